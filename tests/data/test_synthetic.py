import numpy as np
import pytest
import torch

from mvs_pipeline.data.datasets import MVSScene
from mvs_pipeline.data.stats import source_angles, texture_level
from mvs_pipeline.data.synthetic import (
    SynthConfig,
    covisibility,
    generate,
    look_at,
    render_scene,
    sample_cameras,
    score_pairs,
    sparse_depth_range,
)
from mvs_pipeline.data.textures import Material, make_noise_table, random_material, shade_albedo
from mvs_pipeline.geometry import depth_to_world_points, project_points, transform_points
from mvs_pipeline.io.mvsnet import read_cam_txt, read_pair_txt

TINY = SynthConfig(height=64, width=80, views=4, supersample=1)


@pytest.fixture(scope="module")
def scene():
    return render_scene(1, 7, SynthConfig(height=96, width=128, views=4, supersample=1, layout="orbit"))


def test_render_is_deterministic_from_seed():
    a = render_scene(0, 3, TINY)
    b = render_scene(0, 3, TINY)
    c = render_scene(0, 4, TINY)
    assert all(np.array_equal(x, y) for x, y in zip(a["images"], b["images"], strict=True))
    assert np.array_equal(a["depths"], b["depths"]) and np.array_equal(a["cam_from_world"], b["cam_from_world"])
    assert not np.array_equal(a["depths"], c["depths"])


def test_depth_reprojects_onto_the_same_surface(scene):
    """Back-project view 0's depth, project into view 1: where view 1 sees that point, its own
    depth at the landing pixel equals the point's z there (same surface point, exact z-depth)."""
    K = torch.from_numpy(scene["K"])
    T = torch.from_numpy(scene["cam_from_world"])
    depths = torch.from_numpy(scene["depths"]).double()
    H, W = depths.shape[1:]
    world = depth_to_world_points(depths[:1], K[:1], T[:1]).reshape(1, -1, 3)
    uv, z = project_points(transform_points(T[1:2], world), K[1:2])
    grid = torch.stack([2 * uv[0, :, 0] / (W - 1) - 1, 2 * uv[0, :, 1] / (H - 1) - 1], -1).reshape(1, H, W, 2)
    d1 = torch.nn.functional.grid_sample(depths[1:2, None], grid, align_corners=True)[0, 0].reshape(-1)
    lo = -torch.nn.functional.max_pool2d(-depths[1:2, None], 3, 1, 1)
    hi = torch.nn.functional.max_pool2d(depths[1:2, None], 3, 1, 1)
    smooth = torch.nn.functional.grid_sample(((lo > 0) & (hi < lo * 1.05)).double(), grid, mode="nearest",
                                             align_corners=True)[0, 0].reshape(-1) > 0
    z = z[0]
    ok = (depths[0].reshape(-1) > 0) & (z > 0) & smooth
    rel = (d1[ok] - z[ok]).abs() / z[ok]
    visible = rel < 0.1  # not occluded in view 1
    assert visible.sum() > 0.1 * H * W
    # bilinear interpolation of a smooth surface's depth is exact to second order
    assert torch.quantile(rel[visible], 0.5) < 1e-3
    assert (rel[visible] < 0.01).double().mean() > 0.9


def test_depth_is_z_not_ray_length():
    """A camera looking straight at a plane z = 0 from height 500 sees depth 500 at every pixel."""
    import open3d as o3d

    from mvs_pipeline.data.render import Renderer, Scene, render_view

    plane = o3d.geometry.TriangleMesh.create_box(4000, 4000, 1).translate([-2000, -2000, -1])
    sc = Scene(noise_table=make_noise_table(np.random.default_rng(0)))
    sc.add(plane, Material("noise", np.full((3, 3), 0.5), 0.05))
    pose = look_at(np.array([0.0, 0, 500]), np.array([0.0, 0, 0]), up=np.array([0.0, 1, 0]))
    K = np.array([[60.0, 0, 39.5], [0, 60.0, 31.5], [0, 0, 1]])
    r = render_view(Renderer(sc), K, pose, 64, 80, supersample=1)
    assert np.allclose(r.depth, 500.0, rtol=1e-5)
    assert r.image.shape == (64, 80, 3) and r.image.dtype == np.uint8


def test_generate_writes_mvsnet_layout_and_resumes(tmp_path):
    stats = generate(tmp_path, 2, 11, TINY)
    assert stats["rendered"] == 2
    scene_dir = tmp_path / "scene_00000"
    for sub, ext in (("images", ".jpg"), ("depths", ".npy"), ("masks", ".png")):
        assert len(list((scene_dir / sub).glob(f"*{ext}"))) == TINY.views
    cam = read_cam_txt(scene_dir / "cams" / "00000000_cam.txt")
    depth = np.load(scene_dir / "depths" / "00000000.npy")
    assert depth.dtype == np.float32
    # a views-stage-like range (percentiles of covisible depths): it holds nearly all of the GT
    valid = depth[depth > 0]
    assert cam.depth_num == 192 and 0 < cam.depth_min < cam.depth_max
    assert ((valid >= cam.depth_min) & (valid <= cam.depth_max)).mean() > 0.95
    pairs = read_pair_txt(scene_dir / "pair.txt")
    assert set(pairs) == set(range(TINY.views)) and all(0 not in [s for s, _ in pairs[0]] for _ in [0])
    assert MVSScene(scene_dir).view_ids() == list(range(TINY.views))
    assert generate(tmp_path, 2, 11, TINY)["skipped"] == 2


def test_pair_scores_prefer_overlapping_views(scene):
    pairs = score_pairs(scene["K"], scene["cam_from_world"], scene["depths"], num_sources=3)
    for ref, srcs in pairs.items():
        scores = [s for _, s in srcs]
        assert scores == sorted(scores, reverse=True) and ref not in [v for v, _ in srcs]


def test_synth_command(tmp_path):
    from mvs_pipeline.cli import main

    assert main(["synth", str(tmp_path), "--scenes", "1", "--views", "2", "--size", "32x48", "--supersample", "1"]) == 0
    assert (tmp_path / "scene_00000" / "scene.json").exists()
    assert main(["synth", str(tmp_path), "--size", "big"]) != 0


# --------------------------------------------------------------------------- realism (issue #10)


def _neighbour_angles(poses: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Angle (degrees) at ``target`` from each camera to its nearest other camera."""
    c = np.stack([-p[:3, :3].T @ p[:3, 3] for p in poses]) - target
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(c @ c.T, -1, 1)))
    np.fill_diagonal(ang, np.inf)
    return ang.min(axis=1)


@pytest.mark.parametrize("layout", ["orbit", "hemisphere"])
def test_rigs_place_neighbours_5_to_15_degrees_apart(layout):
    for index in range(5):
        rng = np.random.default_rng([9, index])
        _, poses = sample_cameras(rng, layout, 24, 256, 320)
        near = _neighbour_angles(poses, np.array([0.0, 0, 60]))
        assert 4.0 < np.median(near) < 15.0, (layout, index, np.median(near))


def test_walk_moves_a_few_degrees_per_frame():
    rng = np.random.default_rng(3)
    _, poses = sample_cameras(rng, "walk", 24, 256, 320)
    centres = np.stack([-p[:3, :3].T @ p[:3, 3] for p in poses])
    dist = -centres[:, 1].mean()
    step = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert 2.0 < np.degrees(np.median(step) / dist) < 7.0
    assert np.all(np.stack([p[2, 1] for p in poses]) > 0.9)  # all look along +y


@pytest.fixture(scope="module")
def rig_scene():
    """A 12-view orbit at 64x80: enough views to rank 4 sources."""
    return render_scene(2, 21, SynthConfig(height=64, width=80, views=12, supersample=1, layout="orbit"))


def test_best_sources_are_5_to_15_degrees_away(rig_scene):
    angles = source_angles(rig_scene["K"], rig_scene["cam_from_world"], rig_scene["depths"], rig_scene["pairs"])
    median = np.nanmedian(angles, axis=0)
    assert np.all(np.isfinite(median))
    assert 4.0 < median[0] < 12.0 and median[3] < 20.0, median
    assert median[0] <= median[3]


def test_depth_ranges_are_like_the_views_stage(rig_scene):
    ratios = np.array([hi / lo for lo, hi in rig_scene["ranges"]])
    assert 1.3 < np.median(ratios) < 4.0, ratios
    assert rig_scene["info"]["range_source"].count("sparse") == 12
    # the same rule as views.depth_range on the covisible samples
    cov = covisibility(rig_scene["K"], rig_scene["cam_from_world"], rig_scene["depths"], seed=5)
    lo, hi, src = sparse_depth_range(cov[0], rig_scene["depths"][0])
    z = cov[0]["z"][cov[0]["visible"].any(axis=0)]
    p1, p99 = np.percentile(z, [1, 99])
    assert src == "sparse" and np.isclose(lo, p1 - 0.1 * (p99 - p1)) and np.isclose(hi, p99 + 0.1 * (p99 - p1))


def test_sparse_range_falls_back_to_gt_without_covisible_points():
    depth = np.full((4, 5), 500.0, np.float32)
    depth[0, 0] = 800.0
    cov = {"z": np.array([500.0, 800.0]), "visible": np.zeros((3, 2), bool), "angle": np.zeros((3, 2))}
    lo, hi, src = sparse_depth_range(cov, depth)
    assert src == "gt" and np.isclose(lo, 495.0) and np.isclose(hi, 808.0)


def test_rendered_views_have_photo_like_texture():
    """Median 7x7 local std at 320 px over surface pixels, the issue's measure (real photos 0.04-0.09,
    the old generator 0.004-0.016)."""
    data = render_scene(0, 1, SynthConfig(height=256, width=320, views=3, supersample=1))
    levels = [texture_level(im, d > 0) for im, d in zip(data["images"], data["depths"], strict=True)]
    assert 0.03 < np.median(levels) < 0.12, levels


def test_materials_have_photo_like_statistics():
    """A fronto-parallel patch of each of 40 materials seen with a 2-unit pixel footprint: most are
    textured like photos, a few stay flat."""
    rng = np.random.default_rng(4)
    table = make_noise_table(rng)
    v, u = np.mgrid[0:96, 0:128].astype(np.float64)
    points = np.stack([u.ravel() * 2.0, v.ravel() * 2.0, np.full(u.size, 7.0)], 1) + 300.0
    footprint = np.full(len(points), 2.0)
    levels = []
    for _ in range(40):
        albedo = shade_albedo(random_material(rng), points, table, footprint)
        srgb = (np.clip(albedo / np.median(albedo) * 0.4, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)
        levels.append(texture_level(srgb.reshape(96, 128, 3), width=128))
    levels = np.array(levels)
    assert np.median(levels) > 0.04, np.median(levels)
    assert (levels < 0.01).mean() < 0.2


def test_detail_below_the_pixel_fades_out():
    """Seen from far away (large footprint) a fine noise texture averages out instead of aliasing."""
    rng = np.random.default_rng(0)
    table = make_noise_table(rng)
    points = rng.uniform(0, 500, (4000, 3))
    m = Material("noise", np.array([[0.1, 0.1, 0.1], [0.9, 0.9, 0.9]]), scale=0.5, octaves=3, gain=0.9, detail=0.0)
    near = shade_albedo(m, points, table, np.full(len(points), 0.1))
    far = shade_albedo(m, points, table, np.full(len(points), 50.0))
    assert near.std() > 0.15 and far.std() < 0.01

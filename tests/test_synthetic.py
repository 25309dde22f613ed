import numpy as np
import pytest
import torch

from mvs_pipeline.data.datasets import MVSScene
from mvs_pipeline.data.synthetic import SynthConfig, generate, look_at, render_scene, score_pairs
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
    from mvs_pipeline.data.textures import Material

    plane = o3d.geometry.TriangleMesh.create_box(4000, 4000, 1).translate([-2000, -2000, -1])
    sc = Scene(noise_table=np.random.default_rng(0).random(1 << 16))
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
    assert cam.depth_min <= depth[depth > 0].min() and cam.depth_max >= depth.max()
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

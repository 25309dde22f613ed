"""Fuse stage on rendered scenes with exact depth, plus the consistency/normal geometry it uses."""

from __future__ import annotations

from functools import partial

import cv2
import numpy as np
import open3d as o3d
import pytest
import torch
from scenes import render_scene, write_workspace

from mvs_pipeline.errors import InputError, StageError
from mvs_pipeline.evaluation.pointcloud import precision_recall
from mvs_pipeline.geometry.consistency import dynamic_keep, forward_backward, sample_bilinear
from mvs_pipeline.geometry.normals import normals_from_depth
from mvs_pipeline.io.depthmap import save_map
from mvs_pipeline.io.masks import write_mask
from mvs_pipeline.io.ply import read_point_ply
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages.fuse import FuseConfig

run = partial(run_stage, "fuse")


@pytest.fixture(scope="module")
def table():
    return render_scene("table", num_cams=16)


@pytest.fixture(scope="module")
def gt_points(table):
    # The reconstructable surface: seen by >= min_views + 1 = 5 cameras (like DTU's observation mask).
    return table.visible_surface_points(min_views=5)


def _cloud(ws) -> np.ndarray:
    d = read_point_ply(ws.fused_ply_path)
    return np.stack([d["x"], d["y"], d["z"]], 1)


def _noisy(table, sigma: float, outlier_frac: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    depths, outliers = {}, {}
    for n in table.names:
        d = table.depths[n].copy()
        valid = d > 0
        d[valid] *= 1 + rng.normal(0, sigma, valid.sum())
        out = valid & (rng.random(d.shape) < outlier_frac)
        lo, hi = d[valid].min(), d[valid].max()
        d[out] = rng.uniform(0.8 * lo, 1.2 * hi, out.sum())
        depths[n], outliers[n] = d.astype(np.float32), out
    return depths, outliers


def test_gt_depth_fuses_to_f_above_098(table, gt_points, tmp_path):
    ws = write_workspace(table, tmp_path / "ws")
    summary = run(ws, FuseConfig())
    pts = _cloud(ws)
    th = 0.005 * table.scene_size
    p, r, f = precision_recall(pts, gt_points, th)
    assert f >= 0.98, (p, r, f)
    assert summary["points"] == len(pts)
    name = table.names[0]
    per = summary["images"][name]
    assert per["pixels"] >= per["after_photometric"] >= per["after_geometric"] >= per["after_mask_bbox"] > 0
    mask = cv2.imread(str(ws.filter_mask_path(name)), cv2.IMREAD_GRAYSCALE)
    assert mask.shape == (table.height, table.width) and (mask > 0).sum() == per["after_mask_bbox"]
    cloud = o3d.io.read_point_cloud(str(ws.fused_ply_path))
    assert len(cloud.points) == len(pts) and cloud.has_colors() and cloud.has_normals()
    ply = read_point_ply(ws.fused_ply_path)
    # min_views 4 agreeing sources, 2 within half the thresholds (tight_views) or 1 within a quarter
    # (pair_factor): >= 2 views a point
    assert {"confidence", "views"} <= set(ply) and ply["views"].min() >= 2


def test_tight_agreement_keeps_surface_seen_by_few_views_and_no_outliers(table, gt_points, tmp_path):
    depths, outliers = _noisy(table, sigma=0.0005, outlier_frac=0.10)
    ws = write_workspace(table, tmp_path / "ws", depths=depths)
    results = {}
    for tight in (0, 2):
        summary = run(ws, FuseConfig(tight_views=tight, pair_factor=0.0), overwrite=True)
        views = read_point_ply(ws.fused_ply_path)["views"]
        kept = sum((cv2.imread(str(ws.filter_mask_path(n)), 0) > 0)[outliers[n]].sum() for n in table.names)
        results[tight] = (summary["points"], int(views.min()), kept / sum(o.sum() for o in outliers.values()),
                          precision_recall(_cloud(ws), gt_points, 0.005 * table.scene_size))
    (n0, v0, out0, (p0, r0, _)), (n2, v2, out2, (p2, r2, _)) = results[0], results[2]
    assert v0 >= 5 and v2 == 3 and n2 > n0, results  # 2 tightly agreeing sources are enough
    assert r2 > r0 and p2 > min(0.97, p0 - 0.01) and out0 < 0.05 and out2 < 0.05, results  # more surface, no outliers
    with pytest.raises(ValueError, match="tight_factor"):
        FuseConfig(tight_factor=0.0)


def test_pair_agreement_keeps_surface_seen_by_two_views_and_no_outliers(table, tmp_path):
    depths, outliers = _noisy(table, sigma=0.0005, outlier_frac=0.10)
    ws = write_workspace(table, tmp_path / "ws", depths=depths)
    seen_by_two = table.visible_surface_points(min_views=2)  # the surface two of the cameras see
    results = {}
    for factor in (0.0, 0.25):
        summary = run(ws, FuseConfig(pair_factor=factor), overwrite=True)
        views = read_point_ply(ws.fused_ply_path)["views"]
        kept = sum((cv2.imread(str(ws.filter_mask_path(n)), 0) > 0)[outliers[n]].sum() for n in table.names)
        results[factor] = (summary["points"], int(views.min()), kept / sum(o.sum() for o in outliers.values()),
                           precision_recall(_cloud(ws), seen_by_two, 0.005 * table.scene_size))
    (n0, v0, out0, (p0, r0, _)), (n1, v1, out1, (p1, r1, _)) = results[0.0], results[0.25]
    assert v0 == 3 and v1 == 2 and n1 > n0, results  # one closely agreeing source is enough
    assert r1 > r0 and p1 > p0 - 0.01 and out0 < 0.05 and out1 < 0.05, results  # more surface, outliers out
    with pytest.raises(ValueError, match="pair_factor"):
        FuseConfig(pair_factor=1.5)


def test_normals_point_to_the_camera_and_match_the_surface(table, tmp_path):
    ws = write_workspace(table, tmp_path / "ws")
    run(ws, FuseConfig())
    ply = read_point_ply(ws.fused_ply_path)
    pts = np.stack([ply["x"], ply["y"], ply["z"]], 1)
    nrm = np.stack([ply["nx"], ply["ny"], ply["nz"]], 1)
    on_plate = np.abs(pts[:, 2]) < 1e-3  # the plate's top face, normal +z
    assert on_plate.sum() > 1000
    assert np.median(nrm[on_plate, 2]) > 0.99


@pytest.mark.parametrize("mode", ["static", "dynamic"])
def test_outliers_removed_and_f_stays_high(table, gt_points, tmp_path, mode):
    depths, outliers = _noisy(table, sigma=0.002, outlier_frac=0.10)
    ws = write_workspace(table, tmp_path / "ws", depths=depths)
    run(ws, FuseConfig(geometric=mode))
    kept = sum((cv2.imread(str(ws.filter_mask_path(n)), 0) > 0)[outliers[n]].sum() for n in table.names)
    removed = 1 - kept / sum(o.sum() for o in outliers.values())
    assert removed >= 0.95, removed
    p, r, f = precision_recall(_cloud(ws), gt_points, 0.005 * table.scene_size)
    assert f >= 0.9, (mode, p, r, f)


def test_photometric_filter_uses_confidence(table, tmp_path):
    confs = {n: np.where(table.depths[n] > 0, 0.9, 0).astype(np.float32) for n in table.names}
    confs[table.names[0]][:, : table.width // 2] = 0.3
    ws = write_workspace(table, tmp_path / "ws", confs=confs)
    summary = run(ws, FuseConfig(min_confidence=0.5))
    mask = cv2.imread(str(ws.filter_mask_path(table.names[0])), 0) > 0
    assert mask[:, : table.width // 2].sum() == 0 and mask[:, table.width // 2:].sum() > 1000
    per = summary["images"][table.names[0]]
    assert per["after_photometric"] < per["pixels"]


def test_photometric_mean_mode(table, tmp_path):
    rng = np.random.default_rng(0)
    confs = {n: np.where(table.depths[n] > 0, rng.uniform(0.6, 1.0, table.depths[n].shape), 0).astype(np.float32)
             for n in table.names}
    ws = write_workspace(table, tmp_path / "ws", confs=confs)
    per = run(ws, FuseConfig(photometric="mean"))["images"][table.names[0]]
    assert 0.4 < per["after_photometric"] / per["pixels"] < 0.6


def test_depth_maps_at_lower_resolution_than_images(table, gt_points, tmp_path):
    ws = write_workspace(table, tmp_path / "ws", depth_scale=0.5)
    run(ws, FuseConfig())
    p, r, f = precision_recall(_cloud(ws), gt_points, 0.01 * table.scene_size)
    assert p > 0.99 and f > 0.95, (p, r, f)


def test_masks_and_bbox_honoured(table, tmp_path):
    """Masks of the half of the scene with x < 0 (as the sfm stage stages them: OUT/masks, the images'
    pixels): fusion keeps a point only inside the mask of every image that frames it, then the box."""
    ws = write_workspace(table, tmp_path / "ws")
    for n in table.names:
        d = table.depths[n]
        v, u = np.mgrid[0:table.height, 0:table.width]
        rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(table.K[n]).T
        T = np.linalg.inv(table.cam_from_world[n])
        X = (rays * d.reshape(-1, 1)) @ T[:3, :3].T + T[:3, 3]
        write_mask(ws.mask_path(n), ((X[:, 0] < 0) & (d.reshape(-1) > 0)).reshape(d.shape))
    bbox = [-1.0, -1.0, -0.1, 1.0, 1.0, 1.0]
    summary = run(ws, FuseConfig(bbox=bbox))
    assert summary["masks"] and summary["totals"]["outside_masks"] >= 0
    pts = _cloud(ws)
    assert len(pts) > 1000
    assert (pts >= np.array(bbox[:3]) - 1e-5).all() and (pts <= np.array(bbox[3:]) + 1e-5).all()
    assert (pts[:, 0] < 0.02 * table.scene_size).all()
    assert summary["totals"]["after_mask_bbox"] < 0.7 * summary["totals"]["after_geometric"]


def test_no_depth_maps_is_a_clear_error(table, tmp_path):
    ws = write_workspace(table, tmp_path / "ws", with_depth=False)
    with pytest.raises(InputError, match="no depth maps"):
        run(ws, FuseConfig())


def test_mismatched_map_sizes_are_a_clear_error(table, tmp_path):
    ws = write_workspace(table, tmp_path / "ws")
    save_map(ws.depth_path(table.names[0]), np.ones((table.width, table.height), np.float32))  # transposed
    with pytest.raises(InputError, match="aspect"):
        run(ws, FuseConfig())
    ws = write_workspace(table, tmp_path / "ws2")
    save_map(ws.conf_path(table.names[1]), np.ones((10, 10), np.float32))
    with pytest.raises(InputError, match="confidence map"):
        run(ws, FuseConfig())


def test_empty_result_names_the_threshold(table, tmp_path):
    confs = {n: np.full((table.height, table.width), 0.2, np.float32) for n in table.names}
    ws = write_workspace(table, tmp_path / "ws", confs=confs)
    with pytest.raises(StageError, match="min_confidence"):
        run(ws, FuseConfig())
    depths, _ = _noisy(table, sigma=0.2, outlier_frac=0.0)
    ws = write_workspace(table, tmp_path / "ws2", depths=depths)
    with pytest.raises(StageError, match="geometric filter"):
        run(ws, FuseConfig(max_reproj_px=0.01, max_rel_depth=1e-5, pair_factor=0.0))
    assert not ws.fused_ply_path.exists() and not ws.is_done("fuse")


def test_cli_fuse_error_exit_code(table, tmp_path, capsys):
    from mvs_pipeline.cli import main

    ws = write_workspace(table, tmp_path / "ws", with_depth=False)
    assert main(["fuse", str(ws.root)]) != 0
    assert "no depth maps" in capsys.readouterr().err


# --- geometry --------------------------------------------------------------------------------------

def test_sample_bilinear_known_values_and_invalid_neighbours():
    img = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    val, ok = sample_bilinear(img, torch.tensor([0.0, 2.0, 1.5, -0.1, float("nan")]),
                              torch.tensor([0.0, 1.0, 0.5, 0.0, 0.0]))
    assert val[:3].tolist() == [1.0, 6.0, 4.0] and ok.tolist() == [True, True, True, False, False]
    img[0, 0] = 0
    _, ok = sample_bilinear(img, torch.tensor([0.5, 2.0]), torch.tensor([0.5, 1.0]))
    assert ok.tolist() == [False, True]


def test_forward_backward_detects_depth_error(table):
    a, b = table.names[0], table.names[1]
    Ka = torch.tensor(table.K[a], dtype=torch.float32)
    Kb = torch.tensor(table.K[b], dtype=torch.float32)
    T = torch.tensor(table.cam_from_world[b] @ np.linalg.inv(table.cam_from_world[a]), dtype=torch.float32)
    da = torch.from_numpy(table.depths[a])
    ys, xs = torch.nonzero(da > 0, as_tuple=True)
    uv = torch.stack([xs.float(), ys.float()], 1)
    rep = forward_backward(uv, da[ys, xs], Ka, Kb, T, torch.from_numpy(table.depths[b]))
    good = rep.valid & (rep.dist < 1) & (rep.rel < 0.01)
    assert good.float().mean() > 0.6
    assert rep.dist[good].median() < 0.05
    rep2 = forward_backward(uv, da[ys, xs] * 1.05, Ka, Kb, T, torch.from_numpy(table.depths[b]))
    assert (rep2.valid & (rep2.rel < 0.01)).float().mean() < 0.05
    with pytest.raises(ValueError):
        forward_backward(uv[:, :1], da[ys, xs], Ka, Kb, T, torch.from_numpy(table.depths[b]))


def test_dynamic_keep_levels():
    counts = torch.tensor([[1, 3, 0], [2, 3, 3], [2, 3, 4]])
    assert dynamic_keep(counts, torch.tensor([2, 3, 4])).tolist() == [False, True, True]


def test_normals_of_a_tilted_plane():
    K = torch.tensor([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])
    n_true = torch.tensor([0.0, -0.6, -0.8])  # plane n.p = -2 seen from the origin
    rays = torch.linalg.inv(K) @ torch.stack(torch.meshgrid(torch.arange(40.0), torch.arange(30.0),
                                                            indexing="xy") + (torch.ones(30, 40),), 0).reshape(3, -1)
    depth = (-2.0 / (n_true @ rays)).reshape(30, 40)
    n, ok = normals_from_depth(depth, K)
    assert ok.all()
    assert torch.allclose(n.reshape(-1, 3), n_true.expand(1200, 3), atol=1e-4)
    depth[:, :20] = 0
    n, ok = normals_from_depth(depth, K)
    assert not ok[:, :20].any() and ok[:, 21:].all()
    assert torch.allclose(n[:, 25], n_true.expand(30, 3), atol=1e-4)


def test_object_region_crops_the_cloud_and_counts_the_cut(table, tmp_path):
    from mvs_pipeline.geometry.object_region import ObjectRegion
    from mvs_pipeline.io.region import write_object_region

    ws = write_workspace(table, tmp_path / "ws")
    region = ObjectRegion(np.array([-0.3, -1.0, -0.3]), np.array([0.3, 1.0, 0.3]), need=1, cameras=len(table.names))
    write_object_region(ws.object_region_path, region, {"from": "test"})
    summary = run(ws, FuseConfig())
    pts = _cloud(ws)
    assert len(pts) > 500 and (np.abs(pts[:, [0, 2]]) <= 0.3 + 1e-5).all()
    assert summary["object_region"] and summary["totals"]["outside_object"] > 0
    assert summary["points"] == len(pts)


def _floater_views(src_conf: float = 1.0):
    """A wall at depth 4 seen by a reference and three sources shifted along x, and a floating 7x7 patch at
    depth 2 in the reference that the first source also has (so one source agrees with it exactly) while
    the other two see the wall through it."""
    from mvs_pipeline.geometry.intrinsics import PinholeCamera
    from mvs_pipeline.stages.fuse import view_of

    f, c, n = 20.0, 15.0, 31
    K = np.array([[f, 0, c], [0, f, c], [0, 0, 1]])

    def cam(tx: float) -> PinholeCamera:
        T = np.eye(4)
        T[0, 3] = -tx
        return PinholeCamera(name=f"c{tx}", K=K, cam_from_world=T, width=n, height=n)

    ref = np.full((n, n), 4.0, np.float32)
    ref[12:19, 12:19] = 2.0
    first = np.full((n, n), 4.0, np.float32)
    first[12:19, 10:17] = 2.0  # the same patch seen from x = 0.2: shifted by f * 0.2 / 2 = 2 px
    sources = [view_of(cam(tx), d, np.full((n, n), src_conf, np.float32))
               for tx, d in ((0.2, first), (-0.2, np.full((n, n), 4.0, np.float32)),
                             (0.4, np.full((n, n), 4.0, np.float32)))]
    return view_of(cam(0.0), ref), np.ones((n, n), np.float32), sources


def test_free_space_removes_a_floater_that_one_source_confirms():
    from mvs_pipeline.stages.fuse import filter_reference

    ref, conf, sources = _floater_views()
    patch = np.zeros((31, 31), bool)
    patch[12:19, 12:19] = True
    plain = filter_reference(ref, conf, sources, FuseConfig(edge_px=0))
    assert plain.mask[patch].all()  # the pair rule keeps the floater
    for views in (1, 2):
        res = filter_reference(ref, conf, sources, FuseConfig(free_space_views=views, edge_px=0))
        assert not res.mask[patch].any() and res.counts["removed_free_space"] == patch.sum()
        assert (res.mask == (plain.mask & ~patch)).all()  # the wall, occluded or not, stays
    assert filter_reference(ref, conf, sources, FuseConfig(free_space_views=3, edge_px=0)).mask[patch].all()
    # a source's unconfident depth is no evidence of free space
    ref, conf, untrusted = _floater_views(src_conf=0.2)
    assert filter_reference(ref, conf, untrusted, FuseConfig(free_space_views=1, edge_px=0)).mask[patch].all()
    with pytest.raises(ValueError, match="free_space_views"):
        FuseConfig(free_space_views=-1)


def test_edge_filter_drops_one_source_pixels_at_silhouettes():
    from mvs_pipeline.stages.fuse import filter_reference

    ref, conf, sources = _floater_views()
    plain = filter_reference(ref, conf, sources, FuseConfig(edge_px=0))
    res = filter_reference(ref, conf, sources, FuseConfig(edge_px=2, edge_rule="pair"))
    inner = np.zeros((31, 31), bool)
    inner[14:17, 14:17] = True
    ring = np.zeros((31, 31), bool)
    ring[12:19, 12:19] = True
    ring &= ~inner
    # the patch's border pixels (kept by one source alone) go, its interior and the wall (kept by two
    # tightly agreeing sources) stay
    assert res.mask[inner].all() and not res.mask[ring].any()
    assert (res.mask == (plain.mask & ~ring)).all() and res.counts["removed_at_edges"] == ring.sum()
    # 'all' also drops the wall's pixels beside the patch
    every = filter_reference(ref, conf, sources, FuseConfig(edge_px=2))
    assert not every.mask[12:19, 10].any() and every.mask[12:19, 9].all()
    # a band of 1: the edge pixels alone (the patch's outer ring, the wall's column beside it)
    one = filter_reference(ref, conf, sources, FuseConfig(edge_px=1))
    assert not one.mask[12:19, 11].any() and one.mask[12:19, 10].all() and one.mask[13:18, 13].all()
    assert not one.mask[12:19, 12].any()


def _wall_views(n: int = 31):
    """A wall at depth 4 seen by a reference and three sources shifted along x (all confident), the
    reference's own confidence 1 except an unconfident 5x5 patch inside the object (rows and columns 8-12)
    and the columns from 22 on, which lie outside the object's mask (columns < 22)."""
    from mvs_pipeline.geometry.intrinsics import PinholeCamera
    from mvs_pipeline.stages.fuse import view_of

    K = np.array([[20.0, 0, 15.0], [0, 20.0, 15.0], [0, 0, 1]])

    def cam(tx: float) -> PinholeCamera:
        T = np.eye(4)
        T[0, 3] = -tx
        return PinholeCamera(name=f"c{tx}", K=K, cam_from_world=T, width=n, height=n)

    wall = np.full((n, n), 4.0, np.float32)
    sources = [view_of(cam(tx), wall, np.ones((n, n), np.float32)) for tx in (0.2, -0.2, 0.4)]
    conf = np.ones((n, n), np.float32)
    conf[8:13, 8:13] = 0.2
    conf[:, 22:] = 0.2
    mask = np.zeros((n, n), bool)
    mask[:, :22] = True
    return view_of(cam(0.0), wall), conf, sources, mask


def test_unconfident_patch_inside_a_mask_borders_no_silhouette_band():
    """With a mask the 1 px ring around an unconfident patch inside it is kept (it is the object, not a
    background past a silhouette); the column beside the mask's border is still dropped, and without a mask
    (or with fuse.edge_holes_in_mask) the ring is dropped as before."""
    from mvs_pipeline.stages.fuse import filter_reference

    ref, conf, sources, mask = _wall_views()
    ring = np.zeros((31, 31), bool)
    ring[7:14, 7:14] = True
    ring[8:13, 8:13] = False
    cfg = FuseConfig(min_views=3, edge_px=1)
    masked = filter_reference(ref, conf, sources, cfg, None, mask)
    old = filter_reference(ref, conf, sources, FuseConfig(min_views=3, edge_px=1, edge_holes_in_mask=True),
                           None, mask)
    plain = filter_reference(ref, conf, sources, cfg)
    assert masked.mask[ring].all() and not old.mask[ring].any() and not plain.mask[ring].any()
    assert not masked.mask[8:13, 8:13].any()  # the patch itself fails the photometric filter
    assert not masked.mask[3:28, 21].any() and masked.mask[3:28, 20].all()  # the mask's border is an edge
    assert not masked.mask[:, 22:].any()
    assert masked.counts["removed_at_edges"] == old.counts["removed_at_edges"] - ring.sum()
    # without a mask the setting changes nothing
    other = filter_reference(ref, conf, sources, FuseConfig(min_views=3, edge_px=1, edge_holes_in_mask=True))
    assert (other.mask == plain.mask).all() and other.counts == plain.counts

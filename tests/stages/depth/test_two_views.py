"""Two views with known cameras (a stereo pair as an MVSNet folder): depth maps with one source
through `--until depth`, then fusion with min_views lowered (and said) to the one source there is."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from frame_fixtures import render_orbit, ring_cameras, write_images, write_model

from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.depthmap import load_map
from mvs_pipeline.io.mvsnet import MVSNetCam, write_cam_txt
from mvs_pipeline.io.ply import read_point_ply
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages.sfm import stage as sfm
from mvs_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[3]
W, H = 300, 200  # not multiples of 64: the depth maps must keep this size


def mvs_recon(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mvs_pipeline", *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """A rendered stereo pair 6 degrees apart as an MVSNet folder (no pair.txt), with its true depths."""
    root = tmp_path_factory.mktemp("pair")
    cams, depths = render_orbit(root / "render", n=2, step_deg=6.0, width=W, height=H, focal=280.0)
    scan = root / "scan"
    (scan / "images").mkdir(parents=True)
    finite = np.concatenate([d[np.isfinite(d)] for d in depths.values()])
    lo, hi = 0.9 * float(finite.min()), 1.1 * float(finite.max())
    truth = {}
    for i, cam in enumerate(cams):
        name = f"{i:08d}.png"
        (root / "render" / cam.name).rename(scan / "images" / name)
        write_cam_txt(scan / "cams" / f"{i:08d}_cam.txt",
                      MVSNetCam(cam.K, cam.cam_from_world, lo, (hi - lo) / 191, 192, hi))
        truth[name] = (cam, np.where(np.isfinite(depths[cam.name]), depths[cam.name], 0.0))
    return scan, truth


def _agreement(depth: np.ndarray, conf: np.ndarray, gt: np.ndarray) -> float:
    valid = (depth > 0) & (gt > 0) & (conf > 0.5)
    assert valid.mean() > 0.2, valid.mean()
    return float((np.abs(depth[valid] - gt[valid]) < 0.02 * gt[valid]).mean())


def test_stereo_pair_until_depth_then_fusion(pair, tmp_path):
    scan, truth = pair
    out = tmp_path / "out"
    threads = tmp_path / "threads.yaml"  # default settings, one torch thread (a loaded 2-core machine)
    threads.write_text("depth:\n  num_threads: 1\nfuse:\n  num_threads: 1\n")
    proc = mvs_recon(scan, out, "--until", "depth", "--depth-method", "planesweep", "--config", threads)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ws = Workspace(out)
    assert ws.read_summary("sfm")["num_registered"] == 2
    for name, (_, gt) in truth.items():
        depth, conf = load_map(ws.depth_path(name)), load_map(ws.conf_path(name))
        assert depth.shape == (H, W)  # the resolution is kept: not floored to 192x256
        # one source view is enough for depth: most confident pixels within 2% of the truth
        assert _agreement(depth, conf, gt) > 0.7
    images = ws.read_summary("depth")["images"]
    assert images["00000000.png"]["sources"] == ["00000001.png"]  # one source, not repeated to fill 4
    assert images["00000001.png"]["sources"] == ["00000000.png"]
    assert not ws.fused_ply_path.exists()

    proc = mvs_recon(scan, out, "--no-mesh", "--depth-method", "planesweep", "--config", threads)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "depth: already done" in proc.stderr
    # fusion's min_views (4) adapts to the one source, with a warning
    warning = [ln for ln in proc.stderr.splitlines() if ln.startswith("W fuse:")]
    assert warning and "min_views = 4" in warning[0] and "lowered" in warning[0], proc.stderr[-2000:]
    fused = ws.read_summary("fuse")
    assert fused["min_views_lowered"] == dict.fromkeys(truth, 1)
    ply = read_point_ply(ws.fused_ply_path)
    xyz = np.stack([ply["x"], ply["y"], ply["z"]], 1).astype(np.float64)
    assert len(xyz) > 5000
    # the fused points lie on the rendered surface: their depth in the first camera matches the truth
    cam, gt = truth["00000000.png"]
    pc = xyz @ cam.cam_from_world[:3, :3].T + cam.cam_from_world[:3, 3]
    uv = pc @ cam.K.T
    u, v = np.round(uv[:, 0] / uv[:, 2]).astype(int), np.round(uv[:, 1] / uv[:, 2]).astype(int)
    inside = (u >= 0) & (v >= 0) & (u < W) & (v < H) & (pc[:, 2] > 0)
    d = gt[v[inside], u[inside]]
    ok = d > 0
    rel = np.abs(pc[inside, 2][ok] - d[ok]) / d[ok]
    assert inside.mean() > 0.8 and np.median(rel) < 0.01, (inside.mean(), np.median(rel))
    assert ws.report_path.is_file()


def test_a_colmap_model_of_two_images_is_enough(tmp_path):
    cams = ring_cameras(n=2, step_deg=10)
    write_model(tmp_path / "model", cams, np.random.default_rng(0).uniform(-0.6, 0.6, (200, 3)))
    write_images(tmp_path / "photos", [c.name for c in cams])
    ws = Workspace(tmp_path / "out")
    summary = run_stage("sfm", ws, sfm.SfmConfig(), photos=tmp_path / "photos", sfm_model=tmp_path / "model")
    assert summary["num_registered"] == 2
    views = run_stage("views", ws, None)
    assert views["mean_sources"] == 1.0


def test_photos_still_need_three_for_sfm(tmp_path):
    write_images(tmp_path / "photos", ["a.png", "b.png"])
    proc = mvs_recon(tmp_path / "photos", tmp_path / "out")
    assert proc.returncode != 0 and "need at least 3" in proc.stderr


def test_one_source_gives_the_same_depth_as_the_source_repeated():
    """Why the depth stage no longer repeats a lone source to fill num_views: MVSTER averages its
    sources with normalised weights, so the repeats change nothing but the time."""
    from mvs_pipeline.geometry.plane_scene import render_plane_scene
    from mvs_pipeline.models import MVSTER
    from mvs_pipeline.stages.depth.mvster import DepthPredictor

    s = render_plane_scene(64, 128, 2, seed=3)
    imgs = (s.images.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)
    K, T = s.K.numpy().astype(np.float64), s.cam_from_world.numpy().astype(np.float64)
    torch.manual_seed(0)
    pred = DepthPredictor(MVSTER(), device="cpu", max_image_size=128)
    one = pred.predict(imgs, K, T, s.depth_min, s.depth_max)
    rep = [0, 1, 1, 1]
    four = pred.predict(imgs[rep], K[rep], T[rep], s.depth_min, s.depth_max)
    assert np.allclose(one.depth, four.depth, rtol=1e-4) and np.allclose(one.confidence, four.confidence, atol=1e-5)


def test_image_sizes_off_the_multiple_keep_their_k(pair, tmp_path):
    """The depth stage reads each image at its own size when it fits max_image_size (no resize, K as
    given), and scales K by the exact factors when it does not."""
    from mvs_pipeline.stages.depth.compute import load_image
    from mvs_pipeline.stages.depth.planesweep import PlaneSweepPredictor

    scan, truth = pair
    ws = Workspace(tmp_path / "out")
    run_stage("sfm", ws, sfm.SfmConfig(), photos=scan)
    cam = truth["00000000.png"][0]
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    name = "00000000.png"
    img, K = load_image(ws, model.cameras[name], PlaneSweepPredictor(device="cpu", max_image_size=1152))
    assert img.shape == (H, W, 3) and np.allclose(K, cam.K)
    img, K = load_image(ws, model.cameras[name], PlaneSweepPredictor(device="cpu", max_image_size=150))
    assert img.shape == (100, 150, 3) and np.allclose(K[:2], cam.K[:2] * 0.5)
    assert cv2.imread(str(ws.images_dir / name)).shape == (H, W, 3)

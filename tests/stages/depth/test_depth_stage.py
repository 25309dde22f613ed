"""Depth stage: a randomly initialised MVSTER end to end, resume, config refusal, memory refusal,
and depth -> fuse with a predictor that returns the rendered ground truth."""

from __future__ import annotations

from functools import partial

import cv2
import numpy as np
import pytest
import torch
from scenes import render_scene, write_workspace

from mvs_pipeline.errors import ConfigError, InputError
from mvs_pipeline.evaluation.pointcloud import precision_recall
from mvs_pipeline.io.depthmap import load_map
from mvs_pipeline.io.ply import read_point_ply
from mvs_pipeline.models.mvster import MVSTER
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages.depth.compute import check_memory
from mvs_pipeline.stages.depth.config import DepthConfig
from mvs_pipeline.stages.depth.mvster import DepthPrediction, DepthPredictor, working_size
from mvs_pipeline.stages.fuse import FuseConfig

run = partial(run_stage, "depth")
fuse = partial(run_stage, "fuse")


@pytest.fixture(scope="module")
def scene():
    return render_scene("table", num_cams=8, width=240, height=180)


@pytest.fixture(scope="module")
def predictor():
    torch.manual_seed(0)
    return DepthPredictor(MVSTER(), device="cpu", max_image_size=256)


class CountingPredictor:
    """Wraps a predictor and counts calls."""

    def __init__(self, inner):
        self.inner, self.calls = inner, 0
        self.max_image_size, self.device = inner.max_image_size, inner.device

    def working_size(self, h, w):
        return self.inner.working_size(h, w)

    def estimate_memory(self, h, w, v):
        return self.inner.estimate_memory(h, w, v)

    def predict(self, *args):
        self.calls += 1
        return self.inner.predict(*args)


class GroundTruthPredictor:
    """Returns the rendered depth of the reference (found by its pose) at the working size."""

    device = "cpu"

    def __init__(self, scene, max_image_size=256):
        self.scene, self.max_image_size = scene, max_image_size

    def working_size(self, h, w):
        return working_size(h, w, self.max_image_size)

    def estimate_memory(self, h, w, v):
        return 1

    def predict(self, images, K, cam_from_world, depth_min, depth_max):
        name = next(n for n in self.scene.names if np.allclose(self.scene.cam_from_world[n], cam_from_world[0]))
        h, w = images[0].shape[:2]
        # nearest resize of the rendered depth: close to (not exactly) the depth for the scaled K
        d = cv2.resize(self.scene.depths[name], (w, h), interpolation=cv2.INTER_NEAREST)
        return DepthPrediction(d, (d > 0).astype(np.float32), K[0], (h, w), images[0].shape[:2])


def test_depth_stage_with_random_mvster(scene, predictor, tmp_path):
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    counting = CountingPredictor(predictor)
    summary = run(ws, DepthConfig(num_views=3, max_image_size=256), method=counting)
    assert counting.calls == len(scene.names) and summary["num_images"] == len(scene.names)
    h, w = working_size(scene.height, scene.width, 256)
    for name in scene.names:
        d, c = load_map(ws.depth_path(name)), load_map(ws.conf_path(name))
        assert d.shape == c.shape == (h, w)
        assert np.isfinite(d).all() and (c >= 0).all() and (c <= 1).all()
        prev = cv2.imread(str(ws.depth_preview_path(name)))
        assert prev is not None and max(prev.shape[:2]) <= 320
        assert cv2.imread(str(ws.conf_preview_path(name))) is not None
    assert len(summary["images"][scene.names[0]]["sources"]) == 2
    # resume: nothing recomputed; one missing map -> only that one
    again = CountingPredictor(predictor)
    run(ws, DepthConfig(num_views=3, max_image_size=256), method=again)
    assert again.calls == 0
    ws.depth_path(scene.names[2]).unlink()
    ws.clear_done("depth")
    run(ws, DepthConfig(num_views=3, max_image_size=256, device="cpu"), method=again)
    assert again.calls == 1
    # a changed config is refused without --overwrite
    with pytest.raises(ConfigError, match="different config"):
        run(ws, DepthConfig(num_views=4, max_image_size=256), method=again)


def test_memory_refusal_suggests_a_size(scene, predictor, tmp_path):
    big = DepthPredictor(predictor.model, device="cpu", max_image_size=1152)
    limit = big.estimate_memory(1200, 1600, 5) // 2
    with pytest.raises(InputError, match="--max-image-size") as err:
        check_memory(big, 1200, 1600, 5, limit)
    size = int(str(err.value).rsplit(" ", 1)[1])
    assert size < 1152 and big.max_image_size == 1152
    assert DepthPredictor(big.model, max_image_size=size).estimate_memory(1200, 1600, 5) <= limit
    assert DepthPredictor(big.model, max_image_size=size + 64).estimate_memory(1200, 1600, 5) > limit
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    with pytest.raises(InputError, match="needs about"):
        run(ws, DepthConfig(memory_limit_gb=0.01), method=predictor)
    assert not ws.depth_path(scene.names[0]).exists()


def test_gt_predictor_depth_then_fuse(scene, tmp_path):
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    run(ws, DepthConfig(num_views=5, max_image_size=256), method=GroundTruthPredictor(scene))
    summary = fuse(ws, FuseConfig(min_views=2))
    assert summary["points"] > 10000
    ply = read_point_ply(ws.fused_ply_path)
    pts = np.stack([ply[k] for k in "xyz"], 1)
    p, _, _ = precision_recall(pts, scene.visible_surface_points(min_views=3), 0.01 * scene.scene_size)
    assert p > 0.97


def test_depth_stage_without_views_is_a_clear_error(scene, predictor, tmp_path):
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    ws.pairs_json_path.unlink()
    with pytest.raises(InputError, match="views"):
        run(ws, DepthConfig(), method=predictor)


def test_depth_cli_with_weights_file(scene, predictor, tmp_path, capsys):
    from mvs_pipeline.cli import main
    from mvs_pipeline.models.checkpoint import save_checkpoint

    ckpt = tmp_path / "random.pt"
    save_checkpoint(ckpt, predictor.model)
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    args = ["depth", str(ws.root), "--weights", str(ckpt), "--device", "cpu", "--max-image-size", "192",
            "--num-views", "3"]
    assert main(args) == 0
    assert all(ws.depth_path(n).is_file() for n in scene.names)
    assert load_map(ws.depth_path(scene.names[0])).shape == working_size(scene.height, scene.width, 192)
    assert main(["depth", str(ws.root), "--num-views", "4"]) != 0  # changed config, no --overwrite
    assert "different config" in capsys.readouterr().err
    ws2 = write_workspace(scene, tmp_path / "ws2", with_depth=False)
    assert main(["depth", str(ws2.root), "--weights", str(tmp_path / "missing.pt")]) != 0
    assert "checkpoint not found" in capsys.readouterr().err
    # the failed run recorded nothing, so the user's fix (another --weights) is not refused
    assert ws2.read_stage_config("depth") is None
    args2 = ["depth", str(ws2.root), "--weights", str(ckpt), "--device", "cpu", "--max-image-size", "192",
             "--num-views", "3"]
    assert main(args2) == 0


def test_planesweep_method_needs_no_weights_and_finds_the_surface(scene, tmp_path):
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    summary = run(ws, DepthConfig(num_views=3, max_image_size=192, method="planesweep", planes=48, device="cpu"))
    assert summary["method"] == "planesweep" and summary["weights"] is None
    close = []
    for name in scene.names:
        d, c = load_map(ws.depth_path(name)), load_map(ws.conf_path(name))
        gt = cv2.resize(scene.depths[name], (d.shape[1], d.shape[0]), interpolation=cv2.INTER_NEAREST)
        valid = (gt > 0) & (c > 0.5)
        assert (c >= 0).all() and (c <= 1).all() and valid.mean() > 0.2
        close.append(float((np.abs(d[valid] - gt[valid]) < 0.05 * gt[valid]).mean()))
    # textured rendered scene at 192 px: confident plane-sweep depths are mostly within 5% of the truth
    assert np.median(close) > 0.6, close


def test_auto_method_and_recorded_keys(scene, tmp_path, predictor):
    assert DepthConfig().chosen_method == "mvster"  # the shipped weights give the better cloud (README)
    assert DepthConfig(weights="mine.pt").chosen_method == "mvster"
    assert DepthConfig(method="mvster").chosen_method == "mvster"
    from mvs_pipeline.stages.depth.stage import record

    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    recorded = record(ws, DepthConfig(method="mvster"))
    assert recorded["method"] == "mvster" and "weights" in recorded and "planes" not in recorded
    auto = record(ws, DepthConfig())
    assert auto["method"] == "mvster" and auto["refine_sweep"] == 64 and "planes" not in auto
    plane_sweep = record(ws, DepthConfig(method="planesweep"))
    assert "weights" not in plane_sweep and "refine_sweep" not in plane_sweep and plane_sweep["planes"] == 96
    cfg = DepthConfig(method="mvster", num_views=3, max_image_size=256, device="cpu")
    run(ws, cfg, method=predictor)
    # another plane count belongs to the other method: the finished MVSTER maps are reused, not refused
    again = run(ws, DepthConfig(method="mvster", num_views=3, max_image_size=256, device="cpu", planes=16),
                method=predictor)
    assert again["computed"] == len(scene.names) and again["method"] == "mvster"
    with pytest.raises(ConfigError, match="changed: method"):
        run(ws, DepthConfig(method="planesweep", num_views=3, max_image_size=256))


def test_masks_limit_the_depth_maps_to_the_dilated_mask(scene, tmp_path):
    """With OUT/masks (as the sfm stage stages them), depth exists only inside each image's mask grown
    by depth.mask_margin; inside it is as good as without masks."""
    from mvs_pipeline.io.masks import dilate_mask, resize_mask, write_mask

    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    for name in scene.names:
        keep = np.zeros((scene.height, scene.width), bool)
        keep[:, : scene.width // 2] = True
        write_mask(ws.mask_path(name), keep)
    cfg = DepthConfig(num_views=3, max_image_size=192, method="planesweep", planes=48, device="cpu")
    summary = run(ws, cfg)
    for name in scene.names:
        d, c = load_map(ws.depth_path(name)), load_map(ws.conf_path(name))
        keep = resize_mask(cv2.imread(str(ws.mask_path(name)), 0) > 0, d.shape)
        region = dilate_mask(keep, round(cfg.mask_margin * np.hypot(*d.shape)))
        assert (d[~region] == 0).all() and (c[~region] == 0).all()
        gt = cv2.resize(scene.depths[name], (d.shape[1], d.shape[0]), interpolation=cv2.INTER_NEAREST)
        valid = keep & (gt > 0) & (c > 0.5)
        assert valid.mean() > 0.1 and (np.abs(d[valid] - gt[valid]) < 0.05 * gt[valid]).mean() > 0.6
        assert 0.5 < summary["images"][name]["region_fraction"] < 0.6

"""Adapt stage: teacher, labels, fine-tuning, self-check and the depth stage using the winner, on a
small rendered scene with a tiny budget (this checks the wiring, resume and decisions, not quality)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scenes import render_scene, write_workspace

from mvs_pipeline.errors import ConfigError, InputError
from mvs_pipeline.io.depthmap import load_map
from mvs_pipeline.pipeline import load_pipeline_config, run_stage
from mvs_pipeline.stages.adapt.stage import CANDIDATES, NETWORK_PLANES, AdaptConfig, _check_reserve
from mvs_pipeline.stages.depth.config import DepthConfig

TINY = {"budget_s": 300.0, "steps": 6, "resolution": 320, "teacher_planes": 48, "holdout": 2, "adabn_samples": 2}


@pytest.fixture(scope="module")
def adapted(tmp_path_factory):
    scene = render_scene("table", num_cams=8, width=320, height=256)
    ws = write_workspace(scene, tmp_path_factory.mktemp("adapt") / "ws", with_depth=False)
    cfgs = load_pipeline_config("fast", {"adapt": TINY, "depth.adapt": "on", "depth.device": "cpu",
                                         "depth.num_views": 3, "depth.max_image_size": 320})
    summary = run_stage("adapt", ws, cfgs["adapt"], depth_cfg=cfgs["depth"])
    return scene, ws, cfgs, summary


def test_adapt_parts_and_decision(adapted):
    scene, ws, _, s = adapted
    assert s["winner"] in CANDIDATES and set(s["consistency"]) == set(CANDIDATES)
    assert s["winner"] == max(CANDIDATES, key=lambda k: s["consistency"][k])
    assert all(0.0 <= v <= 1.0 for v in s["consistency"].values())
    assert len(s["withheld"]) == 2 and all(s["label_coverage"][n] == 0.0 for n in s["withheld"])
    # the labels are few on this small, smoothly textured render, but they are right
    assert s["mean_label_coverage"] > 0.003
    scene_dir = ws.adapt_labels_dir / "scene"
    names = json.loads((scene_dir / "scene.json").read_text())["image_names"]
    errors = []
    for i, name in enumerate(names):
        label = np.load(scene_dir / "depths" / f"{i:08d}.npy")
        gt = cv2.resize(scene.depths[name], label.shape[::-1], interpolation=cv2.INTER_NEAREST)
        m = (label > 0) & (gt > 0)
        errors.append(np.abs(label[m] - gt[m]) / gt[m])
    errors = np.concatenate(errors)
    assert len(errors) > 500 and (errors < 0.02).mean() > 0.8, (len(errors), float((errors < 0.02).mean()))
    assert 0 < s["train"]["steps"] <= 6 and ws.adapt_weights_path.is_file()
    assert set(s["times"]) >= {"teacher_s", "labels_s", "finetune_s", "check_s", "total_s"}
    assert all(ws.adapt_teacher_dir.joinpath(f"{n.rsplit('.', 1)[0]}.depth.npy").is_file() for n in scene.names)
    assert (ws.adapt_labels_dir / "scene" / "scene.json").is_file()


def test_rerun_is_skipped_and_depth_uses_the_winner(adapted):
    _, ws, cfgs, s = adapted
    assert run_stage("adapt", ws, cfgs["adapt"], depth_cfg=cfgs["depth"]) == s  # done: skipped
    depth = run_stage("depth", ws, cfgs["depth"])
    assert depth["method"] == s["method"]
    if s["winner"] == "adapted":
        assert depth["weights"] == str(ws.adapt_weights_path)
    name = next(iter(depth["images"]))
    assert load_map(ws.depth_path(name)).shape == tuple(depth["images"][name]["size"])


def test_depth_with_adapt_needs_the_adapt_stage(tmp_path):
    scene = render_scene("table", num_cams=6, width=160, height=120)
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    cfgs = load_pipeline_config("fast", {"depth.adapt": "on"})
    with pytest.raises(InputError, match="adapt stage has not run"):
        run_stage("depth", ws, cfgs["depth"])
    assert ws.read_stage_config("depth") is None


def test_adapt_config_checks():
    with pytest.raises(ValueError):
        AdaptConfig(holdout=0)
    with pytest.raises(ConfigError, match="unknown key"):
        load_pipeline_config("default", {"adapt.stepz": 3})
    assert np.isclose(AdaptConfig().budget_s, 600.0)


def test_report_shows_the_decision(adapted):
    from mvs_pipeline.report import build_report

    _, ws, _, s = adapted
    html = build_report(ws, inline=True).read_text(encoding="utf-8")
    assert "Per-scene adaptation" in html and "used by the depth stage" in html
    assert "Fine-tuning loss" in html and "withheld" in html
    assert f"{100 * s['consistency'][s['winner']]:.1f}%" in html


def test_check_reserve_scales_the_teacher_time_to_the_depth_stage_size_and_planes():
    cfg = AdaptConfig(resolution=320, teacher_planes=64)
    # 10 images of 480x640: the teacher worked at 240x320, the check at 480x640 with 96 planes; the
    # refinement adds its hypotheses to every candidate (59 with 13 steps and 2 rounds; the networks'
    # 88 with their second start from a 64-plane sweep at half size)
    got = _check_reserve(20.0, 10, 9, cfg, DepthConfig(max_image_size=640, planes=96), (480, 640))
    per_hyp = 2.0 / (64 + 59)  # per teacher image at 240x320
    assert got == pytest.approx(9 * 4.0 * per_hyp * (96 + 59 + 2 * (NETWORK_PLANES + 88)))
    smaller = _check_reserve(20.0, 10, 9, cfg, DepthConfig(max_image_size=320, planes=64, refine=0), (480, 640))
    assert smaller == pytest.approx(9 * 2.0 / 64 * (64 + 2 * NETWORK_PLANES))

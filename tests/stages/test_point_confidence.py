"""The calibrated point confidence (the shipped table, its monotonicity, the curve) and the
``min_point_confidence`` filter of fused.ply (exactly the points below removed, the unfiltered cloud kept,
no second fusion, bad thresholds refused in one line)."""

from __future__ import annotations

import doctest
import json

import numpy as np
import pytest
from scenes import render_scene, write_workspace

from mvs_pipeline.cli import main
from mvs_pipeline.errors import ConfigError
from mvs_pipeline.io.ply import read_point_ply
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages import point_confidence as pc
from mvs_pipeline.stages.fuse import FuseConfig


def _base(n: int = 200) -> dict[str, np.ndarray]:
    return {"confidence": np.full(n, 0.9), "views": np.full(n, 5), "spread": np.full(n, 1e-4),
            "depth": np.full(n, 5.0), "footprint": 1e-3, "scale": 10.0}


@pytest.mark.parametrize("feature, values, rising", [
    ("confidence", np.linspace(0.5, 0.999, 200), True),
    ("views", np.arange(2, 202) % 11 + 2, True),
    ("spread", np.geomspace(1e-6, 0.05, 200), False),
    ("depth", np.geomspace(0.5, 200, 200), False),
])
def test_calibration_is_monotone_in_each_feature(feature, values, rising):
    model = pc.load_model()
    args = {**_base(), feature: values}
    order = np.argsort(values, kind="stable")
    p = model.predict(**args)[order].astype(np.float64)
    assert ((p > 0) & (p < 1)).all()
    steps = np.diff(p)
    assert (steps >= -1e-7).all() if rising else (steps <= 1e-7).all()
    assert (p[-1] - p[0]) * (1 if rising else -1) > 1e-4  # the feature matters at all


def test_one_source_point_is_less_confident_than_two_sources():
    model = pc.load_model()
    views = np.array([2, 3, 4])
    p = model.predict(**{**_base(3), "views": views})
    assert p[0] < p[1] < p[2]


def test_shipped_table_records_its_fit_on_the_tuning_half():
    doc = json.loads(pc.MODEL_PATH.read_text())
    assert "bench/calibrate_confidence.py" in doc["command"]
    assert doc["scenes"] and all(int(s.rsplit("-", 1)[1]) % 2 == 0 for s in doc["scenes"])
    assert [f["name"] for f in doc["features"]] == [n for n, _ in pc.FEATURES]


def test_curve_tally_matches_a_direct_count_and_the_doctests():
    rng = np.random.default_rng(0)
    p = rng.beta(20, 1, 5000)
    tally = pc.CurveTally()
    for chunk in np.array_split(p, 7):
        tally.add(chunk)
    for row in tally.rows():
        kept = p >= row["threshold"]
        assert row["kept"] == pytest.approx(kept.mean(), abs=1e-4)
        assert row["expected_precision"] == pytest.approx(p[kept].mean() if kept.any() else 1.0, abs=1e-6)
    assert doctest.testmod(pc).failed == 0


def test_scene_scale_ignores_stray_points():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 1, (2000, 3))
    with_strays = np.concatenate([pts, rng.uniform(50, 60, (20, 3))])
    assert pc.scene_scale(with_strays) == pytest.approx(pc.scene_scale(pts), rel=0.05)
    assert np.isnan(pc.scene_scale(pts[:5]))


# --- the filter on a fused workspace ------------------------------------------------------------------

@pytest.fixture(scope="module")
def table():
    return render_scene("table", num_cams=10)


@pytest.fixture()
def fused(table, tmp_path):
    rng = np.random.default_rng(0)
    depths = {n: (d * (1 + rng.normal(0, 0.002, d.shape)) * (d > 0)).astype(np.float32)
              for n, d in table.depths.items()}
    ws = write_workspace(table, tmp_path / "ws", depths=depths)
    summary = run_stage("fuse", ws, FuseConfig())
    return ws, summary, ws.fused_ply_path.read_bytes()


def test_fusion_writes_point_confidence_and_the_curve(fused):
    ws, summary, _ = fused
    ply = read_point_ply(ws.fused_ply_path)
    p = ply["point_confidence"]
    assert {"confidence", "views", "point_confidence"} <= set(ply)
    assert ((p > 0) & (p < 1)).all() and p.std() > 0
    curve = summary["point_confidence"]["curve"]
    assert curve[0]["threshold"] == 0 and curve[0]["kept"] == 1.0
    assert curve[0]["expected_precision"] == pytest.approx(float(p.mean()), abs=1e-5)
    kept = [r["kept"] for r in curve]
    assert kept == sorted(kept, reverse=True)
    assert not ws.fused_unfiltered_ply_path.exists() and summary["point_filter"]["threshold"] == 0


def test_filter_removes_exactly_the_points_below_and_keeps_the_unfiltered_cloud(fused):
    ws, summary, original = fused
    p = read_point_ply(ws.fused_ply_path)["point_confidence"]
    threshold = float(np.quantile(p, 0.3))
    mask_mtime = ws.filter_mask_path(sorted(summary["images"])[0]).stat().st_mtime_ns
    refreshed = run_stage("fuse", ws, FuseConfig(min_point_confidence=threshold))  # no --overwrite needed
    full = read_point_ply(ws.fused_unfiltered_ply_path)
    kept = read_point_ply(ws.fused_ply_path)
    assert ws.fused_unfiltered_ply_path.read_bytes() == original
    below = full["point_confidence"] < threshold
    assert below.any() and len(kept["x"]) == (~below).sum()
    for key in full:
        assert np.array_equal(kept[key], full[key][~below]), key
    assert refreshed["points"] == (~below).sum() and refreshed["point_filter"]["removed"] == below.sum()
    assert "refresh" in refreshed["timing"]
    assert ws.filter_mask_path(sorted(summary["images"])[0]).stat().st_mtime_ns == mask_mtime  # not fused again
    # a higher threshold filters the full cloud again, 0 brings every point back
    run_stage("fuse", ws, FuseConfig(min_point_confidence=float(np.quantile(p, 0.6))))
    assert ws.fused_unfiltered_ply_path.read_bytes() == original
    assert len(read_point_ply(ws.fused_ply_path)["x"]) < len(kept["x"])
    run_stage("fuse", ws, FuseConfig())
    assert ws.fused_ply_path.read_bytes() == original and not ws.fused_unfiltered_ply_path.exists()


def test_fusion_with_a_threshold_writes_both_clouds(fused):
    ws, _, original = fused
    summary = run_stage("fuse", ws, FuseConfig(min_point_confidence=0.5, min_views=3), overwrite=True)
    full = read_point_ply(ws.fused_unfiltered_ply_path)
    kept = read_point_ply(ws.fused_ply_path)
    assert len(kept["x"]) == (full["point_confidence"] >= 0.5).sum() == summary["points"]
    assert summary["totals"]["after_mask_bbox"] == len(full["x"])


def test_cli_filters_a_fused_workspace_and_refuses_bad_thresholds(fused, capsys):
    ws, _, original = fused
    assert main(["fuse", str(ws.root), "--min-point-confidence", "0.9"]) == 0
    out = capsys.readouterr().out
    assert "removed" in out and "fused_unfiltered.ply" in out
    assert ws.fused_unfiltered_ply_path.read_bytes() == original
    for bad in ("1", "1.5", "-0.1"):
        assert main(["fuse", str(ws.root), "--min-point-confidence", bad]) != 0
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "[0, 1)" in err and "Traceback" not in err
    assert ws.fused_unfiltered_ply_path.read_bytes() == original


def test_cloud_without_point_confidence_is_refused_untouched(fused, capsys):
    from mvs_pipeline.io.ply import write_point_ply

    ws, _, _ = fused
    ply = read_point_ply(ws.fused_ply_path)
    write_point_ply(ws.fused_ply_path, np.stack([ply["x"], ply["y"], ply["z"]], 1), confidence=ply["confidence"])
    before = ws.fused_ply_path.read_bytes()
    assert main(["fuse", str(ws.root), "--min-point-confidence", "0.5"]) != 0
    assert "no point_confidence" in capsys.readouterr().err
    assert ws.fused_ply_path.read_bytes() == before and not ws.fused_unfiltered_ply_path.exists()


def test_config_refuses_a_threshold_of_one():
    with pytest.raises((ConfigError, ValueError)):
        FuseConfig(min_point_confidence=1.0)

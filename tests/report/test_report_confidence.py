"""The report's point-confidence curve (fusion section) and the viewer's slider data."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
from test_report import _section, write_fake_workspace
from test_viewer import _viewer_attrs, needs_chromium

from mvs_pipeline.io.ply import read_point_ply, write_point_ply
from mvs_pipeline.report import build_report
from mvs_pipeline.stages.point_confidence import confidence_curve


def _with_point_confidence(ws) -> np.ndarray:
    """Give the fake run's fused.ply a point_confidence (and the summary its curve); returns the values."""
    ply = read_point_ply(ws.fused_ply_path)
    n = len(ply["x"])
    p = np.random.default_rng(0).beta(30, 1, n).astype(np.float32)
    write_point_ply(ws.fused_ply_path, np.stack([ply["x"], ply["y"], ply["z"]], 1),
                    np.stack([ply["red"], ply["green"], ply["blue"]], 1),
                    np.stack([ply["nx"], ply["ny"], ply["nz"]], 1),
                    confidence=ply["confidence"], views=ply["views"], point_confidence=p)
    summary = json.loads(ws.stage_summary_path("fuse").read_text())
    summary["point_confidence"] = {"curve": confidence_curve(p)}
    ws.stage_summary_path("fuse").write_text(json.dumps(summary))
    return p


def test_report_draws_the_curve_and_the_viewer_sorts_by_confidence(tmp_path):
    ws = write_fake_workspace(tmp_path / "run")
    p = _with_point_confidence(ws)
    html = build_report(ws).read_text(encoding="utf-8")
    fusion = _section(html, "fusion")
    assert "Point confidence" in fusion and "point_confidence_curve" in fusion
    rows = re.findall(r"<tr><td>([0-9.]+)</td><td>([0-9.]+)%</td><td>([0-9.]+)</td></tr>", fusion)
    assert len(rows) == len(confidence_curve(p))
    kept = [float(r[1]) for r in rows]
    assert kept[0] == 100.0 and kept == sorted(kept, reverse=True)
    assert float(rows[0][2]) == round(float(p.mean()), 4)
    viewer = _section(html, "viewer")
    assert 'name="minconf"' in viewer
    meta = json.loads(re.search(r'id="mvs-viewer-meta">(.*?)</script>', viewer, re.S).group(1).replace("<\\/", "</"))
    blob = base64.b64decode(re.search(r'id="mvs-viewer-data">(.*?)</script>', viewer, re.S).group(1))
    a = meta["arrays"]["cloud_conf"]
    conf = np.frombuffer(blob, np.uint16, a["length"], a["offset"])
    assert len(conf) == meta["cloud"]["count"] and (np.diff(conf.astype(int)) <= 0).all()
    assert conf[0] == np.floor(p.max() * 65535)


def test_report_without_point_confidence_has_no_curve_or_slider(tmp_path):
    html = build_report(write_fake_workspace(tmp_path / "run")).read_text(encoding="utf-8")
    assert "Point confidence" not in _section(html, "fusion") and 'name="minconf"' not in html


@needs_chromium
def test_viewer_slider_hides_the_points_below_the_threshold(tmp_path):
    ws = write_fake_workspace(tmp_path / "run", width=160, height=120, num_cams=6)
    p = _with_point_confidence(ws)
    page = build_report(ws)
    attrs, console = _viewer_attrs(tmp_path, page)
    assert console == [] and attrs["data-viewer-status"] == "ok", (attrs, console)
    html = page.read_text(encoding="utf-8")
    meta = json.loads(re.search(r'id="mvs-viewer-meta">(.*?)</script>', html, re.S).group(1).replace("<\\/", "</"))
    drawn_all = dict(item.split(":") for item in attrs["data-viewer-layers"].split(","))["cloud"]
    shown, drawn = (int(v) for v in attrs["data-viewer-minconf"].split(":"))
    assert meta["cloud"]["count"] == len(p)  # every point drawn (fewer than the viewer's cap)
    # 16-bit values (floor(p * 65535)): a point up to 1 / 65535 below 0.99 may show, none at or above hides
    assert (p >= 0.99).sum() <= shown <= (p >= 0.99 - 1 / 65535).sum()
    assert 0 < shown < len(p) and 0 < drawn < int(drawn_all)

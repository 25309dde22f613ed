"""View scoring and depth ranges on synthetic COLMAP models built with pycolmap in tmp_path."""

from __future__ import annotations

import json

import numpy as np
import pytest
from frame_fixtures import blob_points, ring_cameras, write_model

from mvs_pipeline.errors import ConfigError, StageError
from mvs_pipeline.geometry.intrinsics import PinholeCamera
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.mvsnet import read_pair_txt
from mvs_pipeline.io.views import read_views
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages.views import ViewsConfig, depth_range, score_matrix, select_views, visible_depths
from mvs_pipeline.workspace import Workspace


def _two_view_model(tmp_path, angle_deg: float, n_points: int = 5):
    """Two cameras seeing points at the origin region under a triangulation angle ``angle_deg``."""
    from frame_fixtures import look_at

    cams = []
    K = np.array([[150.0, 0, 80], [0, 150, 60], [0, 0, 1]])
    for i, sign in enumerate((-1, 1)):
        a = np.radians(sign * angle_deg / 2)
        C = np.array([4 * np.sin(a), 0.0, -4 * np.cos(a)])
        cams.append(PinholeCamera(f"v{i}.png", K, look_at(C, np.zeros(3)), 160, 120))
    points = np.zeros((n_points, 3))
    write_model(tmp_path / "m", cams, points)
    return read_sparse_model(tmp_path / "m")


@pytest.mark.parametrize("angle", [1.0, 5.0, 12.0, 30.0])
def test_score_known_value(tmp_path, angle):
    model = _two_view_model(tmp_path, angle, n_points=5)
    s = score_matrix(model, ["v0.png", "v1.png"])
    sigma = 1.0 if angle <= 5 else 10.0
    expected = 5 * np.exp(-((angle - 5.0) ** 2) / (2 * sigma ** 2))
    assert s[0, 1] == pytest.approx(expected, rel=1e-6)
    assert s[1, 0] == pytest.approx(s[0, 1])
    assert s[0, 0] == 0


def test_score_prefers_theta0():
    # the MVSNet kernel is asymmetric: small angles (tiny baselines) are punished harder than wide ones
    g = lambda t, s: np.exp(-((t - 5) ** 2) / (2 * s ** 2))  # noqa: E731
    assert g(5, 1) > g(15, 10) > g(3, 1)


@pytest.fixture
def ring_model(tmp_path):
    cams = ring_cameras(n=9, step_deg=15.0)
    write_model(tmp_path / "ring", cams, blob_points(400))
    return read_sparse_model(tmp_path / "ring"), cams


def test_ring_sources_are_neighbours(ring_model):
    model, cams = ring_model
    views = select_views(model, ViewsConfig(max_sources=4))
    names = [c.name for c in cams]
    for i, name in enumerate(names):
        v = views[name]
        assert name not in v.sources
        assert len(v.sources) == 4
        assert v.scores == sorted(v.scores, reverse=True)
        ring_dist = [abs(names.index(s) - i) for s in v.sources]
        # 15 deg neighbours beat 30 deg ones, which beat 45 deg ones (score peaks near 5 deg)
        assert ring_dist == sorted(ring_dist)
        assert ring_dist == sorted(abs(j - i) for j in range(len(names)) if j != i)[:4]


def test_depth_range_covers_visible_points(ring_model):
    model, cams = ring_model
    cfg = ViewsConfig()
    views = select_views(model, cfg)
    for cam in cams:
        z = visible_depths(model, cam.name)
        v = views[cam.name]
        assert v.range_source == "sparse"
        assert v.num_points == len(z) >= cfg.min_points
        assert 0 < v.depth_min <= np.percentile(z, 1) and v.depth_max >= np.percentile(z, 99)
        # margin 0.1 of the span on each side, not more
        span = np.percentile(z, 99) - np.percentile(z, 1)
        assert v.depth_min == pytest.approx(np.percentile(z, 1) - 0.1 * span, rel=1e-6)
        assert v.depth_max == pytest.approx(np.percentile(z, 99) + 0.1 * span, rel=1e-6)
        # true geometry: the blob is within 0.6*sqrt(3) of the origin, cameras ~4.03 away
        assert 4.03 - 1.1 < v.depth_min and v.depth_max < 4.03 + 1.3


def test_depth_range_rejects_bad_inputs():
    cfg = ViewsConfig(min_points=10, max_depth_ratio=50)
    assert depth_range(np.linspace(1, 2, 5), cfg)[2].startswith("only 5")
    assert "ratio" in depth_range(np.concatenate([np.full(20, 0.01), np.full(20, 10.0)]), cfg)[2]
    dmin, dmax, problem = depth_range(np.linspace(2, 3, 50), cfg)
    assert problem is None and 1.8 < dmin < 2 and 3 < dmax < 3.2
    # a margin reaching below zero keeps half the nearest depth instead of a non-positive minimum
    dmin, _, problem = depth_range(np.linspace(0.1, 3, 50), ViewsConfig(min_points=10, margin=0.5))
    assert problem is None and dmin > 0


def test_fallback_to_neighbours(tmp_path):
    cams = ring_cameras(n=6, step_deg=15.0)
    points = blob_points(400)
    # image 2 observes only 5 points: its own range is rejected
    mask = np.zeros(len(points), bool)
    mask[:5] = True
    write_model(tmp_path / "m", cams, points, observed_by={cams[2].name: mask})
    model = read_sparse_model(tmp_path / "m")
    views = select_views(model, ViewsConfig(fallback_neighbours=2))
    bad = views[cams[2].name]
    assert bad.range_source == "fallback" and "rejected" in bad.notes[0]
    neighbours = [s for s in bad.sources if views[s].range_source == "sparse"][:2]
    assert bad.depth_min == pytest.approx(min(views[s].depth_min for s in neighbours))
    assert bad.depth_max == pytest.approx(max(views[s].depth_max for s in neighbours))
    assert all(views[c.name].range_source == "sparse" for c in cams if c.name != cams[2].name)


def test_no_valid_range_is_a_stage_error(ring_model):
    model, _ = ring_model
    with pytest.raises(StageError, match="no image has a usable depth range"):
        select_views(model, ViewsConfig(min_points=100000))


def test_views_config_validation():
    with pytest.raises(ValueError):
        ViewsConfig(max_sources=0)
    with pytest.raises(ValueError):
        ViewsConfig(fallback_neighbours=0)
    from mvs_pipeline.config import from_dict

    with pytest.raises(ConfigError, match="valid keys"):
        from_dict(ViewsConfig, {"num_view": 3})


def test_views_stage_writes_and_resumes(tmp_path, ring_model):
    _, cams = ring_model
    ws = Workspace(tmp_path / "out")
    write_model(ws.sparse_dir, cams, blob_points(400))
    summary = run_stage("views", ws, ViewsConfig())
    assert summary["num_images"] == 9 and summary["max_sources"] == 10
    assert "timing" in summary
    views = read_views(ws.pairs_json_path)
    assert set(views) == {c.name for c in cams}
    pairs = read_pair_txt(ws.pair_txt_path)
    names = sorted(views)
    for ref, srcs in pairs.items():
        assert [names[s] for s, _ in srcs] == views[names[ref]].sources
    stamp = ws.pairs_json_path.stat().st_mtime_ns
    assert run_stage("views", ws, ViewsConfig()) == summary  # done: skipped
    assert ws.pairs_json_path.stat().st_mtime_ns == stamp
    with pytest.raises(ConfigError, match="max_sources"):
        run_stage("views", ws, ViewsConfig(max_sources=3))
    assert ws.pairs_json_path.stat().st_mtime_ns == stamp  # refused: nothing touched
    again = run_stage("views", ws, ViewsConfig(max_sources=3), overwrite=True)
    assert again["max_sources"] == 3
    assert json.loads(ws.stage_summary_path("views").read_text())["max_sources"] == 3


def test_object_mode_narrows_ranges_and_writes_the_region(tmp_path):
    """An orbit around a blob with far background points: --object keeps the blob's region, narrows
    the depth ranges to it, and a run without it leaves no region behind."""
    cams = ring_cameras(n=10, step_deg=25)
    rng = np.random.default_rng(1)
    far = rng.uniform(-1, 1, (200, 3)) * 3 + np.array([0.0, 0.0, 9.0])  # behind the blob for some cameras
    ws = Workspace(tmp_path)
    write_model(ws.sparse_dir, cams, np.concatenate([blob_points(400, scale=0.4), far]))
    plain = run_stage("views", ws, ViewsConfig())
    assert "object" not in plain and not ws.object_region_path.exists()
    before = read_views(ws.pairs_json_path)
    summary = run_stage("views", ws, ViewsConfig(object=True), overwrite=True)
    region = summary["object"]
    assert ws.object_region_path.is_file() and region["from"] == "view cones and sparse points"
    assert np.all(np.array(region["box_min"]) > -1.0) and np.all(np.array(region["box_max"]) < 1.0)
    after = read_views(ws.pairs_json_path)
    assert region["ranges_narrowed"] > 0
    for name in after:
        assert before[name].depth_min <= after[name].depth_min < after[name].depth_max <= before[name].depth_max
    run_stage("views", ws, ViewsConfig(), overwrite=True)
    assert not ws.object_region_path.exists()

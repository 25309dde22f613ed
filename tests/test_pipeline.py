"""Pipeline composition: config presets + overrides, stage ranges, lazy stage modules, invalidation."""

from __future__ import annotations

import pytest
from frame_fixtures import ring_cameras, write_mvsnet_folder

from mvs_pipeline import pipeline
from mvs_pipeline.errors import ConfigError, InputError
from mvs_pipeline.pipeline import (
    StageUnavailable,
    cli_overrides,
    load_pipeline_config,
    run_pipeline,
    run_stage,
    stage_range,
)
from mvs_pipeline.sfm import SfmConfig
from mvs_pipeline.views import ViewsConfig
from mvs_pipeline.workspace import Workspace


@pytest.mark.parametrize("preset", ["default", "fast", "high"])
def test_presets_load(preset):
    cfgs = load_pipeline_config(preset)
    assert set(cfgs) == {"sfm", "views", "depth", "fuse", "mesh"}
    assert isinstance(cfgs["sfm"], SfmConfig) and isinstance(cfgs["views"], ViewsConfig)


def test_fast_is_smaller_than_high():
    assert load_pipeline_config("fast")["sfm"].max_image_size < load_pipeline_config("high")["sfm"].max_image_size


def test_overrides_and_cli_mapping():
    over = cli_overrides(max_image_size=640, num_views=3)
    assert over == {"sfm.max_image_size": 640, "depth.max_image_size": 640, "views.num_views": 3,
                    "depth.num_views": 3}
    assert cli_overrides(device="cpu", weights="w.pt") == {"depth.device": "cpu", "depth.weights": "w.pt"}
    cfgs = load_pipeline_config("default", {"sfm.max_image_size": 640, "views": {"num_views": 3}})
    assert cfgs["sfm"].max_image_size == 640 and cfgs["views"].num_views == 3


def test_unknown_section_and_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("sfm:\n  max_image_siz: 100\n")
    with pytest.raises(ConfigError, match="unknown key.*max_image_siz.*valid keys:.*max_image_size"):
        load_pipeline_config(bad)
    bad.write_text("sfmm:\n  max_image_size: 100\n")
    with pytest.raises(ConfigError, match="unknown section.*sfmm.*valid sections: sfm, views"):
        load_pipeline_config(bad)
    bad.write_text("views:\n  num_views: five\n")
    with pytest.raises(ConfigError, match="views.num_views.*integer"):
        load_pipeline_config(bad)
    bad.write_text("views: 3\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_pipeline_config(bad)
    with pytest.raises(ConfigError, match="unknown section"):
        load_pipeline_config("default", {"viewz.num_views": 3})
    with pytest.raises(ConfigError, match="unknown config preset"):
        load_pipeline_config("superfast")


def test_base_inheritance(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("base: fast\nviews:\n  num_views: 4\n")
    cfgs = load_pipeline_config(f)
    assert cfgs["views"].num_views == 4 and cfgs["sfm"].max_image_size == 800


def test_stage_range():
    assert stage_range(None, None) == ["sfm", "views", "depth", "fuse", "mesh"]
    assert stage_range("views", "depth") == ["views", "depth"]
    assert stage_range(None, None, mesh=False) == ["sfm", "views", "depth", "fuse"]
    with pytest.raises(ConfigError, match="unknown stage"):
        stage_range("dense", None)
    with pytest.raises(ConfigError, match="comes after"):
        stage_range("fuse", "views")


def test_missing_stage_module_is_reported(tmp_path, monkeypatch):
    monkeypatch.setitem(pipeline.STAGE_MODULES, "depth", ("mvs_pipeline.not_built_depth", "DepthConfig"))
    cfgs = load_pipeline_config("default", {"depth.device": "cpu"})
    assert isinstance(cfgs["depth"], dict) and cfgs["depth"]["device"] == "cpu"  # raw until the module exists
    with pytest.raises(StageUnavailable, match="not available in this build"):
        run_stage("depth", Workspace(tmp_path), cfgs["depth"])


@pytest.fixture
def scan(tmp_path):
    root = tmp_path / "scan"
    write_mvsnet_folder(root, ring_cameras(n=5, step_deg=15))
    return root


def test_run_until_views_from_mvsnet_folder(tmp_path, scan):
    out = tmp_path / "out"
    summaries = run_pipeline(scan, out, until_stage="views")
    assert list(summaries) == ["sfm", "views"]
    ws = Workspace(out)
    assert ws.is_done("sfm") and ws.is_done("views") and ws.log_path.is_file()
    assert "views" in ws.log_path.read_text()
    # rerun: both skipped, same summaries
    assert run_pipeline(scan, out, until_stage="views") == summaries


def test_run_stops_after_views_when_depth_missing(tmp_path, scan, monkeypatch):
    monkeypatch.setitem(pipeline.STAGE_MODULES, "depth", ("mvs_pipeline.not_built_depth", "DepthConfig"))
    with pytest.raises(StageUnavailable, match=r"stopped after views \(sfm, views done\).*depth"):
        run_pipeline(scan, tmp_path / "out")
    assert Workspace(tmp_path / "out").is_done("views")


def test_from_requires_earlier_stages(tmp_path, scan):
    with pytest.raises(InputError, match="stage 'sfm' is not done"):
        run_pipeline(None, tmp_path / "out", from_stage="views", until_stage="views")


def test_rerun_of_a_stage_invalidates_later_ones(tmp_path, scan):
    out = tmp_path / "out"
    run_pipeline(scan, out, until_stage="views")
    ws = Workspace(out)
    # a changed views config is refused without --overwrite, and nothing is touched
    with pytest.raises(ConfigError, match="different config"):
        run_pipeline(scan, out, until_stage="views", overrides={"views.num_views": 3})
    assert ws.read_summary("views")["num_views"] == 5
    # pretend depth ran after views; redoing views marks depth stale
    ws.stage_dir("depth").mkdir()
    ws.write_summary("depth", {"images": 5})
    ws.stage_config_path("depth").write_text("{}\n")
    run_pipeline(scan, out, from_stage="views", until_stage="views", overrides={"views.num_views": 3},
                 overwrite=True)
    assert ws.read_summary("views")["num_views"] == 3
    assert not ws.is_done("depth") and not ws.stage_config_path("depth").exists()

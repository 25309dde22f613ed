"""Pipeline composition: config presets + overrides, stage ranges, the stage registry and lifecycle,
invalidation."""

from __future__ import annotations

import pytest
from frame_fixtures import ring_cameras, write_mvsnet_folder

from mvs_pipeline.errors import ConfigError, InputError
from mvs_pipeline.pipeline import load_pipeline_config, option_overrides, run_pipeline, run_stage, stage_range
from mvs_pipeline.stages import STAGES
from mvs_pipeline.stages.sfm.stage import SfmConfig
from mvs_pipeline.stages.views import ViewsConfig
from mvs_pipeline.workspace import Workspace


@pytest.mark.parametrize("preset", ["default", "fast", "high"])
def test_presets_load(preset):
    cfgs = load_pipeline_config(preset)
    assert set(cfgs) == {"sfm", "views", "adapt", "depth", "fuse", "mesh"}
    assert isinstance(cfgs["sfm"], SfmConfig) and isinstance(cfgs["views"], ViewsConfig)


def test_fast_is_smaller_than_high():
    assert load_pipeline_config("fast")["sfm"].max_image_size < load_pipeline_config("high")["sfm"].max_image_size


def test_overrides_and_cli_mapping(tmp_path):
    over = option_overrides(max_image_size=640, num_views=3)
    assert over == {"sfm.max_image_size": 640, "depth.max_image_size": 640, "depth.num_views": 3}
    assert option_overrides(device="cpu", weights=tmp_path / "w.pt", mesh_formats=[]) == {
        "depth.device": "cpu", "depth.weights": str(tmp_path / "w.pt")}
    with pytest.raises(ConfigError, match="unknown option 'colour'"):
        option_overrides(colour=1)
    cfgs = load_pipeline_config("default", {"sfm.max_image_size": 640, "views": {"max_sources": 6}})
    assert cfgs["sfm"].max_image_size == 640 and cfgs["views"].max_sources == 6


def test_registry_follows_the_workspace_order():
    from mvs_pipeline.workspace import STAGES as NAMES

    assert tuple(STAGES) == NAMES
    for name, stage in STAGES.items():
        assert stage.name == name and callable(stage.run) and stage.summary


def test_unknown_section_and_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("sfm:\n  max_image_siz: 100\n")
    with pytest.raises(ConfigError, match="unknown key.*max_image_siz.*valid keys:.*max_image_size"):
        load_pipeline_config(bad)
    bad.write_text("sfmm:\n  max_image_size: 100\n")
    with pytest.raises(ConfigError, match="unknown section.*sfmm.*valid sections: sfm, views"):
        load_pipeline_config(bad)
    bad.write_text("views:\n  max_sources: five\n")
    with pytest.raises(ConfigError, match="views.max_sources.*integer"):
        load_pipeline_config(bad)
    bad.write_text("views: 3\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_pipeline_config(bad)
    with pytest.raises(ConfigError, match="unknown section"):
        load_pipeline_config("default", {"viewz.max_sources": 3})
    with pytest.raises(ConfigError, match="unknown config preset"):
        load_pipeline_config("superfast")


def test_base_inheritance(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("base: fast\nviews:\n  max_sources: 4\n")
    cfgs = load_pipeline_config(f)
    assert cfgs["views"].max_sources == 4 and cfgs["sfm"].max_image_size == 800 and cfgs["depth"].num_views == 4


def test_stage_range():
    assert stage_range(None, None) == ["sfm", "views", "adapt", "depth", "fuse", "mesh"]
    assert stage_range("views", "depth") == ["views", "adapt", "depth"]
    assert stage_range(None, None, mesh=False) == ["sfm", "views", "adapt", "depth", "fuse"]
    with pytest.raises(ConfigError, match="unknown stage"):
        stage_range("dense", None)
    with pytest.raises(ConfigError, match="comes after"):
        stage_range("fuse", "views")


def test_run_stage_takes_dicts_and_refuses_unknown_stages(tmp_path):
    with pytest.raises(ConfigError, match="unknown stage 'dense'"):
        run_stage("dense", Workspace(tmp_path))
    with pytest.raises(ConfigError, match="unknown key.*colour"):
        run_stage("views", Workspace(tmp_path), {"colour": 1})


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


def test_a_done_stage_whose_output_is_gone_runs_again(tmp_path, scan):
    out = tmp_path / "out"
    run_pipeline(scan, out, until_stage="views")
    ws = Workspace(out)
    ws.pairs_json_path.unlink()
    run_pipeline(scan, out, until_stage="views")
    assert ws.pairs_json_path.is_file() and ws.is_done("views")


def test_adapt_runs_only_when_asked(tmp_path, scan):
    with pytest.raises(ConfigError, match="only with --adapt"):
        run_pipeline(scan, tmp_path / "out", from_stage="adapt", until_stage="adapt")
    out = tmp_path / "out"
    run_pipeline(scan, out, until_stage="views")
    # --from depth does not need the (optional, off) adapt stage; with adapt on it does
    with pytest.raises(InputError, match="stage 'adapt' is not done"):
        run_pipeline(scan, out, from_stage="depth", until_stage="depth", overrides={"depth.adapt": "on"})


def test_from_requires_earlier_stages(tmp_path, scan):
    with pytest.raises(InputError, match="stage 'sfm' is not done"):
        run_pipeline(None, tmp_path / "out", from_stage="views", until_stage="views")


def test_rerun_of_a_stage_invalidates_later_ones(tmp_path, scan):
    out = tmp_path / "out"
    run_pipeline(scan, out, until_stage="views")
    ws = Workspace(out)
    # a changed views config is refused without --overwrite, and nothing is touched
    with pytest.raises(ConfigError, match="different config"):
        run_pipeline(scan, out, until_stage="views", overrides={"views.max_sources": 3})
    assert ws.read_summary("views")["max_sources"] == 10
    # pretend depth ran after views; redoing views marks depth stale
    ws.stage_dir("depth").mkdir()
    ws.write_summary("depth", {"images": 5})
    ws.stage_config_path("depth").write_text("{}\n")
    run_pipeline(scan, out, from_stage="views", until_stage="views", overrides={"views.max_sources": 3},
                 overwrite=True)
    assert ws.read_summary("views")["max_sources"] == 3
    assert not ws.is_done("depth") and not ws.stage_config_path("depth").exists()


def test_masks_and_object_options_set_one_key_each():
    from pathlib import Path

    assert option_overrides(masks=Path("m"), masks_optional=True, object=True) == {
        "sfm.mask_dir": "m", "sfm.masks_optional": True, "views.object": True}
    cfgs = load_pipeline_config("default", option_overrides(masks=Path("m")))
    assert cfgs["sfm"].mask_dir == "m" and not hasattr(cfgs["fuse"], "mask_dir")

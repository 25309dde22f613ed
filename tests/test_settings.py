"""Every option on the command line (--set), the merged configuration with its origins (config --show),
and resuming a workspace made by an earlier version of the code."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mvs_pipeline.config import field_defaults
from mvs_pipeline.errors import ConfigError
from mvs_pipeline.pipeline import config_origins, load_pipeline_config, parse_sets, run_pipeline
from mvs_pipeline.stages import STAGES
from mvs_pipeline.workspace import Workspace, config_changes

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "examples" / "toy_orbit" / "images"
# sfm, views and depth of five bundled photos at 192 px, made by landed main 2d50a14 (tests/fixtures/README.md)
OLD_WORKSPACE = REPO / "tests" / "fixtures" / "workspace_2d50a14"
OLD_PHOTOS = "/tmp/resume_fixture/photos"


def mvs_recon(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mvs_pipeline", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=600)


def test_parse_sets_reads_yaml_values_by_the_option_type():
    sets = parse_sets(["depth.refine=0", "fuse.min_views=3", "depth.adapt=on", "fuse.bbox=[0, 0, 0, 1, 1, 1]",
                       "depth.weights=null", "mesh.texture=false", "sfm.matcher=retrieval"])
    assert sets == {"depth.refine": 0.0, "fuse.min_views": 3, "depth.adapt": "on",
                    "fuse.bbox": [0.0, 0.0, 0.0, 1.0, 1.0, 1.0], "depth.weights": None, "mesh.texture": False,
                    "sfm.matcher": "retrieval"}
    assert isinstance(sets["depth.refine"], float)


@pytest.mark.parametrize("item, message", [
    ("depth.refien=0", r"did you mean depth\.refine\?"),
    ("dpeth.refine=0", r"did you mean depth\.refine\?"),
    ("depth.refine", "expected SECTION.KEY=VALUE"),
    ("refine=0", "expected SECTION.KEY=VALUE"),
    ("fuse.min_views=many", "expected an integer"),
    ("sfm.matcher=fastest", "expected one of"),
])
def test_parse_sets_refuses_what_it_cannot_use(item, message):
    with pytest.raises(ConfigError, match=message):
        parse_sets([item])


def test_set_is_checked_by_the_bounds_of_the_config():
    with pytest.raises(ConfigError, match="min_views"):
        load_pipeline_config("fast", sets=parse_sets(["fuse.min_views=-4"]))


def test_set_overrides_preset_and_options_and_origins_say_so():
    cfgs = load_pipeline_config("fast", {"depth.max_image_size": 500, "depth.num_views": 3},
                                parse_sets(["depth.max_image_size=400"]))
    assert cfgs["depth"].max_image_size == 400  # --set beats the dedicated option
    assert cfgs["depth"].num_views == 3
    origins = config_origins("fast", {"depth.max_image_size": 500, "depth.num_views": 3},
                             parse_sets(["depth.max_image_size=400"]))
    assert origins["depth"]["max_image_size"] == "--set"
    assert origins["depth"]["num_views"] == "option"
    assert origins["sfm"]["max_image_size"] == "preset fast"
    assert origins["sfm"]["matcher"] == "preset default"  # from fast's base
    assert origins["views"]["theta0"] == "default"
    assert set(origins) == set(STAGES)
    assert all(set(origins[s]) == set(field_defaults(STAGES[s].config)) for s in STAGES)


def test_config_show_prints_every_option_with_its_origin(tmp_path):
    extra = tmp_path / "mine.yaml"
    extra.write_text("base: fast\nfuse:\n  min_confidence: 0.4\n")
    proc = mvs_recon("config", "--config", extra, "--set", "mesh.depth=7")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert any(line.strip().startswith("min_confidence: 0.4") and f"# file {extra}" in line for line in lines)
    assert any(line.strip().startswith("depth: 7") and line.endswith("# --set") for line in lines)
    assert any(line.strip().startswith("max_num_features: 4096") and line.endswith("# preset fast") for line in lines)
    option_lines = [line for line in lines if line.startswith("  ")]
    assert len(option_lines) == sum(len(field_defaults(s.config)) for s in STAGES.values())
    written = tmp_path / "all.yaml"
    proc = mvs_recon("config", "--config", "fast", "--no-show", "--write", written)
    assert proc.returncode == 0, proc.stderr
    assert load_pipeline_config(written) == load_pipeline_config("fast")
    proc = mvs_recon("config", "--write", written)
    assert proc.returncode != 0 and "already exists" in proc.stderr


def test_a_mistyped_set_fails_in_one_line_before_any_stage(tmp_path):
    photos = tmp_path / "photos"
    shutil.copytree(EXAMPLE, photos)
    out = tmp_path / "out"
    proc = mvs_recon(photos, out, "--set", "depth.refien=0")
    assert proc.returncode != 0
    assert proc.stderr.strip().count("\n") == 0, proc.stderr
    assert "depth.refine" in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()


def _old_workspace(tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the committed workspace of 2d50a14 and its photos, the photo folder's recorded path
    pointed at the copy (the workspace was made where its photos were)."""
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(5):
        shutil.copy2(EXAMPLE / f"toy_0{i}.jpg", photos / f"toy_0{i}.jpg")
    out = tmp_path / "out"
    shutil.copytree(OLD_WORKSPACE, out)
    sfm_config = out / "sfm" / "config.yaml"
    text = sfm_config.read_text()
    assert OLD_PHOTOS in text
    sfm_config.write_text(text.replace(OLD_PHOTOS, str(photos)))
    return photos, out


def test_workspace_of_an_earlier_version_resumes_without_redoing_sfm_or_depth(tmp_path, caplog):
    photos, out = _old_workspace(tmp_path)
    ws = Workspace(out)
    # an option the old version did not have: the record lacks it, its default is what the old code did
    depth_cfg = yaml.safe_load((out / "depth" / "config.yaml").read_text())
    del depth_cfg["refine_rounds"]
    (out / "depth" / "config.yaml").write_text(yaml.safe_dump(depth_cfg))
    before = {p: p.stat().st_mtime_ns for p in (out / "depth").glob("*.npy")}
    before_summaries = {s: ws.read_summary(s) for s in ("sfm", "views", "depth")}
    with caplog.at_level("INFO", logger="mvs_pipeline"):
        summaries = run_pipeline(photos, out, config="fast", overrides={"sfm.max_image_size": 192,
                                                                        "depth.max_image_size": 192})
    for stage in ("sfm", "views", "depth"):
        assert f"{stage}: already done with this config, skipping" in caplog.text
        assert ws.read_summary(stage) == before_summaries[stage]
    assert {p: p.stat().st_mtime_ns for p in (out / "depth").glob("*.npy")} == before
    assert summaries["fuse"]["points"] > 1000
    assert (out / "fused" / "fused.ply").is_file() and (out / "mesh" / "mesh.ply").is_file()


def test_a_changed_option_is_refused_naming_the_key_and_what_it_invalidates(tmp_path):
    photos, out = _old_workspace(tmp_path)
    proc = mvs_recon(photos, out, "--config", "fast", "--max-image-size", "192", "--set", "depth.refine=0")
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert "stage 'depth'" in last and "refine 0.03 -> 0.0" in last
    assert "invalidates depth" in last and "--overwrite" in last
    info = mvs_recon("info", out, "--no-images", "--config", "fast", "--set", "depth.refine=0",
                     "--set", "sfm.max_image_size=192", "--set", "depth.max_image_size=192")
    assert info.returncode == 0, info.stderr
    assert "redoes depth" in info.stdout and "refine 0.03 -> 0.0" in info.stdout
    assert "sfm:" not in info.stdout.split("redoes", 1)[1]  # sfm is kept
    same = mvs_recon("info", out, "--no-images", "--config", "fast", "--set", "sfm.max_image_size=192",
                     "--set", "depth.max_image_size=192")
    assert "keeps every finished stage" in same.stdout, same.stdout


def test_set_on_a_stage_command_is_recorded_with_the_stage(tmp_path):
    photos, out = _old_workspace(tmp_path)
    proc = mvs_recon("fuse", out, "--config", "fast", "--set", "fuse.min_views=2", "--set", "fuse.min_confidence=0.3")
    assert proc.returncode == 0, proc.stderr
    recorded = yaml.safe_load(Workspace(out).stage_config_path("fuse").read_text())
    assert recorded["min_views"] == 2 and recorded["min_confidence"] == 0.3
    assert "'min_views': 2" in (out / "mvs_pipeline.log").read_text()


def test_config_changes_ignores_added_defaults_and_removed_options():
    defaults = {"a": 1, "new": 0.5}
    assert config_changes({"a": 1, "old": 3}, {"a": 1, "new": 0.5}, defaults=defaults) == {}
    assert config_changes({"a": 1}, {"a": 1, "new": 0.7}, defaults=defaults) == {"new": (None, 0.7)}
    assert config_changes({"a": 1, "t": 2}, {"a": 2, "t": 4}, ignore_keys=("t",)) == {"a": (1, 2)}


def test_added_options_leaves_out_what_a_record_omits_by_design(tmp_path):
    """A run on photos records no video options (nor ``recursive`` when it is off): `info` must not call
    them options added since; an option really missing from the record still is."""
    from mvs_pipeline.pipeline import added_options

    ws = Workspace(tmp_path / "out")
    ws.root.mkdir()
    record = STAGES["sfm"].recorded(ws, load_pipeline_config()["sfm"], photos=EXAMPLE)
    assert "max_frames" not in record and "recursive" not in record
    ws.record_stage_config("sfm", record)
    assert "sfm" not in added_options(ws)
    ws.record_stage_config("sfm", {k: v for k, v in record.items() if k != "verify_max_trials"})
    assert added_options(ws)["sfm"] == ["verify_max_trials"]

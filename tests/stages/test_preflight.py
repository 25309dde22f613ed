"""Fail fast: every bad option, config key, weights file and output folder is refused before the first
stage runs, in one line, quickly (timed through the CLI), with nothing written."""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
import time
import typing
from pathlib import Path

import pytest
from frame_fixtures import ring_cameras, write_images, write_mvsnet_folder

from mvs_pipeline.errors import ConfigError, InputError
from mvs_pipeline.io.checkpoint import DEFAULT_WEIGHTS, check_checkpoint_file
from mvs_pipeline.pipeline import load_pipeline_config, run_pipeline
from mvs_pipeline.stages import STAGES
from mvs_pipeline.stages.preflight import check_run, estimate_workspace
from mvs_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[2]
LIMIT_S = 2.0


def refused(*args) -> tuple[str, float]:
    """Run the CLI; return its one-line error and the wall time (best of two runs, so that a moment of
    load on a shared machine does not decide)."""
    times, proc = [], None
    for _ in range(2):
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "mvs_pipeline", *map(str, args)], cwd=REPO,
                              capture_output=True, text=True, timeout=120)
        times.append(time.perf_counter() - t0)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines[-1].startswith("mvs-recon: error: "), proc.stderr
    return lines[-1], min(times)


@pytest.fixture
def photos(tmp_path):
    write_images(tmp_path / "photos", [f"p{i}.png" for i in range(4)])
    return tmp_path / "photos"


def test_weights_that_are_not_a_checkpoint_are_refused_before_sfm(photos, tmp_path):
    fake = tmp_path / "photo.jpg"
    fake.write_bytes((photos / "p0.png").read_bytes())
    out = tmp_path / "out"
    line, seconds = refused(photos, out, "--weights", fake)
    assert "is not a torch checkpoint" in line and str(fake) in line
    assert seconds < LIMIT_S, seconds
    assert not out.exists()


def test_an_unknown_config_key_is_refused_fast(photos, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("depth:\n  num_view: 3\n")
    line, seconds = refused(photos, tmp_path / "out", "--config", cfg)
    assert re.search(r"unknown key\(s\) num_view in depth \(did you mean depth\.num_views\?\); "
                     r"valid keys: .*num_views", line)
    assert seconds < LIMIT_S, seconds
    assert not (tmp_path / "out").exists()


def test_an_unwritable_output_is_refused_fast(photos, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    line, seconds = refused(photos, blocker / "out")
    assert "not writable" in line and "lies under the file" in line
    assert seconds < LIMIT_S, seconds
    assert blocker.read_text() == "not a folder"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_output_folder_is_refused(photos, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        line, seconds = refused(photos, ro / "out")
        assert "no write permission" in line and seconds < LIMIT_S
        assert not (ro / "out").exists()
    finally:
        ro.chmod(0o755)


def test_out_of_range_options_are_refused_with_the_range(photos, tmp_path):
    line, _ = refused(photos, tmp_path / "out", "--num-views", "1")
    assert "num_views must be in [2, 64], got 1" in line
    line, _ = refused(photos, tmp_path / "out", "--max-frames", "0")
    assert "max_frames must be in [3, 100000], got 0" in line
    assert not (tmp_path / "out").exists()


def test_every_numeric_option_has_a_range():
    for name, stage in STAGES.items():
        hints = typing.get_type_hints(stage.config)
        numeric = {f.name for f in dataclasses.fields(stage.config) if hints[f.name] in (int, float)}
        bounds = set(getattr(stage.config, "BOUNDS", {}))
        assert numeric <= bounds, f"{name}: options without a range: {sorted(numeric - bounds)}"
        assert bounds <= numeric | {f.name for f in dataclasses.fields(stage.config)}
        for key, b in stage.config.BOUNDS.items():
            default = getattr(stage.config(), key)
            assert default is None or b.ok(default), f"{name}.{key} default {default} outside {b.describe()}"


@pytest.mark.parametrize("key, value, message", [
    ("views.margin", -0.1, "margin must be in"),
    ("fuse.max_reproj_px", 0, "max_reproj_px must be > 0"),
    ("fuse.min_confidence", 1.0, r"min_confidence must be in \[0, 1\)"),
    ("mesh.trim_quantile", 1.5, "trim_quantile"),
    ("sfm.num_threads", 0, "num_threads must be -1 or in"),
    ("sfm.blur_ratio", 1.0, "blur_ratio"),
    ("depth.image_cache", 0, "image_cache must be >= 2"),
])
def test_ranges_through_the_config(key, value, message):
    with pytest.raises(ConfigError, match=message):
        load_pipeline_config("default", {key: value})


def test_checkpoint_files(tmp_path):
    import torch

    from mvs_pipeline.models.mvster import MVSTER

    check_checkpoint_file(DEFAULT_WEIGHTS)
    state = MVSTER().state_dict()
    torch.save({"epoch": 1, "model": state}, tmp_path / "legacy.ckpt", _use_new_zipfile_serialization=False)
    torch.save({"epoch": 1, "model": {f"module.{k}": v for k, v in state.items()}}, tmp_path / "parallel.ckpt")
    for ok in ("legacy.ckpt", "parallel.ckpt"):
        check_checkpoint_file(tmp_path / ok)
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    torch.save({"model": {"encoder.weight": torch.zeros(3)}}, tmp_path / "foreign.pt")
    (tmp_path / "cut.pt").write_bytes(DEFAULT_WEIGHTS.read_bytes()[:4000])
    (tmp_path / "notes.txt").write_text("hello")
    import pickle

    class Boom:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    (tmp_path / "evil.pt").write_bytes(pickle.dumps({"model": {"feature.x": Boom()}}))
    cases = {"other.pt": "not an MVSTER checkpoint", "foreign.pt": "without MVSTER's feature",
             "cut.pt": "damaged zip", "notes.txt": "not a torch checkpoint", "evil.pt": "not a torch checkpoint",
             "missing.pt": "checkpoint not found"}
    for name, message in cases.items():
        with pytest.raises(InputError, match=message):
            check_checkpoint_file(tmp_path / name)
    assert not (tmp_path / "pwned").exists()  # nothing in a checkpoint is ever executed by the check


def test_preflight_does_not_import_torch(photos, tmp_path):
    code = ("import sys; from mvs_pipeline.pipeline import load_pipeline_config, check_run; "
            f"check_run({str(tmp_path / 'out')!r}, load_pipeline_config('default', {{'depth.method': 'mvster'}}), "
            f"['sfm', 'views', 'depth', 'fuse', 'mesh'], photos={str(photos)!r}); print('torch' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "False"
    assert not (tmp_path / "out").exists()


def test_not_enough_disk_is_refused_with_the_estimate(photos, tmp_path, monkeypatch):
    import mvs_pipeline.stages.preflight as preflight

    monkeypatch.setattr(preflight, "free_bytes", lambda path: 1000)
    with pytest.raises(InputError, match=r"not enough free disk.*writes about .*sfm .*depth .*only 0 MB are free"):
        run_pipeline(photos, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_the_estimate_scales_with_the_working_size(photos, tmp_path):
    from mvs_pipeline.stages.preflight import InputSummary

    ws = Workspace(tmp_path / "out")
    big = InputSummary("photos", 100, (4000, 3000), 0.5)
    names = ["sfm", "views", "depth", "fuse", "mesh"]
    default = estimate_workspace(ws, load_pipeline_config("default"), names, big)
    fast = estimate_workspace(ws, load_pipeline_config("fast"), names, big)
    assert default.total > fast.total > 0
    # 100 photos at 1600 px: staged + undistorted copies, features, 1152 px depth maps
    assert 0.3e9 < default.total < 3e9, default.describe()
    assert set(default.per_stage) == {"sfm", "depth", "fuse", "mesh"}


@pytest.fixture
def finished(tmp_path):
    write_mvsnet_folder(tmp_path / "scan", ring_cameras(n=4, step_deg=15))
    run_pipeline(tmp_path / "scan", tmp_path / "out", until_stage="views")
    return tmp_path


def test_a_changed_config_of_a_later_stage_is_refused_before_earlier_stages_run(finished):
    ws = Workspace(finished / "out")
    ws.stage_dir("depth").mkdir(exist_ok=True)
    ws.record_stage_config("depth", {"num_views": 5})
    ws.write_summary("depth", {"images": {}})
    log = ws.log_path.read_text()
    with pytest.raises(ConfigError, match="stage 'depth' .* different config"):
        run_pipeline(finished / "scan", ws.root, until_stage="depth", overrides={"depth.num_views": 3})
    assert ws.log_path.read_text() == log  # refused before the workspace was opened
    # after a stage that recomputes, later stages are recomputed anyway: no refusal for them
    check_run(ws.root, load_pipeline_config("default", {"views.max_sources": 3, "depth.num_views": 3}),
              ["views", "depth"], overwrite=True)


def test_missing_inputs_and_masks_are_refused_up_front(finished, tmp_path):
    cfgs = load_pipeline_config("default", {"sfm.mask_dir": str(tmp_path / "no_masks")})
    with pytest.raises(InputError, match="mask folder .* does not exist"):
        check_run(tmp_path / "o1", cfgs, ["sfm"], photos=finished / "scan" / "images")
    with pytest.raises(InputError, match="stage 'sfm' is not done .*does not exist"):
        check_run(tmp_path / "fresh", load_pipeline_config(), ["depth"])
    with pytest.raises(InputError, match="holds no COLMAP model"):
        check_run(tmp_path / "o2", load_pipeline_config(), ["sfm"], photos=finished / "scan" / "images",
                  sfm_model=tmp_path)
    assert not (tmp_path / "fresh").exists() and not (tmp_path / "o2").exists()


def test_doctests_of_the_ranges_and_the_working_size():
    import doctest

    from mvs_pipeline import config
    from mvs_pipeline.stages.depth import method as depth_method

    for module in (config, depth_method):
        result = doctest.testmod(module)
        assert result.attempted > 0 and result.failed == 0, module.__name__

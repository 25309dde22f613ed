"""The CLI on bad input: one clear line on stderr, non-zero exit, no traceback, nothing lost.
Plus `info`, the stage subcommands and the log file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from frame_fixtures import ring_cameras, write_images, write_mvsnet_folder

from mvs_pipeline.commands.recon import format_info
from mvs_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parent.parent


def mvs_recon(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mvs_pipeline", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def assert_clean_error(proc: subprocess.CompletedProcess, pattern: str) -> str:
    """Non-zero exit, no traceback, and the last stderr line is our one-line error."""
    assert proc.returncode != 0, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("mvs-recon: error: "), proc.stderr
    import re

    assert re.search(pattern, last), last
    return last


def test_photos_missing(tmp_path):
    proc = mvs_recon(tmp_path / "nope", tmp_path / "out")
    assert_clean_error(proc, "does not exist")
    assert proc.stderr.strip().count("\n") == 0  # exactly one line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("args, pattern", [
    (["run", "PHOTOS", "OUT", "--stages", "depth"], r"No such option: --stages.*mvs-recon run --help"),
    (["depth", "OUT", "--bogus"], r"No such option: --bogus"),
    (["pseudo-labels", "OUT"], r"Missing argument"),
])
def test_usage_errors_are_one_line(tmp_path, args, pattern):
    args = [str(tmp_path / a) if a in ("PHOTOS", "OUT") else a for a in args]
    proc = mvs_recon(*args)
    assert_clean_error(proc, pattern)
    assert proc.stderr.strip().count("\n") == 0
    assert not (tmp_path / "OUT").exists()


def test_photos_empty(tmp_path):
    (tmp_path / "photos").mkdir()
    assert_clean_error(mvs_recon(tmp_path / "photos", tmp_path / "out"), "is empty")


def test_no_readable_images(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "notes.txt").write_text("x")
    (photos / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    proc = mvs_recon(photos, tmp_path / "out")
    assert_clean_error(proc, "no readable images.*broken.jpg")
    assert "skipping 1 non-image file" in proc.stderr and "notes.txt" in proc.stderr


def test_fewer_than_three_images(tmp_path):
    write_images(tmp_path / "photos", ["a.png", "b.png"])
    assert_clean_error(mvs_recon(tmp_path / "photos", tmp_path / "out"), "only 2 readable image.*at least 3")


def test_sfm_registers_too_few(tmp_path):
    write_images(tmp_path / "photos", [f"n{i}.png" for i in range(4)], width=200, height=200)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("sfm:\n  max_num_features: 500\n")
    proc = mvs_recon("sfm", tmp_path / "photos", tmp_path / "out", "--config", cfg)
    last = assert_clean_error(proc, r"registered|register")
    assert "overlapping photos" in last or "take more" in last
    assert (tmp_path / "out" / "sfm" / "colmap.log").stat().st_size > 0
    assert "stopped" in (tmp_path / "out" / "mvs_pipeline.log").read_text()


def test_out_not_writable(tmp_path):
    write_images(tmp_path / "photos", ["a.png", "b.png", "c.png"])
    blocker = tmp_path / "file"
    blocker.write_text("I am a file")
    assert_clean_error(mvs_recon(tmp_path / "photos", blocker / "out"), "not writable")


@pytest.mark.parametrize("text, pattern", [
    ("sfm:\n  bogus: 1\n", "unknown key.*bogus.*valid keys"),
    ("views:\n  max_sources: many\n", "max_sources.*expected an integer"),
    ("sfm:\n  matcher: magic\n", "matcher.*expected one of"),
    ("nonsense: {}\n", "unknown section.*nonsense"),
    ("sfm: [1, 2\n", "not valid YAML"),
])
def test_bad_config_file(tmp_path, text, pattern):
    write_images(tmp_path / "photos", ["a.png", "b.png", "c.png"])
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    assert_clean_error(mvs_recon(tmp_path / "photos", tmp_path / "out", "--config", cfg), pattern)


def test_unknown_stage_flag(tmp_path):
    assert_clean_error(mvs_recon(tmp_path, tmp_path / "out", "--from", "dense"), "unknown stage")


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A workspace with sfm + views done from an MVSNet folder (no SfM needed)."""
    root = tmp_path_factory.mktemp("cli")
    write_mvsnet_folder(root / "scan", ring_cameras(n=5, step_deg=15))
    proc = mvs_recon(root / "scan", root / "out", "--until", "views")
    assert proc.returncode == 0, proc.stderr
    return root


def test_nothing_lost_on_bad_rerun(finished):
    ws = Workspace(finished / "out")
    before = {s: ws.stage_summary_path(s).read_text() for s in ("sfm", "views")}
    bad = finished / "bad.yaml"
    bad.write_text("views:\n  bogus: 1\n")
    assert_clean_error(mvs_recon(finished / "scan", finished / "out", "--config", bad), "bogus")
    assert_clean_error(mvs_recon(finished / "scan", finished / "out", "--until", "views", "--max-image-size", "96"),
                       "different config.*--overwrite")
    assert {s: ws.stage_summary_path(s).read_text() for s in ("sfm", "views")} == before


def test_info_and_log(finished):
    ws = Workspace(finished / "out")
    proc = mvs_recon("info", finished / "out")
    assert proc.returncode == 0, proc.stderr
    assert "sfm    done" in proc.stdout and "registered 5/5" in proc.stdout
    assert "views  done" in proc.stdout and "00000002.png: depth [2, 6] (cams" in proc.stdout
    assert "depth  not run" in proc.stdout
    assert "frame: unit unknown, up unknown (no OUT/sfm/frame.json: known cameras" in proc.stdout
    assert format_info(ws, images=False).count("\n") < proc.stdout.count("\n")
    log = ws.log_path.read_text()
    assert "stage sfm" in log and "range [2, 6]" in log
    assert json.loads(ws.stage_summary_path("views").read_text())["max_sources"] == 10


def test_views_subcommand(finished, tmp_path):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(finished / "out", out)
    cfg = tmp_path / "three.yaml"
    cfg.write_text("views:\n  max_sources: 3\n")
    assert_clean_error(mvs_recon("views", out, "--config", cfg), "different config.*--overwrite")
    proc = mvs_recon("views", out, "--config", cfg, "--overwrite")
    assert proc.returncode == 0, proc.stderr
    assert Workspace(out).read_summary("views")["max_sources"] == 3
    assert_clean_error(mvs_recon("views", tmp_path / "empty_out"), "no finished sfm stage")
    assert not (tmp_path / "empty_out").exists()


def test_end_to_end_until_depth_on_rendered_photos(tmp_path):
    """Photos -> sfm -> views -> depth through `mvs-recon PHOTOS OUT` (random MVSTER weights: this checks the
    wiring and the files, not depth quality)."""
    import torch
    from frame_fixtures import render_orbit

    from mvs_pipeline.models.checkpoint import save_checkpoint
    from mvs_pipeline.models.mvster import MVSTER

    torch.manual_seed(0)
    save_checkpoint(tmp_path / "random.pt", MVSTER())
    cams, _ = render_orbit(tmp_path / "photos", n=6)
    out = tmp_path / "out"
    proc = mvs_recon(tmp_path / "photos", out, "--config", "fast", "--max-image-size", "192", "--num-views", "3",
                     "--weights", tmp_path / "random.pt", "--device", "cpu", "--until", "depth")
    assert proc.returncode == 0, proc.stderr
    ws = Workspace(out)
    assert all(ws.is_done(s) for s in ("sfm", "views", "depth"))
    assert ws.read_summary("depth")["num_views"] == 3
    assert all(ws.depth_path(c.name).is_file() for c in cams)
    info = mvs_recon("info", out)
    assert "registered 6/6" in info.stdout and "depth  done" in info.stdout


def test_scale_distance_naming_no_photo_is_one_line_before_any_work(tmp_path):
    photos = tmp_path / "photos"
    write_images(photos, [f"img_{i}.png" for i in range(4)])
    proc = mvs_recon("sfm", photos, tmp_path / "out", "--scale-distance", "img_7.png", "img_1.png", "2.5")
    assert_clean_error(proc, r"--scale-distance: no photo named 'img_7.png' \(did you mean 'img_.\.png'\?\)")
    assert not (tmp_path / "out").exists()
    proc = mvs_recon("sfm", photos, tmp_path / "out", "--set", "sfm.scale_distance=[img_0.png, 2.5]")
    assert_clean_error(proc, r"scale_distance must be \[IMG_A, IMG_B, METRES\]")
    assert not (tmp_path / "out").exists()

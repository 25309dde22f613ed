"""Video input: sharpness and motion measures, the frame choice, rotation metadata, and a short rendered
orbit with blurred frames reconstructed end to end through `mvs-recon clip.mp4 OUT`."""

from __future__ import annotations

import doctest
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from frame_fixtures import motion_blur, render_orbit, set_mp4_rotation, write_video

from mvs_pipeline.errors import InputError
from mvs_pipeline.io.ply import read_point_ply
from mvs_pipeline.stages.sfm import video
from mvs_pipeline.stages.sfm.video import FrameStats, select_frames
from mvs_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[3]
BLURRED = (7, 8, 20)


def _texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), np.uint8), (5, 5), 0)


def test_doctests():
    assert doctest.testmod(video).failed == 0


def test_sharpness_falls_with_blur_and_motion_is_measured_in_pixels():
    img = _texture()
    assert video.sharpness(motion_blur(img)) < 0.3 * video.sharpness(img)
    grey = video._grey(img, video.MOTION_SIZE)
    for shift in (2, 5, 9):
        moved = np.roll(grey, shift, axis=1)
        assert video.image_motion(grey, moved) == pytest.approx(shift, abs=0.3)
    # a blank frame has no corners: phase correlation takes over
    flat = np.zeros((120, 160), np.uint8)
    flat[40:80, 50:90] = 200
    assert video.image_motion(flat, np.roll(flat, 4, axis=1)) == pytest.approx(4, abs=0.5)


def _stats(motions, sharp=100.0, blurred=()):
    return [FrameStats(i, i / 10, 10.0 if i in blurred else sharp, m) for i, m in enumerate(motions)]


def test_frames_are_spaced_by_motion_not_time():
    # the camera moves, stops for 20 frames, then pans fast: kept frames follow the motion
    motions = [0.0] + [0.01] * 20 + [0.0] * 20 + [0.05] * 5
    sel = select_frames(_stats(motions), max_frames=100, frame_motion=0.05, blur_ratio=0.5, blur_window=5)
    assert sel.kept == [0, 5, 10, 15, 20, 41, 42, 43, 44, 45]
    assert not any(21 <= k <= 40 for k in sel.kept[:-5])  # nothing while the camera stood still
    assert sel.not_moved == len(motions) - len(sel.kept)


def test_blurred_frames_are_never_kept_and_the_cap_widens_the_spacing():
    motions = [0.0] + [0.02] * 59
    sel = select_frames(_stats(motions, blurred=(5, 6, 30)), max_frames=100, frame_motion=0.04, blur_ratio=0.5,
                        blur_window=5)
    assert set(sel.rejected) == {5, 6, 30} and "blurred" in sel.rejected[5]
    assert not set(sel.kept) & {5, 6, 30}
    assert 7 in sel.kept  # the next sharp frame after the blurred ones stands in for them
    capped = select_frames(_stats(motions), max_frames=6, frame_motion=0.04, blur_ratio=0.5, blur_window=5)
    assert len(capped.kept) == 6 and capped.spacing == pytest.approx(sum(motions) / 5)
    assert capped.kept[0] == 0 and capped.kept[-1] == 59


def test_frame_names_sort_in_time_order():
    names = [video.frame_name("clip", t) for t in (0.0, 9.967, 10.0, 123.4)]
    assert names == sorted(names) and names[1] == "clip_00009.967s.jpg"


def test_rotation_metadata_is_honoured(tmp_path):
    frames = [np.roll(_texture(), 4 * i, axis=1) for i in range(6)]
    clip = write_video(tmp_path / "phone.mp4", frames)
    set_mp4_rotation(clip, 90)
    info = video.probe(clip)
    assert info.rotation == 90 and (info.width, info.height) == (240, 320)
    _, _, first = next(video.frames(clip))
    stored = cv2.VideoCapture(str(clip), cv2.CAP_FFMPEG)
    stored.set(cv2.CAP_PROP_ORIENTATION_AUTO, 0)
    _, raw = stored.read()
    assert first.shape == (320, 240, 3) and raw.shape == (240, 320, 3)
    assert np.array_equal(first, cv2.rotate(raw, cv2.ROTATE_90_CLOCKWISE))
    # where a backend does not rotate itself, the same turn is applied here
    assert np.array_equal(video._upright(raw, 90, auto=False), first)
    assert video._upright(raw, 90, auto=True) is raw


def test_not_a_video(tmp_path):
    (tmp_path / "notes.mp4").write_text("not a video")
    assert video.probe(tmp_path / "notes.mp4") is None
    with pytest.raises(InputError, match="cannot open video"):
        next(video.frames(tmp_path / "missing.mp4"))


def mvs_recon(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mvs_pipeline", *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def orbit_clip(tmp_path_factory):
    """A 4-second 10 fps orbit (2 degrees a frame) of the rendered box scene with frames 7, 8 and 20
    motion-blurred, as an MP4."""
    root = tmp_path_factory.mktemp("video")
    cams, _ = render_orbit(root / "frames", n=40, step_deg=2.0)
    images = [cv2.imread(str(root / "frames" / c.name)) for c in cams]
    images = [motion_blur(img) if i in BLURRED else img for i, img in enumerate(images)]
    return write_video(root / "orbit clip.mp4", images)


def test_video_reconstructed_end_to_end_with_blurred_frames_rejected(orbit_clip, tmp_path):
    cfg = tmp_path / "video.yaml"
    # one torch thread: on a loaded 2-core machine two threads make the plane sweep ~20x slower
    cfg.write_text("base: fast\nsfm:\n  max_image_size: 320\n  frame_motion: 0.03\n"
                   "depth:\n  max_image_size: 128\n  num_views: 3\n  method: planesweep\n  planes: 24\n"
                   "  num_threads: 1\nfuse:\n  min_views: 2\n  num_threads: 1\nmesh:\n  depth: 6\n")
    out = tmp_path / "out"
    proc = mvs_recon(orbit_clip, out, "--config", cfg)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ws = Workspace(out)
    record = json.loads(ws.frames_json_path.read_text())
    kept = [f["name"] for f in record["frames"]]
    # blurred frames rejected, named with their reason in the log and in frames.json
    assert {r["index"] for r in record["rejected"]} == set(BLURRED)
    log = ws.log_path.read_text()
    for index in BLURRED:
        assert f"rejected frame {index} (t={index / 10:.3f} s): blurred" in log
    assert not {f["index"] for f in record["frames"]} & set(BLURRED)
    # spaced by motion: 2 degrees a frame, 3% of the diagonal apart -> about every 5 frames
    steps = np.diff([f["index"] for f in record["frames"]])
    assert 6 <= len(kept) <= 10 and steps.min() >= 2 and steps.max() <= 8, steps
    # frames named by time stamp (spaces in the video name become '_'), staged as the photos are
    assert kept == sorted(kept) and kept[0] == "orbit_clip_00000.000s.jpg"
    assert sorted(p.name for p in ws.sfm_input_dir.iterdir()) == kept
    sfm = ws.read_summary("sfm")
    assert sfm["method"] == "video" and sfm["matcher"] == "sequential" and sfm["intrinsics"] == "shared"
    assert sfm["num_registered"] == len(kept) and sorted(sfm["frames_rejected"]) == sorted(map(str, BLURRED))
    assert all(ws.depth_path(n).is_file() for n in kept)
    assert len(read_point_ply(ws.fused_ply_path)["x"]) > 1000
    assert ws.mesh_ply_path.is_file() and ws.report_path.is_file()
    info = mvs_recon("info", out, "--no-images").stdout
    assert f"{len(kept)} frames kept of 40 analysed, 3 rejected as blurred (7, 8, 20)" in info
    # rerun: nothing redone, the staged frames untouched
    stamps = {p.name: p.stat().st_mtime_ns for p in ws.sfm_input_dir.iterdir()}
    again = mvs_recon(orbit_clip, out, "--config", cfg)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "sfm: already done" in again.stderr and "depth: already done" in again.stderr
    assert {p.name: p.stat().st_mtime_ns for p in ws.sfm_input_dir.iterdir()} == stamps


def test_video_frames_resume_after_an_interruption(orbit_clip, tmp_path):
    """Frames extracted before a kill are kept; the choice in frames.json is reused, not remade."""
    from mvs_pipeline.pipeline import load_pipeline_config
    from mvs_pipeline.stages.sfm import stage as sfm

    cfg = load_pipeline_config("fast", {"sfm.max_image_size": 320, "sfm.frame_motion": 0.03})["sfm"]
    ws = Workspace(tmp_path / "out")
    record = sfm._choose_frames(ws, cfg, orbit_clip)
    chosen = {f["index"]: f["name"] for f in record["frames"]}
    first = dict(list(chosen.items())[:3])
    video.extract_frames(orbit_clip, first, ws.sfm_input_dir, cfg.max_image_size)  # then "killed"
    stamps = {p.name: p.stat().st_mtime_ns for p in ws.sfm_input_dir.iterdir()}
    assert sorted(stamps) == sorted(first.values())
    assert sfm._choose_frames(ws, cfg, orbit_clip) == record
    video.extract_frames(orbit_clip, chosen, ws.sfm_input_dir, cfg.max_image_size)
    assert sorted(p.name for p in ws.sfm_input_dir.iterdir()) == sorted(chosen.values())
    assert all(ws.sfm_input_dir.joinpath(n).stat().st_mtime_ns == t for n, t in stamps.items())
    img = cv2.imread(str(ws.sfm_input_dir / chosen[max(chosen)]))
    assert img.shape == (240, 320, 3)


def test_a_still_video_is_refused_with_a_reason(tmp_path):
    clip = write_video(tmp_path / "still.mp4", [_texture()] * 12)
    proc = mvs_recon(clip, tmp_path / "out", "--until", "sfm")
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "usable frame" in proc.stderr.strip().splitlines()[-1] and "moving around it" in proc.stderr


def test_a_single_image_or_unreadable_file_is_refused_before_anything_is_written(tmp_path):
    cv2.imwrite(str(tmp_path / "one.png"), _texture())
    proc = mvs_recon(tmp_path / "one.png", tmp_path / "out")
    assert proc.returncode != 0 and "is a single image" in proc.stderr
    (tmp_path / "clip.mp4").write_bytes(b"\x00" * 1000)
    proc = mvs_recon(tmp_path / "clip.mp4", tmp_path / "out")
    assert proc.returncode != 0 and "neither a folder of photos nor a video" in proc.stderr
    assert not (tmp_path / "out").exists()

"""What an add brings besides photos (stages/sfm/added_inputs.py): a second video clip added to a
reconstruction made from a first, and photos with their own MVSNet cam files added to one made from known
cameras. Small rendered scenes (tests/frame_fixtures.py), plane-sweep depth at 128 px."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from frame_fixtures import render_orbit, write_video

from mvs_pipeline.errors import InputError
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.mvsnet import MVSNetCam, write_cam_txt
from mvs_pipeline.io.views import read_views
from mvs_pipeline.pipeline import run_pipeline
from mvs_pipeline.stages.additions import add_photos, recorded_configs
from mvs_pipeline.stages.sfm.added_inputs import clip_prefix
from mvs_pipeline.stages.sfm.extend import centres
from mvs_pipeline.workspace import Workspace

DEPTH = {"depth.method": "planesweep", "depth.max_image_size": 128, "depth.planes": 24, "depth.num_views": 3,
         "depth.refine": 0.0, "depth.device": "cpu", "depth.previews": False, "depth.num_threads": 1,
         "fuse.min_views": 2}


def test_clip_prefix_never_collides():
    assert clip_prefix("orbit", set()) == "orbit"
    assert clip_prefix("orbit", {"orbit_00000.000s.jpg"}) == "orbit_2"
    assert clip_prefix("orbit", {"orbit_00000.000s.jpg", "orbit_2_00001.000s.jpg"}) == "orbit_3"
    assert clip_prefix("orbit", {"orbital_00000.000s.jpg", "orbit.jpg"}) == "orbit"


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """Two 10 fps clips of the rendered box orbit, 2 degrees a frame, both named orbit.mp4: frames 0-24
    and 18-39 (they overlap by 7 frames)."""
    root = tmp_path_factory.mktemp("clips")
    cams, _ = render_orbit(root / "frames", n=40, step_deg=2.0)
    images = [cv2.imread(str(root / "frames" / c.name)) for c in cams]
    (root / "a").mkdir()
    (root / "b").mkdir()
    return write_video(root / "a" / "orbit.mp4", images[:25]), write_video(root / "b" / "orbit.mp4", images[18:])


def test_a_second_clip_is_added_to_a_first(clips, tmp_path):
    first, second = clips
    out = tmp_path / "out"
    sets = {"sfm.max_image_size": 320, "sfm.frame_motion": 0.03, **DEPTH}
    run_pipeline(first, out, config="fast", sets=sets, until_stage="fuse")
    ws = Workspace(out)
    old = sorted(ws.read_summary("sfm")["registered"])
    assert ws.read_summary("sfm")["method"] == "video" and all(n.startswith("orbit_0") for n in old)
    before = centres(ws.sfm_model_dir)
    record = add_photos(ws, recorded_configs(ws), [second])
    chosen = record["clips"][str(second.resolve())]["frames"]
    new = sorted(f["name"] for f in chosen)
    # the second clip's frames are chosen like a video run's, named apart from the first clip's
    assert len(new) >= 4 and all(n.startswith("orbit_2_") for n in new) and not set(new) & set(old)
    assert sorted(record["registered"]) == new and record["left_out"] == {}
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    assert sorted(model.cameras) == sorted(old + new)
    after = centres(ws.sfm_model_dir)
    was = np.array([before[n] for n in old])
    spread = np.linalg.norm(was - was.mean(0), axis=1).mean()
    assert max(np.linalg.norm(np.subtract(after[n], before[n])) for n in old) < 1e-9 * spread
    # the new frames continue the orbit: their centres lie beyond the first clip's last one
    last = np.array(before[old[-1]])
    assert np.linalg.norm(np.array(after[new[-1]]) - last) > np.linalg.norm(np.array(after[new[0]]) - last)
    assert all(ws.depth_path(n).is_file() for n in new) and set(ws.read_summary("fuse")["images"]) == set(old + new)
    staged = sorted(p.name for p in ws.sfm_input_dir.iterdir())
    assert staged == sorted(old + new)
    # the same clip again (under another path too) is refused in one line, nothing written
    again = tmp_path / "copy.mp4"
    again.write_bytes(second.read_bytes())
    for clip in (first, second, again):
        with pytest.raises(InputError, match="same clip twice"):
            add_photos(ws, recorded_configs(ws), [clip])
    assert sorted(p.name for p in ws.sfm_input_dir.iterdir()) == staged and not ws.pending_add_path.exists()


def _mvsnet_folder(folder, cams, depths, names, with_cams=True):
    (folder / "images").mkdir(parents=True)
    (folder / "cams").mkdir()
    for cam in cams:
        if cam.name not in names:
            continue
        image = cv2.imread(str(folder.parent / "renders" / cam.name))
        cv2.imwrite(str(folder / "images" / cam.name), image)
        if with_cams:
            z = depths[cam.name][np.isfinite(depths[cam.name])]
            write_cam_txt(folder / "cams" / f"{cam.name[:-4]}_cam.txt",
                          MVSNetCam(cam.K, cam.cam_from_world, float(z.min()) * 0.9, 0.0, 192, float(z.max()) * 1.1))


def test_photos_with_known_cameras_are_added_as_given(tmp_path, capsys):
    from mvs_pipeline.cli import main

    cams, depths = render_orbit(tmp_path / "renders", n=11, step_deg=8.0)
    names = [c.name for c in cams]
    old, new = names[:7], names[7:9]
    _mvsnet_folder(tmp_path / "scene", cams, depths, old)
    _mvsnet_folder(tmp_path / "more", cams, depths, new)
    _mvsnet_folder(tmp_path / "nocam", cams, depths, names[9:10], with_cams=False)
    out = tmp_path / "out"
    run_pipeline(tmp_path / "scene", out, config="fast", sets=DEPTH, until_stage="fuse")
    ws = Workspace(out)
    assert ws.read_summary("sfm")["method"] == "mvsnet"
    before = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    mtimes = {n: ws.depth_path(n).stat().st_mtime_ns for n in old}
    # a plain photo folder has no cams: one line, nothing written
    plain = tmp_path / "plain"
    plain.mkdir()
    cv2.imwrite(str(plain / names[9]), cv2.imread(str(tmp_path / "renders" / names[9])))
    capsys.readouterr()  # the run's log, when an earlier test left a console handler on stderr
    assert main(["add", str(out), str(plain)]) != 0
    err = capsys.readouterr().err.strip()
    assert "cam files" in err and "\n" not in err and "Traceback" not in err, err
    assert not ws.pending_add_path.exists()

    record = add_photos(ws, recorded_configs(ws), [tmp_path / "more", tmp_path / "nocam" / "images" / names[9]])
    assert sorted(record["registered"]) == new and list(record["left_out"]) == [names[9]]
    assert "no cam file" in record["left_out"][names[9]] and record["pairing"] == "known cameras"
    after = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    assert sorted(after) == sorted(old + new)
    by_name = {c.name: c for c in cams}
    for name in old:  # the old cameras untouched
        assert np.allclose(after[name].cam_from_world, before[name].cam_from_world, atol=1e-12)
        assert np.allclose(after[name].K, before[name].K, atol=1e-12)
    for name in new:  # the new ones as their cam files give them (the photos are at their stored size)
        assert np.allclose(after[name].cam_from_world, by_name[name].cam_from_world, atol=1e-9)
        assert np.allclose(after[name].K, by_name[name].K, atol=1e-9)
        assert (ws.images_dir / name).is_file() and ws.depth_path(name).is_file()
    views = read_views(ws.pairs_json_path)
    for name in new:  # depth ranges from the cam files, as run takes them
        z = depths[name][np.isfinite(depths[name])]
        assert views[name].range_source == "cams" and abs(views[name].depth_min - 0.9 * z.min()) < 1e-6
    redone = {n for n, r in record["depth_recomputed"].items() if r != "new photo"}
    assert {n for n in old if ws.depth_path(n).stat().st_mtime_ns != mtimes[n]} == redone
    assert set(ws.read_summary("fuse")["images"]) == set(old + new)
    summary = ws.read_summary("sfm")
    assert summary["num_registered"] == 9 and names[9] in summary["left_out"]
    info = json.loads(ws.additions_path.read_text())["additions"]
    assert len(info) == 1 and info[0]["registered"] == sorted(new)
    # `mvs-recon SCENE OUT` again after the MVSNet folder gained an image with its cam file: that one is added
    _mvsnet_folder(tmp_path / "gained", cams, depths, names[10:])
    for sub in ("images", "cams"):
        for f in (tmp_path / "gained" / sub).iterdir():
            f.replace(tmp_path / "scene" / sub / f.name)
    run_pipeline(tmp_path / "scene", out, config="fast", sets=DEPTH, until_stage="fuse")
    assert read_sparse_model(ws.sparse_dir, with_points=False).cameras.keys() == set(old + new + names[10:])
    assert json.loads(ws.additions_path.read_text())["additions"][-1]["registered"] == names[10:]

"""Photos added to a finished reconstruction (stages/additions.py, stages/sfm/extend.py): on the bundled
toy orbit, 11 photos reconstructed once (sfm at 320 px, plane-sweep depth at 160 px, fusion), copied per
test, then photos added, interrupted, refused or removed."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mvs_pipeline.errors import InputError, StageError
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.views import ViewInfo
from mvs_pipeline.pipeline import load_pipeline_config, run_pipeline
from mvs_pipeline.stages import additions
from mvs_pipeline.stages.additions import add_photos, maps_to_redo, moved_cameras, recorded_configs
from mvs_pipeline.stages.sfm.extend import centres
from mvs_pipeline.workspace import Workspace

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "toy_orbit" / "images"
OLD = [f"toy_{i:02d}.jpg" for i in (0, 1, 2, 3, 4, 5, 9, 10, 11, 12, 13)]
NEW = ["toy_06.jpg", "toy_07.jpg", "toy_08.jpg"]
SETS = {"sfm.max_image_size": 320, "sfm.feature_max_image_size": 320, "sfm.max_num_features": 2000,
        "depth.method": "planesweep", "depth.max_image_size": 160, "depth.planes": 32, "depth.num_views": 3,
        "depth.refine": 0.0, "depth.device": "cpu", "depth.previews": False, "fuse.min_views": 2}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """(photo folder with the 11 old photos, folder with the 3 new ones, a finished workspace on the 11)."""
    if not EXAMPLE.is_dir():
        pytest.skip("examples/toy_orbit missing")
    root = tmp_path_factory.mktemp("additions")
    photos, extra = root / "photos", root / "extra"
    photos.mkdir()
    extra.mkdir()
    for name in OLD:
        shutil.copy(EXAMPLE / name, photos / name)
    for name in NEW:
        shutil.copy(EXAMPLE / name, extra / name)
    out = root / "out"
    run_pipeline(photos, out, config="fast", sets=SETS, until_stage="fuse")
    return photos, extra, out


@pytest.fixture
def ws(finished, tmp_path):
    """A private copy of the finished workspace (and its photo folder: the sfm record points there)."""
    photos, extra, out = finished
    shutil.copytree(out, tmp_path / "out")
    return Workspace(tmp_path / "out")


def _maps(ws: Workspace) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in ws.depth_dir.glob("*.depth.npy")}


def test_add_to_a_finished_run(finished, ws):
    _, extra, _ = finished
    before_centres = centres(ws.sfm_model_dir)
    before_sparse = centres(ws.sparse_dir)
    before_maps = _maps(ws)
    record = add_photos(ws, recorded_configs(ws), [extra])
    assert sorted(record["registered"]) == NEW and record["left_out"] == {}
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    assert sorted(model.cameras) == sorted(OLD + NEW)
    after = centres(ws.sfm_model_dir)
    spread = np.linalg.norm(np.array(list(before_centres.values())) - np.mean(list(before_centres.values()), 0),
                            axis=1).mean()
    assert max(np.linalg.norm(np.subtract(after[n], c)) for n, c in before_centres.items()) < 1e-9 * spread
    # the cameras later stages read (OUT/sfm/sparse, in the recorded output frame) stay put as well
    sparse = centres(ws.sparse_dir)
    assert max(np.linalg.norm(np.subtract(sparse[n], c)) for n, c in before_sparse.items()) < 1e-6 * spread
    redo = record["depth_recomputed"]
    assert {n for n, r in redo.items() if r == "new photo"} == set(NEW)
    assert len(redo) < len(OLD) + len(NEW), "an add recomputed every depth map"
    now = _maps(ws)
    for name, mtime in before_maps.items():
        image = name.replace(".depth.npy", ".jpg")
        assert (now[name] == mtime) == (image not in redo), image
    assert all(f"{Path(n).stem}.depth.npy" in now for n in NEW)
    depth = ws.read_summary("depth")
    assert depth["computed"] == len(redo) and sorted(depth["images"]) == sorted(OLD + NEW)
    assert ws.is_done("fuse") and ws.read_summary("fuse")["images"].keys() == set(OLD + NEW)
    assert not ws.pending_add_path.exists()
    from mvs_pipeline.commands.recon import format_info

    text = format_info(ws, images=False)
    assert "add 1" in text and "3 of 3 photo(s) added" in text and "depth maps computed: 3 new" in text


def test_add_interrupted_and_resumed(finished, ws, monkeypatch):
    _, extra, _ = finished
    from mvs_pipeline.stages.depth import stage as depth_stage

    real = depth_stage.compute_image
    calls = []

    def killed_after_two(*args, **kwargs):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(args[3])
        return real(*args, **kwargs)

    monkeypatch.setattr(depth_stage, "compute_image", killed_after_two)
    with pytest.raises(KeyboardInterrupt):
        add_photos(ws, recorded_configs(ws), [extra])
    pending = json.loads(ws.pending_add_path.read_text())
    assert pending["step"] == "views" and len(pending["redo"]) > 2
    assert not ws.is_done("depth") and ws.read_stage_config("depth") is not None, "the depth config was wiped"
    done_before = {n: ws.depth_path(n).stat().st_mtime_ns for n in calls}
    monkeypatch.setattr(depth_stage, "compute_image", real)
    with pytest.raises(InputError, match="unfinished"):
        add_photos(ws, recorded_configs(ws), [EXAMPLE / "toy_06.jpg"])
    record = add_photos(ws, recorded_configs(ws))  # `mvs-recon add OUT`
    assert sorted(record["registered"]) == NEW
    assert {n: ws.depth_path(n).stat().st_mtime_ns for n in calls} == done_before, "finished maps were redone"
    assert ws.read_summary("depth")["computed"] == len(pending["redo"]) - 2
    assert not ws.pending_add_path.exists() and len(additions.read_history(ws)) == 1


def test_a_photo_that_cannot_register(finished, ws, tmp_path):
    import cv2

    _, extra, _ = finished
    noise = tmp_path / "noise.jpg"
    cv2.imwrite(str(noise), np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8))
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"not a jpeg at all")
    record = add_photos(ws, recorded_configs(ws), [extra / "toy_07.jpg", noise, broken])
    assert record["registered"] == ["toy_07.jpg"]
    assert set(record["left_out"]) == {"noise.jpg", "broken.jpg"}
    assert "not a decodable image" in record["left_out"]["broken.jpg"]
    assert "match" in record["left_out"]["noise.jpg"]
    assert "noise.jpg" not in read_sparse_model(ws.sparse_dir, with_points=False).cameras
    # only unregistrable photos: one line, nothing else changed
    model = (ws.sparse_dir / "images.bin").read_bytes()
    other = tmp_path / "other.jpg"
    cv2.imwrite(str(other), np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8))
    with pytest.raises(StageError, match="none of the 1 photo"):
        add_photos(ws, recorded_configs(ws), [other])
    assert (ws.sparse_dir / "images.bin").read_bytes() == model and not ws.pending_add_path.exists()


def test_adding_the_same_photo_twice_is_refused(finished, ws, tmp_path, capsys):
    from mvs_pipeline.cli import main

    photos, _, _ = finished
    copy = tmp_path / "copy_of_00.jpg"
    shutil.copy(photos / "toy_00.jpg", copy)
    before = sorted(p.name for p in ws.sfm_input_dir.iterdir())
    for args, message in (([str(photos / "toy_03.jpg")], "already in the reconstruction"),
                          ([str(copy)], "same file as toy_00.jpg"),
                          ([str(EXAMPLE / "toy_06.jpg"), str(EXAMPLE / "toy_06.jpg")], "given twice")):
        assert main(["add", str(ws.root), *args]) != 0
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err and "Traceback" not in err, err
    assert sorted(p.name for p in ws.sfm_input_dir.iterdir()) == before and not ws.pending_add_path.exists()


def test_run_notices_new_and_removed_photos(finished, ws, tmp_path):
    photos, extra, _ = finished
    folder = tmp_path / "photos"
    shutil.copytree(photos, folder)
    cfg = ws.read_stage_config("sfm")
    cfg["input"]["photos"] = str(folder)  # the copy of the workspace reads the copy of the folder
    ws.record_stage_config("sfm", cfg)
    summary = ws.read_summary("sfm")
    ws.write_summary("sfm", {**summary, "photos": str(folder)})
    shutil.copy(extra / "toy_06.jpg", folder / "toy_06.jpg")
    (folder / "toy_13.jpg").unlink()
    with pytest.raises(InputError, match=r"1 photo\(s\) of the reconstruction are gone .*toy_13.jpg.*--drop-missing"):
        run_pipeline(folder, ws.root, config="fast", sets=SETS, until_stage="fuse")
    assert not ws.pending_add_path.exists() and "toy_06.jpg" not in read_sparse_model(ws.sparse_dir).cameras
    run_pipeline(folder, ws.root, config="fast", sets=SETS, until_stage="fuse", drop_missing=True)
    names = set(read_sparse_model(ws.sparse_dir, with_points=False).cameras)
    assert "toy_06.jpg" in names and "toy_13.jpg" not in names
    assert not ws.depth_path("toy_13.jpg").exists() and "toy_13.jpg" not in ws.read_summary("fuse")["images"]
    record = additions.read_history(ws)[-1]
    assert record["registered"] == ["toy_06.jpg"] and record["dropped"] == ["toy_13.jpg"]
    # nothing new any more: the run keeps every stage
    before = _maps(ws)
    run_pipeline(folder, ws.root, config="fast", sets=SETS, until_stage="fuse")
    assert _maps(ws) == before and len(additions.read_history(ws)) == 1


def test_maps_to_redo_reasons():
    made = {"a": {"sources": ["b", "c"], "depth_min": 1.0, "depth_max": 2.0},
            "b": {"sources": ["a", "c"], "depth_min": 1.0, "depth_max": 2.0},
            "c": {"sources": ["a", "b"], "depth_min": 1.0, "depth_max": 2.0}}
    views = {"a": ViewInfo(["c", "b", "d"], [3, 2, 1], 1.0, 2.0),     # same used set, other order: kept
             "b": ViewInfo(["a", "c"], [2, 1], 1.04, 2.0),             # range moved 4 %: kept
             "c": ViewInfo(["a", "b"], [2, 1], 1.0, 2.2),              # range moved 20 %: redone
             "d": ViewInfo(["a", "b"], [2, 1], 1.0, 2.0)}              # new
    out = maps_to_redo(made, views, num_views=3)
    assert set(out) == {"c", "d"} and "20%" in out["c"] and out["d"] == "new photo"
    assert set(maps_to_redo(made, views, num_views=3, tolerance=0.01)) == {"b", "c", "d"}
    assert set(maps_to_redo(made, views, num_views=3, moved={"b"})) == {"a", "b", "c", "d"}


def test_moved_cameras():
    T = np.eye(4)[:3].tolist()
    shifted = np.eye(4)[:3]
    shifted[0, 3] = 1e-3
    assert moved_cameras({"a": T, "b": T}, {"a": T, "b": shifted.tolist()}, spread=1.0) == {"b"}
    assert moved_cameras({"a": T}, {"a": shifted.tolist()}, spread=1e4) == set()


def test_recorded_configs_round_trip(finished):
    _, _, out = finished
    cfgs = recorded_configs(Workspace(out))
    wanted = load_pipeline_config("fast", sets=SETS)
    for name in ("sfm", "views", "depth", "fuse"):
        assert cfgs[name] == wanted[name], name


def test_refine_existing_keeps_the_frame(finished, ws):
    _, extra, _ = finished
    before = centres(ws.sfm_model_dir)
    record = add_photos(ws, recorded_configs(ws), [extra], refine_existing=True)
    assert sorted(record["registered"]) == NEW and record["refine_existing"]
    after = centres(ws.sfm_model_dir)
    was = np.array([before[n] for n in sorted(before)])
    now = np.array([after[n] for n in sorted(before)])
    spread = np.linalg.norm(was - was.mean(0), axis=1).mean()
    # the bundle adjustment moved the old cameras a little; the similarity keeps the frame
    assert np.linalg.norm(now - was, axis=1).max() < 0.01 * spread
    assert abs(record["old_centres_moved"] - np.linalg.norm(now - was, axis=1).max() / spread) < 1e-9


def test_adding_to_a_masked_reconstruction_is_refused_in_one_line(finished, ws, capsys):
    from mvs_pipeline.cli import main

    _, extra, _ = finished
    ws.masks_dir.mkdir()  # what --masks leaves: OUT/masks
    before = sorted(p.name for p in ws.sfm_input_dir.iterdir())
    assert main(["add", str(ws.root), str(extra)]) != 0
    err = capsys.readouterr().err.strip()
    assert "--masks" in err and "\n" not in err and "Traceback" not in err, err
    assert sorted(p.name for p in ws.sfm_input_dir.iterdir()) == before and not ws.pending_add_path.exists()


def test_add_with_recursive_takes_the_photos_in_subfolders(finished, ws, tmp_path):
    from dataclasses import replace

    _, extra, _ = finished
    nested = tmp_path / "more"
    for sub, name in (("left", "toy_06.jpg"), ("left", "toy_07.jpg"), ("right", "toy_08.jpg")):
        (nested / sub).mkdir(parents=True, exist_ok=True)
        shutil.copy(extra / name, nested / sub / name)
    cfgs = recorded_configs(ws)
    assert not cfgs["sfm"].recursive
    with pytest.raises(InputError, match="--recursive"):  # the run was not recursive: subfolders not searched
        add_photos(ws, cfgs, [nested])
    assert not ws.pending_add_path.exists()
    cfgs["sfm"] = replace(cfgs["sfm"], recursive=True)  # what `mvs-recon add --recursive` (or a --recursive run) does
    record = add_photos(ws, cfgs, [nested])
    added = ["left/toy_06.jpg", "left/toy_07.jpg", "right/toy_08.jpg"]
    assert sorted(record["registered"]) == added and record["left_out"] == {}
    assert sorted(read_sparse_model(ws.sparse_dir, with_points=False).cameras) == sorted(OLD + added)
    for name in added:
        assert (ws.sfm_input_dir / name).is_file() and (ws.images_dir / name).is_file()
        assert ws.depth_path(name).is_file() and ws.depth_path(name).name.startswith(name.split("/")[0] + "__")
    assert set(ws.read_summary("fuse")["images"]) == set(OLD + added)


try:
    import ray
except ImportError:
    ray = None
needs_ray = pytest.mark.skipif(ray is None, reason="Ray is not installed (pip install 'mvs_pipeline[ray]'; "
                                                   "`make test` installs it)")


@pytest.fixture
def ray_cluster():
    """A Ray cluster on this machine only (loopback, two CPUs), as tests/stages/depth/test_ray_executor.py
    starts it; yields its address."""
    import os

    from ray._private import ray_constants

    repo = Path(__file__).resolve().parents[2]
    saved = {k: os.environ.get(k) for k in ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "PYTHONPATH")}
    saved_constant = ray_constants.ENABLE_RAY_CLUSTER
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    os.environ["PYTHONPATH"] = os.pathsep.join([str(repo), *filter(None, [saved["PYTHONPATH"]])])
    ray_constants.ENABLE_RAY_CLUSTER = False
    ray.init(address="local", num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1",
             logging_level="warning")
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        ray_constants.ENABLE_RAY_CLUSTER = saved_constant
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@needs_ray
def test_add_on_the_ray_executor(finished, ws, ray_cluster):
    from dataclasses import replace

    _, extra, _ = finished
    before = _maps(ws)
    cfgs = recorded_configs(ws)
    # what `mvs-recon add OUT PHOTOS --executor ray --ray-address HOST:PORT` (or a run recorded with ray) does
    cfgs["depth"] = replace(cfgs["depth"], executor="ray", ray_address=ray_cluster)
    record = add_photos(ws, cfgs, [extra])
    assert sorted(record["registered"]) == NEW
    depth = ws.read_summary("depth")
    redo = record["depth_recomputed"]
    assert depth["executor"] == "ray" and depth["computed"] == len(redo)
    assert sum(depth["ray"]["workers"].values()) == len(redo), depth["ray"]
    now = _maps(ws)
    for name, mtime in before.items():
        assert (now[name] == mtime) == (name.replace(".depth.npy", ".jpg") not in redo), name
    assert all(ws.depth_path(n).is_file() for n in NEW) and set(ws.read_summary("fuse")["images"]) == set(OLD + NEW)

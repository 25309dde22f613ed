"""Photo discovery and validation, EXIF orientation, and known-camera inputs (MVSNet folder, COLMAP model)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from frame_fixtures import blob_points, ring_cameras, write_images, write_model, write_mvsnet_folder

from mvs_pipeline.errors import InputError
from mvs_pipeline.io.colmap import load_reconstruction, read_sparse_model
from mvs_pipeline.io.views import read_views
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages import views
from mvs_pipeline.stages.sfm import matching
from mvs_pipeline.stages.sfm import stage as sfm
from mvs_pipeline.stages.sfm.inputs import find_photos, stage_photos
from mvs_pipeline.workspace import Workspace


def test_missing_and_empty_folders(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        find_photos(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="is empty"):
        find_photos(tmp_path / "empty")
    (tmp_path / "file.jpg").write_bytes(b"x")
    with pytest.raises(InputError, match="not a folder"):
        find_photos(tmp_path / "file.jpg")


def test_non_images_and_corrupt_jpeg_are_skipped(tmp_path):
    folder = tmp_path / "p"
    write_images(folder, ["a.png", "b.png", "c.jpg"])
    (folder / "notes.txt").write_text("hello")
    good = (folder / "c.jpg").read_bytes()
    (folder / "broken.jpg").write_bytes(good[: len(good) // 2])  # truncated JPEG
    (folder / "garbage.png").write_bytes(b"\x89PNG not really")
    photos = find_photos(folder)
    assert photos.names == ["a.png", "b.png", "c.jpg"]
    assert set(photos.skipped) == {"broken.jpg", "garbage.png"}
    assert "truncated" in photos.skipped["broken.jpg"]


def test_truncated_or_corrupted_png_is_skipped_without_decoding_the_good_ones(tmp_path, monkeypatch):
    import cv2

    from mvs_pipeline.stages.sfm import inputs

    folder = tmp_path / "p"
    write_images(folder, ["a.png", "b.png", "c.png"])
    good = (folder / "a.png").read_bytes()
    (folder / "cut.png").write_bytes(good[: len(good) - 100])
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0xFF  # one byte of the image data
    (folder / "flipped.png").write_bytes(bytes(flipped))
    decoded = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: decoded.append(len(buf)) or real(buf, flags))
    photos = inputs.find_photos(folder)
    assert photos.names == ["a.png", "b.png", "c.png"]
    assert set(photos.skipped) == {"cut.png", "flipped.png"}
    assert sorted(decoded) == sorted([len(good) - 100, len(good)])  # only the two damaged files


def test_no_readable_images(tmp_path):
    folder = tmp_path / "p"
    folder.mkdir()
    (folder / "readme.txt").write_text("x")
    with pytest.raises(InputError, match="no image files"):
        find_photos(folder)
    (folder / "x.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="no readable images.*x.jpg"):
        find_photos(folder)


def test_fewer_than_three_images(tmp_path):
    write_images(tmp_path / "p", ["a.png", "b.png"])
    with pytest.raises(InputError, match="only 2 readable image"):
        find_photos(tmp_path / "p")


def test_stage_applies_exif_orientation_and_downscales(tmp_path):
    from PIL import Image

    folder = tmp_path / "p"
    folder.mkdir()
    img = Image.fromarray(np.random.default_rng(0).integers(0, 255, (20, 40, 3), dtype=np.uint8))
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to display
    img.save(folder / "rot.jpg", exif=exif, quality=95)
    big = np.random.default_rng(1).integers(0, 255, (100, 200, 3), dtype=np.uint8)
    Image.fromarray(big).save(folder / "big.png")
    Image.fromarray(big[:30, :50]).save(folder / "small.png")
    photos = find_photos(folder)
    sizes = stage_photos(photos, tmp_path / "staged", max_image_size=64)
    assert sizes["rot.jpg"] == (20, 40)  # upright: width and height swapped
    assert sizes["big.png"] == (64, 32)
    assert sizes["small.png"] == (50, 30)
    # an image needing no change is copied byte for byte
    assert (tmp_path / "staged" / "small.png").read_bytes() == (folder / "small.png").read_bytes()
    with Image.open(tmp_path / "staged" / "rot.jpg") as im:
        assert im.size == (20, 40) and im.getexif().get(0x0112, 1) == 1


def test_mvsnet_folder_import(tmp_path):
    cams = ring_cameras(n=5, step_deg=15)
    src = tmp_path / "scan"
    write_mvsnet_folder(src, cams, depth_range=(2.5, 5.5))
    ws = Workspace(tmp_path / "out")
    summary = run_stage("sfm", ws, sfm.SfmConfig(), photos=src)
    assert summary["method"] == "mvsnet" and summary["num_registered"] == 5
    model = read_sparse_model(ws.sparse_dir)
    for i, cam in enumerate(cams):
        got = model.cameras[f"{i:08d}.png"]
        np.testing.assert_allclose(got.K, cam.K, atol=1e-9)
        np.testing.assert_allclose(got.cam_from_world, cam.cam_from_world, atol=1e-9)
        assert (ws.images_dir / f"{i:08d}.png").is_file()
    v = run_stage("views", ws, views.ViewsConfig())
    assert v["range_sources"]["cams"] == 5
    pairs = read_views(ws.pairs_json_path)
    assert pairs["00000002.png"].sources == ["00000001.png", "00000003.png", "00000000.png", "00000004.png"]
    assert (pairs["00000000.png"].depth_min, pairs["00000000.png"].depth_max) == pytest.approx((2.5, 5.5))


def test_mvsnet_import_downscales_and_without_pair(tmp_path):
    cams = ring_cameras(n=4, step_deg=15)
    src = tmp_path / "scan"
    write_mvsnet_folder(src, cams, with_pair=False)
    ws = Workspace(tmp_path / "out")
    run_stage("sfm", ws, sfm.SfmConfig(max_image_size=80), photos=src)
    model = read_sparse_model(ws.sparse_dir)
    cam = model.cameras["00000000.png"]
    assert (cam.width, cam.height) == (80, 60)
    np.testing.assert_allclose(cam.K[0, 0], cams[0].K[0, 0] / 2)
    selected = views.select_views(model, views.ViewsConfig(),
                                  read_views(ws.known_views_path))
    # no pair.txt, no points: sources ranked by viewing-direction angle, nearest ring neighbour first
    assert selected["00000000.png"].sources[0] == "00000001.png"


def test_colmap_model_input(tmp_path):
    cams = ring_cameras(n=6, step_deg=15)
    model_dir = tmp_path / "model"
    write_model(model_dir, cams, blob_points(300))
    photos = tmp_path / "photos"
    write_images(photos, [c.name for c in cams if c.name != "img005.png"])  # one photo missing
    ws = Workspace(tmp_path / "out")
    summary = run_stage("sfm", ws, sfm.SfmConfig(), photos=photos, sfm_model=model_dir)
    assert summary["method"] == "colmap_model"
    assert summary["num_registered"] == 5 and summary["left_out"] == ["img005.png"]
    model = read_sparse_model(ws.sparse_dir)
    assert set(model.cameras) == {c.name for c in cams[:5]}
    for cam in cams[:5]:
        np.testing.assert_allclose(model.cameras[cam.name].cam_from_world, cam.cam_from_world, atol=1e-6)
        assert (ws.images_dir / cam.name).is_file()
    assert len(model.points) > 100
    assert run_stage("views", ws, views.ViewsConfig())["range_sources"]["sparse"] == 5


def test_colmap_model_with_distortion_is_undistorted(tmp_path):
    import pycolmap

    cams = ring_cameras(n=4, step_deg=15)
    model_dir = tmp_path / "model"
    write_model(model_dir, cams, blob_points(200))
    rec = pycolmap.Reconstruction(str(model_dir))
    for cam in rec.cameras.values():
        f, cx, cy = cam.params[0], cam.params[2], cam.params[3]
        rec.cameras[cam.camera_id] = pycolmap.Camera(model="SIMPLE_RADIAL", width=cam.width, height=cam.height,
                                                     params=[f, cx, cy, 0.05], camera_id=cam.camera_id)
    rec.write(str(model_dir))
    assert {c.model_name for c in load_reconstruction(model_dir).cameras.values()} == {"SIMPLE_RADIAL"}
    photos = tmp_path / "photos"
    write_images(photos, [c.name for c in cams])
    ws = Workspace(tmp_path / "out")
    run_stage("sfm", ws, sfm.SfmConfig(), photos=photos, sfm_model=model_dir)
    out = load_reconstruction(ws.sparse_dir)
    assert {c.model_name for c in out.cameras.values()} == {"PINHOLE"}
    assert out.num_reg_images() == 4


def test_colmap_model_names_must_match(tmp_path):
    cams = ring_cameras(n=4, step_deg=15)
    write_model(tmp_path / "model", cams, blob_points(100))
    write_images(tmp_path / "photos", ["other1.png", "other2.png", "other3.png"])
    with pytest.raises(InputError, match="only 0 registered image"):
        run_stage("sfm", Workspace(tmp_path / "out"), sfm.SfmConfig(), photos=tmp_path / "photos",
                sfm_model=tmp_path / "model")


def test_out_must_not_overwrite_photos(tmp_path):
    cams = ring_cameras(n=4, step_deg=15)
    scan = tmp_path / "scan"
    write_mvsnet_folder(scan, cams)
    before = sorted(p.name for p in (scan / "images").iterdir())
    with pytest.raises(InputError, match="overwrite the photos"):
        run_stage("sfm", Workspace(scan), sfm.SfmConfig(), photos=scan / "images")
    with pytest.raises(InputError, match="overwrite the photos"):
        run_stage("sfm", Workspace(scan), sfm.SfmConfig(), photos=scan)
    write_images(tmp_path / "out" / "images", ["mine.png"])
    with pytest.raises(InputError, match="not written by mvs-recon"):
        run_stage("sfm", Workspace(tmp_path / "out"), sfm.SfmConfig(), photos=scan)
    assert sorted(p.name for p in (scan / "images").iterdir()) == before
    assert (tmp_path / "out" / "images" / "mine.png").is_file()


# --- folders as people keep them ------------------------------------------------------------------

def test_recursive_finds_nested_photos_with_their_subfolder_in_the_name(tmp_path):
    folder = tmp_path / "p"
    write_images(folder / "day1", ["a.png", "b.png"])
    write_images(folder / "day2" / "close", ["c.png"])
    write_images(folder / ".thumbs", ["x.png"])  # hidden: never searched
    write_images(folder, ["top.png"])
    assert find_photos(folder, min_images=1).names == ["top.png"]  # not recursive: the old behaviour
    photos = find_photos(folder, recursive=True)
    assert photos.names == ["day1/a.png", "day1/b.png", "day2/close/c.png", "top.png"]
    sizes = stage_photos(photos, tmp_path / "staged", max_image_size=1600)
    assert set(sizes) == set(photos.names) and (tmp_path / "staged" / "day2" / "close" / "c.png").is_file()


def test_without_recursive_nested_photos_are_pointed_out(tmp_path, caplog):
    folder = tmp_path / "p"
    write_images(folder / "sub", ["a.png", "b.png", "c.png"])
    with pytest.raises(InputError, match="no image files.*add --recursive"):
        find_photos(folder)
    write_images(folder, ["a.png", "b.png", "c.png"])
    with caplog.at_level("WARNING", logger="mvs_pipeline"):
        find_photos(folder)
    assert "1 subfolder(s)" in caplog.text and "add --recursive" in caplog.text


def test_recursive_skips_the_output_folder_and_names_that_would_collide(tmp_path):
    folder = tmp_path / "p"
    write_images(folder, ["a__b.png", "c.png", "d.png"])
    write_images(folder / "a", ["b.png"])
    write_images(folder / "out" / "images", ["old.png"])
    photos = find_photos(folder, recursive=True, exclude=(folder / "out",))
    assert "out/images/old.png" not in photos.names
    # a/b.png and a__b.png would both write depth/a__b.*: the second one is skipped and named
    assert photos.names == ["a/b.png", "c.png", "d.png"] and "a__b" in photos.skipped["a__b.png"]


def test_nested_photos_end_to_end_until_depth(tmp_path):
    """An orbit kept in two subfolders, through `mvs-recon PHOTOS OUT --recursive --until depth`."""
    import subprocess
    import sys

    from frame_fixtures import render_orbit

    cams, _ = render_orbit(tmp_path / "render", n=6)
    photos = tmp_path / "photos"
    for i, cam in enumerate(cams):
        target = photos / ("left" if i < 3 else "right/far") / cam.name
        target.parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "render" / cam.name).rename(target)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("base: fast\ndepth:\n  max_image_size: 96\n  num_views: 2\n  planes: 16\n  num_threads: 1\n")
    out = photos / "out"  # inside the photo folder: must not be searched on the rerun
    cmd = [sys.executable, "-m", "mvs_pipeline", str(photos), str(out), "--recursive", "--config", str(cfg),
           "--until", "depth", "--depth-method", "planesweep"]
    repo = __import__("pathlib").Path(__file__).resolve().parents[3]
    proc = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ws = Workspace(out)
    names = ["left/r00.png", "left/r01.png", "left/r02.png", "right/far/r03.png", "right/far/r04.png",
             "right/far/r05.png"]
    assert ws.read_summary("sfm")["registered"] == names
    assert ws.read_stage_config("sfm")["recursive"] is True
    assert (ws.images_dir / "right" / "far" / "r05.png").is_file()
    assert ws.depth_path("right/far/r05.png").name == "right__far__r05.depth.npy"
    assert all(ws.depth_path(n).is_file() for n in names)
    again = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "sfm: already done" in again.stderr, again.stderr[-2000:]


# --- EXIF orientation with --sfm-model ---------------------------------------------------------------

def _save(path, pixels, orientation=1):
    from PIL import Image

    exif = Image.Exif()
    if orientation != 1:
        exif[0x0112] = orientation
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels).save(path, exif=exif, quality=100)


def test_photo_for_camera_decides_from_the_sizes(tmp_path):
    from mvs_pipeline.stages.sfm.inputs import photo_for_camera

    px = np.zeros((120, 160, 3), np.uint8)
    _save(tmp_path / "plain.jpg", px)
    _save(tmp_path / "turned.jpg", np.rot90(px).copy(), orientation=6)  # stored 120 wide, shown 160 wide
    _save(tmp_path / "upside.jpg", px, orientation=3)
    assert photo_for_camera(tmp_path / "plain.jpg", (160, 120)) == "as stored"
    assert photo_for_camera(tmp_path / "turned.jpg", (160, 120)) == "upright"
    assert photo_for_camera(tmp_path / "turned.jpg", (120, 160)) == "as stored, EXIF ignored"  # as COLMAP reads
    assert photo_for_camera(tmp_path / "turned.jpg", (80, 60)) == "upright, resized"
    assert photo_for_camera(tmp_path / "plain.jpg", (80, 60)) == "as stored, resized"
    assert photo_for_camera(tmp_path / "upside.jpg", (160, 120)) == "as stored, EXIF ambiguous"
    assert photo_for_camera(tmp_path / "plain.jpg", (100, 100)).startswith("mismatch: the photo is 160x120")


def test_sfm_model_with_exif_rotated_photos(tmp_path):
    """Photos stored sideways with EXIF orientation 6, whose upright size is the model's: they are
    rotated upright before undistortion; a photo fitting no orientation is left out, named."""
    cams = ring_cameras(n=4, step_deg=15)
    write_model(tmp_path / "model", cams, blob_points(200))
    rng = np.random.default_rng(0)
    upright = {c.name: np.repeat(np.kron(rng.integers(0, 255, (12, 16, 1)), np.ones((10, 10, 1))), 3, axis=2)
               .astype(np.uint8) for c in cams}  # grey blocks: JPEG keeps them
    photos = tmp_path / "photos"
    for cam in cams[:3]:
        _save(photos / cam.name.replace(".png", ".jpg"), np.rot90(upright[cam.name]).copy(), orientation=6)
    _save(photos / cams[3].name.replace(".png", ".jpg"), np.zeros((50, 50, 3), np.uint8))
    import pycolmap

    rec = pycolmap.Reconstruction(str(tmp_path / "model"))
    for image in rec.images.values():
        image.name = image.name.replace(".png", ".jpg")
    rec.write(str(tmp_path / "model"))
    ws = Workspace(tmp_path / "out")
    summary = run_stage("sfm", ws, sfm.SfmConfig(), photos=photos, sfm_model=tmp_path / "model")
    assert summary["num_registered"] == 3 and summary["left_out"] == ["img003.jpg"]
    assert summary["photos_read"] == {"upright": 3}
    import cv2

    for cam in cams[:3]:
        got = cv2.cvtColor(cv2.imread(str(ws.images_dir / cam.name.replace(".png", ".jpg"))), cv2.COLOR_BGR2RGB)
        assert got.shape == (120, 160, 3)
        assert np.abs(got.astype(int) - upright[cam.name]).mean() < 3  # upright, not sideways
        assert np.abs(got.astype(int) - upright[cam.name][::-1, ::-1]).mean() > 30


def test_sfm_model_made_from_sideways_photos_as_colmap_reads_them(tmp_path):
    """Photos tagged EXIF 6 whose stored size is the model's: used as stored, and written without the
    tag, so the images every later stage reads have the camera's size (a tag copied along would make
    them turn again)."""
    import cv2
    from PIL import Image

    cams = ring_cameras(n=3, step_deg=15)
    for cam in cams:
        cam.width, cam.height, cam.K = 120, 160, cam.K.copy()
        cam.K[0, 2], cam.K[1, 2] = 60.0, 80.0
        cam.name = cam.name.replace(".png", ".jpg")
    write_model(tmp_path / "model", cams, blob_points(200))
    rng = np.random.default_rng(0)
    stored = {}
    for cam in cams:
        stored[cam.name] = np.repeat(np.kron(rng.integers(0, 255, (16, 12, 1)), np.ones((10, 10, 1))), 3, axis=2
                                     ).astype(np.uint8)
        _save(tmp_path / "photos" / cam.name, stored[cam.name], orientation=6)
    ws = Workspace(tmp_path / "out")
    summary = run_stage("sfm", ws, sfm.SfmConfig(), photos=tmp_path / "photos", sfm_model=tmp_path / "model")
    assert summary["photos_read"] == {"as stored, EXIF ignored": 3}
    for cam in cams:
        path = ws.images_dir / cam.name
        with Image.open(path) as im:
            assert im.getexif().get(0x0112, 1) == 1
        got = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)  # as the depth stage reads it
        assert got.shape == (160, 120, 3) and np.abs(got.astype(int) - stored[cam.name]).mean() < 3


def test_matching_progress_counts_the_blocks_pycolmap_logs_after_the_call_starts(tmp_path):
    log = tmp_path / "colmap.log"
    log.write_bytes(b"I pairing.cc:938] Processing block [1/9]\n")  # an earlier call's block
    blocks = matching._blocks_started(log)
    assert blocks() == 0
    with open(log, "ab") as f:
        f.write(b"I pairing.cc:938] Processing block [1/3]\nI matching: pair 1\nI pairing.cc:938] Processing bl")
    assert blocks() == 1  # the cut line is not counted yet
    with open(log, "ab") as f:
        f.write(b"ock [2/3]\n")
    assert blocks() == 2
    assert matching._blocks_started(tmp_path / "missing.log")() == 0


def damaged_png(path: Path, seed: int = 0) -> None:
    """A PNG whose chunk CRCs all pass but whose compressed pixel data does not inflate."""
    import zlib

    import cv2

    image = np.random.default_rng(seed).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    data = bytearray(cv2.imencode(".png", image)[1].tobytes())
    pos = 8
    while pos < len(data):
        size = int.from_bytes(data[pos:pos + 4], "big")
        if bytes(data[pos + 4:pos + 8]) == b"IDAT":
            body = pos + 8
            for i in range(body, body + size, 7):
                data[i] ^= 0x5A
            data[body + size:body + size + 4] = zlib.crc32(bytes(data[pos + 4:body + size])).to_bytes(4, "big")
        pos += 12 + size
    path.write_bytes(bytes(data))


def test_png_with_good_crcs_but_damaged_pixels_is_skipped_at_staging(tmp_path, caplog):
    from mvs_pipeline.stages.sfm.inputs import png_intact

    folder = tmp_path / "p"
    folder.mkdir()
    from PIL import Image

    for i in range(3):
        Image.fromarray(np.random.default_rng(i).integers(0, 255, (30, 40, 3), dtype=np.uint8)).save(
            folder / f"good{i}.png")
    damaged_png(folder / "bad.png")
    assert png_intact((folder / "bad.png").read_bytes())  # the cheap check lets it through
    photos = find_photos(folder)
    assert "bad.png" in photos.names
    with caplog.at_level("WARNING", logger="mvs_pipeline"):
        sizes = stage_photos(photos, tmp_path / "staged", max_image_size=64)
    assert sorted(sizes) == ["good0.png", "good1.png", "good2.png"]
    assert photos.names == ["good0.png", "good1.png", "good2.png"]
    assert photos.skipped == {"bad.png": "not a decodable image"}
    assert "bad.png" in caplog.text
    assert not (tmp_path / "staged" / "bad.png").exists()


def test_staging_that_leaves_fewer_than_three_photos_is_one_clear_error(tmp_path):
    from PIL import Image

    folder = tmp_path / "p"
    folder.mkdir()
    for i in range(2):
        Image.fromarray(np.full((30, 40, 3), 40 * i, np.uint8)).save(folder / f"good{i}.png")
    damaged_png(folder / "bad.png")
    photos = find_photos(folder)
    with pytest.raises(InputError, match="only 2 readable image.*bad.png"):
        stage_photos(photos, tmp_path / "staged", max_image_size=64)

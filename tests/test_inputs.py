"""Photo discovery and validation, EXIF orientation, and known-camera inputs (MVSNet folder, COLMAP model)."""

from __future__ import annotations

import numpy as np
import pytest
from frame_fixtures import blob_points, ring_cameras, write_images, write_model, write_mvsnet_folder

from mvs_pipeline.errors import InputError
from mvs_pipeline.inputs import find_photos, stage_photos
from mvs_pipeline.io.colmap import load_reconstruction, read_sparse_model
from mvs_pipeline.io.views import read_views
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages import sfm, views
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

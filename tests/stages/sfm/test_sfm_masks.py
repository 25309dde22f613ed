"""Masks given with the photos (--masks): matched before any work, staged with the photos (EXIF turn,
resize), used by SfM's features, undistorted into OUT/masks; the bad ones refused with one line."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from frame_fixtures import render_orbit, ring_cameras, write_mvsnet_folder
from PIL import Image

from mvs_pipeline.config import from_dict
from mvs_pipeline.errors import InputError
from mvs_pipeline.io.masks import read_mask
from mvs_pipeline.pipeline import load_pipeline_config, run_pipeline, run_stage
from mvs_pipeline.stages import sfm
from mvs_pipeline.stages.preflight import check_run
from mvs_pipeline.stages.sfm.masks import match_masks, orient, stage_masks
from mvs_pipeline.workspace import Workspace


def _photos(folder, names, size=(64, 48)):
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        cv2.imwrite(str(folder / n), np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), np.uint8))


def _mask(path, size, value=255):
    path.parent.mkdir(parents=True, exist_ok=True)
    m = np.zeros((size[1], size[0]), np.uint8)
    m[: size[1] // 2, : size[0] // 3] = value
    cv2.imwrite(str(path), m)


def test_a_missing_mask_is_one_error_naming_the_photos(tmp_path):
    _photos(tmp_path / "p", ["a.jpg", "b.jpg", "c.jpg"])
    _mask(tmp_path / "m" / "a.jpg.png", (64, 48))
    _mask(tmp_path / "m" / "b.png", (32, 24))  # the stem, another size of the same aspect: fine
    with pytest.raises(InputError, match=r"no mask in .* for 1 of 3 photo\(s\): c.jpg .*--masks-optional"):
        match_masks(tmp_path / "m", tmp_path / "p", ["a.jpg", "b.jpg", "c.jpg"])
    plans = match_masks(tmp_path / "m", tmp_path / "p", ["a.jpg", "b.jpg", "c.jpg"], optional=True)
    assert plans["c.jpg"].path is None and plans["b.jpg"].path.name == "b.png" and not plans["a.jpg"].turn


def test_a_mask_of_another_aspect_or_not_an_image_is_refused(tmp_path):
    _photos(tmp_path / "p", ["a.jpg"])
    _mask(tmp_path / "m" / "a.png", (48, 48))
    with pytest.raises(InputError, match="a.jpg: a.png is 48x48 but the photo is 64x48"):
        match_masks(tmp_path / "m", tmp_path / "p", ["a.jpg"])
    (tmp_path / "m" / "a.png").write_bytes(b"garbage")
    with pytest.raises(InputError, match="not a readable image"):
        match_masks(tmp_path / "m", tmp_path / "p", ["a.jpg"])


def test_a_mask_of_the_stored_pixels_turns_with_the_photo(tmp_path):
    """A portrait photo stored landscape with EXIF orientation 6: a mask of the stored 64x48 pixels is
    turned as the photo is, a mask of the upright 48x64 photo is used as it is."""
    folder = tmp_path / "p"
    folder.mkdir()
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(folder / "a.jpg", exif=exif)
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(folder / "b.jpg", exif=exif)
    _mask(tmp_path / "m" / "a.png", (64, 48))  # stored pixels' shape
    _mask(tmp_path / "m" / "b.png", (48, 64))  # upright shape
    plans = match_masks(tmp_path / "m", folder, ["a.jpg", "b.jpg"])
    assert plans["a.jpg"].turn and not plans["b.jpg"].turn
    ws = Workspace(tmp_path / "out")
    black = stage_masks(ws, plans, {"a.jpg": (48, 64), "b.jpg": (48, 64)}, {"a.jpg": "a.jpg", "b.jpg": "b.jpg"})
    assert black == []
    a, b = read_mask(ws.staged_mask_path("a.jpg")), read_mask(ws.staged_mask_path("b.jpg"))
    assert a.shape == b.shape == (64, 48)
    stored = np.zeros((48, 64), bool)
    stored[:24, :21] = True
    assert np.array_equal(a, orient(stored, 6))  # the top-left block lands top-right, as in the photo
    assert a[:21, -24:].all() and b[:32, :16].all()


def test_an_all_black_mask_leaves_its_photo_out(tmp_path):
    _photos(tmp_path / "p", ["a.jpg"])
    _mask(tmp_path / "m" / "a.png", (64, 48), value=0)
    ws = Workspace(tmp_path / "out")
    plans = match_masks(tmp_path / "m", tmp_path / "p", ["a.jpg"])
    assert stage_masks(ws, plans, {"a.jpg": (64, 48)}, {"a.jpg": "a.jpg"}) == ["a.jpg"]


def test_all_black_masks_that_leave_too_few_photos_stop_before_any_feature(tmp_path):
    _photos(tmp_path / "p", ["a.jpg", "b.jpg", "c.jpg", "d.jpg"])
    for n, value in zip("abcd", (255, 0, 0, 255), strict=True):
        _mask(tmp_path / "m" / f"{n}.png", (64, 48), value=value)
    ws = Workspace(tmp_path / "out")
    cfg = from_dict(sfm.SfmConfig, {"mask_dir": str(tmp_path / "m")})
    with pytest.raises(InputError, match=r"only 2 photo\(s\) have a mask that keeps anything; need 3"):
        run_stage("sfm", ws, cfg, photos=tmp_path / "p")
    assert not ws.database_path.exists()


def test_preflight_refuses_missing_masks_before_writing_anything(tmp_path):
    _photos(tmp_path / "p", ["a.jpg", "b.jpg", "c.jpg"])
    (tmp_path / "m").mkdir()
    _mask(tmp_path / "m" / "a.png", (64, 48))
    cfgs = load_pipeline_config("default", {"sfm.mask_dir": str(tmp_path / "m")})
    with pytest.raises(InputError, match="no mask in .* for 2 of 3"):
        check_run(tmp_path / "out", cfgs, ["sfm", "views"], photos=tmp_path / "p")
    assert not (tmp_path / "out").exists()


def test_known_cameras_get_their_masks_at_the_image_size(tmp_path):
    scan = tmp_path / "scan"
    write_mvsnet_folder(scan, ring_cameras(n=4, step_deg=15))
    for i in range(4):
        _mask(scan / "masks" / f"{i:08d}.png", (80, 60))  # half the images' 160x120
    out = tmp_path / "out"
    summary = run_pipeline(scan, out, until_stage="sfm", overrides={"sfm.mask_dir": str(scan / "masks")})["sfm"]
    ws = Workspace(out)
    assert summary["masks"] and summary["masked_out"] == []
    m = read_mask(ws.mask_path("00000000.png"))
    assert m.shape == (120, 160) and m[:30, :26].all() and not m[60:].any()


def test_sfm_features_only_inside_the_masks_and_masks_undistorted(tmp_path):
    import pycolmap

    cams, depths = render_orbit(tmp_path / "photos", n=8)
    masks = tmp_path / "masks"
    masks.mkdir()
    for c in cams:
        keep = np.zeros((c.height, c.width), np.uint8)
        keep[:, 40:240] = 255
        cv2.imwrite(str(masks / c.name), keep)
    ws = Workspace(tmp_path / "out")
    cfg = from_dict(sfm.SfmConfig, {"max_num_features": 2000, "mask_dir": str(masks)})
    summary = run_stage("sfm", ws, cfg, photos=tmp_path / "photos")
    assert summary["num_registered"] >= 6
    db = pycolmap.Database.open(str(ws.database_path))
    try:
        xs = np.concatenate([db.read_keypoints(im.image_id)[:, 0] for im in db.read_all_images()])
    finally:
        db.close()
    assert len(xs) > 500 and xs.min() >= 40 and xs.max() <= 240
    for name in summary["registered"]:
        image = cv2.imread(str(ws.images_dir / name))
        mask = read_mask(ws.mask_path(name))
        assert mask.shape == image.shape[:2] and 0.5 < mask.mean() < 0.75


def test_a_heic_photo_keeps_its_mask_under_the_staged_jpeg_name(tmp_path):
    from mvs_pipeline.io.photos import register_heif
    from mvs_pipeline.stages.sfm import inputs

    register_heif()
    folder = tmp_path / "p"
    folder.mkdir()
    for i in range(3):
        Image.fromarray(np.random.default_rng(i).integers(0, 255, (48, 64, 3), np.uint8)).save(
            folder / f"IMG_{i}.HEIC", quality=90)
        _mask(tmp_path / "m" / f"IMG_{i}.png", (128, 96))  # twice the photo's size
    photos = inputs.find_photos(folder)
    plans = match_masks(tmp_path / "m", folder, photos.names)
    ws = Workspace(tmp_path / "out")
    sizes = inputs.stage_photos(photos, ws.sfm_input_dir, 1600)
    assert stage_masks(ws, plans, sizes, {n: inputs.staged_name(n) for n in photos.names}) == []
    staged = read_mask(ws.staged_mask_path("IMG_0.jpg"))  # COLMAP's name of the staged IMG_0.jpg
    assert staged.shape == (48, 64) and staged[:24, :21].all() and not staged[24:].any()

"""One camera per device: which photos share intrinsics, and the EXIF focal length as their prior."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mvs_pipeline.config import from_dict
from mvs_pipeline.io.photos import PhotoExif, read_exif, register_heif
from mvs_pipeline.stages.sfm import cameras, features, inputs
from mvs_pipeline.stages.sfm import stage as sfm
from mvs_pipeline.workspace import Workspace

PHONE = PhotoExif("Apple", "iPhone 13", 5.1, 26.0)
CAMERA = PhotoExif("Canon", "EOS 5D", 35.0, 35.0)


def test_auto_gives_one_camera_per_device_and_size():
    names = ["a1", "a2", "b1", "b2", "b3", "c"]
    sizes = {n: (64, 48) for n in names} | {"c": (48, 64)}
    exifs = {"a1": PHONE, "a2": PHONE, "b1": CAMERA, "b2": CAMERA, "b3": CAMERA, "c": PHONE}
    groups = cameras.camera_groups(names, sizes, exifs, "auto")
    assert [g.names for g in groups] == [["a1", "a2"], ["b1", "b2", "b3"], ["c"]]  # c: the phone held upright
    assert groups[0].device == "Apple iPhone 13" and groups[1].focal_px == pytest.approx(35 / np.hypot(36, 24) * 80)
    assert cameras.intrinsics_label(groups, len(names)) == "per_device"
    assert [g.names for g in cameras.camera_groups(names, sizes, exifs, "shared")] == [sorted(names)]
    assert len(cameras.camera_groups(names, sizes, exifs, "per_image")) == len(names)


def test_auto_without_exif_keeps_the_old_rule():
    same = {n: (64, 48) for n in "abc"}
    assert [g.names for g in cameras.camera_groups(list("abc"), same, {}, "auto")] == [["a", "b", "c"]]
    mixed = same | {"c": (80, 60)}
    assert [g.names for g in cameras.camera_groups(list("abc"), mixed, {}, "auto")] == [["a"], ["b"], ["c"]]
    # a zoom setting of one camera is a camera of its own
    zoom = {"a": PHONE, "b": PHONE, "c": PhotoExif("Apple", "iPhone 13", 9.0, 52.0)}
    assert [g.names for g in cameras.camera_groups(list("abc"), same, zoom, "auto")] == [["a", "b"], ["c"]]


def _photo(path, exif: bytes | None = None, seed: int = 0):
    rng = np.random.default_rng(seed)
    img = Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).resize((128, 96))
    img.save(path, **({"exif": exif} if exif else {}), quality=95)


def _exif(make: str, model: str, focal: float, focal35: int) -> bytes:
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = make, model
    sub = exif.get_ifd(0x8769)
    sub[0x920A], sub[0xA405] = focal, focal35
    return exif.tobytes()


def test_two_devices_heic_and_16bit_png_get_their_cameras_in_the_database(tmp_path):
    """A folder of two phones' photos (one HEIC with EXIF, one without; JPEGs of another phone) and a
    16-bit PNG: staged as pycolmap reads them, one camera per device with its EXIF focal length."""
    import cv2
    import pycolmap

    register_heif()
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(3):
        _photo(folder / f"IMG_{i}.HEIC", _exif("Apple", "iPhone 13", 5.1, 26), seed=i)
        _photo(folder / f"P_{i}.jpg", _exif("Google", "Pixel 7", 6.8, 24), seed=10 + i)
    _photo(folder / "noexif.heic", seed=20)
    deep = (np.random.default_rng(3).integers(0, 4096, (96, 128, 3))).astype(np.uint16)
    cv2.imwrite(str(folder / "deep.png"), deep)
    photos = inputs.find_photos(folder)
    assert len(photos.names) == 8 and not photos.skipped
    ws = Workspace(tmp_path / "out")
    sizes = inputs.stage_photos(photos, ws.sfm_input_dir, max_image_size=1600)
    assert sorted(sizes) == sorted(["IMG_0.jpg", "IMG_1.jpg", "IMG_2.jpg", "P_0.jpg", "P_1.jpg", "P_2.jpg",
                                    "noexif.jpg", "deep.png"])
    staged_deep = cv2.imread(str(ws.sfm_input_dir / "deep.png"), cv2.IMREAD_UNCHANGED)
    assert staged_deep.dtype == np.uint8 and staged_deep.max() > 240  # 12 bits scaled, not clipped to 4095>>8
    names = [inputs.staged_name(n) for n in photos.names]
    exifs = {inputs.staged_name(n): read_exif(folder / n) for n in photos.names}
    groups = cameras.camera_groups(names, sizes, exifs, "auto")
    assert sorted(len(g.names) for g in groups) == [1, 1, 3, 3]
    cfg = from_dict(sfm.SfmConfig, {"max_num_features": 500})
    features.extract(ws, cfg, ws.sfm_input_dir, names, groups)
    db = pycolmap.Database.open(str(ws.database_path))
    try:
        images = {im.name: im.camera_id for im in db.read_all_images()}
        cams = {c.camera_id: c for c in db.read_all_cameras()}
    finally:
        db.close()
    assert len(cams) == 4
    assert len({images[f"IMG_{i}.jpg"] for i in range(3)}) == 1 and len({images[f"P_{i}.jpg"] for i in range(3)}) == 1
    iphone = cams[images["IMG_0.jpg"]]
    assert iphone.has_prior_focal_length
    assert iphone.params[0] == pytest.approx(26 / np.hypot(36, 24) * np.hypot(128, 96))
    assert not cams[images["noexif.jpg"]].has_prior_focal_length

"""Decoding photos as phones and cameras write them: HEIC/HEIF, 16-bit PNG/TIFF, EXIF fields."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from PIL import Image

from mvs_pipeline.io.photos import PhotoExif, read_exif, read_photo, register_heif, to_uint8


def _exif(orientation: int = 1, make: str = "Apple", model: str = "iPhone 13", focal: float = 5.1,
          focal35: int = 26, gps: tuple | None = None) -> bytes:
    exif = Image.Exif()
    exif[0x0112], exif[0x010F], exif[0x0110] = orientation, make, model
    sub = exif.get_ifd(0x8769)
    sub[0x920A], sub[0xA405] = focal, focal35
    if gps:
        lat, lon, alt = gps
        g = exif.get_ifd(0x8825)
        g[1], g[2] = ("N" if lat >= 0 else "S"), (abs(lat), 0.0, 0.0)
        g[3], g[4] = ("E" if lon >= 0 else "W"), (abs(lon), 0.0, 0.0)
        g[5], g[6] = b"\x00", alt
    return exif.tobytes()


def _pattern(h: int = 48, w: int = 64) -> np.ndarray:
    """RGB uint8 [H,W,3] with a bright top-left corner, so orientation is visible."""
    img = np.full((h, w, 3), 40, np.uint8)
    img[: h // 4, : w // 4] = 250
    return img


def test_heic_with_exif_is_upright_and_keeps_its_focal_length(tmp_path):
    register_heif()
    path = tmp_path / "IMG_0001.HEIC"
    Image.fromarray(_pattern()).save(path, exif=_exif(orientation=6), quality=95)
    image = read_photo(path)
    assert image.shape == (64, 48, 3)  # turned 90 degrees: stored 64 wide, upright 48 wide
    assert image[:8, -8:].mean() > 200  # the bright corner went to the top right (orientation 6)
    exif = read_exif(path)
    assert (exif.make, exif.model, exif.focal_mm, exif.focal_35mm) == ("Apple", "iPhone 13", 5.1, 26.0)
    assert exif.device == "Apple iPhone 13"
    assert exif.focal_px(48, 64) == pytest.approx(26 / np.hypot(36, 24) * 80)


def test_heic_without_exif_decodes(tmp_path):
    register_heif()
    path = tmp_path / "plain.heif"
    Image.fromarray(_pattern()).save(path, quality=95)
    image = read_photo(path)
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8
    assert abs(float(image[:12, :16].mean()) - 250) < 12
    assert read_exif(path) == PhotoExif() and read_exif(path).focal_px(64, 48) is None


@pytest.mark.parametrize("orientation", [None, 1, 6])
def test_heic_decodes_to_the_pixels_pillow_gives(tmp_path, orientation):
    """The decoder's own BGR buffer (upright photos) or Pillow's decode turned by the tag (others): the
    same pixels as Pillow's RGB decode, upright, channels reversed."""
    from PIL import ImageOps

    register_heif()
    path = tmp_path / "IMG_0002.HEIC"
    rgb = np.random.default_rng(0).integers(0, 255, size=(37, 53, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(path, quality=90, **({} if orientation is None else {"exif": _exif(orientation)}))
    with Image.open(path) as im:
        ref = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))[:, :, ::-1]
    image = read_photo(path)
    assert image.flags["C_CONTIGUOUS"] and image.dtype == np.uint8
    assert image.shape == ((53, 37, 3) if orientation == 6 else (37, 53, 3))
    np.testing.assert_array_equal(image, ref)


def test_damaged_heic_is_unreadable_not_a_crash(tmp_path):
    path = tmp_path / "bad.heic"
    path.write_bytes(b"\x00\x00\x00\x18ftypheic" + bytes(100))
    assert read_photo(path) is None
    assert read_exif(path) == PhotoExif()


@pytest.mark.parametrize("ext", ["png", "tif"])
@pytest.mark.parametrize("bits", [16, 12])
def test_16bit_photos_are_scaled_by_the_bits_they_use(tmp_path, ext, bits):
    top = (1 << bits) - 1
    ramp = np.linspace(0, top, 64).round().astype(np.uint16)
    img = np.repeat(np.repeat(ramp[None, :, None], 48, 0), 3, 2)
    path = tmp_path / f"deep.{ext}"
    assert cv2.imwrite(str(path), img)
    out = read_photo(path)
    assert out.dtype == np.uint8 and out.shape == (48, 64, 3)
    expected = np.rint(ramp.astype(np.float64) * 255 / top)
    assert np.abs(out[0, :, 0].astype(int) - expected).max() <= 1  # the whole range, not clipped at 255
    assert out[0, -1, 0] == 255 and out[0, 0, 0] == 0 and len(np.unique(out[0, :, 0])) > 50


def test_to_uint8_edge_cases():
    assert to_uint8(np.zeros((2, 2), np.uint16)).max() == 0
    assert to_uint8(np.array([[200]], np.uint16)).tolist() == [[200]]  # values < 256: already 8-bit data
    assert to_uint8(np.array([[np.nan, 2.0]], np.float32)).tolist() == [[0, 255]]
    u8 = np.arange(6, dtype=np.uint8).reshape(2, 3)
    assert to_uint8(u8) is u8


def test_gps_from_exif(tmp_path):
    path = tmp_path / "g.jpg"
    Image.fromarray(_pattern()).save(path, exif=_exif(gps=(47.5, -8.25, 410.0)))
    lat, lon, alt = read_exif(path).gps
    assert (lat, lon, alt) == (pytest.approx(47.5), pytest.approx(-8.25), pytest.approx(410.0))

"""Photos as cameras and phones write them: decoding to upright 8-bit BGR (JPEG, PNG, TIFF, BMP, WebP
through OpenCV; HEIC/HEIF through pillow-heif; 16-bit and float images scaled, never clipped) and the
EXIF fields SfM uses (device, focal length, orientation, GPS).

Shapes: H, W the image's rows and columns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HEIF_EXTENSIONS = (".heic", ".heif")
"""Decoded by pillow-heif (iPhones' default format); staged as JPEG, since pycolmap cannot read them."""
_ORIENTATION, _MAKE, _MODEL, _EXIF_IFD, _GPS_IFD = 0x0112, 0x010F, 0x0110, 0x8769, 0x8825
_FOCAL, _FOCAL_35MM, _FP_XRES, _FP_UNIT = 0x920A, 0xA405, 0xA20E, 0xA210
_FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # EXIF FocalPlaneResolutionUnit -> mm per unit


@dataclass(frozen=True)
class PhotoExif:
    """What EXIF says about one photo (empty strings and None where it says nothing)."""

    make: str = ""
    model: str = ""
    focal_mm: float | None = None
    focal_35mm: float | None = None
    """35 mm-equivalent focal length (by the diagonal, as the CIPA standard defines it)."""
    focal_plane_px_per_mm: float | None = None
    """Pixels per millimetre on the sensor, at the stored image's width (FocalPlaneXResolution)."""
    orientation: int = 1
    gps: tuple[float, float, float | None] | None = None
    """(latitude deg, longitude deg, altitude m or None), north and east positive."""

    @property
    def device(self) -> str:
        """Make and model, '' when unknown."""
        return " ".join(p for p in (self.make, self.model) if p)

    def focal_px(self, width: int, height: int, stored_width: int | None = None) -> float | None:
        """Focal length in pixels of the photo at ``width`` x ``height`` (upright, after any resize),
        from the 35 mm equivalent or from the focal length and the focal-plane resolution (given at the
        ``stored_width`` of the file's own pixels); None when EXIF tells neither.

        >>> round(PhotoExif(focal_35mm=26.0).focal_px(4032, 3024), 1)
        3028.7
        """
        if self.focal_35mm and self.focal_35mm > 0:
            return self.focal_35mm / _FULL_FRAME_DIAGONAL_MM * math.hypot(width, height)
        if self.focal_mm and self.focal_plane_px_per_mm and stored_width:
            scale = max(width, height) / stored_width if stored_width else 1.0
            return self.focal_mm * self.focal_plane_px_per_mm * scale
        return None


def read_exif(path: Path | str) -> PhotoExif:
    """The EXIF fields of ``path`` (any format Pillow reads, HEIC/HEIF included); an empty
    :class:`PhotoExif` when it has none or cannot be read."""
    try:
        from PIL import Image

        register_heif()
        with Image.open(path) as im:
            exif = im.getexif()
            if not exif:
                return PhotoExif()
            sub = exif.get_ifd(_EXIF_IFD)
            gps = exif.get_ifd(_GPS_IFD)
    except Exception:  # noqa: BLE001 - no EXIF or an unreadable one: the photo is used without it
        return PhotoExif()
    unit = _UNIT_MM.get(int(sub.get(_FP_UNIT, 2) or 2))
    xres = _number(sub.get(_FP_XRES))
    return PhotoExif(
        make=str(exif.get(_MAKE, "") or "").strip().strip("\x00"),
        model=str(exif.get(_MODEL, "") or "").strip().strip("\x00"),
        focal_mm=_number(sub.get(_FOCAL)),
        focal_35mm=_number(sub.get(_FOCAL_35MM)),
        focal_plane_px_per_mm=xres / unit if xres and unit else None,
        orientation=int(exif.get(_ORIENTATION, 1) or 1),
        gps=_gps(gps),
    )


def _number(value) -> float | None:
    try:
        out = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return out if math.isfinite(out) and out > 0 else None


def _gps(ifd) -> tuple[float, float, float | None] | None:
    """(lat, lon, alt) from an EXIF GPS IFD: 1 N/S, 2 lat, 3 E/W, 4 lon, 5 altitude ref, 6 altitude."""
    try:
        lat = sum(float(v) / 60 ** i for i, v in enumerate(ifd[2]))
        lon = sum(float(v) / 60 ** i for i, v in enumerate(ifd[4]))
    except (KeyError, TypeError, ValueError, ZeroDivisionError, IndexError):
        return None
    lat = -lat if str(ifd.get(1, "N")).upper().startswith("S") else lat
    lon = -lon if str(ifd.get(3, "E")).upper().startswith("W") else lon
    try:
        alt = float(ifd[6])
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return (lat, lon, None)
    ref = ifd.get(5, 0)
    below = (ref[:1] == b"\x01") if isinstance(ref, bytes) else int(ref or 0) == 1
    return (lat, lon, -alt if below else alt)


def register_heif() -> None:
    """Let Pillow open HEIC/HEIF files (pillow-heif), once."""
    import pillow_heif

    pillow_heif.register_heif_opener()


def read_photo(path: Path | str) -> np.ndarray | None:
    """The photo at ``path`` upright (EXIF orientation applied) as uint8 BGR [H,W,3], None when it does
    not decode. 16-bit and float images are scaled to 8 bits (:func:`to_uint8`)."""
    import cv2

    path = Path(path)
    if path.suffix.lower() in HEIF_EXTENSIONS:
        return _read_heif(path)
    image = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)  # applies EXIF orientation
    if image is None or image.size == 0:
        return None
    return to_uint8(image)


def _read_heif(path: Path) -> np.ndarray | None:
    from PIL import Image, ImageOps

    try:
        import pillow_heif

        heif = pillow_heif.open_heif(path, convert_hdr_to_8bit=True, bgr_mode=True)
        if heif.mode == "BGR" and _orientation_tag(heif.info.get("exif")) == 1:
            # the decoder's own buffer, already BGR and upright, without Pillow's copies (its image, the
            # converted one, the array, the BGR one): staging 48 MP HEICs on 2 threads peaked 1.32 GB
            # above the imports through Pillow, 0.53 GB this way (bench/bench_formats.py --streaming)
            return np.ascontiguousarray(np.asarray(heif))
    except Exception:  # noqa: BLE001 - a damaged or unsupported HEIF is an unreadable photo
        return None
    try:
        register_heif()
        with Image.open(path) as im:
            # pillow-heif applies the HEIF transforms and resets the EXIF orientation to 1; a tag still
            # set (a writer that did not use the transforms) is applied here
            rgb = ImageOps.exif_transpose(im).convert("RGB")
            return np.ascontiguousarray(np.asarray(rgb)[:, :, ::-1])
    except Exception:  # noqa: BLE001 - a damaged or unsupported HEIF is an unreadable photo
        return None


def _orientation_tag(exif: bytes | None) -> int:
    """The orientation tag (1..8) of raw EXIF bytes: 1 when there are none, 0 when they do not parse."""
    if not exif:
        return 1
    try:
        from PIL import Image

        tags = Image.Exif()
        tags.load(exif)
        return int(tags.get(_ORIENTATION, 1) or 1)
    except Exception:  # noqa: BLE001 - unreadable EXIF: the Pillow path decides
        return 0


def heif_size(path: Path | str) -> tuple[int, int] | None:
    """(width, height) of a HEIF as decoded (upright), from its header; None when it is not one."""
    from PIL import Image

    try:
        register_heif()
        with Image.open(path) as im:
            return im.size
    except Exception:  # noqa: BLE001
        return None


def to_uint8(image: np.ndarray) -> np.ndarray:
    """An image of any depth as uint8 [H,W(,C)], scaled by its effective bit depth, never clipped.

    uint16: the bits it uses (10, 12, 14 or 16, from its largest value; cameras write 12- and 14-bit
    data into 16-bit files) map onto 0..255; float: [0, 1] onto 0..255 (or its maximum when larger).

    >>> to_uint8(np.array([[0, 65535]], np.uint16)).tolist(), to_uint8(np.array([[0, 4095]], np.uint16)).tolist()
    ([[0, 255]], [[0, 255]])
    >>> to_uint8(np.array([[0.0, 0.5, 1.0]], np.float32)).tolist()
    [[0, 128, 255]]
    """
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        top = int(image.max(initial=0))
        bits = next((b for b in (10, 12, 14) if top < (1 << b)), 16) if top >= 256 else 8
        scale = 255.0 / ((1 << bits) - 1)
    elif np.issubdtype(image.dtype, np.floating):
        finite = np.nan_to_num(image, nan=0.0, posinf=0.0, neginf=0.0)
        top = float(finite.max(initial=0.0))
        scale = 255.0 / max(1.0, top)
        image = np.maximum(finite, 0)
    else:
        info = np.iinfo(image.dtype)
        scale = 255.0 / info.max
        image = np.maximum(image, 0)
    return np.clip(np.rint(image.astype(np.float32) * scale), 0, 255).astype(np.uint8)

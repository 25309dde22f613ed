"""Object masks as files: where the mask of a photo is, how it is read, written and resized.

A mask folder follows COLMAP's convention, ``DIR/<image name>.png`` (``IMG_1.jpg`` -> ``IMG_1.jpg.png``,
subfolders kept), and also takes the image's stem with any image extension (``IMG_1.png``,
``IMG_1.jpg``). A pixel is kept where the mask is non-zero (white); an RGBA mask (a cut-out) keeps
its opaque pixels. Inside the workspace masks are 8-bit PNGs, 0 or 255.

Shapes: H, W the mask's rows and columns; h, w a map's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path

MASK_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")


def mask_candidates(mask_dir: Path, name: str) -> list[Path]:
    """Where the mask of image ``name`` may be, in order: ``<name>.png`` (COLMAP's), then the stem of
    ``name`` with each of :data:`MASK_EXTENSIONS` (either case).

    >>> [p.name for p in mask_candidates(Path("m"), "a/IMG_1.JPG")][:3]
    ['IMG_1.JPG.png', 'IMG_1.png', 'IMG_1.PNG']
    """
    base = Path(name).with_suffix("")
    out = [mask_dir / f"{name}.png"]
    for ext in MASK_EXTENSIONS:
        out += [mask_dir / f"{base.as_posix()}{ext}", mask_dir / f"{base.as_posix()}{ext.upper()}"]
    return out


def find_mask(mask_dir: Path, name: str) -> Path | None:
    """The mask file of image ``name`` in ``mask_dir`` (:func:`mask_candidates`), None when it has none."""
    return next((p for p in mask_candidates(Path(mask_dir), name) if p.is_file()), None)


def mask_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of a mask file from its header; None when it is not a readable image."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            return im.size
    except Exception:  # noqa: BLE001 - not an image Pillow reads: the caller names the file
        return None


def read_mask(path: Path) -> np.ndarray | None:
    """Mask [H,W] bool of a file as stored (EXIF ignored): non-zero in any colour channel, or the
    alpha channel of an RGBA image; None when the file does not decode."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        return None
    if img.ndim == 3:
        img = img[..., 3] if img.shape[2] == 4 else img.max(axis=2)
    return img > 0


def write_mask(path: Path, mask: np.ndarray) -> None:
    """Write mask [H,W] bool as an 8-bit PNG (255 = keep), atomically."""
    import cv2

    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), np.where(mask, 255, 0).astype(np.uint8)):
            raise OSError(f"cannot write mask {path}")


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Mask [H,W] bool at ``size`` (h, w): area-averaged when shrinking and kept where at least half
    of a pixel is, nearest neighbour when growing.

    >>> resize_mask(np.eye(4, dtype=bool), (2, 2)).tolist()
    [[True, False], [False, True]]
    """
    import cv2

    h, w = size
    if mask.shape == (h, w):
        return mask
    shrink = h < mask.shape[0] or w < mask.shape[1]
    src = mask.astype(np.float32)
    out = cv2.resize(src, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_NEAREST)
    return out >= 0.5


def load_mask(path: Path, size: tuple[int, int]) -> np.ndarray:
    """A workspace mask [h,w] bool at a map's ``size`` (h, w) (:func:`resize_mask`)."""
    mask = read_mask(path)
    if mask is None:
        raise OSError(f"cannot read mask {path}")
    return resize_mask(mask, size)


def dilate_mask(mask: np.ndarray, radius: int) -> np.ndarray:
    """Mask [H,W] bool grown by ``radius`` pixels (a disc); the mask itself for radius 0.

    >>> int(dilate_mask(np.pad(np.ones((1, 1), bool), 3), 2).sum())
    17
    """
    import cv2

    if radius <= 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel) > 0


def load_folder_mask(mask_dir: Path, name: str, size: tuple[int, int]) -> np.ndarray:
    """The mask [h,w] bool of image ``name`` from a user's mask folder (:func:`find_mask`) at ``size``
    (h, w), as stored (no EXIF turn); OSError when it has none or it does not decode."""
    path = find_mask(Path(mask_dir), name)
    if path is None:
        raise OSError(f"no mask for image {name} in {mask_dir}")
    return load_mask(path, size)

"""Object masks given with the photos (``--masks DIR``, ``sfm.mask_dir``): matched to the photos before
any work, then staged with them so every later stage reads a mask of the same pixels as its image.

- :func:`match_masks` finds each photo's mask (:func:`~mvs_pipeline.io.masks.find_mask`) and decides
  how it maps onto the photo: a missing mask is one error naming the photos without one (unless
  ``sfm.masks_optional``: those photos are then kept whole), a mask whose aspect fits neither the
  photo as stored nor upright is one error naming it and both sizes.
- :func:`stage_masks` writes them beside the staged photos (``OUT/sfm/masks/<name>.png``, COLMAP's
  convention, which pycolmap's feature extraction reads): turned by the photo's EXIF orientation when
  the mask has the stored pixels' shape, resized to the staged size. A mask with no pixel kept (all
  black) leaves its photo out of the run, with a warning (nothing of the object is in it).
- Undistortion (:mod:`.undistort`) warps the staged masks with the photos into ``OUT/masks``; known
  cameras (an MVSNet folder, which is never undistorted) get theirs by :func:`import_masks`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...io.masks import MASK_EXTENSIONS, find_mask, mask_size, read_mask, resize_mask, write_mask
from ...log import logger, progress
from ...runtime.resources import in_threads
from ...workspace import Workspace

ASPECT_TOLERANCE = 0.01
"""Relative difference of width / height up to which a mask of another size is the photo's, resized."""


@dataclass(frozen=True)
class MaskPlan:
    """How one photo's mask is read: its file (None: no mask, the photo is kept whole) and whether it
    has the stored pixels' orientation (turned by the photo's EXIF tag when staged)."""

    path: Path | None
    turn: bool = False
    orientation: int = 1


def _same_aspect(a: tuple[int, int], b: tuple[int, int]) -> bool:
    return abs(a[0] / a[1] - b[0] / b[1]) <= ASPECT_TOLERANCE * (b[0] / b[1])


def plan_for(mask_wh: tuple[int, int], stored_wh: tuple[int, int], orientation: int) -> bool | None:
    """Whether a mask of ``mask_wh`` must be turned by EXIF ``orientation`` to fit a photo whose stored
    pixels are ``stored_wh``: False when it fits the upright photo, True when only the stored pixels
    (a tag of 90 degrees: the shapes differ), None when it fits neither. A tag that keeps the shape
    (180 degrees, flips, or a square photo) is taken as upright: the mask of the photo as it is seen.

    >>> plan_for((300, 400), (400, 300), 6), plan_for((400, 300), (400, 300), 6), plan_for((100, 100), (400, 300), 1)
    (False, True, None)
    """
    turned = orientation in (5, 6, 7, 8)
    upright = (stored_wh[1], stored_wh[0]) if turned else stored_wh
    if _same_aspect(mask_wh, upright):
        return False
    if orientation != 1 and _same_aspect(mask_wh, stored_wh):
        return True
    return None


def check_mask_dir(mask_dir: str | Path | None) -> Path | None:
    """``sfm.mask_dir`` as a folder (None when unset); a missing folder is one clear error."""
    if not mask_dir:
        return None
    path = Path(mask_dir).expanduser()
    if not path.is_dir():
        raise InputError(f"mask folder {path} does not exist or is not a folder (--masks / sfm.mask_dir)")
    return path


def match_masks(mask_dir: Path, folder: Path, names: list[str], optional: bool = False) -> dict[str, MaskPlan]:
    """Each photo's :class:`MaskPlan` (``names`` relative to ``folder``), from file headers only.

    Raises InputError, before any work, for photos without a mask (unless ``optional``) and for masks
    that are not images or whose aspect fits neither the photo nor the photo upright.
    """
    from ...io.photos import read_exif
    from .inputs import _image_size

    found = {n: find_mask(mask_dir, n) for n in names}
    missing = [n for n, p in found.items() if p is None]
    if missing and not optional:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        example = missing[0]
        raise InputError(f"no mask in {mask_dir} for {len(missing)} of {len(names)} photo(s): {shown} (for "
                         f"{example} looked for {example}.png or {Path(example).stem} with one of "
                         f"{', '.join(MASK_EXTENSIONS)}); add them, or pass --masks-optional to keep those "
                         "photos whole")
    if missing:
        logger.warning("sfm: %d of %d photos have no mask in %s and are kept whole (--masks-optional): %s",
                       len(missing), len(names), mask_dir, ", ".join(missing[:10]))

    def plan(name: str) -> MaskPlan | str:
        path = found[name]
        if path is None:
            return MaskPlan(None)
        size = mask_size(path)
        if size is None:
            return f"{path.name} is not a readable image"
        stored = _image_size(folder / name)
        orientation = read_exif(folder / name).orientation
        turn = plan_for(size, stored, orientation)
        if turn is None:
            up = (stored[1], stored[0]) if orientation in (5, 6, 7, 8) else stored
            return f"{path.name} is {size[0]}x{size[1]} but the photo is {up[0]}x{up[1]} (another aspect ratio)"
        return MaskPlan(path, turn, orientation)

    plans = dict(zip(names, in_threads(plan, names), strict=True))
    bad = {n: p for n, p in plans.items() if isinstance(p, str)}
    if bad:
        first = next(iter(bad.items()))
        raise InputError(f"{len(bad)} mask(s) in {mask_dir} do not fit their photo, e.g. {first[0]}: {first[1]}; "
                         "a mask must have the photo's aspect ratio (any size: it is resized)")
    return plans  # type: ignore[return-value]


def orient(mask: np.ndarray, orientation: int) -> np.ndarray:
    """Mask [H,W] bool turned by an EXIF orientation tag (1..8) as a viewer turns the photo.

    >>> orient(np.array([[True, False]]), 6).tolist()
    [[True], [False]]
    """
    from PIL import Image

    methods = {2: Image.Transpose.FLIP_LEFT_RIGHT, 3: Image.Transpose.ROTATE_180, 4: Image.Transpose.FLIP_TOP_BOTTOM,
               5: Image.Transpose.TRANSPOSE, 6: Image.Transpose.ROTATE_270, 7: Image.Transpose.TRANSVERSE,
               8: Image.Transpose.ROTATE_90}
    if orientation not in methods:
        return mask
    image = Image.fromarray(mask.astype(np.uint8) * 255).transpose(methods[orientation])
    return np.asarray(image) > 0


def staged_mask(plan: MaskPlan, size: tuple[int, int]) -> np.ndarray:
    """The mask [h,w] bool of a photo staged at ``size`` (width, height): all kept without a mask file."""
    w, h = size
    if plan.path is None:
        return np.ones((h, w), bool)
    mask = read_mask(plan.path)
    if mask is None:
        raise InputError(f"cannot decode mask {plan.path}")
    if plan.turn:
        mask = orient(mask, plan.orientation)
    return resize_mask(mask, (h, w))


def stage_masks(ws: Workspace, plans: dict[str, MaskPlan], sizes: dict[str, tuple[int, int]],
                staged_names: dict[str, str]) -> list[str]:
    """Write each photo's mask at its staged size (``sizes`` {staged name: (w, h)}) into
    ``OUT/sfm/masks/<staged name>.png`` (kept when already there: resume). ``staged_names``: {photo
    name: staged name}. Returns the photos whose mask keeps nothing (left out, with a warning)."""
    todo = [n for n in plans if staged_names[n] in sizes]

    def one(name: str) -> float:
        target = ws.staged_mask_path(staged_names[name])
        if target.is_file():
            kept = read_mask(target)
            if kept is not None:
                return float(kept.mean())
        mask = staged_mask(plans[name], sizes[staged_names[name]])
        write_mask(target, mask)
        return float(mask.mean())

    shares = dict(zip(todo, progress(in_threads(one, todo), desc="sfm: stage masks", total=len(todo)), strict=True))
    black = sorted(n for n, share in shares.items() if share == 0)
    if black:
        logger.warning("sfm: %d photo(s) have an all-black mask (nothing kept) and are left out: %s", len(black),
                       ", ".join(black[:10]))
    if shares:
        logger.info("sfm: masks staged for %d photos; they keep %.0f%% of the pixels on average (features, depth, "
                    "fusion, mesh and texture only inside them)", len(shares),
                    100 * float(np.mean(list(shares.values()))))
    return black


def import_masks(ws: Workspace, mask_dir: Path, folder: Path, sizes: dict[str, tuple[int, int]],
                 optional: bool = False) -> list[str]:
    """Known cameras (their images used as stored, never undistorted): each image's mask (``sizes``
    {name: (w, h)} of ``OUT/images``, photos in ``folder``) written to ``OUT/masks`` at that size.
    Returns the images whose mask keeps nothing."""
    plans = match_masks(mask_dir, folder, sorted(sizes), optional)
    plans = {n: MaskPlan(p.path) for n, p in plans.items()}  # known cameras belong to the stored pixels

    def one(name: str) -> float:
        mask = staged_mask(plans[name], sizes[name])
        write_mask(ws.mask_path(name), mask)
        return float(mask.mean())

    names = sorted(sizes)
    shares = dict(zip(names, in_threads(one, names), strict=True))
    logger.info("sfm: masks of %d images into %s (%.0f%% of the pixels kept on average)", len(names), ws.masks_dir,
                100 * float(np.mean(list(shares.values()))))
    black = sorted(n for n, s in shares.items() if s == 0)
    if black:
        logger.warning("sfm: %d image(s) have an all-black mask: no depth or points from them: %s", len(black),
                       ", ".join(black[:10]))
    return black

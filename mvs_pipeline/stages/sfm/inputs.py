"""What the user hands us: a folder of photos, an MVSNet folder, or an existing COLMAP model.

- :func:`find_photos` lists and validates the images of a photo folder (non-image files and
  unreadable images are skipped with a warning naming them).
- :func:`stage_photos` writes each photo, EXIF orientation applied and downscaled to the working
  resolution, into a staging folder (``OUT/sfm/input``) that pycolmap then reads. Per image, atomic,
  skipped when already staged.
- :func:`is_mvsnet_folder` / :func:`import_mvsnet` and :func:`import_colmap_model` turn known cameras
  into the same workspace products SfM writes (``OUT/sfm/sparse`` PINHOLE model and ``OUT/images``),
  so later stages read one format. Everything is keyed by image name.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...geometry.intrinsics import PinholeCamera, scale_intrinsics
from ...io.atomic import atomic_path
from ...io.mvsnet import read_cam_txt, read_pair_txt
from ...io.photos import HEIF_EXTENSIONS, heif_size, read_photo, to_uint8
from ...io.views import ViewInfo
from ...log import logger, progress
from ...runtime.resources import in_threads
from ...workspace import stem

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", *HEIF_EXTENSIONS)
MIN_IMAGES = 3
"""Photos SfM needs (a pair has no redundancy to register a third view against)."""
MIN_KNOWN_VIEWS = 2
"""Images needed with known cameras: a reference and one source (a stereo pair) give depth maps."""
_EXIF_ORIENTATION = 0x0112


@dataclass
class PhotoSet:
    """The usable photos of a folder (names relative to it, sorted) and what was skipped and why."""

    folder: Path
    names: list[str]
    skipped: dict[str, str] = field(default_factory=dict)


def find_photos(folder: Path | str, min_images: int = MIN_IMAGES, check_decode: bool = True,
                recursive: bool = False, exclude: tuple[Path, ...] = ()) -> PhotoSet:
    """List the images of ``folder`` (directly inside it, or in all its subfolders with ``recursive``),
    checking each one decodes. Names are relative to ``folder`` with '/' (``a/b.jpg``), as COLMAP's.

    Hidden files and folders and the folders in ``exclude`` (the output folder, when it lies inside)
    are never searched. Raises InputError when the folder is missing or empty, holds no readable image,
    or fewer than ``min_images``.
    """
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"photo folder {folder} does not exist")
    if not folder.is_dir():
        raise InputError(f"{folder} is not a folder; give the folder that holds the photos")
    excluded = {Path(p).resolve() for p in exclude}
    entries = _list_files(folder, recursive, excluded)
    if not entries and not any(p for p in folder.iterdir() if not p.name.startswith(".")):
        raise InputError(f"photo folder {folder} is empty; put at least {min_images} photos of the object in it")
    rel = {p: p.relative_to(folder).as_posix() for p in entries}
    images = [p for p in entries if p.suffix.lower() in IMAGE_EXTENSIONS]
    others = [rel[p] for p in entries if p.suffix.lower() not in IMAGE_EXTENSIONS]
    if others:
        shown = ", ".join(others[:5]) + (f" (+{len(others) - 5} more)" if len(others) > 5 else "")
        logger.warning("skipping %d non-image file(s) in %s: %s", len(others), folder, shown)
    nested = [] if recursive else _subfolders_with_images(folder, excluded)
    if nested:
        logger.warning("%d subfolder(s) of %s hold images that are not used (%s); add --recursive to use them",
                       len(nested), folder, ", ".join(nested[:5]))
    if not images:
        hint = ("; add --recursive to use the images in its subfolders" if nested else
                "; give the folder that directly contains the photos" if not recursive else "")
        raise InputError(f"no image files in {folder}{' or its subfolders' if recursive else ''} "
                         f"(looked for {', '.join(IMAGE_EXTENSIONS)}){hint}")
    skipped: dict[str, str] = {}
    names: list[str] = []
    stems: dict[str, str] = {}
    reasons = in_threads(_unreadable_reason, images) if check_decode else (None for _ in images)
    for path, reason in zip(images, reasons, strict=True):
        name = rel[path]
        what = "unreadable"
        if reason is None and stem(name) in stems:
            reason = f"same output name as {stems[stem(name)]} (per-image outputs are named {stem(name)}.*)"
            what = "duplicate-named"
        if reason:
            skipped[name] = reason
            logger.warning("skipping %s image %s: %s", what, name, reason)
        else:
            names.append(name)
            stems[stem(name)] = name
    if not names:
        raise InputError(f"no readable images in {folder}: all {len(images)} image files failed to decode "
                         f"({', '.join(sorted(skipped)[:5])})")
    if len(names) < min_images:
        extra = f" ({len(skipped)} unreadable: {', '.join(sorted(skipped))})" if skipped else ""
        raise InputError(f"only {len(names)} readable image(s) in {folder}{extra}; need at least {min_images} "
                         "overlapping photos of the object")
    return PhotoSet(folder, names, skipped)


def _visible(path: Path) -> bool:
    return not path.name.startswith(".")


def _list_files(folder: Path, recursive: bool, excluded: set[Path]) -> list[Path]:
    """Files of ``folder`` (and its subfolders when ``recursive``), sorted by relative path."""
    if not recursive:
        return sorted(p for p in folder.iterdir() if _visible(p) and p.is_file())
    out = []
    for root, dirs, files in os.walk(folder):
        here = Path(root)
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and (here / d).resolve() not in excluded)
        out += [here / f for f in files if not f.startswith(".")]
    return sorted(out, key=lambda p: p.relative_to(folder).as_posix())


def _subfolders_with_images(folder: Path, excluded: set[Path]) -> list[str]:
    """Names of the direct subfolders holding image files directly (for the --recursive hint)."""
    found = []
    for sub in sorted(p for p in folder.iterdir() if _visible(p) and p.is_dir() and p.resolve() not in excluded):
        with contextlib.suppress(OSError):
            if any(f.suffix.lower() in IMAGE_EXTENSIONS for f in sub.iterdir() if f.is_file()):
                found.append(sub.name)
    return found


def _unreadable_reason(path: Path) -> str | None:
    import cv2

    try:
        data = path.read_bytes()
    except OSError as exc:
        return f"cannot read file ({exc.strerror or exc})"
    if not data:
        return "empty file"
    if path.suffix.lower() in HEIF_EXTENSIONS:
        return None if heif_size(path) else "not a decodable HEIC/HEIF image"
    if path.suffix.lower() in (".jpg", ".jpeg") and b"\xff\xd9" not in data[-4096:]:
        return "truncated JPEG (no end-of-image marker)"
    if path.suffix.lower() == ".png" and png_intact(data):
        return None  # staging decodes it anyway; a full decode here was a third of DTU's staging time
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8)
    if image is None or image.size == 0:
        return "not a decodable image"
    return None


def png_intact(data: bytes) -> bool:
    """Whether ``data`` is a whole PNG: the signature, then chunks whose CRCs match, an IHDR first,
    image data, and the IEND last (a truncated or corrupted file fails). Reads no pixels.

    >>> import zlib
    >>> chunk = lambda kind, body: (len(body).to_bytes(4, "big") + kind + body
    ...                             + zlib.crc32(kind + body).to_bytes(4, "big"))
    >>> png = b"\\x89PNG\\r\\n\\x1a\\n" + chunk(b"IHDR", bytes(13)) + chunk(b"IDAT", b"x") + chunk(b"IEND", b"")
    >>> png_intact(png), png_intact(png[:-5]), png_intact(png.replace(b"IDATx", b"IDATy"))
    (True, False, False)
    """
    import zlib

    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        return False
    pos, kinds = 8, []
    while pos + 12 <= len(data):
        size = int.from_bytes(data[pos:pos + 4], "big")
        end = pos + 12 + size
        if end > len(data):
            return False
        kind = data[pos + 4:pos + 8]
        if zlib.crc32(data[pos + 4:end - 4]) != int.from_bytes(data[end - 4:end], "big"):
            return False
        kinds.append(kind)
        pos = end
        if kind == b"IEND":
            break
    return bool(kinds) and kinds[0] == b"IHDR" and b"IDAT" in kinds and kinds[-1] == b"IEND"


def exif_orientation(path: Path) -> int:
    """EXIF orientation tag (1 = upright, 1..8), 1 when absent or unreadable."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            return int(im.getexif().get(_EXIF_ORIENTATION, 1) or 1)
    except Exception:  # noqa: BLE001 - missing EXIF or unknown format: treat as upright
        return 1


def staged_name(name: str) -> str:
    """The name a photo is staged (and known in SfM and every later stage) under: its own, but HEIC/HEIF
    as JPEG (``IMG_0001.HEIC`` -> ``IMG_0001.jpg``), which pycolmap reads."""
    path = Path(name)
    return path.with_suffix(".jpg").as_posix() if path.suffix.lower() in HEIF_EXTENSIONS else name


def stage_photos(photos: PhotoSet, dest: Path, max_image_size: int) -> dict[str, tuple[int, int]]:
    """Write every photo upright (EXIF orientation applied), as 8-bit, with its longest side at most
    ``max_image_size`` into ``dest``, under :func:`staged_name`. Returns ``{staged name: (width, height)}``.

    A photo that needs neither rotation, resizing nor a change of depth or format is copied byte for
    byte (keeping its EXIF focal length for pycolmap; the others get it as a camera prior, see
    :mod:`.cameras`). 16-bit photos are scaled by the bits they use, never clipped
    (:func:`~mvs_pipeline.io.photos.to_uint8`); HEIC/HEIF are staged as JPEG. Already staged photos are
    skipped, so a killed run resumes.

    A photo that passed :func:`find_photos`' cheap check but does not decode (a PNG whose chunks pass
    their CRCs around damaged pixel data) is skipped and named: it leaves ``photos.names`` for
    ``photos.skipped``, with its reason. Raises InputError when fewer than 3 photos are left.
    """

    dest.mkdir(parents=True, exist_ok=True)
    sizes = {name: _image_size(dest / staged_name(name)) for name in photos.names
             if (dest / staged_name(name)).is_file()}
    todo = [name for name in photos.names if name not in sizes]
    staged = in_threads(lambda name: _stage_one(photos.folder / name, dest / staged_name(name), max_image_size),
                        todo)
    converted: dict[str, str] = {}
    for name, result in progress(zip(todo, staged, strict=True), desc="sfm: stage photos", total=len(todo)):
        if result is None:
            photos.skipped[name] = "not a decodable image"
            logger.warning("skipping unreadable image %s: not a decodable image", name)
            continue
        sizes[name], how = result
        if how:
            converted[name] = how
        _after_stage_hook(name)
    for how in sorted(set(converted.values())):
        which = sorted(n for n, h in converted.items() if h == how)
        logger.info("sfm: %d photo(s) %s (%s)", len(which), how, ", ".join(which[:5]) + (" ..." if len(which) > 5
                                                                                        else ""))
    photos.names[:] = [name for name in photos.names if name in sizes]
    if len(photos.names) < MIN_IMAGES:
        raise InputError(f"only {len(photos.names)} readable image(s) in {photos.folder} ({len(photos.skipped)} "
                         f"unreadable: {', '.join(sorted(photos.skipped))}); need at least {MIN_IMAGES} "
                         "overlapping photos of the object")
    return {staged_name(name): sizes[name] for name in photos.names}


def _after_stage_hook(name: str) -> None:
    """Called after each staged photo (tests use it to simulate a kill mid-stage)."""


def _stage_one(src: Path, target: Path, max_image_size: int) -> tuple[tuple[int, int], str] | None:
    """Stage one photo; its staged (width, height) and how its pixels were converted ('' when they
    were not), or None when it does not decode."""
    import cv2

    heif = src.suffix.lower() in HEIF_EXTENSIONS
    if heif:
        image = read_photo(src)
        how = "decoded from HEIC/HEIF, staged as JPEG"
    else:
        image = cv2.imread(str(src), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)  # applies EXIF orientation
        how = ""
        if image is not None and image.dtype != np.uint8:
            top = int(image.max(initial=0)) if image.dtype == np.uint16 else None
            how = (f"of {image.dtype} pixels scaled to 8 bits" if top is None else
                   f"of 16-bit pixels scaled to 8 bits by the bits they use (largest value {top})")
            image = to_uint8(image)
    if image is None or image.size == 0:
        return None
    h, w = image.shape[:2]
    scale = min(1.0, max_image_size / max(h, w)) if max_image_size > 0 else 1.0
    # the tag only matters for a byte copy (reading it from a PNG decodes the whole file again)
    if scale == 1.0 and not heif and not how and exif_orientation(src) == 1:
        with atomic_path(target) as tmp:
            shutil.copyfile(src, tmp)
        return (w, h), how
    if scale < 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        logger.debug("staged %s at %dx%d (from %dx%d)", src.name, size[0], size[1], w, h)
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(target, suffix=target.suffix) as tmp:
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if target.suffix.lower() in (".jpg", ".jpeg") else []
        if not cv2.imwrite(str(tmp), image, params):
            raise InputError(f"cannot write staged image {target}")
    return (image.shape[1], image.shape[0]), how


def _image_size(path: Path, oriented: bool = False) -> tuple[int, int]:
    """(width, height) of the stored pixels (``oriented``: after the EXIF orientation), from the header
    (a HEIC/HEIF: as decoded, upright)."""
    if path.suffix.lower() in HEIF_EXTENSIONS:
        size = heif_size(path)
        if size is None:
            raise InputError(f"cannot read the HEIC/HEIF image {path}")
        return size
    try:
        from PIL import Image

        with Image.open(path) as im:
            w, h = im.size
    except Exception:  # noqa: BLE001 - fall back to a full decode
        import cv2

        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # stored pixels, EXIF ignored
        h, w = image.shape[:2]
    return (h, w) if oriented and exif_orientation(path) in (5, 6, 7, 8) else (w, h)


# --- known cameras: MVSNet folder ---------------------------------------------------------------

def is_mvsnet_folder(folder: Path | str) -> bool:
    """True for a folder laid out as MVSNet/DTU/BlendedMVS ship scenes: ``images/`` and ``cams/``."""
    folder = Path(folder)
    return (folder / "images").is_dir() and (folder / "cams").is_dir()


def mvsnet_cam_path(folder: Path, name: str) -> Path:
    """Where an MVSNet folder keeps the camera of its image ``images/NAME``: ``cams/<stem>_cam.txt``.

    >>> mvsnet_cam_path(Path("scene"), "00000003.jpg").as_posix()
    'scene/cams/00000003_cam.txt'
    """
    return folder / "cams" / f"{Path(name).stem}_cam.txt"


def import_mvsnet(folder: Path | str, images_dir: Path, sparse_dir: Path,
                  max_image_size: int) -> tuple[list[PinholeCamera], dict[str, ViewInfo]]:
    """Turn an MVSNet folder (``images/``, ``cams/<stem>_cam.txt``, optional ``pair.txt``) into a
    PINHOLE COLMAP model in ``sparse_dir`` and images in ``images_dir`` (downscaled to
    ``max_image_size`` with K scaled to match).

    Returns the cameras and the views it defines: depth range from each cam file
    (``range_source="cams"``) and sources from ``pair.txt`` when present (else empty lists).
    Images without a cam file are skipped with a warning.
    """
    folder = Path(folder)
    photos = find_photos(folder / "images", min_images=MIN_KNOWN_VIEWS)
    cams_dir = folder / "cams"
    cams: list[PinholeCamera] = []
    ranges: dict[str, tuple[float, float]] = {}
    missing = []
    for name in progress(photos.names, desc="sfm: import MVSNet cameras", total=len(photos.names)):
        cam_path = mvsnet_cam_path(folder, name)
        if not cam_path.is_file():
            missing.append(name)
            continue
        cam, ranges[name] = import_mvsnet_image(name, folder / "images" / name, cam_path, images_dir / name,
                                                max_image_size)
        cams.append(cam)
    if missing:
        logger.warning("skipping %d image(s) without a cam file in %s: %s", len(missing), cams_dir,
                       ", ".join(missing[:10]))
    if len(cams) < MIN_KNOWN_VIEWS:
        raise InputError(f"only {len(cams)} image(s) in {folder / 'images'} have a cam file in {cams_dir}; "
                         f"need at least {MIN_KNOWN_VIEWS}")
    write_pinhole_model(sparse_dir, cams)
    views = {c.name: ViewInfo(sources=[], scores=[], depth_min=float(ranges[c.name][0]),
                              depth_max=float(ranges[c.name][1]), range_source="cams") for c in cams}
    pair_path = folder / "pair.txt"
    if pair_path.is_file():
        _apply_pair_txt(pair_path, photos.names, views)
    return cams, views


def import_mvsnet_image(name: str, src: Path, cam_path: Path, target: Path,
                        max_image_size: int) -> tuple[PinholeCamera, tuple[float, float]]:
    """One image of known camera, ``name``: the photo ``src`` written to ``target`` (downscaled to
    ``max_image_size``, re-encoded without an EXIF tag: the cam belongs to the stored pixels; kept when
    already there), its camera from the MVSNet ``cam_path`` with K scaled to match, and its depth range."""
    import cv2

    cam = read_cam_txt(cam_path)
    if target.is_file():
        w, h = _image_size(target)
        w0, h0 = _image_size(src)
    else:
        image = cv2.imread(str(src), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if image is None:
            raise InputError(f"cannot decode {src}")
        h0, w0 = image.shape[:2]
        scale = min(1.0, max_image_size / max(h0, w0)) if max_image_size > 0 else 1.0
        if scale < 1.0 or exif_orientation(src) != 1:
            if scale < 1.0:
                image = cv2.resize(image, (round(w0 * scale), round(h0 * scale)), interpolation=cv2.INTER_AREA)
            with atomic_path(target, suffix=target.suffix) as tmp:
                cv2.imwrite(str(tmp), image)
        else:
            with atomic_path(target) as tmp:
                shutil.copyfile(src, tmp)
        h, w = image.shape[:2]
    K = scale_intrinsics(cam.K, w / w0, h / h0)
    return PinholeCamera(name, K, cam.cam_from_world.copy(), w, h), cam.depth_range()


def _apply_pair_txt(path: Path, names: list[str], views: dict[str, ViewInfo]) -> None:
    """pair.txt ids are the integer stems of the image files (00000003.jpg -> 3), else list order."""
    stems = [Path(n).stem for n in names]
    if all(s.isdigit() for s in stems):
        by_id = {int(s): n for s, n in zip(stems, names, strict=True)}
    else:
        by_id = dict(enumerate(names))
    for ref_id, srcs in read_pair_txt(path).items():
        ref = by_id.get(ref_id)
        if ref not in views:
            continue
        kept = [(by_id[s], sc) for s, sc in srcs if by_id.get(s) in views and by_id[s] != ref]
        views[ref].sources = [n for n, _ in kept]
        views[ref].scores = [float(sc) for _, sc in kept]
        views[ref].notes.append("sources from pair.txt")


def write_pinhole_model(model_dir: Path, cameras: list[PinholeCamera],
                        points: np.ndarray | None = None, tracks: list[list[tuple[str, np.ndarray]]] | None = None,
                        colors: np.ndarray | None = None) -> None:
    """Write a COLMAP model (binary) with one PINHOLE camera per image, atomically (temp folder +
    rename). Optional ``points`` [P,3] with ``tracks``: per point a list of (image name, xy [2])."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    ids: dict[str, int] = {}
    keypoints: dict[str, list[np.ndarray]] = {c.name: [] for c in cameras}
    observations: list[list[tuple[str, int]]] = []
    for track in tracks or []:
        obs = []
        for name, xy in track:
            obs.append((name, len(keypoints[name])))
            keypoints[name].append(np.asarray(xy, np.float64))
        observations.append(obs)
    for i, cam in enumerate(cameras, start=1):
        K = cam.K
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            model="PINHOLE", width=int(cam.width), height=int(cam.height),
            params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=i))
        kps = np.asarray(keypoints[cam.name]).reshape(-1, 2)
        image = pycolmap.Image(name=cam.name, keypoints=kps, camera_id=i, image_id=i)
        T = np.asarray(cam.cam_from_world, np.float64)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(_orthonormal(T[:3, :3])), T[:3, 3])
        rec.add_image_with_trivial_frame(image, pose)
        ids[cam.name] = i
    if points is not None:
        for p, obs in enumerate(observations):
            track = pycolmap.Track([pycolmap.TrackElement(ids[n], k) for n, k in obs])
            color = colors[p] if colors is not None else np.array([128, 128, 128], np.uint8)
            rec.add_point3D(np.asarray(points[p], np.float64), track, np.asarray(color, np.uint8))
    write_model_atomic(rec, model_dir)


def _orthonormal(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    out = U @ Vt
    if np.linalg.det(out) < 0:
        raise InputError("camera rotation has a negative determinant (left-handed extrinsic matrix)")
    return out


def write_model_atomic(rec, model_dir: Path) -> None:
    """Write a pycolmap Reconstruction into ``model_dir`` via a temporary sibling folder."""
    model_dir = Path(model_dir)
    tmp = model_dir.parent / f".{model_dir.name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    rec.write(str(tmp))
    replace_dir(tmp, model_dir)


def replace_dir(src: Path, dst: Path) -> None:
    """Move folder ``src`` onto ``dst`` (old ``dst`` moved aside first, then removed; a kill in between
    leaves ``dst`` absent, never half-written, and the next call clears the leftover)."""
    old = dst.parent / f".{dst.name}.old"
    if old.exists():
        shutil.rmtree(old)
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        dst.rename(old)
    src.rename(dst)
    if old.exists():
        shutil.rmtree(old)


# --- known cameras: existing COLMAP model ------------------------------------------------------

def filter_model_to_photos(model_dir: Path | str, photo_folder: Path, out_dir: Path
                           ) -> tuple[int, list[str], dict[str, str]]:
    """Copy the COLMAP model in ``model_dir`` to ``out_dir`` keeping only registered images whose
    file is in ``photo_folder`` (keyed by name) and can be brought to the model's image size
    (:func:`photo_for_camera`). Returns (kept count, names left out, {kept name: how its photo is read}).
    """
    from ...io.colmap import load_reconstruction

    rec = load_reconstruction(model_dir)
    missing, mismatched = [], []
    how: dict[str, str] = {}
    for image_id in list(rec.reg_image_ids()):
        image = rec.image(image_id)
        path = photo_folder / image.name
        cam = rec.camera(image.camera_id)
        plan = photo_for_camera(path, (int(cam.width), int(cam.height))) if path.is_file() else None
        if plan is None or plan.startswith("mismatch"):
            (missing if plan is None else mismatched).append((image.name, plan))
            rec.deregister_frame(image.frame_id)
        else:
            how[image.name] = plan
    kept = rec.num_reg_images()
    if missing:
        logger.warning("%d image(s) of the COLMAP model are not in %s and are left out: %s", len(missing),
                       photo_folder, ", ".join(sorted(n for n, _ in missing)[:10]))
    for name, plan in mismatched:
        logger.warning("image %s of the COLMAP model is left out: %s", name, plan)
    upright = sorted(n for n, h in how.items() if h.startswith("upright"))
    if upright:
        logger.info("%d photo(s) are rotated by their EXIF orientation to match the model's image sizes: %s",
                    len(upright), ", ".join(upright[:10]))
    ambiguous = sorted(n for n, h in how.items() if h == "as stored, EXIF ambiguous")
    if ambiguous:
        logger.warning("%d photo(s) have an EXIF rotation or flip that keeps their size (e.g. %s); the model's "
                       "image sizes cannot tell, so they are used as stored, as COLMAP reads them", len(ambiguous),
                       ambiguous[0])
    if kept < MIN_KNOWN_VIEWS:
        raise InputError(f"only {kept} registered image(s) of the COLMAP model {model_dir} are present in "
                         f"{photo_folder}; need at least {MIN_KNOWN_VIEWS} (image names must match the model)")
    write_model_atomic(rec, out_dir)
    return kept, sorted(n for n, _ in missing + mismatched), how


def photo_for_camera(path: Path, camera_size: tuple[int, int]) -> str:
    """How to read the photo at ``path`` so it has the model camera's ``(width, height)``:

    - ``"as stored"``: no EXIF orientation, and its pixels have that size;
    - ``"as stored, EXIF ignored"``: a 90-degree EXIF tag, but the stored pixels fit (how COLMAP, which
      ignores EXIF, read it);
    - ``"upright"``: only with its 90-degree EXIF tag applied fits (the model was made from upright
      copies, e.g. by mvs-recon's own staging);
    - ``"upright, resized"`` / ``"as stored, resized"``: the same aspect at another scale (a model made
      from downscaled copies);
    - ``"as stored, EXIF ambiguous"``: a size-keeping tag (180 degrees, flips) the sizes cannot decide;
    - ``"mismatch: ..."``: neither fits.

    Every plan but ``"as stored"`` means the photo is re-encoded for the model without its EXIF tag,
    so that no later reader rotates it again.
    """
    w0, h0 = _image_size(path, oriented=False)
    orientation = exif_orientation(path)
    turned = orientation in (5, 6, 7, 8)
    stored, upright = (w0, h0), ((h0, w0) if turned else (w0, h0))
    if stored == camera_size and not turned:
        return "as stored" if orientation == 1 else "as stored, EXIF ambiguous"
    if upright == camera_size:
        return "upright"
    if stored == camera_size:
        return "as stored, EXIF ignored"
    for label, size in ([("upright", upright)] if turned else []) + [("as stored", stored)]:
        s = camera_size[0] / size[0]
        if abs(round(size[1] * s) - camera_size[1]) <= 1:
            return f"{label}, resized"
    return (f"mismatch: the photo is {w0}x{h0}{f' ({upright[0]}x{upright[1]} upright)' if turned else ''} "
            f"but the model's camera is {camera_size[0]}x{camera_size[1]}")


def stage_for_model(how: dict[str, str], photo_folder: Path, dest: Path, sizes: dict[str, tuple[int, int]]) -> Path:
    """The folder to undistort the model's images from: ``photo_folder`` itself when every photo is
    used as stored and has no EXIF orientation, else ``dest`` holding every image at its camera's size
    (``sizes`` {name: (w, h)}): rotated upright and/or resized where :func:`photo_for_camera` says so,
    re-encoded without the EXIF tag (pycolmap copies undistorted files byte for byte, and a tag left
    in would turn the image again for every later reader), linked or copied when plain. Images
    already in ``dest`` are kept (resume)."""
    import cv2

    if all(h == "as stored" for h in how.values()):
        return photo_folder
    for name in progress(sorted(how), desc="sfm: match photos to the model", total=len(how)):
        src, target = photo_folder / name, dest / name
        if target.is_file():
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        plan = how[name]
        if plan == "as stored":
            with atomic_path(target) as tmp:
                tmp.unlink()
                try:
                    os.link(src, tmp)
                except OSError:
                    shutil.copyfile(src, tmp)
            continue
        flags = cv2.IMREAD_COLOR if plan.startswith("upright") else cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
        image = cv2.imread(str(src), flags)
        if image is None:
            raise InputError(f"cannot decode {src}; remove it from the photo folder")
        w, h = sizes[name]
        if image.shape[:2] != (h, w):
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        with atomic_path(target, suffix=target.suffix) as tmp:
            params = [cv2.IMWRITE_JPEG_QUALITY, 95] if target.suffix.lower() in (".jpg", ".jpeg") else []
            if not cv2.imwrite(str(tmp), image, params):
                raise InputError(f"cannot write {target}")
    return dest

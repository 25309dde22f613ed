"""What an add brings besides photos: a video clip's frames, and photos with their own cameras.

- A **clip** (``mvs-recon add OUT clip.mp4``): its frames are chosen as a run chooses a video's
  (:mod:`.video`: sharp, spaced by image motion, the ``sfm`` video options), named by time stamp after
  the clip's stem, with a ``_2``, ``_3``, ... after the stem when frames of a clip of that stem are
  already in the reconstruction, so no name collides (:func:`plan_clip`); the frames are then
  extracted, matched and registered like photos (:func:`extract_clip_frames`,
  :func:`sequential_clip_pairs`). The choice is made once and kept in the pending add, so a resumed add
  extracts the same frames.
- **Known cameras** (a reconstruction made from an MVSNet folder): the new photos come with MVSNet cam
  files, as ``run`` reads them (``images/NAME`` with ``cams/<stem>_cam.txt``). Their poses are taken as
  given: the reconstruction's frame is the cam files' frame (``run`` applies no transform to them), so
  no SfM and no mapping; each photo is written at the working size with K scaled
  (:func:`~.inputs.import_mvsnet_image`), its camera appended to ``OUT/sfm/sparse`` and its depth range
  to ``OUT/sfm/known_views.json`` (:func:`import_known`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ...errors import InputError
from ...io.views import ViewInfo, read_views, write_views
from ...log import logger
from ...workspace import Workspace
from . import inputs, video
from .config import SfmConfig


def is_clip(path: Path) -> bool:
    """A file that is not a photo and that OpenCV's FFmpeg backend reads as a video."""
    return path.is_file() and path.suffix.lower() not in inputs.IMAGE_EXTENSIONS and video.probe(path) is not None


def clip_prefix(stem: str, known: set[str]) -> str:
    """The name prefix of a clip's frames: its stem (spaces -> '_'), then ``_2``, ``_3``, ... while a
    known name already starts with that prefix and a time stamp.

    >>> clip_prefix("walk", {"walk_00001.000s.jpg", "walk_2_00000.500s.jpg", "other.jpg"})
    'walk_3'
    >>> clip_prefix("my clip", {"walk_00001.000s.jpg"})
    'my_clip'
    """
    base = "_".join(stem.split())
    prefix, k = base, 1
    while any(n.startswith(f"{prefix}_") and n[len(prefix) + 1:len(prefix) + 2].isdigit()
              and n.endswith("s.jpg") and n[len(prefix) + 1:].count("_") == 0 for n in known):
        k += 1
        prefix = f"{base}_{k}"
    return prefix


def plan_clip(cfg: SfmConfig, clip: Path, known: set[str]) -> tuple[dict[int, str], dict[str, Any]]:
    """The frames of ``clip`` to add ({frame index: name}, names not in ``known``) and the selection record
    (as OUT/sfm/frames.json holds the first clip's)."""
    info = video.probe(clip)
    if info is None:
        raise InputError(f"cannot read video {clip}")
    logger.info("add: video %s: %dx%d, %.3g fps, %d frames (container)", clip.name, info.width, info.height,
                info.fps, info.frame_count)
    stats = video.analyse_video(clip, info)
    sel = video.select_frames(stats, cfg.max_frames, cfg.frame_motion, cfg.blur_ratio, cfg.blur_window)
    prefix = clip_prefix(clip.stem, known)
    names: dict[int, str] = {}
    for index in sel.kept:
        name = video.frame_name(prefix, sel.stats[index].time_s)
        names[index] = name if name not in names.values() else name.replace("s.jpg", f"s_f{index}.jpg")
    logger.info("add: video %s: kept %d of %d analysed frames (%d blurred), named %s_<time>s.jpg", clip.name,
                len(sel.kept), len(stats), len(sel.rejected), prefix)
    if len(sel.kept) < video.MIN_FRAMES:
        raise InputError(f"only {len(sel.kept)} usable frame(s) in {clip} ({len(stats)} analysed, {len(sel.rejected)} "
                         "blurred); film the object while moving around it, or lower sfm.frame_motion")
    return names, video.selection_record(info, sel, names)


def extract_clip_frames(ws: Workspace, cfg: SfmConfig, frames: dict[str, dict[int, str]]) -> None:
    """Write the chosen frames ({clip: {index: name}}) into OUT/sfm/input as a run writes a video's
    (frames already there are kept: resume)."""
    for clip, chosen in frames.items():
        video.extract_frames(Path(clip), chosen, ws.sfm_input_dir, cfg.max_image_size)


def sequential_clip_pairs(clips: dict[str, list[str]], overlap: int) -> list[tuple[str, str]]:
    """Each added clip's frames matched in time order (name order), as a run matches a video's."""
    from .pairing import sequential_pairs

    out: set[tuple[str, str]] = set()
    for names in clips.values():
        out |= set(sequential_pairs(sorted(names), overlap))
    return sorted(out)


def cam_file(image: Path) -> Path | None:
    """The MVSNet cam file of an image ``FOLDER/images/NAME``: ``FOLDER/cams/<stem>_cam.txt`` (as ``run``
    reads an MVSNet folder), None when it has none."""
    cam = inputs.mvsnet_cam_path(image.parent.parent, image.name) if image.parent.name == "images" else None
    return cam if cam is not None and cam.is_file() else None


def known_camera_files(paths: list[Path]) -> tuple[list[tuple[Path, str]], dict[str, str | None]]:
    """For an add to a reconstruction made from known cameras: the (file, name) of each photo among
    ``paths`` (MVSNet folders, or photos in their ``images/``) and {name: its cam file, None when it has
    none}. One line for a path that is neither."""
    files: list[tuple[Path, str]] = []
    cams: dict[str, str | None] = {}
    for path in paths:
        path = Path(path).expanduser()
        if path.is_dir():
            if not inputs.is_mvsnet_folder(path):
                raise InputError(f"{path} is not an MVSNet folder (images/ and cams/); photos added to a "
                                 "reconstruction made from known cameras need their cam files")
            found = inputs.find_photos(path / "images", min_images=1)
            chosen = [(path / "images" / n, n) for n in found.names]
        elif path.is_file() and path.suffix.lower() in inputs.IMAGE_EXTENSIONS:
            if path.parent.name != "images" or not (path.parent.parent / "cams").is_dir():
                raise InputError(f"{path} has no cam file: photos added to a reconstruction made from known "
                                 "cameras come in an MVSNet folder (FOLDER/images/NAME, FOLDER/cams/<stem>_cam.txt)")
            chosen = [(path, path.name)]
        else:
            raise InputError(f"{path} does not exist" if not path.exists() else f"{path} is not a photo")
        for file, name in chosen:
            cam = cam_file(file)
            files.append((file, name))
            cams[name] = str(cam) if cam else None
    return files, cams


def import_known(ws: Workspace, cfg: SfmConfig, photos: list[Any]) -> tuple[list[str], dict[str, str]]:
    """The photos (``NewPhoto`` with ``cam``) into the known-camera reconstruction of ``ws``: images at the
    working size into OUT/images, their cameras appended to OUT/sfm/sparse (written atomically), their
    depth ranges to OUT/sfm/known_views.json (a photo already there, imported before a kill, is kept).
    Returns (names added, {name left out: reason})."""
    from ...io.colmap import read_sparse_model

    model = read_sparse_model(ws.sparse_dir, with_points=False)
    cams = list(model.cameras.values())
    known = read_views(ws.known_views_path) if ws.known_views_path.is_file() else {}
    added, left = [], {}
    for photo in photos:
        if photo.name in model.cameras:  # a resumed add: imported before the kill
            added.append(photo.name)
            continue
        if photo.cam is None:
            looked = inputs.mvsnet_cam_path(Path(photo.source).parent.parent, photo.name)
            left[photo.name] = f"no cam file (looked for {looked})"
            continue
        try:
            cam, (lo, hi) = inputs.import_mvsnet_image(photo.name, Path(photo.source), Path(photo.cam),
                                                       ws.images_dir / photo.name, cfg.max_image_size)
        except (InputError, ValueError, IndexError) as exc:
            left[photo.name] = f"not a decodable image or cam file ({exc})"
            continue
        cams.append(cam)
        known[photo.name] = ViewInfo(sources=[], scores=[], depth_min=float(lo), depth_max=float(hi),
                                     range_source="cams")
        added.append(photo.name)
    if added:
        write_views(ws.known_views_path, known)
        inputs.write_pinhole_model(ws.sparse_dir, cams)
        logger.info("add: %d photo(s) with known cameras added as given (no SfM)", len(added))
    return added, left

"""New photos into a finished SfM model: staged like the others, their features extracted, matched with
the model's photos by the pairing rule of the whole set, registered by pycolmap's incremental mapper
continuing the kept model (``input_path``) with the existing poses fixed, and undistorted alone.

Each step resumes as the stage's own do: staged photos, extracted features and matched pairs are skipped;
the extended model replaces ``OUT/sfm/model`` atomically; only the new photos' undistorted images are
written (the old ones are the same pixels as long as their camera is unchanged, which is checked).

The existing poses and cameras stay fixed unless ``refine_existing``; when they moved (or the mapper
renormalised the model), the model is brought back onto the old cameras' centres by a similarity, so
nothing downstream sees another frame. :func:`plan_photos` decides which files are new photos and
refuses a photo that is already in the reconstruction.
"""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...geometry.similarity import umeyama
from ...io.photos import read_exif
from ...log import logger
from ...runtime.resources import in_threads
from ...workspace import Workspace, stem
from . import cameras, features, inputs, mapping, matching, undistort
from . import frame as sfm_frame
from . import pairing as sfm_pairing
from .colmap import colmap_log
from .config import SfmConfig


@dataclass
class NewPhoto:
    """One photo to add: the file it comes from and the name it has in the workspace."""

    source: str
    name: str
    frame: int | None = None
    """A video frame: its index in the clip ``source``."""
    cam: str | None = None
    """Known cameras: the photo's MVSNet cam file (None: it has none)."""


@dataclass
class Registration:
    """What registering the new photos decided."""

    registered: list[str]
    left_out: dict[str, str]
    """Name -> why it is not in the model."""
    pairs: int
    pairing: str
    moved: float
    """Largest movement of an old camera centre, as a fraction of the centres' spread (after the
    similarity, when one was needed)."""
    aligned: bool
    """Whether the model was brought back onto the old centres by a similarity."""
    changed_images: list[str] = field(default_factory=list)
    """Old images whose undistorted camera changed (their images were written again)."""


def photo_files(paths: list[Path], recursive: bool) -> tuple[list[tuple[Path, str]], list[Path]]:
    """(file, name) of each photo among ``paths``: a file under its own file name, the photos of a
    folder under their names relative to it (:func:`~.inputs.find_photos`); and the video clips among
    them. One line for a path that is none of these."""
    from .added_inputs import is_clip

    out: list[tuple[Path, str]] = []
    clips: list[Path] = []
    for path in paths:
        path = Path(path).expanduser()
        if path.is_dir():
            found = inputs.find_photos(path, min_images=1, recursive=recursive)
            out += [(path / n, n) for n in found.names]
            for name, reason in found.skipped.items():
                logger.warning("add: %s left out: %s", path / name, reason)
        elif path.is_file() and path.suffix.lower() in inputs.IMAGE_EXTENSIONS:
            out.append((path, path.name))
        elif is_clip(path):
            if path.resolve() in clips:
                raise InputError(f"video {path} is given twice; each clip is added once")
            clips.append(path.resolve())
        elif path.is_file():
            raise InputError(f"{path} is neither a photo ({', '.join(inputs.IMAGE_EXTENSIONS)}) nor a video "
                             "OpenCV's FFmpeg backend reads")
        else:
            raise InputError(f"{path} does not exist")
    return out, clips


def plan_photos(ws: Workspace, files: list[tuple[Path, str]], known: dict[str, str]) -> list[NewPhoto]:
    """The photos to add from ``files`` ((file, name) pairs), refusing in one line a photo given twice,
    one whose name (or output name) is already in the workspace, and one whose bytes equal a photo
    already in it (``known``: name -> its source file, where that is still readable)."""
    seen: dict[str, Path] = {}
    stems = {stem(n): n for n in known}
    for path, name in files:
        staged = inputs.staged_name(name)
        if staged in seen:
            what = "twice" if seen[staged].resolve() == path.resolve() else f"twice ({seen[staged]} and {path})"
            raise InputError(f"photo {staged} is given {what}; each photo is added once")
        if staged in known:
            raise InputError(f"photo {staged} ({path}) is already in the reconstruction in {ws.root}; "
                             "adding the same photo twice is refused (rename it if it is another photo)")
        if stem(staged) in stems:
            raise InputError(f"photo {staged} would share the output name {stem(staged)}.* with "
                             f"{stems[stem(staged)]}, already in {ws.root}; rename it")
        seen[staged] = path
    by_size: dict[int, list[str]] = {}
    for name, source in known.items():
        p = Path(source)
        if p.is_file():
            by_size.setdefault(p.stat().st_size, []).append(name)
    for path in seen.values():
        same = by_size.get(path.stat().st_size, [])
        if same:
            digest = _sha1(path)
            twin = next((n for n in same if _sha1(Path(known[n])) == digest), None)
            if twin is not None:
                raise InputError(f"photo {path} is the same file as {twin}, already in the reconstruction in "
                                 f"{ws.root}; adding the same photo twice is refused")
    return [NewPhoto(str(path.resolve()), staged) for staged, path in seen.items()]


def _sha1(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def stage_new(ws: Workspace, cfg: SfmConfig, photos: list[NewPhoto]) -> dict[str, str]:
    """Stage the new photos into OUT/sfm/input as the stage does (upright, at the working size) and the
    new clips' chosen frames as a video run does; already staged ones are kept (resume). Returns
    {name: reason} of those that do not decode."""
    from .added_inputs import extract_clip_frames

    todo = [p for p in photos if not (ws.sfm_input_dir / p.name).is_file()]
    frames: dict[str, dict[int, str]] = {}
    for p in todo:
        if p.frame is not None:
            frames.setdefault(p.source, {})[p.frame] = p.name
    extract_clip_frames(ws, cfg, frames)
    todo = [p for p in todo if p.frame is None]
    staged = in_threads(lambda p: inputs._stage_one(Path(p.source), ws.sfm_input_dir / p.name, cfg.max_image_size),
                        todo)
    return {p.name: "not a decodable image" for p, result in zip(todo, staged, strict=True) if result is None}


def extract_new(ws: Workspace, cfg: SfmConfig, old: list[str], new: list[NewPhoto], sources: dict[str, str]) -> None:
    """SIFT of the new photos; each joins the camera of the old photos it would have shared one with in
    a run on all of them (:func:`~.cameras.camera_groups`; ``sources``: name -> file, for EXIF); the frames
    of each new clip share one camera of their own, as a video run's do (``sfm.intrinsics: per_image``:
    one each)."""
    frames = [p for p in new if p.frame is not None]
    names = sorted([*old, *(p.name for p in new if p.frame is None)])
    sizes = {n: inputs._image_size(ws.sfm_input_dir / n) for n in names}
    readable = {n: Path(sources[n]) if n in sources and Path(sources[n]).is_file() else ws.sfm_input_dir / n
                for n in names}
    exifs = dict(zip(names, in_threads(lambda n: read_exif(readable[n]), names), strict=True))
    groups = cameras.camera_groups(names, sizes, exifs, cfg.intrinsics)
    by_clip: dict[str, list[str]] = {}
    for p in frames:
        by_clip.setdefault(p.source, []).append(p.name)
    for clip_frames in by_clip.values():
        size = inputs._image_size(ws.sfm_input_dir / clip_frames[0])
        buckets = [[n] for n in sorted(clip_frames)] if cfg.intrinsics == "per_image" else [sorted(clip_frames)]
        groups += [cameras.CameraGroup(b, "", size, None, None) for b in buckets]
    features.extract(ws, cfg, ws.sfm_input_dir, sorted([*names, *(p.name for p in frames)]), groups)


def new_pairs(ws: Workspace, cfg: SfmConfig, names: list[str], new: list[str],
              clips: dict[str, list[str]] | None = None) -> tuple[list, str]:
    """Pairs between the new photos and all photos by the pairing rule of a photo set of ``names``
    (:func:`~.pairing.choose_pairing`; a video run's sequential rule would only link a new clip's first
    frames to the old clip's last): every such pair, the sequential neighbours, or each new photo's
    retrieved neighbours (the vocabulary reused or built on all photos); and the frames of each new clip
    (``clips``: clip -> frame names) with their neighbours in time, as a video run matches them."""
    from .added_inputs import sequential_clip_pairs

    choice = sfm_pairing.choose_pairing(len(names), cfg.matcher, "photos", cfg.exhaustive_max_images)
    fresh = set(new)
    if choice.method == "retrieval":
        from functools import partial

        log = partial(colmap_log, ws.colmap_log_path)
        sfm_pairing.build_vocabulary(ws.database_path, names, ws.vocab_tree_path, cfg.retrieval_words,
                                     sfm_pairing.train_descriptors(cfg, len(names)), cfg.seed, cfg.num_threads, log)
        found = sfm_pairing.retrieve(ws.database_path, names, ws.vocab_tree_path, ws.retrieval_path,
                                     cfg.retrieval_neighbors, cfg.retrieval_max_features, cfg.num_threads, log,
                                     queries=sorted(fresh))
        pairs = sfm_pairing.retrieval_pairs(found, cfg.retrieval_neighbors)
    else:
        order = sorted(names) if choice.method == "exhaustive" else (sfm_pairing.sequence_order(names) or
                                                                     sorted(names))
        pairs = [p for p in sfm_pairing.image_pairs(order, choice.method, cfg.sequential_overlap)
                 if p[0] in fresh or p[1] in fresh]
    if clips:
        seen = {frozenset(p) for p in pairs}
        pairs = [*pairs, *(p for p in sequential_clip_pairs(clips, cfg.sequential_overlap) if frozenset(p) not in seen)]
    logger.info("add: %s pairing of the %d new photos with the model's (%s): %d pairs", choice.method, len(new),
                choice.reason, len(pairs))
    return pairs, choice.method


def register(ws: Workspace, cfg: SfmConfig, old: list[str], new: list[str], refine_existing: bool,
             old_centres: dict[str, list[float]]) -> tuple[object, dict[str, str], float, bool]:
    """Continue the model in OUT/sfm/model with the photos ``new`` (pycolmap incremental mapping with
    ``input_path``; existing frames and cameras fixed unless ``refine_existing``), bring it back onto
    ``old_centres`` (name -> world centre before the add) when they moved, and write it atomically
    when a new photo joined it.
    Returns (model, {left-out name: reason}, largest old-centre movement / spread, aligned)."""
    import pycolmap

    _restore_model(ws)
    before = pycolmap.Reconstruction(str(ws.sfm_model_dir))
    options = mapping.mapper_options(cfg, len(old) + len(new))
    options.fix_existing_frames = not refine_existing
    if not refine_existing:
        options.constant_cameras = {before.image(i).camera_id for i in before.reg_image_ids()}
    options.image_names = sorted({*old, *new})
    options.multiple_models = False
    work = ws.sfm_dir / "models.add"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    logger.info("add: registering %d photo(s) into the model of %d (existing poses and cameras %s)", len(new),
                len(old), "refined" if refine_existing else "fixed")
    with colmap_log(ws.colmap_log_path):
        models = pycolmap.incremental_mapping(ws.database_path, ws.sfm_input_dir, work, options,
                                              input_path=ws.sfm_model_dir)
    rec = _model_with(models, old)
    shutil.rmtree(work, ignore_errors=True)
    if rec is None:
        raise InputError("the mapper lost the existing model while adding photos; nothing was changed")
    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    lost = sorted(set(old) - registered)
    if lost:
        raise InputError(f"adding photos would drop {len(lost)} photo(s) of the model ({', '.join(lost[:5])}); "
                         "nothing was changed")
    names = sorted(old_centres)
    now = np.array([_centre(rec, n) for n in names])
    was = np.array([old_centres[n] for n in names])
    spread = float(np.linalg.norm(was - was.mean(0), axis=1).mean()) or 1.0
    moved = float(np.linalg.norm(now - was, axis=1).max()) / spread
    aligned = False
    if moved > 1e-9 and len(names) >= 3:
        s, R, t = umeyama(now, was)
        rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t))
        aligned = True
        after = np.array([_centre(rec, n) for n in names])
        logger.info("add: the old camera centres moved by up to %.4f%% of their spread; brought back by a "
                    "similarity (scale %.6f): now %.4f%%", 100 * moved, s,
                    100 * float(np.linalg.norm(after - was, axis=1).max()) / spread)
        moved = float(np.linalg.norm(after - was, axis=1).max()) / spread
    matched = matching.matched_pairs(ws.database_path)
    missing = [n for n in new if n not in registered]
    reasons = {n: r["reason"] for n, r in mapping.describe_models(
        missing, [sorted(registered)], matched).items()} if missing else {}
    if len(missing) < len(new):  # a model without a new photo stays as it was, byte for byte
        inputs.write_model_atomic(rec, ws.sfm_model_dir)
    return rec, reasons, moved, aligned


def _restore_model(ws: Workspace) -> None:
    """A kill between the two renames of :func:`~.inputs.replace_dir` leaves the model aside: put it back."""
    aside = ws.sfm_model_dir.parent / f".{ws.sfm_model_dir.name}.old"
    if not (ws.sfm_model_dir / "images.bin").is_file() and (aside / "images.bin").is_file():
        aside.rename(ws.sfm_model_dir)


def _model_with(models: dict, names: list[str]):
    """The model holding most of ``names`` (the continued one)."""
    best, count = None, -1
    for rec in models.values():
        have = {rec.image(i).name for i in rec.reg_image_ids()}
        k = len(have & set(names))
        if k > count:
            best, count = rec, k
    return best


def _centre(rec, name: str) -> np.ndarray:
    image = rec.find_image_with_name(name)
    return np.asarray(image.projection_center(), np.float64)


def centres(model_dir: Path) -> dict[str, list[float]]:
    """World camera centre of every registered image of the COLMAP model in ``model_dir``."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    return {rec.image(i).name: [float(v) for v in rec.image(i).projection_center()] for i in rec.reg_image_ids()}


def undistort_new(ws: Workspace, cfg: SfmConfig, new: list[str]) -> list[str]:
    """Undistorted images of the photos ``new`` into OUT/images and the whole extended model into
    OUT/sfm/sparse; the old images are written again only where their undistorted camera changed
    (returned), which a model with fixed cameras never does."""
    import pycolmap

    before = pycolmap.Reconstruction(str(ws.sparse_dir))
    old_cams = {before.image(i).name: before.camera(before.image(i).camera_id).params.tolist()
                for i in before.reg_image_ids()}
    tmp = ws.sfm_dir / "undistorted.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    rec = pycolmap.Reconstruction(str(ws.sfm_model_dir))
    model_dir = sfm_frame.realign(ws, rec)
    undistorted = undistort.undistorted_cameras(rec, cfg.max_image_size)
    changed = sorted(n for n, params in old_cams.items()
                     if n in undistorted and not np.allclose(params, undistorted[n], rtol=1e-9, atol=1e-9))
    write = sorted(set(new) | set(changed))
    undistort.undistort_images(model_dir, ws.sfm_input_dir, tmp, cfg.max_image_size, cfg.num_threads,
                               names=write)
    for name in write:
        target = ws.images_dir / name
        target.parent.mkdir(parents=True, exist_ok=True)
        (tmp / "images" / name).replace(target)
    inputs.replace_dir(tmp / "sparse", ws.sparse_dir)
    shutil.rmtree(tmp, ignore_errors=True)
    if changed:
        logger.warning("add: the undistorted camera of %d old image(s) changed (--refine-existing); their images "
                       "were written again", len(changed))
    return changed


def drop_photos(ws: Workspace, names: list[str]) -> None:
    """Take the photos ``names`` out of OUT/sfm/model, OUT/sfm/sparse and OUT/images (their staged copies
    and database entries stay: adding them back needs no extraction)."""
    import pycolmap

    for folder in (ws.sfm_model_dir, ws.sfm_aligned_dir, ws.sparse_dir):
        if not (folder / "images.bin").is_file():
            continue  # OUT/sfm/aligned: absent in workspaces made before frames were recorded
        rec = pycolmap.Reconstruction(str(folder))
        for name in names:
            image = rec.find_image_with_name(name)
            if image is not None and image.has_pose:
                rec.deregister_frame(image.frame_id)
        inputs.write_model_atomic(rec, folder)
    for name in names:
        (ws.images_dir / name).unlink(missing_ok=True)

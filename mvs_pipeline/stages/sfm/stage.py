"""Stage ``sfm``: photos -> undistorted PINHOLE images (``OUT/images``) and their COLMAP model
(``OUT/sfm/sparse``), with pycolmap on the CPU.

Steps, each resumable: stage the photos upright at the working resolution (``OUT/sfm/input``, per
image), SIFT extraction (per image; pycolmap skips images already in the database), pair selection
(exhaustive, sequential or retrieval: :mod:`.sfm_pairing`; retrieval resumes per query image),
matching (pairs already matched are skipped), incremental or global mapping keeping the largest model
(``OUT/sfm/model``), undistortion. pycolmap's own log goes to ``OUT/sfm/colmap.log``.

A video as PHOTOS: its sharp frames, spaced by image motion (:mod:`mvs_pipeline.stages.sfm.video`), are extracted
into ``OUT/sfm/input`` (the choice in ``OUT/sfm/frames.json``) and matched sequentially in time order.

Known cameras skip SfM: an MVSNet folder as PHOTOS, or ``sfm_model=`` an existing COLMAP model
(undistorted here when it is not PINHOLE already; photos rotated by their EXIF orientation or resized
where that is what matches the model's image sizes).
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

from ...config import Bounds, check_bounds, to_dict
from ...errors import ConfigError, InputError, StageError
from ...io.atomic import write_text_atomic
from ...io.colmap import load_reconstruction
from ...io.views import write_views
from ...log import logger, progress
from ...workspace import Workspace
from ..base import Stage
from . import inputs, undistort, video
from . import pairing as sfm_pairing

MIN_REGISTERED = 3
VIDEO_KEYS = ("max_frames", "frame_motion", "blur_ratio", "blur_window")
"""Options that only apply to video input (recorded for it only)."""


@dataclass
class SfmConfig:
    max_image_size: int = 1600
    """Working resolution: longest image side of OUT/images (photos larger than this are downscaled
    before SfM). -1 keeps the full resolution."""
    feature_max_image_size: int = 1600
    """Longest side SIFT sees; larger images are downscaled for feature extraction only."""
    max_num_features: int = 8192
    """Most SIFT features per image."""
    matcher: Literal["auto", "exhaustive", "sequential", "retrieval"] = "auto"
    """Pairs to match: every pair (small sets), neighbours in file-name order (video-like ordered
    captures), or each photo's most similar photos by visual-word retrieval (big unordered sets; pairs
    grow linearly with the photo count). auto: video frames sequential; photos exhaustive up to
    exhaustive_max_images, else retrieval."""
    exhaustive_max_images: int = 30
    """Image count up to which matcher=auto matches every pair: n(n-1)/2 pairs stay below what retrieval
    matches (about n (retrieval_neighbors + retrieval_expansion)) plus its vocabulary and queries."""
    retrieval_neighbors: int = 12
    """Retrieval: most similar images each photo is matched with."""
    retrieval_expansion: int = 4
    """Retrieval: after the retrieved pairs are verified, each photo is also matched with up to this many
    neighbours of its verified neighbours (0: off)."""
    retrieval_bridge: int = 3
    """Retrieval: when the verified pairs still form separate groups (a walk past two different
    buildings, two sets of photos that only a few views link), each photo outside the largest group is
    queried again 4x deeper and matched with up to this many of its best images in other groups, and
    the 2x this many least-linked photos of each group (a split chain's ends) with those of the other
    groups, a few rounds while that joins groups (0: off)."""
    retrieval_sequence_overlap: int = 3
    """Retrieval: when file names are numbered and the retrieved neighbours agree with that order, each
    photo is also matched with this many next ones in name order (0: off)."""
    retrieval_words: int = 2048
    """Retrieval: visual words of the vocabulary built from the photos' own SIFT descriptors (fewer when
    the sample is small: at least 40 descriptors per word)."""
    retrieval_train_descriptors: int = 50_000
    """Retrieval: most SIFT descriptors sampled (evenly over the photos) to build the vocabulary."""
    retrieval_train_per_image: int = 500
    """Retrieval: descriptors sampled per photo, up to retrieval_train_descriptors. The k-means time
    grows with the square of the sample (the words grow with it) and fewer photos need fewer words to
    tell apart: DTU's 49 photos, 24,500 descriptors, 1.1 s against 3.7 s, the same pairs found."""
    retrieval_max_features: int = 1024
    """Retrieval: largest-scale features per image indexed and queried (-1: all). 1,024 of 3,885 found
    as many verified pairs as 4,096 on 300 rendered street photos in 9 s against 43 s (DTU: 1.2 s
    against 4.1 s)."""
    mapper: Literal["incremental", "global"] = "incremental"
    """Pose estimation: incremental (COLMAP: register images one by one, bundle adjustment as it grows)
    or global (GLOMAP: rotation averaging, global positioning, one bundle adjustment)."""
    prune_global_ba: Literal["auto", "always", "never"] = "auto"
    """Incremental mapper: each global bundle adjustment refines the cameras with only the 3D points
    needed to cover every image well, not all of them (COLMAP's
    ``mapper.ba_global_ignore_redundant_points3D``). Measured on 300 rendered photos: mapping 307 s
    against 540 s, camera centres 0.21 % against 0.17 % of their spread; on DTU's 49 photos 11 s
    against 13 s, 0.33 % against 0.31 %. auto: from prune_min_images photos, where the global
    adjustments are most of the SfM time."""
    prune_min_images: int = 100
    """prune_global_ba=auto: the photo count from which global bundle adjustments are pruned."""
    guided_matching: Literal["auto", "always", "never"] = "auto"
    """Re-match each verified pair guided by its epipolar geometry: more matches on weakly textured or
    wide-baseline photos (needed to register all of Middlebury's templeSparseRing) but ~10x slower per
    pair at 8000 features. auto: only when images have at most guided_max_features features on average."""
    guided_max_features: int = 3000
    """matcher guided_matching=auto: the mean feature count per image up to which guided matching runs."""
    sequential_overlap: int = 10
    """Sequential matcher: match each image with this many following ones (in name order)."""
    camera_model: Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"] = "SIMPLE_RADIAL"
    """COLMAP camera model estimated during SfM (images are undistorted to PINHOLE afterwards)."""
    intrinsics: Literal["auto", "shared", "per_image"] = "auto"
    """shared: one camera for all photos (same camera and zoom); per_image: own intrinsics per photo;
    auto: shared when all photos have the same size, else per_image."""
    num_threads: int = -1
    """Threads for pycolmap (-1: all cores)."""
    seed: int = 0
    """Random seed of the mapper (same photos + seed -> same model)."""
    extraction: dict[str, Any] = field(default_factory=dict)
    """Extra pycolmap FeatureExtractionOptions, e.g. {"sift.peak_threshold": 0.004}."""
    matching: dict[str, Any] = field(default_factory=dict)
    """Extra pycolmap FeatureMatchingOptions, e.g. {"sift.max_ratio": 0.85}."""
    mapping: dict[str, Any] = field(default_factory=dict)
    """Extra pycolmap options of the mapper: IncrementalPipelineOptions, e.g. {"mapper.init_min_tri_angle": 8},
    or with mapper=global GlobalPipelineOptions, e.g. {"mapper.ba_num_iterations": 5}."""
    recursive: bool = False
    """Also search the subfolders of PHOTOS; image names keep the subfolder (``a/b.jpg``), as COLMAP's."""
    max_frames: int = 120
    """Video input: most frames kept for SfM (the spacing between kept frames grows to fit)."""
    frame_motion: float = 0.05
    """Video input: image motion between kept frames, as a fraction of the frame diagonal (median
    optical-flow displacement of tracked corners): frames are spaced by how far the view moved, not by
    time, so a pause adds no frames and a fast pan is not undersampled."""
    blur_ratio: float = 0.6
    """Video input: a frame is rejected as blurred when its sharpness (variance of the Laplacian) is
    below this fraction of the median sharpness of the frames around it (``blur_window``)."""
    blur_window: int = 15
    """Video input: frames on each side of a frame that its sharpness is compared with."""

    BOUNDS: ClassVar[dict[str, Bounds]] = {
        "max_image_size": Bounds(64, 16384, also=(-1,)), "feature_max_image_size": Bounds(64, 16384),
        "max_num_features": Bounds(100, 10_000_000), "exhaustive_max_images": Bounds(2),
        "guided_max_features": Bounds(0), "prune_min_images": Bounds(2), "sequential_overlap": Bounds(1),
        "retrieval_neighbors": Bounds(1, 1000), "retrieval_expansion": Bounds(0, 1000),
        "retrieval_bridge": Bounds(0, 1000),
        "retrieval_sequence_overlap": Bounds(0, 1000), "retrieval_words": Bounds(16, 1 << 20),
        "retrieval_train_descriptors": Bounds(1000, 100_000_000),
        "retrieval_train_per_image": Bounds(1, 1_000_000), "retrieval_max_features": Bounds(16, also=(-1,)),
        "num_threads": Bounds(1, 1024, also=(-1,)),
        "seed": Bounds(0), "max_frames": Bounds(3, 100_000), "frame_motion": Bounds(0, 1, lo_open=True),
        "blur_ratio": Bounds(0, 1, hi_open=True), "blur_window": Bounds(1, 1000),
    }

    def __post_init__(self) -> None:
        check_bounds(self)


def record(ws: Workspace, cfg: SfmConfig, photos: Path | str | None = None,
           sfm_model: Path | str | None = None) -> dict:
    """The config as recorded: the options plus where the photos (and a known model) come from.
    ``photos`` may be omitted on a rerun; the recorded input is then reused."""
    previous = ws.read_stage_config("sfm") or {}
    source = _resolve_source(photos, sfm_model, previous.get("input"))
    options = to_dict(cfg)
    # options of another kind of input never refuse a rerun; recursive only when set, so workspaces
    # made before the option existed resume
    drop = set(VIDEO_KEYS) if source["kind"] != "video" else set()
    if source["kind"] != "photos" or not cfg.recursive:
        drop.add("recursive")
    return {**{k: v for k, v in options.items() if k not in drop}, "input": source}


def prepare(ws: Workspace, cfg: SfmConfig, **inputs_: Any) -> dict:
    """Before anything is written: the output folder must not hold or replace the photos."""
    source = record(ws, cfg, **inputs_)["input"]
    _check_separate(ws, Path(source["photos"]), has_previous=ws.read_stage_config("sfm") is not None)
    return {"source": source}


def run(ws: Workspace, cfg: SfmConfig, source: dict) -> dict:
    """SfM from photos, or the import of known cameras (``source`` as :func:`record` resolves it)."""
    with colmap_log(ws.colmap_log_path):
        pass  # create the log file early so users find it
    if source["kind"] == "mvsnet":
        return _run_mvsnet(ws, cfg, Path(source["photos"]))
    if source["kind"] == "colmap":
        return _run_known_model(ws, cfg, Path(source["photos"]), Path(source["sfm_model"]))
    if source["kind"] == "video":
        return _run_video(ws, cfg, Path(source["photos"]))
    return _run_sfm(ws, cfg, Path(source["photos"]))


def _resolve_source(photos, sfm_model, previous: dict | None) -> dict:
    if photos is None:
        if not previous:
            raise InputError("no photo folder given and no earlier sfm run in this output folder; "
                             "give PHOTOS (mvs-recon sfm PHOTOS OUT)")
        return previous
    photos = Path(photos).expanduser().resolve()
    if not photos.exists():
        raise InputError(f"photo folder {photos} does not exist")
    if photos.is_file():
        return _video_source(photos, sfm_model)
    if sfm_model is not None:
        sfm_model = Path(sfm_model).expanduser().resolve()
        if not sfm_model.is_dir():
            raise InputError(f"--sfm-model {sfm_model} is not a folder with a COLMAP model")
        return {"kind": "colmap", "photos": str(photos), "sfm_model": str(sfm_model)}
    kind = "mvsnet" if inputs.is_mvsnet_folder(photos) else "photos"
    return {"kind": kind, "photos": str(photos), "sfm_model": None}


def _video_source(path: Path, sfm_model) -> dict:
    """A file as PHOTOS must be a video OpenCV reads; its size is recorded so another clip under the
    same name counts as a changed input."""
    if path.suffix.lower() in inputs.IMAGE_EXTENSIONS:
        raise InputError(f"{path} is a single image; give the folder that holds the photos (or a video)")
    if sfm_model is not None:
        raise InputError("--sfm-model needs the folder of the model's photos, not a video")
    if video.probe(path) is None:
        raise InputError(f"{path} is neither a folder of photos nor a video that OpenCV's FFmpeg backend can "
                         "read (mp4, mov, mkv, avi, webm, ...)")
    return {"kind": "video", "photos": str(path), "sfm_model": None, "bytes": path.stat().st_size}


def _check_separate(ws: Workspace, photos: Path, has_previous: bool) -> None:
    """Never write over the user's photos: OUT must not be PHOTOS or hold it in a folder we replace,
    and a first run must not find foreign files where the stage writes (e.g. OUT/images)."""
    root = ws.root.resolve()
    managed = [ws.images_dir, ws.sfm_dir]
    if photos == root or any(photos == p.resolve() or p.resolve() in photos.parents for p in managed):
        raise InputError(f"output folder {ws.root} would overwrite the photos in {photos}; "
                         "choose a separate output folder")
    if not has_previous:
        foreign = [p for p in managed if p.is_dir() and any(p.iterdir())]
        if foreign:
            raise InputError(f"{foreign[0]} already exists and was not written by mvs-recon; "
                             "choose an empty or new output folder")


def _clear_outputs(ws: Workspace) -> None:
    """A fresh start: drop earlier SfM products of this workspace (only reached with --overwrite or
    on the very first run, where nothing exists)."""
    for path in (ws.sfm_input_dir, ws.sfm_model_dir, ws.sparse_dir, ws.images_dir, ws.sfm_dir / "models",
                 ws.sfm_dir / "undistorted.tmp"):
        if path.exists():
            shutil.rmtree(path)
    for path in (ws.database_path, ws.known_views_path, ws.frames_json_path, ws.vocab_tree_path,
                 ws.vocab_tree_path.with_suffix(".json"), ws.retrieval_path, ws.retrieval_deep_path):
        path.unlink(missing_ok=True)


# --- SfM from photos ----------------------------------------------------------------------------

def _run_sfm(ws: Workspace, cfg: SfmConfig, photo_folder: Path) -> dict:
    photos = inputs.find_photos(photo_folder, recursive=cfg.recursive, exclude=(ws.root,))
    sizes = inputs.stage_photos(photos, ws.sfm_input_dir, cfg.max_image_size)
    shared = cfg.intrinsics == "shared" or (cfg.intrinsics == "auto" and len(set(sizes.values())) == 1)
    logger.info("sfm: %d photos (%d skipped as unreadable), %s intrinsics, camera model %s", len(photos.names),
                len(photos.skipped), "shared" if shared else "per-image", cfg.camera_model)
    summary = _reconstruct(ws, cfg, photos.names, shared, "photos")
    return {"method": "sfm", "photos": str(photo_folder), **summary, "unreadable": sorted(photos.skipped),
            "unreadable_reasons": photos.skipped}


def _run_video(ws: Workspace, cfg: SfmConfig, clip: Path) -> dict:
    """SfM on the frames chosen from a video (sequential matching unless sfm.matcher says otherwise)."""
    record = _choose_frames(ws, cfg, clip)
    names = [f["name"] for f in record["frames"]]
    video.extract_frames(clip, {f["index"]: f["name"] for f in record["frames"]}, ws.sfm_input_dir,
                         cfg.max_image_size)
    shared = cfg.intrinsics != "per_image"  # one camera filmed every frame
    logger.info("sfm: %d frames of %s, %s intrinsics, camera model %s", len(names), clip.name,
                "shared" if shared else "per-image", cfg.camera_model)
    summary = _reconstruct(ws, cfg, names, shared, "sequential")
    return {"method": "video", "photos": str(clip), **summary, "frames_kept": len(names),
            "frames_analysed": record["analysed"], "frames_rejected": {str(r["index"]): r["reason"]
                                                                       for r in record["rejected"]},
            "rotation": record["video"]["rotation"], "frames_json": str(ws.frames_json_path.relative_to(ws.root))}


def _choose_frames(ws: Workspace, cfg: SfmConfig, clip: Path) -> dict:
    """The frame choice of OUT/sfm/frames.json, made now (and logged) unless an earlier run made it."""
    if ws.frames_json_path.is_file():
        record = json.loads(ws.frames_json_path.read_text(encoding="utf-8"))
        logger.info("sfm: reusing the frame choice in %s (%d kept, %d rejected)", ws.frames_json_path,
                    len(record["frames"]), len(record["rejected"]))
        return record
    info = video.probe(clip)
    if info is None:
        raise InputError(f"cannot read video {clip}")
    logger.info("sfm: video %s: %dx%d, %.3g fps, %d frames (container), rotation metadata %d deg%s", clip.name,
                info.width, info.height, info.fps, info.frame_count, info.rotation,
                " (applied)" if info.rotation else "")
    stats = video.analyse_video(clip, info)
    sel = video.select_frames(stats, cfg.max_frames, cfg.frame_motion, cfg.blur_ratio, cfg.blur_window)
    for index, reason in sorted(sel.rejected.items()):
        logger.info("sfm: video: rejected frame %d (t=%.3f s): %s", index, sel.stats[index].time_s, reason)
    names: dict[int, str] = {}
    for index in sel.kept:
        name = video.frame_name(clip.stem, sel.stats[index].time_s)
        names[index] = name if name not in names.values() else name.replace("s.jpg", f"s_f{index}.jpg")
    logger.info("sfm: video: kept %d of %d analysed frames (%d rejected as blurred, %d skipped as too close to "
                "the last kept one); spacing %.1f%% of the diagonal, total motion %.2f diagonals", len(sel.kept),
                len(stats), len(sel.rejected), sel.not_moved, 100 * sel.spacing, sel.total_motion)
    if len(sel.kept) < MIN_REGISTERED:
        raise InputError(
            f"only {len(sel.kept)} usable frame(s) in {clip} ({len(stats)} analysed, {len(sel.rejected)} blurred, "
            f"total image motion {100 * sel.total_motion:.0f}% of the frame diagonal); film the object while "
            f"moving around it, or lower sfm.frame_motion ({cfg.frame_motion:g})")
    record = video.selection_record(info, sel, names)
    write_text_atomic(ws.frames_json_path, json.dumps(record, indent=1))
    return record


def _reconstruct(ws: Workspace, cfg: SfmConfig, names: list[str], shared: bool, auto_matcher: str) -> dict:
    """Features, matching, mapping and undistortion of the images ``names`` staged in OUT/sfm/input
    (``auto_matcher``: 'sequential' for video frames, 'photos' to choose by count)."""
    import pycolmap

    staged = ws.sfm_input_dir
    mapper_options(cfg, len(names))  # a bad sfm.mapping key fails now, not after the matching
    _extract(ws, cfg, staged, names, shared)
    choice = sfm_pairing.choose_pairing(len(names), cfg.matcher, auto_matcher, cfg.exhaustive_max_images)
    logger.info("sfm: %s pairing of %d images (%s)", choice.method, len(names), choice.reason)
    t0 = time.perf_counter()
    pairing = _pair_and_match(ws, cfg, names, choice)
    pairing["pairing_and_matching_s"] = round(time.perf_counter() - t0, 1)
    matcher = choice.method

    t0 = time.perf_counter()

    rec = _map(ws, cfg, staged, len(names))
    mapping_s = time.perf_counter() - t0
    registered = sorted(rec.image(i).name for i in rec.reg_image_ids())
    left_out = sorted(set(names) - set(registered))
    logger.info("sfm: registered %d/%d images, %d points, mean reprojection error %.2f px",
                len(registered), len(names), rec.num_points3D(), rec.compute_mean_reprojection_error())
    if left_out:
        logger.warning("sfm: %d image(s) not registered: %s", len(left_out), ", ".join(left_out))
    if len(registered) < MIN_REGISTERED:
        raise StageError(
            f"SfM registered only {len(registered)} of {len(names)} images (need {MIN_REGISTERED}); "
            "take more overlapping photos (60-80% overlap, textured surfaces), try --config high, "
            "or sfm.intrinsics: shared if all photos come from one camera"
        )
    _undistort(ws, cfg, ws.sfm_model_dir, staged)
    return {
        "num_images": len(names),
        "num_registered": len(registered),
        "registered": registered,
        "left_out": left_out,
        "matcher": matcher,
        "pairing": pairing,
        "mapper": cfg.mapper,
        "mapping_s": round(mapping_s, 1),
        "intrinsics": "shared" if shared else "per_image",
        "num_points": int(rec.num_points3D()),
        "mean_reprojection_error": round(float(rec.compute_mean_reprojection_error()), 4),
        "mean_track_length": round(float(rec.compute_mean_track_length()), 3),
        "pycolmap": pycolmap.__version__,
    }


def _extract(ws: Workspace, cfg: SfmConfig, staged: Path, names: list[str], shared: bool) -> None:
    """Import the images in name order (so database ids, hence mapping, do not depend on how a run
    was interrupted), then SIFT per small batch (progress bar; finished batches are kept)."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = cfg.feature_max_image_size
    extraction.sift.max_num_features = cfg.max_num_features
    extraction.num_threads = cfg.num_threads
    extraction.use_gpu = False
    set_options(extraction, cfg.extraction, "sfm.extraction")
    mode = pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE
    if not ws.database_path.is_file():
        pycolmap.Database.open(str(ws.database_path)).close()
    known, done = _database_images(ws.database_path)
    missing = [n for n in names if n not in known]
    if missing:
        if shared and known:
            reader.existing_camera_id = _first_camera_id(ws.database_path)
        with colmap_log(ws.colmap_log_path):
            pycolmap.import_images(ws.database_path, staged, mode, missing, reader)
    todo = [n for n in names if n not in done]
    if done:
        logger.info("sfm: features of %d image(s) already extracted, %d to go", len(names) - len(todo), len(todo))
    batch = max(8, 2 * (os.cpu_count() or 2))  # a call's set-up costs: 2 a call was 16 % slower than 8 (DTU)
    bar = progress(range(len(todo)), desc="sfm: features", total=len(todo))
    for start in range(0, len(todo), batch):
        chunk = todo[start:start + batch]
        with colmap_log(ws.colmap_log_path):
            pycolmap.extract_features(ws.database_path, staged, image_names=chunk, camera_mode=mode,
                                      reader_options=reader, extraction_options=extraction,
                                      device=pycolmap.Device.cpu)
        for _ in chunk:
            next(bar, None)
    for _ in bar:
        pass


def _database_images(database: Path) -> tuple[set[str], set[str]]:
    """Names of the images in the database, and of those whose features are extracted."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        images = db.read_all_images()
        return {im.name for im in images}, {im.name for im in images if db.exists_keypoints(im.image_id)}
    finally:
        db.close()


def _first_camera_id(database: Path) -> int | None:
    import pycolmap

    if not database.is_file():
        return None
    db = pycolmap.Database.open(str(database))
    try:
        cams = db.read_all_cameras()
        return int(cams[0].camera_id) if cams else None
    finally:
        db.close()


def image_pairs(names: list[str], matcher: str, overlap: int) -> list[tuple[str, str]]:
    """Pairs to match: every pair (exhaustive), or in name order each image with the next ``overlap``
    ones plus those 2, 4, 8, ... ahead (sequential, COLMAP's quadratic overlap)."""
    return sfm_pairing.image_pairs(names, matcher, overlap)


def _pair_and_match(ws: Workspace, cfg: SfmConfig, names: list[str], choice: sfm_pairing.PairingChoice) -> dict:
    """Choose the pairs (:mod:`.sfm_pairing`) and match them; the counts for the summary."""
    record: dict[str, Any] = {"method": choice.method, "reason": choice.reason}
    if choice.method != "retrieval":
        pairs = image_pairs(names, choice.method, cfg.sequential_overlap)
        _match(ws, cfg, names, pairs, choice.method)
        return {**record, "pairs": len(pairs)}
    if _has_spaces(names):
        _match_vocabtree(ws, cfg, names)
        return {**record, "pairs": None}
    threads = cfg.num_threads
    t0 = time.perf_counter()
    log = functools.partial(colmap_log, ws.colmap_log_path)
    vocab = sfm_pairing.build_vocabulary(ws.database_path, names, ws.vocab_tree_path, cfg.retrieval_words,
                                         _train_descriptors(cfg, len(names)), cfg.seed, threads, log)
    neighbours = sfm_pairing.retrieve(ws.database_path, names, ws.vocab_tree_path, ws.retrieval_path,
                                      cfg.retrieval_neighbors, cfg.retrieval_max_features, threads, log)
    retrieval_s = time.perf_counter() - t0
    retrieved = set(sfm_pairing.retrieval_pairs(neighbours, cfg.retrieval_neighbors))
    pairs = set(retrieved)
    order = sfm_pairing.sequence_order(names)
    follows, support = sfm_pairing.follows_sequence(order, neighbours) if order else (False, 0.0)
    sequence: set = set()
    if follows and cfg.retrieval_sequence_overlap > 0:
        sequence = set(sfm_pairing.sequential_pairs(order, cfg.retrieval_sequence_overlap, quadratic=False)) - pairs
        pairs |= sequence
    logger.info("sfm: retrieval: %d pairs from %d neighbours per image (vocabulary of %d words); names %s%s",
                len(retrieved), cfg.retrieval_neighbors, vocab["words"],
                "not numbered" if not order else f"numbered, the best match of {100 * support:.0f}% of images is "
                f"within 2 in name order ({'a sequence' if follows else 'not a sequence'})",
                f" -> {len(sequence)} sequential pairs added" if sequence else "")
    _match(ws, cfg, names, sorted(pairs), "retrieval")
    expansion: list = []
    if cfg.retrieval_expansion > 0:
        verified = _verified_inliers(ws, pairs)
        expansion = sfm_pairing.expansion_pairs(verified, cfg.retrieval_expansion, pairs)
        logger.info("sfm: retrieval: %d of %d pairs verified; %d neighbour-of-neighbour pairs to add",
                    sum(1 for v in verified.values() if v > 0), len(pairs), len(expansion))
        _match(ws, cfg, names, expansion, "expansion")
    tried = pairs | set(expansion)
    bridged, found = _bridge_groups(ws, cfg, names, tried, log)
    total = len(tried) + bridged
    logger.info("sfm: retrieval matched %d pairs (%.1f per image; exhaustive would be %d)", total,
                2 * total / max(1, len(names)), len(names) * (len(names) - 1) // 2)
    return {**record, "pairs": total, "retrieved": len(retrieved), "sequential": len(sequence),
            "expansion": len(expansion), "bridge": bridged, "groups": [len(g) for g in found],
            "vocabulary_words": vocab["words"], "sequence_support": round(support, 3),
            "retrieval_s": round(retrieval_s, 1)}


BRIDGE_ROUNDS = 3
"""Rounds of :func:`_bridge_groups` at most (each one queries and matches only while groups join)."""


def _bridge_groups(ws: Workspace, cfg: SfmConfig, names: list[str], tried: set[tuple[str, str]],
                   log) -> tuple[int, list[list[str]]]:
    """Join the groups of the verified pairs (:func:`.sfm_pairing.groups`) by deeper retrieval and
    matching of :func:`.sfm_pairing.bridge_pairs`; returns the pairs added and the groups at the end."""
    tried = set(tried)
    verified = _verified_inliers(ws, tried)
    found = sfm_pairing.groups(names, verified)
    added = 0
    for _ in range(BRIDGE_ROUNDS if cfg.retrieval_bridge > 0 else 0):
        if len(found) == 1:
            break
        outside = sorted(n for g in found[1:] for n in g)
        deep = sfm_pairing.retrieve(ws.database_path, names, ws.vocab_tree_path, ws.retrieval_deep_path,
                                    min(len(names) - 1, 4 * cfg.retrieval_neighbors), cfg.retrieval_max_features,
                                    cfg.num_threads, log, queries=outside)
        retrieved = sfm_pairing.bridge_pairs(found, deep, cfg.retrieval_bridge, tried)
        ends = set(sfm_pairing.end_pairs(found, verified, 2 * cfg.retrieval_bridge, tried))
        bridge = sorted(set(retrieved) | ends)
        logger.info("sfm: retrieval: the verified pairs form %d groups (%s images); %d pairs to join them "
                    "(%d from deeper retrieval, %d more between the least-linked photos of each group)",
                    len(found), ", ".join(str(len(g)) for g in found[:6]) + (", ..." if len(found) > 6 else ""),
                    len(bridge), len(retrieved), len(ends - set(retrieved)))
        if not bridge:
            break
        _match(ws, cfg, names, bridge, "bridge")
        tried |= set(bridge)
        added += len(bridge)
        before = len(found)
        verified = _verified_inliers(ws, tried)
        found = sfm_pairing.groups(names, verified)
        if len(found) >= before:
            break
    if len(found) > 1:
        logger.warning("sfm: retrieval: %d images are not linked to the largest group (%d of %d images) by "
                       "verified pairs; they can only be registered in a separate model", len(names) - len(found[0]),
                       len(found[0]), len(names))
    elif added:
        logger.info("sfm: retrieval: the bridge pairs joined every image into one group")
    return added, found


def _train_descriptors(cfg: SfmConfig, num_images: int) -> int:
    """SIFT descriptors sampled to build the vocabulary of ``num_images`` photos."""
    return min(cfg.retrieval_train_descriptors, cfg.retrieval_train_per_image * num_images)


def _has_spaces(names: list[str]) -> bool:
    return any(any(c.isspace() for c in n) for n in names)


def _verified_inliers(ws: Workspace, pairs: set[tuple[str, str]]) -> dict[tuple[str, str], int]:
    """Inlier count of each of ``pairs`` in the database (0 when verification rejected it)."""
    import pycolmap

    db = pycolmap.Database.open(str(ws.database_path))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, counts = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    out = dict.fromkeys(pairs, 0)
    for pair_id, count in zip(pair_ids, counts, strict=True):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        key = sfm_pairing.ordered(names[a], names[b])
        if key in out:
            out[key] = int(count)
    return out


def _matching_options(ws: Workspace, cfg: SfmConfig, names: list[str]):
    """FeatureMatchingOptions of this run and whether guided matching is on."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = cfg.num_threads
    matching.use_gpu = False
    db = pycolmap.Database.open(str(ws.database_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        mean_features = sum(db.num_keypoints_for_image(ids[n]) for n in names) / max(1, len(names))
    finally:
        db.close()
    guided = cfg.guided_matching == "always" or (
        cfg.guided_matching == "auto" and mean_features <= cfg.guided_max_features)
    matching.guided_matching = guided
    set_options(matching, cfg.matching, "sfm.matching")
    return matching, mean_features, guided


def _match(ws: Workspace, cfg: SfmConfig, names: list[str], pairs: list[tuple[str, str]], what: str) -> None:
    """Match ``pairs`` (progress bar; pairs matched before an interruption are skipped, so a killed run
    redoes at most one block of MATCH_BLOCK pairs)."""
    import pycolmap

    matching, mean_features, guided = _matching_options(ws, cfg, names)
    db = pycolmap.Database.open(str(ws.database_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        todo = [(a, b) for a, b in pairs if not db.exists_two_view_geometry(ids[a], ids[b])]
    finally:
        db.close()
    logger.info("sfm: %d %s pairs to match, %.0f features per image, guided matching %s", len(todo), what,
                mean_features, "on" if guided else "off")
    if len(todo) < len(pairs):
        logger.info("sfm: %d of %d pairs already matched", len(pairs) - len(todo), len(pairs))
    if _has_spaces([n for pair in todo for n in pair]):
        # COLMAP's pair-list file separates names by whitespace, so such names cannot go in it: let
        # pycolmap pair the images itself (by id, same pairs; no per-chunk progress or resume)
        logger.info("sfm: image names with spaces: matching with pycolmap's own %s pairing", what)
        with colmap_log(ws.colmap_log_path):
            if what == "exhaustive":
                pycolmap.match_exhaustive(ws.database_path, matching_options=matching, device=pycolmap.Device.cpu)
            else:
                seq = pycolmap.SequentialPairingOptions()
                seq.overlap = cfg.sequential_overlap
                pycolmap.match_sequential(ws.database_path, matching_options=matching, pairing_options=seq,
                                          device=pycolmap.Device.cpu)
        return
    if not todo:
        return
    list_path = ws.sfm_dir / "pairs.tmp.txt"
    write_text_atomic(list_path, "".join(f"{a} {b}\n" for a, b in todo))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = list_path
    # one call, committed to the database every MATCH_BLOCK pairs (a kill keeps the finished blocks):
    # separate calls per block reload each image's features per call, 16 % slower on DTU's 354 pairs
    pairing.block_size = MATCH_BLOCK
    blocks = _blocks_started(ws.colmap_log_path)
    with colmap_log(ws.colmap_log_path), watch_progress(
            lambda: max(0, blocks() - 1) * MATCH_BLOCK, len(todo), f"sfm: matching ({what})"):
        pycolmap.match_image_pairs(ws.database_path, matching_options=matching, pairing_options=pairing,
                                   device=pycolmap.Device.cpu)
    list_path.unlink(missing_ok=True)


MATCH_BLOCK = 64
"""Pairs pycolmap matches and commits to the database at a time."""


def _blocks_started(log_path: Path) -> Callable[[], int]:
    """A counter of the blocks pycolmap's pair matcher has started since now, read from its log
    (``Processing block [k/n]``). The progress comes from the log, not the database: a second SQLite
    library in this process (Python's) must not open the database pycolmap is writing, since the two
    do not see each other's locks."""
    state = {"offset": log_path.stat().st_size if log_path.is_file() else 0, "blocks": 0, "rest": b""}

    def count() -> int:
        try:
            with open(log_path, "rb") as f:
                f.seek(state["offset"])
                data = state["rest"] + f.read()
        except OSError:
            return state["blocks"]
        state["offset"] += len(data) - len(state["rest"])
        lines = data.split(b"\n")
        state["rest"] = lines.pop()  # an unfinished last line is read again next time
        state["blocks"] += sum(1 for line in lines if b"Processing block [" in line)
        return state["blocks"]

    return count


def _match_vocabtree(ws: Workspace, cfg: SfmConfig, names: list[str]) -> None:
    """Retrieval for names the pair-list file cannot hold (spaces): pycolmap's own vocab-tree matching
    with the vocabulary built from these photos (no expansion, no per-chunk resume)."""
    import pycolmap

    vocab = ws.vocab_tree_path
    sfm_pairing.build_vocabulary(ws.database_path, names, vocab, cfg.retrieval_words,
                                 _train_descriptors(cfg, len(names)), cfg.seed, cfg.num_threads,
                                 functools.partial(colmap_log, ws.colmap_log_path))
    matching, _, _ = _matching_options(ws, cfg, names)
    pairing = pycolmap.VocabTreePairingOptions()
    pairing.vocab_tree_path = vocab
    pairing.num_images = cfg.retrieval_neighbors + 1
    pairing.max_num_features = cfg.retrieval_max_features
    pairing.num_threads = cfg.num_threads
    logger.info("sfm: image names with spaces: matching with pycolmap's own vocab-tree pairing")
    with colmap_log(ws.colmap_log_path):
        pycolmap.match_vocabtree(ws.database_path, matching_options=matching, pairing_options=pairing,
                                 device=pycolmap.Device.cpu)


def _map(ws: Workspace, cfg: SfmConfig, staged: Path, num_images: int):
    """Incremental or global mapping of ``num_images`` photos; keeps the model with most registered
    images in OUT/sfm/model."""
    import pycolmap

    target = ws.sfm_model_dir
    if (target / "images.bin").is_file():
        logger.info("sfm: reusing the mapped model in %s", target)
        return pycolmap.Reconstruction(str(target))
    options = mapper_options(cfg, num_images)
    work = ws.sfm_dir / "models"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    if cfg.mapper == "global":
        logger.info("sfm: global mapping")
    else:
        pruned, why = prune_decision(cfg, num_images)
        logger.info("sfm: incremental mapping; global bundle adjustments with %s (%s)",
                    "the points needed to cover each image" if pruned else "every point", why)
    with colmap_log(ws.colmap_log_path):
        if cfg.mapper == "global":
            models = pycolmap.global_mapping(ws.database_path, staged, work, options)
        else:
            models = pycolmap.incremental_mapping(ws.database_path, staged, work, options)
    if not models:
        shutil.rmtree(work, ignore_errors=True)
        raise StageError(
            "SfM could not register any image pair (0 registered); the photos may not overlap or lack "
            "texture: take more overlapping photos, or try sfm.intrinsics: shared"
        )
    sizes = {k: r.num_reg_images() for k, r in models.items()}
    best = max(sizes, key=lambda k: (sizes[k], -k))
    if len(models) > 1:
        logger.warning("sfm: %d models (sizes %s); keeping the largest (%d images)", len(models),
                       sorted(sizes.values(), reverse=True), sizes[best])
    rec = models[best]
    inputs.write_model_atomic(rec, target)
    shutil.rmtree(work, ignore_errors=True)
    return rec


PRUNE_KEY = "mapper.ba_global_ignore_redundant_points3D"


def prune_decision(cfg: SfmConfig, num_images: int) -> tuple[bool, str]:
    """Whether the incremental mapper's global bundle adjustments keep only the points needed to cover
    each image, for ``num_images`` photos, and why (for the log): the pycolmap key in ``cfg.mapping``
    when given, else ``cfg.prune_global_ba`` (auto: from ``cfg.prune_min_images`` photos)."""
    if PRUNE_KEY in cfg.mapping:
        return bool(cfg.mapping[PRUNE_KEY]), f"sfm.mapping {PRUNE_KEY}"
    if cfg.prune_global_ba != "auto":
        return cfg.prune_global_ba == "always", f"sfm.prune_global_ba: {cfg.prune_global_ba}"
    pruned = num_images >= cfg.prune_min_images
    return pruned, (f"sfm.prune_global_ba: auto, {num_images} photos {'>=' if pruned else '<'} "
                    f"prune_min_images {cfg.prune_min_images}")


def mapper_options(cfg: SfmConfig, num_images: int = 0):
    """pycolmap options of ``cfg.mapper`` (CPU only) for ``num_images`` photos, with ``cfg.mapping``
    applied and checked (a key set there wins over the options this derives)."""
    import pycolmap

    if cfg.mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.mapper.num_threads = cfg.num_threads
        options.mapper.random_seed = cfg.seed
        options.mapper.global_positioning.use_gpu = False
        options.mapper.bundle_adjustment.ceres.use_gpu = False
    else:
        options = pycolmap.IncrementalPipelineOptions()
        options.mapper.ba_global_ignore_redundant_points3D = prune_decision(cfg, num_images)[0]
    options.num_threads = cfg.num_threads
    options.random_seed = cfg.seed
    options.min_model_size = MIN_REGISTERED
    set_options(options, cfg.mapping, "sfm.mapping")
    return options


def _undistort(ws: Workspace, cfg: SfmConfig, model: Path, image_path: Path) -> None:
    """PINHOLE images at the working resolution into OUT/images and their model into OUT/sfm/sparse."""
    tmp = ws.sfm_dir / "undistorted.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    undistort.undistort_images(model, image_path, tmp, cfg.max_image_size, cfg.num_threads)
    inputs.replace_dir(tmp / "images", ws.images_dir)
    inputs.replace_dir(tmp / "sparse", ws.sparse_dir)
    shutil.rmtree(tmp, ignore_errors=True)


# --- known cameras --------------------------------------------------------------------------------

def _run_mvsnet(ws: Workspace, cfg: SfmConfig, folder: Path) -> dict:
    logger.info("sfm: %s is an MVSNet folder; using its cameras (no SfM)", folder)
    cams, views = inputs.import_mvsnet(folder, ws.images_dir, ws.sparse_dir, cfg.max_image_size)
    write_views(ws.known_views_path, views)
    with_pairs = sum(1 for v in views.values() if v.sources)
    logger.info("sfm: imported %d cameras; depth ranges from cams/, sources from pair.txt for %d images",
                len(cams), with_pairs)
    names = sorted(c.name for c in cams)
    return {"method": "mvsnet", "photos": str(folder), "num_images": len(names), "num_registered": len(names),
            "registered": names, "left_out": [], "num_points": 0, "pair_txt": with_pairs > 0}


def _run_known_model(ws: Workspace, cfg: SfmConfig, photo_folder: Path, model: Path) -> dict:
    logger.info("sfm: using the COLMAP model in %s with photos from %s (no SfM)", model, photo_folder)
    kept, left_out, how = inputs.filter_model_to_photos(model, photo_folder, ws.sfm_model_dir)
    filtered = load_reconstruction(ws.sfm_model_dir)
    sizes = {}
    for image_id in filtered.reg_image_ids():
        image = filtered.image(image_id)
        cam = filtered.camera(image.camera_id)
        sizes[image.name] = (int(cam.width), int(cam.height))
    image_path = inputs.stage_for_model(how, photo_folder, ws.sfm_input_dir, sizes)
    _undistort(ws, cfg, ws.sfm_model_dir, image_path)
    rec = load_reconstruction(ws.sparse_dir)
    registered = sorted(rec.image(i).name for i in rec.reg_image_ids())
    return {"method": "colmap_model", "photos": str(photo_folder), "sfm_model": str(model),
            "num_images": kept + len(left_out), "num_registered": len(registered), "registered": registered,
            "left_out": left_out, "num_points": int(rec.num_points3D()),
            "photos_read": {h: sum(1 for v in how.values() if v == h) for h in sorted(set(how.values()))}}


# --- helpers ----------------------------------------------------------------------------------------

def set_options(target: Any, overrides: dict[str, Any], where: str) -> None:
    """Apply ``{"a.b": value}`` onto a pycolmap options object, checking each name exists."""
    for key, value in overrides.items():
        obj = target
        parts = key.split(".")
        for part in parts[:-1]:
            if not hasattr(obj, part):
                raise ConfigError(f"unknown pycolmap option '{key}' in {where}; valid: {_option_names(obj)}")
            obj = getattr(obj, part)
        if parts[-1].startswith("_") or not hasattr(obj, parts[-1]):
            raise ConfigError(f"unknown pycolmap option '{key}' in {where}; valid: {_option_names(obj)}")
        try:
            setattr(obj, parts[-1], value)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"bad value for pycolmap option '{key}' in {where}: {value!r} ({exc})") from None


def _option_names(obj: Any) -> str:
    return ", ".join(n for n in dir(obj) if not n.startswith("_") and not callable(getattr(obj, n)))


@contextlib.contextmanager
def watch_progress(count: Callable[[], int], total: int, desc: str, interval: float = 0.25) -> Iterator[None]:
    """A progress bar for a call that does ``total`` items without reporting progress itself: ``count()``
    (how many are done) is polled while it runs (pycolmap releases the GIL)."""
    stop = threading.Event()

    def watch() -> None:
        bar = progress(range(total), desc=desc, total=total)
        seen = 0
        while True:
            done = stop.wait(interval)
            current = total if done else min(total, count())
            for _ in range(current - seen):
                next(bar, None)
            seen = max(seen, current)
            if done:
                for _ in bar:
                    pass
                return

    thread = threading.Thread(target=watch, name="progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


@contextlib.contextmanager
def colmap_log(path: Path) -> Iterator[None]:
    """Send everything pycolmap (glog) writes to stderr into ``path`` while the block runs."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "ab") as log:
        os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


STAGE = Stage("sfm", SfmConfig, run, summary="registered images, left-out and unreadable photos, matcher, "
              "reprojection error", record=record, prepare=prepare,
              outputs=lambda ws: [ws.sparse_dir, ws.images_dir], clear=_clear_outputs,
              volatile=("num_threads",))

"""Stage ``sfm``: photos -> undistorted PINHOLE images (``OUT/images``) and their COLMAP model
(``OUT/sfm/sparse``), with pycolmap on the CPU.

Steps, each resumable, each in its module: stage the photos upright at the working resolution
(``OUT/sfm/input``, per image: :mod:`.inputs`), SIFT extraction (per image; pycolmap skips images
already in the database: :mod:`.features`), pair selection (exhaustive, sequential or retrieval:
:mod:`.pairing`; retrieval resumes per query image) handing the pairs to matching and verification
(pairs already matched are skipped: :mod:`.matching`), incremental or global mapping keeping the
largest model (``OUT/sfm/model``: :mod:`.mapping`), undistortion (:mod:`.undistort`). pycolmap's own
log goes to ``OUT/sfm/colmap.log`` (:mod:`.colmap`). This module routes the input to those steps and is
the stage's lifecycle; the options are :mod:`.config`.

A video as PHOTOS: its sharp frames, spaced by image motion (:mod:`mvs_pipeline.stages.sfm.video`), are extracted
into ``OUT/sfm/input`` (the choice in ``OUT/sfm/frames.json``) and matched sequentially in time order.

Known cameras skip SfM: an MVSNet folder as PHOTOS, or ``sfm_model=`` an existing COLMAP model
(undistorted here when it is not PINHOLE already; photos rotated by their EXIF orientation or resized
where that is what matches the model's image sizes).
"""

from __future__ import annotations

import functools
import json
import shutil
import time
from pathlib import Path
from typing import Any

from ...config import to_dict
from ...errors import InputError, StageError
from ...io.atomic import write_text_atomic
from ...io.colmap import load_reconstruction
from ...io.photos import read_exif
from ...io.views import write_views
from ...log import logger
from ...runtime.resources import in_threads
from ...workspace import Workspace
from ..base import Stage
from . import cameras, features, inputs, mapping, matching, undistort, video
from . import frame as sfm_frame
from . import masks as sfm_masks
from . import pairing as sfm_pairing
from .colmap import colmap_log
from .config import MIN_REGISTERED, VIDEO_KEYS, SfmConfig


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
        if cfg.mask_dir:
            raise InputError("--masks (sfm.mask_dir) works with a folder of photos or known cameras, not a video")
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
    for path in (ws.sfm_input_dir, ws.sfm_model_dir, ws.sfm_aligned_dir, ws.sparse_dir, ws.images_dir,
                 ws.sfm_dir / "models", ws.sfm_dir / "undistorted.tmp", ws.sfm_masks_dir, ws.masks_dir):
        if path.exists():
            shutil.rmtree(path)
    for path in (ws.database_path, ws.known_views_path, ws.frames_json_path, ws.vocab_tree_path,
                 ws.vocab_tree_path.with_suffix(".json"), ws.retrieval_path, ws.retrieval_deep_path,
                 ws.models_json_path, ws.frame_json_path, ws.additions_path, ws.pending_add_path,
                 ws.matching_stats_path):
        path.unlink(missing_ok=True)


def _run_sfm(ws: Workspace, cfg: SfmConfig, photo_folder: Path) -> dict:
    t0 = time.perf_counter()
    photos = inputs.find_photos(photo_folder, recursive=cfg.recursive, exclude=(ws.root,))
    sfm_frame.check_scale_distance(cfg.scale_distance, photos.names)
    mask_dir = sfm_masks.check_mask_dir(cfg.mask_dir)
    plans = sfm_masks.match_masks(mask_dir, photo_folder, photos.names, cfg.masks_optional) if mask_dir else {}
    sizes = inputs.stage_photos(photos, ws.sfm_input_dir, cfg.max_image_size)
    masked_out = []
    if plans:
        masked_out = sfm_masks.stage_masks(ws, {n: plans[n] for n in photos.names}, sizes,
                                           {n: inputs.staged_name(n) for n in photos.names})
        photos.names[:] = [n for n in photos.names if n not in masked_out]
        if len(photos.names) < inputs.MIN_IMAGES:
            raise InputError(f"only {len(photos.names)} photo(s) have a mask that keeps anything; need "
                             f"{inputs.MIN_IMAGES}")
        sizes = {inputs.staged_name(n): sizes[inputs.staged_name(n)] for n in photos.names}
    names = [inputs.staged_name(n) for n in photos.names]
    exifs = dict(zip(names, in_threads(lambda n: read_exif(photo_folder / n), photos.names), strict=True))
    staging_s = time.perf_counter() - t0  # listing, checking, staging the photos (and masks), reading EXIF
    logger.info("sfm: staging took %.1f s", staging_s)
    groups = cameras.camera_groups(names, sizes, exifs, cfg.intrinsics)
    label = cameras.intrinsics_label(groups, len(names))
    logger.info("sfm: %d photos (%d skipped as unreadable), %s intrinsics (%d camera%s), camera model %s",
                len(names), len(photos.skipped), label.replace("_", "-"), len(groups), "s" * (len(groups) > 1),
                cfg.camera_model)
    if label == "per_device":
        for g in groups:
            if len(g.names) > 1:
                logger.info("sfm: one camera for the %d photos of %s at %dx%d%s", len(g.names), g.device or
                            "an unknown device", *g.size, f", {g.focal_mm:g} mm" if g.focal_mm else "")
    summary = _reconstruct(ws, cfg, names, groups, "photos", exifs)
    summary["steps_s"] = {"staging": round(staging_s, 2), **summary["steps_s"]}
    renamed = {inputs.staged_name(n): n for n in photos.names if inputs.staged_name(n) != n}
    return {"method": "sfm", "photos": str(photo_folder), **summary, "unreadable": sorted(photos.skipped),
            "unreadable_reasons": photos.skipped, **({"renamed": renamed} if renamed else {}),
            **({"masks": str(mask_dir), "masked_out": masked_out} if mask_dir else {})}


def _run_video(ws: Workspace, cfg: SfmConfig, clip: Path) -> dict:
    """SfM on the frames chosen from a video (sequential matching unless sfm.matcher says otherwise)."""
    record = _choose_frames(ws, cfg, clip)
    names = [f["name"] for f in record["frames"]]
    video.extract_frames(clip, {f["index"]: f["name"] for f in record["frames"]}, ws.sfm_input_dir,
                         cfg.max_image_size)
    shared = cfg.intrinsics != "per_image"  # one camera filmed every frame
    logger.info("sfm: %d frames of %s, %s intrinsics, camera model %s", len(names), clip.name,
                "shared" if shared else "per-image", cfg.camera_model)
    size = inputs._image_size(ws.sfm_input_dir / names[0])
    groups = [cameras.CameraGroup(names if shared else [n], "", size, None, None)
              for n in (names[:1] if shared else names)]
    sfm_frame.check_scale_distance(cfg.scale_distance, names)
    summary = _reconstruct(ws, cfg, names, groups, "sequential")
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


def _reconstruct(ws: Workspace, cfg: SfmConfig, names: list[str], groups: list[cameras.CameraGroup],
                 auto_matcher: str, exifs: dict | None = None) -> dict:
    """Features, matching, mapping, the output frame and undistortion of the images ``names`` staged in
    OUT/sfm/input (``auto_matcher``: 'sequential' for video frames, 'photos' to choose by count;
    ``exifs``: the photos' EXIF by name, for GPS)."""
    import pycolmap

    staged = ws.sfm_input_dir
    mapping.mapper_options(cfg, len(names))  # a bad sfm.mapping key fails now, not after the matching
    t0 = time.perf_counter()
    features.extract(ws, cfg, staged, names, groups)
    features_s = time.perf_counter() - t0
    choice = sfm_pairing.choose_pairing(len(names), cfg.matcher, auto_matcher, cfg.exhaustive_max_images)
    logger.info("sfm: %s pairing of %d images (%s)", choice.method, len(names), choice.reason)
    t0 = time.perf_counter()
    if choice.method == "retrieval" and sfm_pairing.has_spaces(names):
        matching.match_vocabtree(ws, cfg, names)
        pairing = {"method": choice.method, "reason": choice.reason, "pairs": None}
    else:
        pairing = sfm_pairing.pair_and_match(ws, cfg, names, choice, functools.partial(matching.match, ws, cfg, names),
                                             functools.partial(matching.verified_inliers, ws))
    pairing["pairing_and_matching_s"] = round(time.perf_counter() - t0, 1)
    matcher = choice.method

    t0 = time.perf_counter()

    mapped = mapping.map_images(ws, cfg, staged, len(names), len(groups))
    rejoin = _rejoin(ws, cfg, names, choice.method, mapped)
    if rejoin.get("links"):
        logger.info("sfm: the deeper pairs link %d photo pair(s) across the models; mapping again", rejoin["links"])
        shutil.rmtree(ws.sfm_model_dir, ignore_errors=True)
        mapped = mapping.map_images(ws, cfg, staged, len(names), len(groups))
    rec = mapped.rec
    mapping_s = time.perf_counter() - t0
    registered = sorted(rec.image(i).name for i in rec.reg_image_ids())
    left_out = sorted(set(names) - set(registered))
    logger.info("sfm: registered %d/%d images, %d points, mean reprojection error %.2f px",
                len(registered), len(names), rec.num_points3D(), rec.compute_mean_reprojection_error())
    outside = mapping.describe_models(names, mapped.models, matching.matched_pairs(ws.database_path)) \
        if left_out else {}
    if left_out:
        others = [len(m) for m in mapped.models[1:]]
        logger.warning("sfm: only %d of %d photos are in the kept model (the largest of %d%s); the run goes on "
                       "with it, the %d others are left out (`mvs-recon info %s` lists them with the reason):",
                       len(registered), len(names), len(mapped.models),
                       f", the others of {', '.join(map(str, others))} photos" if others else "",
                       len(left_out), ws.root)
        _log_left_out(left_out, outside)
    if len(registered) < MIN_REGISTERED:
        raise StageError(
            f"SfM registered only {len(registered)} of {len(names)} images (need {MIN_REGISTERED}); "
            "take more overlapping photos (60-80% overlap, textured surfaces), try --config high"
            + ("" if cfg.intrinsics == "shared" or len(groups) == 1 else
               ", or sfm.intrinsics: shared if all photos come from one camera")
        )
    t0 = time.perf_counter()
    frame = sfm_frame.align(ws, cfg, rec, exifs)
    t1 = time.perf_counter()
    _undistort(ws, cfg, ws.sfm_aligned_dir, staged)
    steps = {"features": features_s, "pairing_and_matching": pairing["pairing_and_matching_s"], "mapping": mapping_s,
             "frame": t1 - t0, "undistortion": time.perf_counter() - t1}
    logger.info("sfm: took %s", ", ".join(f"{k.replace('_', ' ')} {v:.1f} s" for k, v in steps.items()))
    return {
        "frame": {k: frame[k] for k in ("unit", "up", "scale_source", "scale_uncertainty", "up_source")},
        "steps_s": {k: round(v, 2) for k, v in steps.items()},
        "matching_steps": matching.matching_record(ws),
        "num_images": len(names),
        "num_registered": len(registered),
        "registered": registered,
        "left_out": left_out,
        "matcher": matcher,
        "pairing": pairing,
        "mapper": cfg.mapper,
        "mapping_s": round(mapping_s, 1),
        "models": [len(m) for m in mapped.models],
        "model_photos": mapped.models,
        "left_out_reasons": outside,
        "mapping_stopped": mapped.stopped,
        "mapping_limits": mapped.limits,
        "rejoin": rejoin,
        "intrinsics": cameras.intrinsics_label(groups, len(names)),
        "cameras": [g.record() for g in groups] if len(groups) < len(names) or len(names) <= 1 else len(groups),
        "num_points": int(rec.num_points3D()),
        "mean_reprojection_error": round(float(rec.compute_mean_reprojection_error()), 4),
        "mean_track_length": round(float(rec.compute_mean_track_length()), 3),
        "pycolmap": pycolmap.__version__,
    }


LOG_NAMES = 60
"""Most photo names one warning line lists (the rest are in OUT/sfm/summary.json)."""


def _log_left_out(left_out: list[str], outside: dict[str, dict]) -> None:
    """One warning per model (and one for the photos in none) outside the kept one, naming its photos,
    then the reason of each photo that has some verified matches with the kept model (at most 10)."""
    by_model: dict[int, list[str]] = {}
    for name in left_out:
        by_model.setdefault(outside[name]["model"], []).append(name)
    for k in sorted(by_model, key=lambda k: (k == 0, k)):
        members = by_model[k]
        linked = sum(1 for n in members if outside[n]["linked"])
        listed = ", ".join(members[:LOG_NAMES]) + (f", ... and {len(members) - LOG_NAMES} more (OUT/sfm/summary.json)"
                                                   if len(members) > LOG_NAMES else "")
        logger.warning("sfm:   %s, %d photo(s), %s: %s", f"model {k}" if k else "in no model", len(members),
                       f"{linked} with some verified matches with the kept model" if linked else
                       "no verified match with the kept model", listed)
    weak = [n for n in left_out if outside[n]["linked"]]
    for name in weak[:10]:
        logger.warning("sfm:     %s: %s", name, outside[name]["reason"])
    if len(weak) > 10:
        logger.warning("sfm:     ... and %d more (OUT/sfm/summary.json)", len(weak) - 10)


def _rejoin(ws: Workspace, cfg: SfmConfig, names: list[str], method: str, mapped: mapping.MappingResult) -> dict:
    """When mapping left photos out and the pairing has a deeper round (retrieval), match its pairs
    between the models; ``links`` > 0 means mapping again may join them."""
    kept = set(mapped.models[0]) if mapped.models else set()
    if len(kept) == len(names):
        return {}
    if method != "retrieval" or cfg.retrieval_bridge == 0 or sfm_pairing.has_spaces(names):
        why = ("every pair was matched" if method == "exhaustive" else
               "sfm.retrieval_bridge is 0" if method == "retrieval" and cfg.retrieval_bridge == 0 else
               f"{method} pairing has no deeper round")
        logger.info("sfm: %d photos outside the kept model; no more pairs to try (%s)", len(names) - len(kept), why)
        return {"pairs": 0, "links": 0, "why": why}
    tried = set(matching.matched_pairs(ws.database_path))
    return sfm_pairing.bridge_models(ws, cfg, names, mapped.models, tried,
                                     functools.partial(matching.match, ws, cfg, names),
                                     functools.partial(matching.verified_inliers, ws))


def _undistort(ws: Workspace, cfg: SfmConfig, model: Path, image_path: Path) -> None:
    """PINHOLE images at the working resolution into OUT/images and their model into OUT/sfm/sparse."""
    tmp = ws.sfm_dir / "undistorted.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    masks = ws.sfm_masks_dir if ws.sfm_masks_dir.is_dir() else None
    undistort.undistort_images(model, image_path, tmp, cfg.max_image_size, cfg.num_threads, mask_dir=masks)
    inputs.replace_dir(tmp / "images", ws.images_dir)
    if masks is not None:
        inputs.replace_dir(tmp / "masks", ws.masks_dir)
    inputs.replace_dir(tmp / "sparse", ws.sparse_dir)
    shutil.rmtree(tmp, ignore_errors=True)


def _run_mvsnet(ws: Workspace, cfg: SfmConfig, folder: Path) -> dict:
    logger.info("sfm: %s is an MVSNet folder; using its cameras (no SfM)", folder)
    cams, views = inputs.import_mvsnet(folder, ws.images_dir, ws.sparse_dir, cfg.max_image_size)
    write_views(ws.known_views_path, views)
    with_pairs = sum(1 for v in views.values() if v.sources)
    logger.info("sfm: imported %d cameras; depth ranges from cams/, sources from pair.txt for %d images",
                len(cams), with_pairs)
    names = sorted(c.name for c in cams)
    mask_dir = sfm_masks.check_mask_dir(cfg.mask_dir)
    masked_out = sfm_masks.import_masks(ws, mask_dir, folder / "images", {c.name: (c.width, c.height) for c in cams},
                                        cfg.masks_optional) if mask_dir else []
    return {"method": "mvsnet", "photos": str(folder), "num_images": len(names), "num_registered": len(names),
            "registered": names, "left_out": [], "num_points": 0, "pair_txt": with_pairs > 0,
            **({"masks": str(mask_dir), "masked_out": masked_out} if mask_dir else {})}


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
    mask_dir = sfm_masks.check_mask_dir(cfg.mask_dir)
    if mask_dir:
        plans = sfm_masks.match_masks(mask_dir, photo_folder, sorted(sizes), cfg.masks_optional)
        # a photo read as stored keeps its mask as stored; one turned upright for the model turns its mask
        plans = {n: sfm_masks.MaskPlan(p.path, p.turn and how[n].startswith("upright"), p.orientation)
                 for n, p in plans.items()}
        sfm_masks.stage_masks(ws, plans, sizes, {n: n for n in plans})
    _undistort(ws, cfg, ws.sfm_model_dir, image_path)
    rec = load_reconstruction(ws.sparse_dir)
    registered = sorted(rec.image(i).name for i in rec.reg_image_ids())
    return {"method": "colmap_model", "photos": str(photo_folder), "sfm_model": str(model),
            "num_images": kept + len(left_out), "num_registered": len(registered), "registered": registered,
            "left_out": left_out, "num_points": int(rec.num_points3D()),
            "photos_read": {h: sum(1 for v in how.values() if v == h) for h in sorted(set(how.values()))}}


STAGE = Stage("sfm", SfmConfig, run, summary="registered images, left-out and unreadable photos, matcher, "
              "reprojection error", record=record, prepare=prepare,
              outputs=lambda ws: [ws.sparse_dir, ws.images_dir], clear=_clear_outputs,
              volatile=("num_threads",), unrecorded=(*VIDEO_KEYS, "recursive"))

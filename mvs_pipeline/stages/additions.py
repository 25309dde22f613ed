"""Photos added to a finished reconstruction (``mvs-recon add OUT PHOTOS...``, and ``mvs-recon run PHOTOS
OUT`` when PHOTOS gained files): only the work they change is redone.

1. sfm: the new photos are staged, extracted, matched with the model's photos and registered into it
   with the existing poses fixed (:mod:`.sfm.extend`); photos that do not register are named with the
   reason and left out; only their undistorted images are written.
2. views is recomputed on the extended model.
3. depth: a map is computed for each new photo and again for each old photo whose depth inference
   would now differ (:func:`maps_to_redo`: its sources changed, a camera it uses moved, or its depth
   range moved by more than ``range_tolerance`` of its span); the others are kept. The depth stage
   resumes as after a kill: it computes the maps that are missing.
4. fuse and mesh are redone from all depth maps.

An add in progress is ``OUT/sfm/add_pending.json`` (written atomically): its photos, the state before it
(camera centres, what each depth map was made with) and the last step it finished, so a killed add
resumes from there (``mvs-recon add OUT``, or the same command again). Each finished add is appended to
``OUT/sfm/additions.json``; ``mvs-recon info`` lists them.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..config import from_dict
from ..errors import InputError, StageError
from ..io.atomic import write_text_atomic
from ..io.colmap import read_sparse_model
from ..io.views import ViewInfo, read_views
from ..log import logger
from ..workspace import Workspace, config_changes
from . import STAGES, execute
from .sfm import added_inputs, extend, inputs, matching
from .sfm.config import SfmConfig

RANGE_TOLERANCE = 0.05
"""A kept depth map's range may move by this fraction of its span at either end (new sparse points
nudge every range a little; a map searched over a range that moved more is computed again)."""
POSE_TOLERANCE = 1e-6
"""A camera (rotation or translation entries of cam_from_world, translation over the centres' spread)
that changed by more than this counts as moved."""
STEPS = ("planned", "sfm", "views", "depth", "fuse", "mesh")


# --- decisions (pure) ---------------------------------------------------------------------------------

def maps_to_redo(made: dict[str, dict[str, Any]], views: dict[str, ViewInfo], num_views: int,
                 moved: set[str] = frozenset(), tolerance: float = RANGE_TOLERANCE) -> dict[str, str]:
    """Why each image of ``views`` needs its depth map computed (again); images left out keep theirs.

    ``made``: per image with a map, what it was made with (``sources``, ``depth_min``, ``depth_max``, as
    the depth summary records them); ``views``: the new view selection, whose first ``num_views - 1``
    sources depth inference uses; ``moved``: images whose camera moved.

    >>> made = {"a": {"sources": ["b"], "depth_min": 1.0, "depth_max": 3.0},
    ...         "b": {"sources": ["a"], "depth_min": 1.0, "depth_max": 3.0}}
    >>> views = {"a": ViewInfo(["c"], [1.0], 1.0, 3.0), "b": ViewInfo(["a"], [1.0], 1.05, 3.0),
    ...          "c": ViewInfo(["a"], [1.0], 1.0, 3.0)}
    >>> sorted(maps_to_redo(made, views, 2).items())
    [('a', 'sources b -> c'), ('c', 'new photo')]
    >>> maps_to_redo(made, {"b": ViewInfo(["a"], [1.0], 1.5, 3.0)}, 2)
    {'b': 'depth range [1, 3] -> [1.5, 3] (moved 25% of its span)'}
    """
    out: dict[str, str] = {}
    for name, info in views.items():
        entry = made.get(name)
        if entry is None:
            out[name] = "new photo"
            continue
        used = list(info.sources[:num_views - 1])
        if set(used) != set(entry["sources"]):
            out[name] = f"sources {', '.join(entry['sources']) or 'none'} -> {', '.join(used) or 'none'}"
            continue
        shifted = sorted(moved & {name, *used})
        if shifted:
            out[name] = f"camera of {', '.join(shifted)} moved"
            continue
        lo, hi = float(entry["depth_min"]), float(entry["depth_max"])
        shift = max(abs(info.depth_min - lo), abs(info.depth_max - hi)) / max(hi - lo, 1e-12)
        if shift > tolerance:
            out[name] = (f"depth range [{lo:.4g}, {hi:.4g}] -> [{info.depth_min:.4g}, {info.depth_max:.4g}] "
                         f"(moved {100 * shift:.0f}% of its span)")
    return out


def moved_cameras(before: dict[str, list], after: dict[str, list], spread: float,
                  tolerance: float = POSE_TOLERANCE) -> set[str]:
    """Names whose cam_from_world ([3,4] as nested lists) differs between ``before`` and ``after``:
    rotation entries by more than ``tolerance``, translation by more than ``tolerance * spread``."""
    import numpy as np

    out = set()
    for name, T0 in before.items():
        if name not in after:
            continue
        a, b = np.asarray(T0, np.float64), np.asarray(after[name], np.float64)
        if np.abs(a[:3, :3] - b[:3, :3]).max() > tolerance or \
                np.abs(a[:3, 3] - b[:3, 3]).max() > tolerance * max(spread, 1e-12):
            out.add(name)
    return out


# --- what the workspace holds ------------------------------------------------------------------------

def recorded_configs(ws: Workspace) -> dict[str, Any]:
    """The config each stage of ``ws`` ran with (from its ``config.yaml``), as config dataclasses; the
    stages that never ran get their defaults."""
    out: dict[str, Any] = {}
    for name, stage in STAGES.items():
        recorded = ws.read_stage_config(name) or {}
        fields = stage.defaults()
        out[name] = from_dict(stage.config, {k: v for k, v in recorded.items() if k in fields}, where=name)
    return out


def read_history(ws: Workspace) -> list[dict[str, Any]]:
    if not ws.additions_path.is_file():
        return []
    return json.loads(ws.additions_path.read_text(encoding="utf-8")).get("additions", [])


def read_pending(ws: Workspace) -> dict[str, Any] | None:
    if not ws.pending_add_path.is_file():
        return None
    return json.loads(ws.pending_add_path.read_text(encoding="utf-8"))


def _save_pending(ws: Workspace, pending: dict[str, Any]) -> None:
    write_text_atomic(ws.pending_add_path, json.dumps(pending, indent=1))


def known_photos(ws: Workspace) -> dict[str, str]:
    """Every photo the workspace has seen (in the model, left out, or tried by an earlier add): staged
    name -> the file it came from."""
    summary = ws.read_summary("sfm") or {}
    folder = Path(summary.get("photos", ""))
    if summary.get("method") == "mvsnet":
        folder = folder / "images"
    renamed = summary.get("renamed") or {}
    out = {n: str(folder / renamed.get(n, n)) for n in [*summary.get("registered", []), *summary.get("left_out", [])]}
    for record in read_history(ws):
        out.update({p["name"]: p["source"] for p in record["photos"]})
    if ws.sfm_input_dir.is_dir():
        for path in ws.sfm_input_dir.rglob("*"):
            name = path.relative_to(ws.sfm_input_dir).as_posix()
            if path.is_file() and not path.name.startswith(".") and name not in out:
                out[name] = str(path)
    return out


KINDS = {"sfm": "a photo folder", "video": "a video", "mvsnet": "known cameras (an MVSNet folder)"}
"""The sfm summary's ``method`` of the reconstructions photos can be added to."""


def _require_finished_photos_run(ws: Workspace) -> dict[str, Any]:
    summary = ws.read_summary("sfm")
    if summary is None:
        raise InputError(f"no finished sfm stage in {ws.root}; run `mvs-recon PHOTOS {ws.root}` first")
    if summary.get("method") not in KINDS:
        raise InputError(f"{ws.root} was made from {summary.get('method')} input; adding photos works for a "
                         f"reconstruction made from {', '.join(KINDS.values())}")
    if ws.has_masks:
        # the new photos' masks are not staged yet: fusion would stop at them
        raise InputError(f"{ws.root} was made with --masks; adding photos to a masked reconstruction is not "
                         "supported yet: rerun it on all the photos and their masks")
    return summary


def _known_cameras(ws: Workspace) -> bool:
    return (ws.read_summary("sfm") or {}).get("method") == "mvsnet"


def given_photos(ws: Workspace, cfg: SfmConfig, paths: list[Path]) -> tuple[list[tuple[Path, str]], list[Path],
                                                                              dict[str, str | None]]:
    """The photos among ``paths`` ((file, name) pairs), the video clips, and (known cameras) each photo's
    cam file by staged name."""
    if _known_cameras(ws):
        files, cams = added_inputs.known_camera_files(paths)
        return files, [], cams
    files, clips = extend.photo_files(paths, cfg.recursive)
    return files, clips, {}


def folder_changes(ws: Workspace, folder: Path, cfg: SfmConfig) -> tuple[list[Path], list[str]]:
    """Photos of ``folder`` (the recorded PHOTOS) the workspace has never seen, and photos of the model
    that came from it and are gone from it."""
    summary = _require_finished_photos_run(ws)
    if summary.get("method") == "mvsnet":
        folder = folder / "images"
    found = inputs.find_photos(folder, min_images=1, recursive=cfg.recursive, exclude=(ws.root,))
    present = {inputs.staged_name(n): n for n in found.names}
    known = known_photos(ws)
    new = [folder / present[n] for n in sorted(present) if n not in known]
    folder = folder.resolve()
    in_model = set(summary.get("registered", []))
    missing = sorted(n for n, source in known.items() if n in in_model and n not in present
                     and Path(source).resolve().is_relative_to(folder))
    return new, missing


# --- the add ----------------------------------------------------------------------------------------

def add_photos(ws: Workspace, cfgs: dict[str, Any], paths: list[Path] | None = None, *,
               drop: list[str] | None = None, refine_existing: bool = False,
               range_tolerance: float = RANGE_TOLERANCE, until: str | None = None, overwrite: bool = False,
               method: Any = None) -> dict[str, Any]:
    """Add the photos in ``paths`` (files or folders) to the finished reconstruction in ``ws`` and take
    the photos ``drop`` out of it, redoing only what that changes, up to stage ``until`` (default: the
    last stage that ran). An add in progress is resumed first (``paths`` must then be the same photos or
    none). ``method``: a depth method to use instead of the configured one (tests). Returns the record
    appended to OUT/sfm/additions.json."""
    pending = read_pending(ws)
    if pending is not None:
        names = sorted(p["name"] for p in pending["photos"])
        if paths:
            files, clips, _ = given_photos(ws, cfgs["sfm"], paths)
            given = sorted([*(inputs.staged_name(n) for _, n in files), *map(str, clips)])
            if given != sorted(p["source"] if p.get("frame") is not None else p["name"]
                               for p in pending["photos"]):
                raise InputError(f"an add of {len(names)} photo(s) ({', '.join(names[:5])}) is unfinished in "
                                 f"{ws.root}; finish it first with `mvs-recon add {ws.root}`")
        logger.info("add: resuming the unfinished add of %d photo(s) after step %s", len(names), pending["step"])
    else:
        if not paths and not drop:
            raise InputError("no photos to add; give files or folders (mvs-recon add OUT PHOTOS...)")
        pending = _plan(ws, cfgs, paths or [], drop or [], refine_existing, range_tolerance)
    stages = [s for s in ("views", "depth", "fuse", "mesh") if ws.stage_config_path(s).is_file()]
    if until is not None:
        stages = [s for s in stages if list(STAGES).index(s) <= list(STAGES).index(until)]
    times = pending.setdefault("times", {})
    for step in ("sfm", *stages):
        if STEPS.index(pending["step"]) >= STEPS.index(step):
            continue
        t0 = time.perf_counter()
        logger.info("add: step %s", step)
        _STEP[step](ws, cfgs, pending, overwrite=overwrite, method=method)
        times[step] = round(time.perf_counter() - t0, 2)
        pending["step"] = step
        _save_pending(ws, pending)
    return _finish(ws, pending, stages)


def _plan(ws: Workspace, cfgs: dict[str, Any], paths: list[Path], drop: list[str], refine_existing: bool,
          range_tolerance: float) -> dict[str, Any]:
    """Checks (nothing is written before they pass), then the pending record with the state before."""
    summary = _require_finished_photos_run(ws)
    known_cameras = summary.get("method") == "mvsnet"
    if cfgs["sfm"].mapper != "incremental" and not known_cameras:
        raise InputError("adding photos needs sfm.mapper: incremental (the global mapper cannot continue a model)")
    files, clips, cams = given_photos(ws, cfgs["sfm"], paths)
    known = known_photos(ws)
    photos = extend.plan_photos(ws, files, known)
    for photo in photos:
        photo.cam = cams.get(photo.name)
    clip_records = {}
    for clip in clips:
        _refuse_known_clip(ws, summary, clip)
        chosen, clip_records[str(clip)] = added_inputs.plan_clip(
            cfgs["sfm"], clip, {*known, *(p.name for p in photos)})
        photos += [extend.NewPhoto(str(clip), name, frame=index) for index, name in sorted(chosen.items())]
    unknown = sorted(set(drop) - set(summary.get("registered", [])))
    if unknown:
        raise InputError(f"cannot drop {', '.join(unknown[:5])}: not in the reconstruction")
    if photos:
        logger.info("add: %d new photo(s): %s", len(photos), ", ".join(p.name for p in photos[:10])
                    + (" ..." if len(photos) > 10 else ""))
    if drop:
        logger.info("add: %d photo(s) to drop: %s", len(drop), ", ".join(drop[:10]))
    sparse = read_sparse_model(ws.sparse_dir, with_points=False)
    made = {}
    depth = ws.read_summary("depth") or {}
    views = read_views(ws.pairs_json_path) if ws.pairs_json_path.is_file() else {}
    num_views = (ws.read_stage_config("depth") or {}).get("num_views", 0)
    for name, info in views.items():
        entry = depth.get("images", {}).get(name)
        if entry is None and num_views:
            entry = {"sources": info.sources[:num_views - 1], "depth_min": info.depth_min,
                     "depth_max": info.depth_max}
        if entry is not None and ws.depth_path(name).is_file():
            made[name] = {k: entry[k] for k in ("sources", "depth_min", "depth_max")}
    pending = {
        "version": 1, "started": time.time(), "step": "planned", "photos": [asdict(p) for p in photos],
        "drop": sorted(drop), "refine_existing": refine_existing, "range_tolerance": range_tolerance,
        "clips": clip_records,
        "before": {"centres": extend.centres(ws.sparse_dir if known_cameras else ws.sfm_model_dir),
                   "cam_from_world": {n: c.cam_from_world[:3].tolist() for n, c in sparse.cameras.items()},
                   "made": made, "depth_images": depth.get("images", {}), "num_views": num_views},
    }
    _save_pending(ws, pending)
    return pending


def _refuse_known_clip(ws: Workspace, summary: dict[str, Any], clip: Path) -> None:
    """A clip already in the reconstruction (the one it was made from, or one an earlier add brought) is
    refused in one line, as a photo given twice is."""
    earlier = [summary["photos"]] if summary.get("method") == "video" else []
    earlier += [p["source"] for r in read_history(ws) for p in r["photos"] if p.get("frame") is not None]
    for path in map(Path, earlier):
        if path.is_file() and (path.resolve() == clip.resolve() or
                               (path.stat().st_size == clip.stat().st_size and
                                extend._sha1(path) == extend._sha1(clip))):
            raise InputError(f"video {clip} is already in the reconstruction in {ws.root} (frames of {path}); "
                             "adding the same clip twice is refused")


def _step_sfm(ws: Workspace, cfgs: dict[str, Any], pending: dict[str, Any], **_: Any) -> None:
    cfg: SfmConfig = cfgs["sfm"]
    summary = ws.read_summary("sfm") or {}
    drop = pending["drop"]
    old = sorted(set(summary.get("registered", [])) - set(drop))
    photos = [extend.NewPhoto(**p) for p in pending["photos"]]
    if drop:
        extend.drop_photos(ws, drop)
        for name in drop:
            for path in (ws.depth_path(name), ws.conf_path(name), ws.depth_preview_path(name),
                         ws.conf_preview_path(name)):
                path.unlink(missing_ok=True)
    known_cameras = summary.get("method") == "mvsnet"
    left: dict[str, str] = {} if known_cameras else extend.stage_new(ws, cfg, photos)
    for name, reason in left.items():
        logger.warning("add: %s left out: %s", name, reason)
    readable = [p for p in photos if p.name not in left]
    registered: list[str] = []
    moved, aligned, pairs, method = 0.0, False, 0, None
    if known_cameras and readable:
        registered, reasons = added_inputs.import_known(ws, cfg, readable)
        left.update(reasons)
        for name, reason in sorted(reasons.items()):
            logger.warning("add: %s left out: %s", name, reason)
        method = "known cameras"
    elif readable:
        sources = {**known_photos(ws), **{p.name: p.source for p in photos}}
        extend.extract_new(ws, cfg, old, readable, sources)
        names = sorted({*old, *(p.name for p in readable)})
        clips: dict[str, list[str]] = {}
        for p in readable:
            if p.frame is not None:
                clips.setdefault(p.source, []).append(p.name)
        pair_list, method = extend.new_pairs(ws, cfg, names, [p.name for p in readable], clips)
        matching.match(ws, cfg, names, pair_list, "add")
        pairs = len(pair_list)
        centres = {n: c for n, c in pending["before"]["centres"].items() if n in set(old)}
        rec, reasons, moved, aligned = extend.register(ws, cfg, old, [p.name for p in readable],
                                                       pending["refine_existing"], centres)
        in_model = {rec.image(i).name for i in rec.reg_image_ids()}
        registered = sorted(p.name for p in readable if p.name in in_model)
        left.update(reasons)
        for name, reason in sorted(reasons.items()):
            logger.warning("add: %s did not register: %s", name, reason)
        logger.info("add: registered %d of %d new photo(s); old camera centres moved by at most %.2e of their "
                    "spread%s", len(registered), len(photos), moved, " (after a similarity)" if aligned else "")
    if not registered and not drop:
        write_text_atomic(ws.additions_path, json.dumps({"additions": [*read_history(ws), _record(
            pending, [], left, {}, [], 0.0)]}, indent=1))
        ws.pending_add_path.unlink(missing_ok=True)
        first = next(iter(sorted(left.items())), ("", "unknown"))
        raise StageError(f"none of the {len(photos)} photo(s) registered into the model ({first[0]}: {first[1]}"
                         f"{f'; {len(left) - 1} more in {ws.additions_path}' if len(left) > 1 else ''}); "
                         "nothing else was changed")
    changed = [] if known_cameras else extend.undistort_new(ws, cfg, registered)
    sparse = read_sparse_model(ws.sparse_dir, with_points=True)
    model_names = sorted(sparse.cameras)
    left_out = sorted(set(summary.get("left_out", [])) | set(left))
    summary.update(
        registered=model_names, num_registered=len(model_names), num_images=len(model_names) + len(left_out),
        left_out=left_out,
        left_out_reasons={**(summary.get("left_out_reasons") or {}),
                          **{n: {"reason": r} for n, r in left.items()}},
        num_points=int(len(sparse.points)), added=sorted({*summary.get("added", []), *registered}),
        dropped=sorted({*summary.get("dropped", []), *drop}))
    ws.write_summary("sfm", summary)
    pending["sfm"] = {"registered": registered, "left_out": left, "moved": moved, "aligned": aligned,
                      "pairs": pairs, "pairing": method, "changed_images": changed}


def _step_views(ws: Workspace, cfgs: dict[str, Any], pending: dict[str, Any], overwrite: bool = False,
                **_: Any) -> None:
    ws.clear_done("views")
    execute(STAGES["views"], ws, cfgs["views"], overwrite)
    views = read_views(ws.pairs_json_path)
    before = pending["before"]
    sparse = read_sparse_model(ws.sparse_dir, with_points=False)
    import numpy as np

    centres = np.array([c.center for c in sparse.cameras.values()])
    spread = float(np.linalg.norm(centres - centres.mean(0), axis=1).mean())
    moved = moved_cameras(before["cam_from_world"], {n: c.cam_from_world[:3].tolist()
                                                     for n, c in sparse.cameras.items()}, spread)
    num_views = cfgs["depth"].num_views
    made = before["made"] if before.get("num_views") == num_views else {}
    redo = maps_to_redo(made, views, num_views, moved, pending["range_tolerance"])
    old = {n: r for n, r in redo.items() if r != "new photo"}
    logger.info("add: depth maps to compute: %d new, %d of the %d old ones changed (%d kept)",
                len(redo) - len(old), len(old), len(views) - (len(redo) - len(old)), len(views) - len(redo))
    for name, reason in sorted(old.items()):
        logger.info("add:   %s: %s", name, reason)
    pending["redo"] = redo


def _step_depth(ws: Workspace, cfgs: dict[str, Any], pending: dict[str, Any], overwrite: bool = False,
                method: Any = None, **_: Any) -> None:
    started = pending["started"]
    for name in pending["redo"]:
        for path in (ws.depth_path(name), ws.conf_path(name)):
            # maps this add computed already (a resumed add) are newer than its start: kept
            if path.is_file() and path.stat().st_mtime < started:
                path.unlink()
    previous = {**pending["before"]["depth_images"], **((ws.read_summary("depth") or {}).get("images") or {})}
    ws.clear_done("depth")
    extra = {"method": method} if method is not None else {}
    summary, _ = execute(STAGES["depth"], ws, cfgs["depth"], overwrite, **extra)
    views = read_views(ws.pairs_json_path)
    kept = {n: e for n, e in previous.items() if n in views and n not in summary["images"]
            and ws.depth_path(n).is_file()}
    summary["images"] = dict(sorted({**kept, **summary["images"]}.items()))
    summary["added"] = {"recomputed": sorted(pending["redo"]), "kept": sorted(kept)}
    ws.write_summary("depth", summary)


def _step_stage(name: str):
    def step(ws: Workspace, cfgs: dict[str, Any], pending: dict[str, Any], overwrite: bool = False,
             **_: Any) -> None:
        ws.clear_done(name)
        execute(STAGES[name], ws, cfgs[name], overwrite)
    return step


_STEP = {"sfm": _step_sfm, "views": _step_views, "depth": _step_depth, "fuse": _step_stage("fuse"),
         "mesh": _step_stage("mesh")}


def _record(pending: dict[str, Any], registered: list[str], left: dict[str, str], redo: dict[str, str],
            stages: list[str], moved: float) -> dict[str, Any]:
    return {"started": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(pending["started"])),
            "photos": pending["photos"], "registered": registered, "left_out": left, "dropped": pending["drop"],
            "refine_existing": pending["refine_existing"], "old_centres_moved": moved,
            "depth_recomputed": redo, "redone": stages, "times_s": pending.get("times", {})}


def _finish(ws: Workspace, pending: dict[str, Any], stages: list[str]) -> dict[str, Any]:
    sfm = pending.get("sfm", {})
    record = _record(pending, sfm.get("registered", []), sfm.get("left_out", {}), pending.get("redo", {}),
                     stages, sfm.get("moved", 0.0))
    record.update(pairs=sfm.get("pairs"), pairing=sfm.get("pairing"), aligned=sfm.get("aligned"))
    if pending.get("clips"):
        record["clips"] = pending["clips"]
    write_text_atomic(ws.additions_path, json.dumps({"additions": [*read_history(ws), record]}, indent=1))
    ws.pending_add_path.unlink(missing_ok=True)
    logger.info("add: done: %d photo(s) added%s; %d depth map(s) computed; redone: %s", len(record["registered"]),
                f", {len(record['left_out'])} left out" if record["left_out"] else "", len(record["depth_recomputed"]),
                ", ".join(["sfm (new photos only)", *stages]))
    return record


def update_from_folder(ws: Workspace, cfgs: dict[str, Any], photos: Path, drop_missing: bool = False,
                       until: str | None = None, overwrite: bool = False) -> dict[str, Any] | None:
    """For ``mvs-recon run PHOTOS OUT`` on a finished workspace: resume an unfinished add; add the photos
    PHOTOS gained since (logged); refuse photos gone from it unless ``drop_missing``. None when nothing
    changed (or the sfm stage will start again anyway because its config changed)."""
    if read_pending(ws) is not None:
        return add_photos(ws, cfgs, until=until, overwrite=overwrite)
    summary = ws.read_summary("sfm")
    if summary is None or summary.get("method") not in ("sfm", "mvsnet"):
        return None
    recorded = ws.read_stage_config("sfm") or {}
    resolved = STAGES["sfm"].recorded(ws, cfgs["sfm"], photos=photos, sfm_model=None)
    if config_changes(recorded, resolved, STAGES["sfm"].volatile, STAGES["sfm"].defaults()):
        return None
    new, missing = folder_changes(ws, Path(photos), cfgs["sfm"])
    if missing and not drop_missing:
        raise InputError(f"{len(missing)} photo(s) of the reconstruction are gone from {photos} "
                         f"({', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}); put them back, or "
                         "rerun with --drop-missing to take them out of it")
    if not new and not missing:
        return None
    logger.info("run: %s gained %d photo(s) since %s was made%s: %s", photos, len(new), ws.root,
                f" and lost {len(missing)}" if missing else "",
                ", ".join(p.name for p in new[:10]) + (" ..." if len(new) > 10 else "") if new else "none new")
    return add_photos(ws, cfgs, new, drop=missing if drop_missing else [], until=until, overwrite=overwrite)


def describe(ws: Workspace) -> list[str]:
    """Lines of ``mvs-recon info`` about the adds: each one's photos, left-out ones, what it redid."""
    lines = []
    pending = read_pending(ws)
    if pending is not None:
        lines.append(f"add in progress: {len(pending['photos'])} photo(s), finished step {pending['step']}; "
                     f"rerun `mvs-recon add {ws.root}` to finish it")
    for k, record in enumerate(read_history(ws), start=1):
        names = record["registered"]
        lines.append(f"add {k} ({record['started']} UTC): {len(names)} of {len(record['photos'])} photo(s) added"
                     + (f" ({', '.join(names[:8])}{' ...' if len(names) > 8 else ''})" if names else "")
                     + (f", dropped {', '.join(record['dropped'])}" if record.get("dropped") else "")
                     + f"; old camera centres moved {100 * record.get('old_centres_moved', 0.0):.2g}% of their spread")
        for name, reason in sorted(record["left_out"].items()):
            lines.append(f"    left out {name}: {reason}")
        redo = record.get("depth_recomputed") or {}
        old = {n: r for n, r in redo.items() if r != "new photo"}
        if redo or record.get("redone"):
            lines.append(f"    redone: sfm (new photos only), {', '.join(record.get('redone') or [])}; depth maps "
                         f"computed: {len(redo) - len(old)} new, {len(old)} old"
                         + (f" ({', '.join(sorted(old)[:8])}{' ...' if len(old) > 8 else ''})" if old else "")
                         + (f"; {sum(record.get('times_s', {}).values()):.1f} s" if record.get("times_s") else ""))
    return lines

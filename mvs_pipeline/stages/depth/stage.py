"""Stage ``depth``: one depth + confidence map per image, ``OUT/depth/<stem>.depth.npy`` /
``<stem>.conf.npy`` (float32 at the method's working resolution, 0 = invalid), plus small
colour-mapped previews ``<stem>.depth.png`` / ``<stem>.conf.png``.

The estimator is a depth method (:class:`~mvs_pipeline.stages.depth.method.DepthMethod`) chosen by
``depth.method`` from :data:`METHODS`: MVSTER with its weights, or the classical NCC plane sweep.
Per reference image: its ranked source views and depth range from ``OUT/views/pairs.json``; the
first ``num_views - 1`` sources are used, or as many as exist (a stereo pair has one): both methods
average over their sources, so repeating one, as the official code does to fill its batch, would only
cost time. Images are read once, downscaled to the working size, and kept in a small LRU cache;
finished images are skipped on a rerun (resume). A working size whose estimated peak memory does not
fit is refused up front with a suggested ``--max-image-size``.

The config and the methods are :mod:`.config`; the per-image work is
:func:`~mvs_pipeline.stages.depth.compute.compute_image`; ``depth.executor`` decides where it runs: in
this process (``local``, in order) or on the actors of a Ray cluster (``ray``, :mod:`.ray`), which call
the same function on a workspace they see through a shared filesystem.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from ...config import to_dict
from ...errors import InputError, MVSError, StageError
from ...io.colmap import read_sparse_model
from ...io.views import read_views
from ...log import logger, progress
from ...runtime.lru import LRUCache
from ...runtime.resources import available_memory_bytes
from ...workspace import Workspace
from ..base import Stage
from .compute import check_memory, compute_image, load_image, remove_partial_files
from .config import _METHOD_KEYS, METHODS, DepthConfig
from .method import DepthMethod

# Keys that do not change the depth maps: a rerun with another value resumes instead of refusing.
VOLATILE = ("device", "memory_limit_gb", "image_cache", "num_threads", "previews", "preview_size",
            "executor", "ray_address", "ray_workers", "ray_threads", "ray_gpus", "ray_retries")


def _clear_outputs(ws: Workspace) -> None:
    if ws.depth_dir.is_dir():
        for pattern in ("*.depth.npy", "*.conf.npy", "*.depth.png", "*.conf.png"):
            for path in ws.depth_dir.glob(pattern):
                path.unlink()


def effective(ws: Workspace, cfg: DepthConfig) -> DepthConfig:
    """``cfg`` with the method (and weights) the adapt stage's self-check chose when ``adapt`` is on."""
    if cfg.adapt == "off":
        return cfg
    decided = ws.read_summary("adapt")
    if decided is None:
        raise InputError(f"depth.adapt is on but the adapt stage has not run in {ws.root}; "
                         f"run `mvs-recon adapt {ws.root}` (or the whole pipeline with --adapt)")
    return replace(cfg, method=decided["method"], weights=decided.get("weights"))


def record(ws: Workspace, cfg: DepthConfig, **inputs: Any) -> dict[str, Any]:
    """The config as recorded: 'auto' (or the adapt stage's choice) decided, without the options of the
    methods not chosen."""
    cfg = effective(ws, cfg)
    own = set(METHODS[cfg.chosen_method].keys)
    resolved = {k: v for k, v in to_dict(cfg).items() if k not in _METHOD_KEYS or k in own}
    return {**resolved, "method": cfg.chosen_method}


def prepare(ws: Workspace, cfg: DepthConfig, method: DepthMethod | None = None) -> dict[str, Any]:
    """Build the depth method before the config is recorded: a missing or bad --weights must not lock
    the stage to a config that never produced anything. ``method`` replaces the one built from
    ``cfg`` (tests inject a randomly initialised network this way)."""
    if cfg.executor == "ray":
        from .ray import import_ray

        import_ray()  # without Ray: one clear error, before the config is recorded
    if cfg.adapt == "on":
        cfg = effective(ws, cfg)
        logger.info("depth: the adapt stage's self-check chose %s%s", cfg.chosen_method,
                    f" with {cfg.weights}" if cfg.weights else "")
    elif cfg.method == "auto":
        why = "weights were given" if cfg.weights else \
            "the shipped MVSTER weights with the photometric refinement are the default (docs/weights.md); " \
            "--depth-method planesweep runs the classical one"
        logger.info("depth: method auto -> %s (%s)", cfg.chosen_method, why)
    return {"method": method if method is not None else METHODS[cfg.chosen_method].build(cfg)}


def run(ws: Workspace, cfg: DepthConfig, method: DepthMethod) -> dict[str, Any]:
    """Depth and confidence maps for every image with views in ``ws`` that has none yet."""
    cfg = effective(ws, cfg)
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    views = read_views(ws.pairs_json_path)
    names = [n for n in views if n in model.cameras]
    if not names:
        raise InputError(f"no image of {ws.pairs_json_path} has a camera in {ws.sparse_dir}; rerun sfm and views")
    todo = [n for n in names if not (ws.depth_path(n).is_file() and ws.conf_path(n).is_file())]
    if remove_partial_files(ws):
        logger.info("depth: removed the temporary files of an interrupted run")
    need, (h, w), device = 0, (0, 0), str(method.device)
    cluster = None
    if todo:
        if cfg.executor == "ray":
            from .ray import RayDepthExecutor

            cluster = RayDepthExecutor.connect(ws, cfg)
            device = cluster.device
        elif cfg.num_threads > 0:
            import torch

            torch.set_num_threads(cfg.num_threads)
        limit = int(cfg.memory_limit_gb * 1e9) if cfg.memory_limit_gb > 0 else \
            cluster.memory_limit() if cluster is not None else int(0.85 * available_memory_bytes(device))
        biggest = max((model.cameras[n] for n in todo), key=lambda c: c.width * c.height)
        try:
            need = check_memory(method, biggest.height, biggest.width, cfg.num_views, limit)
        except MVSError:
            if cluster is not None:
                cluster.close()
            raise
        h, w = method.working_size(biggest.height, biggest.width)
        logger.info("depth: %s, %d images (%d to do), working size up to %dx%d, %d views, est. peak %.1f GB on %s",
                    cfg.chosen_method, len(names), len(todo), w, h, cfg.num_views, need / 1e9, device)
    else:
        logger.info("depth: all %d depth maps exist", len(names))
    notes: list[str] = []
    prev = ws.read_summary("depth") or {}
    per_image = {k: v for k, v in prev.get("images", {}).items() if k in names and k not in todo}
    if cluster is not None:
        results = cluster.compute(todo, need, (biggest.height, biggest.width))
    else:
        cache = LRUCache(lambda n: load_image(ws, model.cameras[n], method), max(2, cfg.image_cache))
        results = ((name, *compute_image(ws, cfg, method, name, views, model.cameras, cache)) for name in todo)
    try:
        for name, entry, image_notes in progress(results, desc="depth", total=len(todo)):
            notes += image_notes
            if entry is None:
                continue
            per_image[name] = entry
            logger.info("depth: %s %dx%d range [%.4g, %.4g] with %s: mean conf %.2f, %.1f s", name,
                        entry["size"][1], entry["size"][0], entry["depth_min"], entry["depth_max"],
                        ", ".join(entry["sources"]), entry["mean_confidence"], entry["seconds"])
    finally:
        results.close()  # the Ray executor stops its workers (and its cluster connection) here
    for note in notes:
        logger.info("depth: note: %s", note)
    done = [n for n in names if ws.depth_path(n).is_file()]
    if not done:
        raise StageError("the depth stage produced no depth map (no image has a usable source view)")
    summary = {"images": per_image, "num_images": len(done), "computed": len(todo),
               "resumed": len(names) - len(todo), "num_views": cfg.num_views, "working_size_max": [h, w],
               "estimated_peak_gb": round(need / 1e9, 2), "device": device, "method": cfg.chosen_method,
               "weights": (cfg.weights or "default") if cfg.chosen_method == "mvster" else None, "notes": notes,
               "executor": cfg.executor}
    if cluster is not None:
        summary["ray"] = cluster.summary()
    return summary


def _outputs(ws: Workspace) -> list:
    return [p for n in (ws.read_summary("depth") or {}).get("images", {})
            for p in (ws.depth_path(n), ws.conf_path(n))]


STAGE = Stage("depth", DepthConfig, run, summary="depth method, maps computed and resumed, working size, "
              "memory estimate", record=record, prepare=prepare, outputs=_outputs, clear=_clear_outputs,
              volatile=VOLATILE)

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

The per-image work is :func:`compute_image`; ``depth.executor`` decides where it runs: in this process
(``local``, in order) or on the actors of a Ray cluster (``ray``, :mod:`mvs_pipeline.stages.depth.ray`),
which call the same function on a workspace they see through a shared filesystem.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import cv2
import numpy as np

from ...config import Bounds, check_bounds, to_dict
from ...errors import InputError, MVSError, StageError
from ...geometry.intrinsics import PinholeCamera
from ...io.atomic import write_bytes_atomic
from ...io.colmap import read_sparse_model
from ...io.depthmap import save_map
from ...io.views import read_views
from ...log import logger, progress
from ...runtime.lru import LRUCache
from ...workspace import Workspace
from ..base import Stage
from .method import DepthMethod

if TYPE_CHECKING:
    from ...photometric.refinement import Refinement

REFINE_KEYS = ("refine", "refine_steps", "refine_rounds")
"""DepthConfig keys of the photometric refinement (both methods)."""
METHOD_REFINE_KEYS = {"mvster": (*REFINE_KEYS, "refine_sweep"), "planesweep": REFINE_KEYS}
"""Each method's refinement keys: MVSTER's also the coarse sweep of its second start (the plane sweep
starts from a full sweep already)."""

AUTO_METHOD = "mvster"
"""What ``method: auto`` runs without explicit weights: the method that gives the better cloud, MVSTER
with its photometric refinement and second start since the shipped v5 weights do (DTU scan24, the
rendered orbit and the demo, in about half the plane sweep's time; docs/dense.md). It was the plane
sweep while the weights were worse."""


@dataclass
class DepthConfig:
    num_views: int = 5
    """Views per depth map including the reference (paper: 5); the best num_views - 1 sources are used."""
    max_image_size: int = 1152
    """Longest side of the working resolution (images are downscaled to it, never cropped or floored to a
    size multiple: MVSTER pads to multiples of 64 and crops its maps back)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Inference device: 'auto' uses a CUDA GPU when present."""
    memory_limit_gb: float = 0.0
    """Refuse sizes whose estimated peak memory exceeds this (0 = 85% of the memory available now)."""
    previews: bool = True
    """Write colour-mapped PNG previews of depth and confidence."""
    preview_size: int = 320
    """Longest side of the previews in pixels."""
    image_cache: int = 12
    """Images kept in memory (LRU) at the working size; bounds memory on large sets."""
    num_threads: int = 0
    """torch threads on CPU (0 = leave torch's setting)."""
    method: Literal["auto", "mvster", "planesweep"] = "auto"
    """'mvster' (the network), 'planesweep' (the classical NCC plane sweep of mvs_pipeline.baseline: no
    weights, about twice as slow, no learned prior) or 'auto': the one that gives the better cloud, which
    is MVSTER with the shipped weights (README "Weights") and always when ``weights`` names a checkpoint."""
    weights: str | None = None
    """method mvster: checkpoint (official or mvs_pipeline format); None = the weights shipped in the package."""
    refine: float = 0.03
    """Photometric refinement of either method's depth: search +-refine (relative, in inverse depth)
    around it by the plane sweep's NCC, keep the best (sub-step) depth, then ``refine_rounds`` rounds of
    neighbour propagation; the final NCC is the confidence (docs/dense.md, "Photometric refinement").
    0 = off (MVSTER: the network's own depth and stage-4 probability). On by default: on DTU scan24 it
    lifts MVSTER v5's consistency 37.4 -> 91.0 % and the plane sweep's 78.5 -> 91.1 %."""
    refine_steps: int = 13
    """refine > 0: hypotheses of the first local search (each later round searches +-refine / 2 with
    half as many)."""
    refine_rounds: int = 2
    """refine > 0: rounds of neighbour propagation after the first search (each pixel tries the depths
    found 4 and 12 pixels away in eight directions and keeps the better NCC, then searches around it
    again), which carry a good depth across a surface where the first search could not reach it
    (docs/dense.md)."""
    refine_sweep: int = 64
    """method mvster, refine > 0: planes of a plane sweep at half the working size whose depth is a second
    start of the first search (a pixel takes it where its NCC is higher and at least 0.6), so that a
    region the network got wrong by more than the search and the propagation reach is found again; 0 =
    off. It costs about 29 more NCC hypotheses per pixel (59 -> 88, still fewer than the plane sweep's
    96 + 59) and lifts MVSTER v5's DTU scan24 consistency 91.0 -> 92.0 % (docs/dense.md)."""
    planes: int = 96
    """method planesweep: inverse-depth planes."""
    adapt: Literal["off", "on"] = "off"
    """'on': the adapt stage first fine-tunes MVSTER on these photos, and its self-check picks the method
    (plane sweep, MVSTER or the adapted MVSTER) that this stage runs; ``method`` is then not used."""
    executor: Literal["local", "ray"] = "local"
    """Where the per-image work runs: 'local' (this process, one image after the other) or 'ray' (actors
    of a Ray cluster, README "Depth on a cluster"; needs ``pip install mvs_pipeline[ray]`` and the
    workspace on a filesystem that every node sees at the same path). The maps are the same."""
    ray_address: str | None = None
    """executor ray: the cluster. None = the one in RAY_ADDRESS or started by ``ray start`` on this
    machine, else a new one on this machine only; 'auto' = an existing cluster only; 'HOST:PORT' = the
    head node of that cluster."""
    ray_workers: int = 0
    """executor ray: depth workers (Ray actors, each builds the depth method once); 0 = as many as the
    cluster's CPUs (GPUs when used) and memory hold."""
    ray_threads: int = 1
    """executor ray: CPU threads per task: the CPUs each worker reserves and the torch threads it uses."""
    ray_gpus: float = 1.0
    """executor ray: GPUs per task when the cluster has GPUs and ``device`` is not 'cpu' (0.5 = two
    workers share one GPU)."""
    ray_retries: int = 2
    """executor ray: times an image whose task failed (an error, or its worker lost) is tried again, on a
    new worker, before it is reported by name."""

    BOUNDS: ClassVar[dict[str, Bounds]] = {
        "num_views": Bounds(2, 64), "max_image_size": Bounds(64, 16384), "memory_limit_gb": Bounds(0),
        "preview_size": Bounds(16, 4096), "image_cache": Bounds(2), "num_threads": Bounds(0, 1024),
        "planes": Bounds(2, 1024), "refine": Bounds(0, 0.5), "refine_steps": Bounds(3, 256),
        "refine_rounds": Bounds(0, 16), "refine_sweep": Bounds(0, 1024),
        "ray_workers": Bounds(0, 100000), "ray_threads": Bounds(1, 1024),
        "ray_gpus": Bounds(0, 64), "ray_retries": Bounds(0, 100),
    }

    def __post_init__(self) -> None:
        check_bounds(self)

    def refine_options(self, method: str) -> dict[str, float | int]:
        """The refinement keyword arguments of ``method``'s predictor ('mvster' or 'planesweep')."""
        return {k: getattr(self, k) for k in METHOD_REFINE_KEYS[method]}

    def refinement(self, method: str) -> Refinement:
        """``method``'s refinement as :class:`~mvs_pipeline.photometric.refinement.Refinement` (its cost, its
        info)."""
        from ...photometric.refinement import Refinement

        opts = self.refine_options(method)
        return Refinement(opts["refine"], opts["refine_steps"], opts["refine_rounds"], opts.get("refine_sweep", 0))

    @property
    def chosen_method(self) -> str:
        """The method that runs: ``method`` with 'auto' decided (see ``method``)."""
        if self.method != "auto":
            return self.method
        return "mvster" if self.weights else AUTO_METHOD


@dataclass(frozen=True)
class MethodSpec:
    """A depth method as the stage knows it: how to build it from the config, and which config keys
    are its own (the other methods' keys are not recorded, so changing them never refuses a rerun)."""

    build: Callable[[DepthConfig], DepthMethod]
    keys: tuple[str, ...] = ()


def _build_mvster(cfg: DepthConfig) -> DepthMethod:
    from .mvster import DepthPredictor

    return DepthPredictor.from_weights(cfg.weights, device=cfg.device, max_image_size=cfg.max_image_size,
                                       **cfg.refine_options("mvster"))


def _build_planesweep(cfg: DepthConfig) -> DepthMethod:
    from ...photometric.sweep import PlaneSweepConfig
    from .planesweep import PlaneSweepPredictor

    return PlaneSweepPredictor(PlaneSweepConfig(num_planes=cfg.planes), device=cfg.device,
                               max_image_size=cfg.max_image_size, **cfg.refine_options("planesweep"))


METHODS: dict[str, MethodSpec] = {
    "mvster": MethodSpec(_build_mvster, keys=("weights", *METHOD_REFINE_KEYS["mvster"])),
    "planesweep": MethodSpec(_build_planesweep, keys=("planes", *METHOD_REFINE_KEYS["planesweep"])),
}
_METHOD_KEYS = {k for spec in METHODS.values() for k in spec.keys}

# Keys that do not change the depth maps: a rerun with another value resumes instead of refusing.
VOLATILE = ("device", "memory_limit_gb", "image_cache", "num_threads", "previews", "preview_size",
            "executor", "ray_address", "ray_workers", "ray_threads", "ray_gpus", "ray_retries")


def available_memory_bytes(device: str) -> int:
    """Memory available now for inference: free GPU memory on CUDA, else MemAvailable from /proc/meminfo."""
    if device.startswith("cuda"):
        import torch

        free, _ = torch.cuda.mem_get_info()
        return int(free)
    try:
        for line in open("/proc/meminfo", encoding="ascii"):
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    import os

    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))


def check_memory(predictor: DepthMethod, height: int, width: int, num_views: int, limit_bytes: int) -> int:
    """Estimated peak bytes for the largest image; a clear error with a size that fits when over the limit."""
    need = int(predictor.estimate_memory(height, width, num_views))
    if need <= limit_bytes:
        return need
    size = predictor.max_image_size
    fits = None
    while size > 64:
        size -= 64
        saved = predictor.max_image_size
        predictor.max_image_size = size
        try:
            if predictor.estimate_memory(height, width, num_views) <= limit_bytes:
                fits = size
                break
        except Exception:  # noqa: BLE001 - a size too small for the photo: stop searching
            break
        finally:
            predictor.max_image_size = saved
    hint = f"rerun with --max-image-size {fits}" if fits else "free memory or use a machine with more memory"
    raise InputError(f"depth inference at max image size {predictor.max_image_size} needs about "
                     f"{need / 1e9:.1f} GB but only {limit_bytes / 1e9:.1f} GB are available; {hint}")


def load_image(ws: Workspace, cam: PinholeCamera, method: DepthMethod) -> tuple[np.ndarray, np.ndarray]:
    """An undistorted image [h,w,3] RGB uint8 at the method's working size, with its K [3,3] there."""
    path = ws.images_dir / cam.name
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read image {path}; the depth stage reads the undistorted images in "
                         f"{ws.images_dir}")
    if img.shape[:2] != (cam.height, cam.width):
        raise InputError(f"image {path} is {img.shape[1]}x{img.shape[0]} but its camera is "
                         f"{cam.width}x{cam.height}; images and sparse model do not match")
    h, w = method.working_size(cam.height, cam.width)
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if (h, w) != img.shape[:2]:
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return img, cam.K_at(h, w)


def colorize(values: np.ndarray, lo: float, hi: float, max_side: int, colormap: int) -> bytes:
    """PNG bytes of a [h,w] map mapped to a colour map over [lo, hi]; invalid (<= 0) pixels black."""
    valid = np.isfinite(values) & (values > 0)
    t = np.clip((values - lo) / max(hi - lo, 1e-12), 0, 1)
    img = cv2.applyColorMap((t * 255).astype(np.uint8), colormap)
    img[~valid] = 0
    scale = max_side / max(img.shape[:2])
    if scale < 1:
        img = cv2.resize(img, (max(1, round(img.shape[1] * scale)), max(1, round(img.shape[0] * scale))),
                         interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise StageError("could not encode a depth preview")
    return buf.tobytes()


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
            "the shipped MVSTER weights with the photometric refinement give the better cloud, in about " \
            "half the plane sweep's time (README \"Weights\"); --depth-method planesweep runs the classical one"
        logger.info("depth: method auto -> %s (%s)", cfg.chosen_method, why)
    return {"method": method if method is not None else METHODS[cfg.chosen_method].build(cfg)}


def _sources(name: str, listed: list[str], cameras: dict, num_views: int, notes: list[str]) -> list[str]:
    """The first num_views - 1 listed sources with a camera (fewer when fewer exist)."""
    sources = [s for s in listed if s in cameras][: num_views - 1]
    if sources and len(sources) < num_views - 1:
        notes.append(f"{name}: {len(sources)} source(s) for {num_views - 1}")
    return sources


def _write_maps(ws: Workspace, cfg: DepthConfig, name: str, depth: np.ndarray, conf: np.ndarray,
                depth_range: tuple[float, float]) -> None:
    # the depth map last: it marks the image done on resume, so a run killed in between redoes the image
    # instead of leaving it without its confidence or previews
    if cfg.previews:
        write_bytes_atomic(ws.depth_preview_path(name),
                           colorize(depth, *depth_range, cfg.preview_size, cv2.COLORMAP_TURBO))
        write_bytes_atomic(ws.conf_preview_path(name),
                           colorize(np.where(depth > 0, conf, 0), 0.0, 1.0, cfg.preview_size, cv2.COLORMAP_VIRIDIS))
    save_map(ws.conf_path(name), conf)
    save_map(ws.depth_path(name), depth)


def predict_image(method: DepthMethod, name: str, views: dict, cameras: dict[str, PinholeCamera],
                  images: LRUCache, num_views: int, notes: list[str]
                  ) -> tuple[np.ndarray, np.ndarray, list[str]] | None:
    """Depth [h,w] and confidence [h,w] float32 of image ``name`` (0 = no depth; confidence 0 there)
    with its first ``num_views - 1`` sources, and those sources; None (with a note) when it has none.

    images: a cache whose ``get(name)`` gives (image [h,w,3] uint8 RGB, K [3,3]) at the working size.
    """
    info = views[name]
    sources = _sources(name, info.sources, cameras, num_views, notes)
    if not sources:
        notes.append(f"{name}: no source view with a camera; no depth map")
        return None
    items = [images.get(n) for n in [name, *sources]]
    poses = np.stack([cameras[n].cam_from_world for n in [name, *sources]])
    res = method.predict([img for img, _ in items], np.stack([K for _, K in items]), poses,
                         info.depth_min, info.depth_max)
    depth = np.where(np.isfinite(res.depth) & (res.depth > 0), res.depth, 0).astype(np.float32)
    conf = np.where(depth > 0, np.nan_to_num(res.confidence, nan=0.0), 0).astype(np.float32)
    return depth, conf, sources


def compute_image(ws: Workspace, cfg: DepthConfig, method: DepthMethod, name: str, views: dict,
                  cameras: dict[str, PinholeCamera], images: LRUCache) -> tuple[dict[str, Any] | None, list[str]]:
    """Depth and confidence maps of image ``name``, written atomically to ``ws``: the work of one image,
    the same for every executor.

    views: {name: ViewInfo} of ``OUT/views/pairs.json``; cameras: {name: PinholeCamera}; images: a cache
    whose ``get(name)`` gives (image [h,w,3] uint8 RGB, K [3,3]) at the working size (:func:`load_image`).
    Returns (the image's entry of the summary, or None when it has no usable source view; notes).
    """
    notes: list[str] = []
    info = views[name]
    t0 = time.perf_counter()
    maps = predict_image(method, name, views, cameras, images, cfg.num_views, notes)
    if maps is None:
        return None, notes
    depth, conf, sources = maps
    _write_maps(ws, cfg, name, depth, conf, (info.depth_min, info.depth_max))
    dt = time.perf_counter() - t0
    return {"size": [int(depth.shape[0]), int(depth.shape[1])], "sources": sources,
            "depth_min": info.depth_min, "depth_max": info.depth_max,
            "mean_confidence": float(conf[depth > 0].mean()) if (depth > 0).any() else 0.0,
            "valid_fraction": float((depth > 0).mean()), "seconds": round(dt, 3)}, notes


def remove_partial_files(ws: Workspace) -> int:
    """Remove the temporary files of map writes that were killed before their rename (atomic writes:
    the maps themselves are never partial); returns how many. Only while no depth run writes here."""
    gone = 0
    if ws.depth_dir.is_dir():
        for path in ws.depth_dir.glob(".*.tmp"):
            path.unlink(missing_ok=True)
            gone += 1
    return gone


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

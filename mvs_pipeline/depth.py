"""Stage ``depth``: one MVSTER depth + confidence map per image, ``OUT/depth/<stem>.depth.npy`` /
``<stem>.conf.npy`` (float32 at the network's working resolution, 0 = invalid), plus small
colour-mapped previews ``<stem>.depth.png`` / ``<stem>.conf.png``.

Per reference image: its ranked source views and depth range from ``OUT/views/pairs.json``; the
first ``num_views - 1`` sources are used (the first repeated when fewer exist, as the official
code does). Images are read once, downscaled to the working size, and kept in a small LRU cache;
finished images are skipped on a rerun (resume). A working size whose estimated peak memory does not
fit is refused up front with a suggested ``--max-image-size``.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np

from .config import to_dict
from .errors import InputError, StageError
from .io.atomic import write_bytes_atomic
from .io.colmap import PinholeCamera, read_sparse_model
from .io.depthmap import save_map
from .io.views import read_views
from .log import StageTimer, logger, progress
from .workspace import Workspace


@dataclass
class DepthConfig:
    num_views: int = 5
    """Views per depth map including the reference (paper: 5); the best num_views - 1 sources are used."""
    max_image_size: int = 1152
    """Longest side of the working resolution (each side then floored to a multiple of 64)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Inference device: 'auto' uses a CUDA GPU when present."""
    weights: str | None = None
    """MVSTER checkpoint (official or mvs_pipeline format); None = the weights shipped in the package."""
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
    method: Literal["mvster", "planesweep"] = "mvster"
    """'mvster' (the network, default) or 'planesweep': the classical NCC plane sweep of
    mvs_pipeline.baseline, a fallback that needs no weights (slower, no learned prior)."""
    planes: int = 96
    """Inverse-depth planes of the plane sweep (method 'planesweep' only)."""

    def __post_init__(self) -> None:
        if self.num_views < 2:
            raise ValueError(f"num_views must be >= 2 (a reference and a source), got {self.num_views}")
        if self.max_image_size < 64:
            raise ValueError(f"max_image_size must be >= 64, got {self.max_image_size}")


# Keys that do not change the depth maps: a rerun with another value resumes instead of refusing.
_IGNORED = ("device", "memory_limit_gb", "image_cache", "num_threads", "previews", "preview_size")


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


def check_memory(predictor, height: int, width: int, num_views: int, limit_bytes: int) -> int:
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


class _ImageCache:
    """LRU of images resized to the working size, with K scaled to match."""

    def __init__(self, ws: Workspace, cameras: dict[str, PinholeCamera], predictor, size: int) -> None:
        self.ws, self.cameras, self.predictor, self.size = ws, cameras, predictor, max(2, size)
        self._items: OrderedDict[str, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def get(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name in self._items:
            self._items.move_to_end(name)
            return self._items[name]
        path = self.ws.images_dir / name
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"cannot read image {path}; the depth stage reads the undistorted images in "
                             f"{self.ws.images_dir}")
        cam = self.cameras[name]
        if img.shape[:2] != (cam.height, cam.width):
            raise InputError(f"image {path} is {img.shape[1]}x{img.shape[0]} but its camera is "
                             f"{cam.width}x{cam.height}; images and sparse model do not match")
        h, w = self.predictor.working_size(cam.height, cam.width)
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if (h, w) != img.shape[:2]:
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        K = cam.K.copy()
        K[0] *= w / cam.width
        K[1] *= h / cam.height
        self._items[name] = (img, K)
        if len(self._items) > self.size:
            self._items.popitem(last=False)
        return self._items[name]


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


def _load_predictor(cfg: DepthConfig):
    if cfg.method == "planesweep":
        from .baseline.plane_sweep import PlaneSweepConfig
        from .baseline.predictor import PlaneSweepPredictor

        return PlaneSweepPredictor(PlaneSweepConfig(num_planes=cfg.planes), device=cfg.device,
                                   max_image_size=cfg.max_image_size)
    from .models.predictor import DepthPredictor

    return DepthPredictor.from_weights(cfg.weights, device=cfg.device, max_image_size=cfg.max_image_size)


def run(ws: Workspace, cfg: DepthConfig | None = None, overwrite: bool = False, predictor=None) -> dict[str, Any]:
    """Depth and confidence maps for every image with views in ``ws``; returns the summary.

    ``predictor`` (a :class:`~mvs_pipeline.models.predictor.DepthPredictor` or anything with the same
    ``predict`` / ``working_size`` / ``estimate_memory`` / ``max_image_size``) replaces the one built
    from ``cfg.weights`` (tests inject a randomly initialised model this way).
    """
    cfg = cfg or DepthConfig()
    resolved = to_dict(cfg)
    if predictor is None and not ws.is_done("depth"):
        # load the weights before the config is recorded: a missing or bad --weights must not lock
        # the stage to a config that never produced anything
        predictor = _load_predictor(cfg)
    restart = ws.claim_stage("depth", resolved, overwrite, ignore_keys=_IGNORED)
    if restart:
        _clear_outputs(ws)
    logger.info("depth: config %s", resolved)
    with StageTimer() as timer:
        model = read_sparse_model(ws.sparse_dir, with_points=False)
        views = read_views(ws.pairs_json_path)
        names = [n for n in views if n in model.cameras]
        if not names:
            raise InputError(f"no image of {ws.pairs_json_path} has a camera in {ws.sparse_dir}; rerun sfm and views")
        todo = [n for n in names if not (ws.depth_path(n).is_file() and ws.conf_path(n).is_file())]
        if not todo and ws.is_done("depth"):
            logger.info("depth: all %d depth maps exist; nothing to do", len(names))
            return ws.read_summary("depth") or {}
        need, (h, w), device = 0, (0, 0), str(getattr(predictor, "device", cfg.device))
        if todo:
            if predictor is None:
                predictor = _load_predictor(cfg)
            if cfg.num_threads > 0:
                import torch

                torch.set_num_threads(cfg.num_threads)
            device = str(getattr(predictor, "device", "cpu"))
            limit = int(cfg.memory_limit_gb * 1e9) if cfg.memory_limit_gb > 0 else \
                int(0.85 * available_memory_bytes(device))
            biggest = max((model.cameras[n] for n in todo), key=lambda c: c.width * c.height)
            need = check_memory(predictor, biggest.height, biggest.width, cfg.num_views, limit)
            h, w = predictor.working_size(biggest.height, biggest.width)
            logger.info("depth: %d images (%d to do), working size up to %dx%d, %d views, est. peak %.1f GB on %s",
                        len(names), len(todo), w, h, cfg.num_views, need / 1e9, device)
        cache = _ImageCache(ws, model.cameras, predictor, cfg.image_cache)
        notes: list[str] = []
        per_image: dict[str, dict[str, Any]] = {}
        prev = ws.read_summary("depth") or {}
        per_image.update({k: v for k, v in prev.get("images", {}).items() if k in names and k not in todo})
        for name in progress(todo, desc="depth"):
            info = views[name]
            sources = [s for s in info.sources if s in model.cameras][: cfg.num_views - 1]
            if not sources:
                notes.append(f"{name}: no source view with a camera; no depth map")
                continue
            if len(sources) < cfg.num_views - 1:
                notes.append(f"{name}: {len(sources)} source(s) for {cfg.num_views - 1}; the first is repeated")
                sources = sources + [sources[0]] * (cfg.num_views - 1 - len(sources))
            t0 = time.perf_counter()
            ref_img, ref_K = cache.get(name)
            items = [(ref_img, ref_K)] + [cache.get(s) for s in sources]
            images = [img for img, _ in items]
            Ks = np.stack([K for _, K in items])
            poses = np.stack([model.cameras[n].cam_from_world for n in [name, *sources]])
            res = predictor.predict(images, Ks, poses, info.depth_min, info.depth_max)
            depth = np.where(np.isfinite(res.depth) & (res.depth > 0), res.depth, 0).astype(np.float32)
            conf = np.where(depth > 0, np.nan_to_num(res.confidence, nan=0.0), 0).astype(np.float32)
            # confidence first: a depth map without its confidence is not 'done' on resume
            save_map(ws.conf_path(name), conf)
            save_map(ws.depth_path(name), depth)
            if cfg.previews:
                write_bytes_atomic(ws.depth_preview_path(name),
                                   colorize(depth, info.depth_min, info.depth_max, cfg.preview_size,
                                            cv2.COLORMAP_TURBO))
                write_bytes_atomic(ws.conf_preview_path(name),
                                   colorize(np.where(depth > 0, conf, 0), 0.0, 1.0, cfg.preview_size,
                                            cv2.COLORMAP_VIRIDIS))
            dt = time.perf_counter() - t0
            per_image[name] = {"size": [int(depth.shape[0]), int(depth.shape[1])], "sources": sources,
                               "depth_min": info.depth_min, "depth_max": info.depth_max,
                               "mean_confidence": float(conf[depth > 0].mean()) if (depth > 0).any() else 0.0,
                               "valid_fraction": float((depth > 0).mean()), "seconds": round(dt, 3)}
            logger.info("depth: %s %dx%d range [%.4g, %.4g] with %s: mean conf %.2f, %.1f s", name,
                        depth.shape[1], depth.shape[0], info.depth_min, info.depth_max, ", ".join(sources),
                        per_image[name]["mean_confidence"], dt)
        for note in notes:
            logger.info("depth: note: %s", note)
        done = [n for n in names if ws.depth_path(n).is_file()]
        if not done:
            raise StageError("the depth stage produced no depth map (no image has a usable source view)")
    summary = {"images": per_image, "num_images": len(done), "computed": len(todo), "resumed": len(names) - len(todo),
               "num_views": cfg.num_views, "working_size_max": [h, w], "estimated_peak_gb": round(need / 1e9, 2),
               "device": device, "method": cfg.method,
               "weights": (cfg.weights or "default") if cfg.method == "mvster" else None, "notes": notes,
               "timing": timer.as_dict()}
    ws.write_summary("depth", summary)
    return summary

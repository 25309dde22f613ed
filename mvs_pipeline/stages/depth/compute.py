"""The depth stage's work on one image, the same for every executor (this process or a Ray worker):
read its views at the method's working size, predict, write the maps atomically."""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np

from ...errors import InputError, StageError
from ...geometry.intrinsics import PinholeCamera
from ...io.atomic import write_bytes_atomic
from ...io.depthmap import save_map
from ...io.masks import dilate_mask, load_mask
from ...runtime.lru import LRUCache
from ...workspace import Workspace
from .config import DepthConfig
from .method import DepthMethod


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


def mask_region(ws: Workspace, cam: PinholeCamera, size: tuple[int, int], margin: float) -> np.ndarray | None:
    """Where the depth of image ``cam.name`` is computed: its object mask (``--masks``) at the working
    ``size`` (h, w), dilated by ``margin`` of the image diagonal; None without masks."""
    if not ws.has_masks:
        return None
    path = ws.mask_path(cam.name)
    if not path.is_file():
        raise InputError(f"no mask {path} for image {cam.name} although the sfm stage staged masks; rerun sfm "
                         "with --overwrite")
    radius = round(margin * float(np.hypot(*size)))
    return dilate_mask(load_mask(path, size), radius)


def predict_image(method: DepthMethod, name: str, views: dict, cameras: dict[str, PinholeCamera],
                  images: LRUCache, num_views: int, notes: list[str], region: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, list[str]] | None:
    """Depth [h,w] and confidence [h,w] float32 of image ``name`` (0 = no depth; confidence 0 there)
    with its first ``num_views - 1`` sources, and those sources; None (with a note) when it has none.

    images: a cache whose ``get(name)`` gives (image [h,w,3] uint8 RGB, K [3,3]) at the working size;
    region [h,w] bool: where depth is computed (None: everywhere).
    """
    info = views[name]
    sources = _sources(name, info.sources, cameras, num_views, notes)
    if not sources:
        notes.append(f"{name}: no source view with a camera; no depth map")
        return None
    items = [images.get(n) for n in [name, *sources]]
    poses = np.stack([cameras[n].cam_from_world for n in [name, *sources]])
    extra = {"region": region} if region is not None else {}
    res = method.predict([img for img, _ in items], np.stack([K for _, K in items]), poses,
                         info.depth_min, info.depth_max, **extra)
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
    region = mask_region(ws, cameras[name], method.working_size(cameras[name].height, cameras[name].width),
                         cfg.mask_margin)
    if region is not None and not region.any():
        notes.append(f"{name}: its mask keeps nothing; no depth map")
        return None, notes
    maps = predict_image(method, name, views, cameras, images, cfg.num_views, notes, region)
    if maps is None:
        return None, notes
    depth, conf, sources = maps
    _write_maps(ws, cfg, name, depth, conf, (info.depth_min, info.depth_max))
    dt = time.perf_counter() - t0
    return {"size": [int(depth.shape[0]), int(depth.shape[1])], "sources": sources,
            "depth_min": info.depth_min, "depth_max": info.depth_max,
            "mean_confidence": float(conf[depth > 0].mean()) if (depth > 0).any() else 0.0,
            "valid_fraction": float((depth > 0).mean()), "seconds": round(dt, 3),
            **({"region_fraction": round(float(region.mean()), 4)} if region is not None else {})}, notes


def remove_partial_files(ws: Workspace) -> int:
    """Remove the temporary files of map writes that were killed before their rename (atomic writes:
    the maps themselves are never partial); returns how many. Only while no depth run writes here."""
    gone = 0
    if ws.depth_dir.is_dir():
        for path in ws.depth_dir.glob(".*.tmp"):
            path.unlink(missing_ok=True)
            gone += 1
    return gone

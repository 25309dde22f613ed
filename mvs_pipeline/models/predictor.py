"""DepthPredictor: run MVSTER on photos of any size (resize to multiples of 64, rescale K).

Shape key: V views (reference first), H, W photo size, h, w working size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError, MVSError
from ..runtime import reuse_freed_memory
from .mvster import MVSTER, SIZE_MULTIPLE

# Peak-memory model of inference (float32, fast path, CPU): peak RSS of the whole process =
# base + h*w*(per_pixel + per_view_pixel*V), fitted by bench/bench_memory.py to fresh-process
# measurements at 256x320 and 512x640 with 3 and 5 views (274 MB, 904 B, 67 B), rounded up ~5%.
_MEM_BASE = 290e6
_MEM_PER_PIXEL = 950.0
_MEM_PER_VIEW_PIXEL = 75.0


@dataclass
class DepthPrediction:
    """Depth of the reference view at the working resolution.

    depth [h,w] float32, confidence [h,w] float32 (stage-4 max probability), K [3,3] float64
    (reference intrinsics at (h, w)), size (h, w), photo_size (H, W) of the reference photo.
    """

    depth: np.ndarray
    confidence: np.ndarray
    K: np.ndarray
    size: tuple[int, int]
    photo_size: tuple[int, int]


def resolve_device(device: str | torch.device) -> torch.device:
    """"auto" -> cuda when available, else cpu; "cuda" without a GPU is a clear error."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise MVSError("device 'cuda' requested but no CUDA GPU is available; use --device cpu or auto")
    if device != "cpu" and not device.startswith("cuda"):
        raise MVSError(f"unknown device {device!r}; use auto, cpu or cuda")
    return torch.device(device)


def working_size(height: int, width: int, max_image_size: int) -> tuple[int, int]:
    """Largest (h, w) multiples of 64 with the photo's aspect, longest side <= max_image_size.

    Each axis is floored to a multiple of 64 after uniform scaling (so the aspect can change
    slightly; K is rescaled per axis), like the official test loader.

    >>> working_size(1200, 1600, 1600)
    (1152, 1600)
    """
    if max_image_size < SIZE_MULTIPLE:
        raise MVSError(f"max_image_size must be at least {SIZE_MULTIPLE}, got {max_image_size}")
    scale = min(1.0, max_image_size / max(height, width))
    h = int(math.floor(height * scale / SIZE_MULTIPLE)) * SIZE_MULTIPLE
    w = int(math.floor(width * scale / SIZE_MULTIPLE)) * SIZE_MULTIPLE
    if h < SIZE_MULTIPLE or w < SIZE_MULTIPLE:
        raise InputError(f"photo {width}x{height} is too small for MVSTER at max size {max_image_size} "
                         f"(each side must reach {SIZE_MULTIPLE} px); use larger photos or a larger max size")
    return h, w


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K [3,3] for an image resized by (sx, sy): fx, cx scale with sx; fy, cy with sy."""
    K = np.array(K, dtype=np.float64, copy=True)
    K[0, :] *= sx
    K[1, :] *= sy
    return K


class DepthPredictor:
    """Runs an MVSTER on one reference view plus sources; resizing, device and precision handled here."""

    def __init__(self, model: MVSTER, device: str | torch.device = "auto", max_image_size: int = 1152,
                 autocast: bool = False):
        self.device = resolve_device(device)
        if self.device.type == "cpu":
            reuse_freed_memory()
        self.model = model.to(self.device).eval()
        self.max_image_size = int(max_image_size)
        self.autocast = bool(autocast) and self.device.type == "cuda"
        self.info: dict = {}

    @classmethod
    def from_weights(cls, path: Path | str | None = None, device: str | torch.device = "auto",
                     max_image_size: int = 1152, autocast: bool = False, **overrides) -> DepthPredictor:
        """Predictor from a checkpoint; ``None`` = the weights shipped in the package."""
        from .checkpoint import DEFAULT_WEIGHTS, load_checkpoint

        if path is None:
            if not DEFAULT_WEIGHTS.is_file():
                raise MVSError(f"no default MVSTER weights are shipped ({DEFAULT_WEIGHTS} is missing); "
                               "pass --weights PATH (an official or mvs_pipeline checkpoint) or run "
                               "`mvs-recon train` first")
            path = DEFAULT_WEIGHTS
        model, info = load_checkpoint(path, **overrides)
        pred = cls(model, device=device, max_image_size=max_image_size, autocast=autocast)
        pred.info = info
        return pred

    def working_size(self, height: int, width: int) -> tuple[int, int]:
        return working_size(height, width, self.max_image_size)

    def estimate_memory(self, height: int, width: int, num_views: int) -> int:
        """Estimated peak resident bytes of :meth:`predict` for a photo size and view count (CPU model)."""
        h, w = self.working_size(height, width)
        return int(_MEM_BASE + h * w * (_MEM_PER_PIXEL + _MEM_PER_VIEW_PIXEL * num_views))

    def _prepare(self, images, K: np.ndarray, size: tuple[int, int]) -> tuple[torch.Tensor, np.ndarray]:
        h, w = size
        tensors, Ks = [], []
        for v, img in enumerate(images):
            img = np.asarray(img)
            if img.ndim != 3 or img.shape[2] != 3:
                raise InputError(f"view {v}: expected an [H,W,3] RGB image, got shape {img.shape}")
            H, W = img.shape[:2]
            t = torch.from_numpy(np.ascontiguousarray(img)).to(self.device)
            t = t.permute(2, 0, 1)[None].float()
            if img.dtype == np.uint8:
                t = t / 255.0
            if (H, W) != (h, w):
                t = F.interpolate(t, size=(h, w), mode="bilinear", align_corners=False,
                                  antialias=(h < H or w < W))
            tensors.append(t.clamp_(0.0, 1.0))
            Ks.append(scale_intrinsics(K[v], w / W, h / H))
        return torch.cat(tensors, 0)[None], np.stack(Ks)

    def predict(self, images, K, cam_from_world, depth_min: float, depth_max: float) -> DepthPrediction:
        """Depth and confidence of view 0.

        images [V,H,W,3] uint8 (or float in [0,1]; a list of differently sized [H_i,W_i,3] works),
        K [V,3,3] at each photo's resolution, cam_from_world [V,4,4], depth range (same units as poses).
        """
        K = np.asarray(K, dtype=np.float64)
        cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
        V = len(images)
        if V < 2:
            raise InputError("depth prediction needs a reference view and at least one source view")
        if K.shape != (V, 3, 3) or cam_from_world.shape != (V, 4, 4):
            raise InputError(f"need K [V,3,3] and cam_from_world [V,4,4] for V={V} views, got "
                             f"{K.shape} and {cam_from_world.shape}")
        if not (0 < depth_min < depth_max) or not math.isfinite(depth_max):
            raise InputError(f"invalid depth range [{depth_min}, {depth_max}]; need 0 < min < max")
        H, W = np.asarray(images[0]).shape[:2]
        size = self.working_size(H, W)
        with torch.inference_mode():
            imgs, Ks = self._prepare(images, K, size)
            dev = self.device
            args = (imgs, torch.from_numpy(Ks).float().to(dev)[None],
                    torch.from_numpy(cam_from_world).float().to(dev)[None],
                    torch.tensor([depth_min], dtype=torch.float32, device=dev),
                    torch.tensor([depth_max], dtype=torch.float32, device=dev))
            if self.autocast:
                with torch.autocast("cuda", dtype=torch.float16):
                    out = self.model(*args)
            else:
                out = self.model(*args)
            depth = out["depth"][0].float().cpu().numpy()
            conf = out["confidence"][0].float().cpu().numpy()
        return DepthPrediction(depth=depth.astype(np.float32), confidence=conf.astype(np.float32), K=Ks[0],
                               size=size, photo_size=(H, W))

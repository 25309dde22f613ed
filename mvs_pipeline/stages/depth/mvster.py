"""DepthPredictor: MVSTER as a depth method (mvs_pipeline.stages.depth.method.DepthMethod) on photos of any
size: downscaled to the working size (longest side <= max_image_size, K rescaled), zero-padded at the
bottom and right to multiples of 64 for the network (K unchanged) and the maps cropped back.

With ``refine`` > 0 the network's depth is then refined photometrically (R-MVSNet refines its depth
maps in the same spirit): per pixel, ``refine_steps`` hypotheses within +-``refine`` (relative, in
inverse depth) of the network's depth are scored by the plane sweep's NCC and the best one, refined by
a parabola, is the depth; then ``refine_rounds`` rounds of neighbour propagation and a narrower search
(:func:`~mvs_pipeline.photometric.refinement.photometric_refine`). With ``refine_sweep`` > 0 a plane sweep
of that many planes at half the size is a second start of the first search, so regions the network got
wrong by more than the search and the propagation reach are found again. The confidence is then the
final NCC clamped to [0, 1], as the plane sweep's: a measured photo-consistency, where the network's own
stage-4 probability (``refine`` = 0) is not calibrated.

Shape key: V views (reference first), H, W photo size, h, w working size.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ...errors import MVSError
from ...models.mvster import MVSTER, SIZE_MULTIPLE
from ...photometric.refinement import Refinement
from ...runtime.process import reuse_freed_memory
from .method import (
    DepthPrediction,
    check_views,
    pad_views,
    padded_size,
    prepare_views,
    region_tensor,
    resolve_device,
    working_size,
)

__all__ = ["DepthPrediction", "DepthPredictor", "resolve_device", "working_size"]

# Peak-memory model of inference (float32, fast path, CPU): peak RSS of the whole process =
# base + h*w*(per_pixel + per_view_pixel*V), fitted by bench/bench_memory.py to fresh-process
# measurements at 256x320 and 512x640 with 3 and 5 views (274 MB, 904 B, 67 B), rounded up ~5%.
_MEM_BASE = 290e6
_MEM_PER_PIXEL = 950.0
_MEM_PER_VIEW_PIXEL = 75.0


class DepthPredictor:
    """Runs an MVSTER on one reference view plus sources; resizing, device and precision handled here."""

    def __init__(self, model: MVSTER, device: str | torch.device = "auto", max_image_size: int = 1152,
                 autocast: bool = False, refinement: Refinement | None = None):
        self.refinement = refinement if refinement is not None else Refinement()
        self.device = resolve_device(device)
        if self.device.type == "cpu":
            reuse_freed_memory()
        self.model = model.to(self.device).eval()
        self.max_image_size = int(max_image_size)
        self.autocast = bool(autocast) and self.device.type == "cuda"
        self.info: dict = {"method": "mvster"}

    @classmethod
    def from_weights(cls, path: Path | str | None = None, device: str | torch.device = "auto",
                     max_image_size: int = 1152, autocast: bool = False, refinement: Refinement | None = None,
                     **overrides) -> DepthPredictor:
        """Predictor from a checkpoint; ``None`` = the weights shipped in the package."""
        from ...models.checkpoint import DEFAULT_WEIGHTS, load_checkpoint

        if path is None:
            if not DEFAULT_WEIGHTS.is_file():
                raise MVSError(f"no default MVSTER weights are shipped ({DEFAULT_WEIGHTS} is missing); "
                               "pass --weights PATH (an official or mvs_pipeline checkpoint) or run "
                               "`mvs-recon train` first")
            path = DEFAULT_WEIGHTS
        model, info = load_checkpoint(path, **overrides)
        pred = cls(model, device=device, max_image_size=max_image_size, autocast=autocast, refinement=refinement)
        pred.info = {"method": "mvster", **info, **pred.refinement.info}
        return pred

    def working_size(self, height: int, width: int) -> tuple[int, int]:
        return working_size(height, width, self.max_image_size)

    def estimate_memory(self, height: int, width: int, num_views: int) -> int:
        """Estimated peak resident bytes of :meth:`predict` for a photo size and view count (CPU model)."""
        h, w = padded_size(*self.working_size(height, width), SIZE_MULTIPLE)
        network = _MEM_BASE + h * w * (_MEM_PER_PIXEL + _MEM_PER_VIEW_PIXEL * num_views)
        if not self.refinement:
            return int(network)
        # the refinement runs after the network's volumes are freed: NCC of one hypothesis chunk
        refine = _MEM_BASE + h * w * self.refinement.bytes_per_pixel(num_views)
        return int(max(network, refine))

    def predict(self, images, K, cam_from_world, depth_min: float, depth_max: float,
                region: np.ndarray | None = None) -> DepthPrediction:
        """Depth and confidence of view 0.

        images [V,H,W,3] uint8 (or float in [0,1]; a list of differently sized [H_i,W_i,3] works),
        K [V,3,3] at each photo's resolution, cam_from_world [V,4,4], depth range (same units as poses);
        region [h,w] bool at the working size: depth only there. The network sees the whole image (its
        views must share one size); the refinement skips what lies outside.
        """
        K, cam_from_world = check_views(images, K, cam_from_world, depth_min, depth_max)
        H, W = np.asarray(images[0]).shape[:2]
        size = h, w = self.working_size(H, W)
        with torch.inference_mode():
            imgs, Ks = prepare_views(images, K, size, self.device)
            dev = self.device
            keep = region_tensor(region, size, dev)
            K_t = torch.from_numpy(Ks).float().to(dev)
            T_t = torch.from_numpy(cam_from_world).float().to(dev)
            args = (pad_views(imgs, SIZE_MULTIPLE), K_t[None], T_t[None],
                    torch.tensor([depth_min], dtype=torch.float32, device=dev),
                    torch.tensor([depth_max], dtype=torch.float32, device=dev))
            if self.autocast:
                with torch.autocast("cuda", dtype=torch.float16):
                    out = self.model(*args)
            else:
                out = self.model(*args)
            if self.refinement:
                d, score = self.refinement(imgs[0], K_t, T_t, out["depth"][0, :h, :w].float(),
                                           depth_range=(depth_min, depth_max), region=keep)
                del out
                depth, conf = d.cpu().numpy(), score.clamp(0, 1).cpu().numpy()
            else:
                depth = out["depth"][0, :h, :w].float().cpu().numpy()
                conf = out["confidence"][0, :h, :w].float().cpu().numpy()
                if keep is not None:
                    outside = ~keep.cpu().numpy()
                    depth[outside], conf[outside] = 0.0, 0.0
        return DepthPrediction(depth=depth.astype(np.float32), confidence=conf.astype(np.float32), K=Ks[0],
                               size=size, photo_size=(H, W))

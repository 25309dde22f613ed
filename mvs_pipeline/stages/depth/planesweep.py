"""The NCC plane sweep as a depth method (``depth.method: planesweep``).

A classical estimator for the depth stage: same inputs, working size and outputs as MVSTER's
:class:`~mvs_pipeline.stages.depth.mvster.DepthPredictor`, no learned weights. Confidence is the best
NCC score clamped to [0, 1], so the fuse stage's photometric threshold reads "NCC above c". With
``refine`` > 0 its depth is refined as MVSTER's is
(:func:`~mvs_pipeline.photometric.refinement.photometric_refine`: a local search, then rounds of neighbour
propagation), and the confidence is the NCC after it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from ...photometric.ncc import ncc_bytes_per_pixel
from ...photometric.refinement import Refinement, grow_region
from ...photometric.sweep import PlaneSweepConfig, plane_sweep
from .method import DepthPrediction, check_views, prepare_views, region_tensor, resolve_device, working_size


class PlaneSweepPredictor:
    """Winner-take-all NCC plane sweep over ``num_planes`` inverse-depth planes, optionally refined
    (``refinement``, as :class:`~mvs_pipeline.stages.depth.mvster.DepthPredictor`'s), the refinement
    scoring with the sweep's own NCC options."""

    def __init__(self, cfg: PlaneSweepConfig | None = None, device: str | torch.device = "auto",
                 max_image_size: int = 1152, refinement: Refinement | None = None):
        self.cfg = cfg or PlaneSweepConfig()
        self.refinement = replace(refinement if refinement is not None else Refinement(), ncc=self.cfg.ncc)
        self.device = resolve_device(device)
        self.max_image_size = int(max_image_size)
        self.info = {"method": "planesweep", "num_planes": self.cfg.num_planes, "window": self.cfg.ncc.window,
                     **self.refinement.info}

    def working_size(self, height: int, width: int) -> tuple[int, int]:
        return working_size(height, width, self.max_image_size)

    def estimate_memory(self, height: int, width: int, num_views: int) -> int:
        """Peak bytes: warped chunk of sources plus their windowed statistics (float32), and the score volume."""
        h, w = self.working_size(height, width)
        return int(300e6 + h * w * ncc_bytes_per_pixel(num_views, self.cfg.num_planes, self.cfg.ncc.chunk))

    def predict(self, images, K, cam_from_world, depth_min: float, depth_max: float,
                region: np.ndarray | None = None) -> DepthPrediction:
        """Depth and NCC confidence of view 0 (arguments as DepthMethod.predict; outside ``region`` the
        sweep and the refinement skip the pixels, depth 0)."""
        K, cam_from_world = check_views(images, K, cam_from_world, depth_min, depth_max)
        H, W = np.asarray(images[0]).shape[:2]
        size = self.working_size(H, W)
        with torch.inference_mode():
            imgs, Ks = prepare_views(images, K, size, self.device)
            K_t = torch.from_numpy(Ks).float().to(self.device)
            T_t = torch.from_numpy(cam_from_world).float().to(self.device)
            keep = region_tensor(region, size, self.device)
            worked = grow_region(keep, self.cfg.ncc.window // 2) if keep is not None else None
            out = plane_sweep(imgs[0], K_t, T_t, float(depth_min), float(depth_max), self.cfg, worked)
            depth, conf = out["depth"], out["confidence"]
            if self.refinement:
                depth, conf = self.refinement(imgs[0], K_t, T_t, depth, region=keep)
            elif keep is not None:
                depth = torch.where(keep, depth, torch.zeros_like(depth))
                conf = torch.where(keep, conf, torch.full_like(conf, -1.0))
        depth = depth.float().cpu().numpy().astype(np.float32)
        conf = conf.float().clamp(0, 1).cpu().numpy().astype(np.float32)
        return DepthPrediction(depth=depth, confidence=conf, K=Ks[0], size=size, photo_size=(H, W))

"""Classical plane-sweep stereo with windowed NCC (:mod:`mvs_pipeline.photometric.ncc`) over inverse-depth
hypotheses, winner-take-all: the ``planesweep`` depth method, and the coarse sweep that gives the
refinement its second start (:func:`coarse_plane_sweep`).

The same inputs as the learned model (reference first), the same depth range and inverse-depth
sampling, no learning. Two schedules:

* ``flat``: D fronto-parallel planes uniform in inverse depth over [depth_min, depth_max];
* ``cascade``: MVSTER's own schedule (default 8, 8, 4, 4 hypotheses, each stage subdividing the
  winning inverse-depth bin of the previous one), here all at full resolution.

Shape key: V views, D hypotheses, H, W. Vectorised torch; planes are processed in chunks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from .ncc import NCCConfig, ncc_scores, subplane_offset


@dataclass
class PlaneSweepConfig:
    """Options of the NCC plane sweep."""

    schedule: str = "flat"
    """'flat' (num_planes planes) or 'cascade' (MVSTER's per-stage hypotheses at full resolution)."""
    num_planes: int = 192
    """Planes of the flat schedule."""
    stage_planes: list[int] = field(default_factory=lambda: [8, 8, 4, 4])
    """Hypotheses per stage of the cascade schedule."""
    ncc: NCCConfig = field(default_factory=NCCConfig)
    """How each hypothesis is scored (window, best k sources, chunk)."""
    subplane: bool = True
    """Flat schedule: refine the winning plane by a parabola through its NCC and its two neighbours'
    (in inverse depth), so depth is not quantised to the plane spacing (which is several percent of the
    depth at the far end of a wide range)."""


def inverse_depth_planes(depth_min: float, depth_max: float, num: int) -> torch.Tensor:
    """[D] depths uniform in inverse depth, far to near (index 0 = depth_max), endpoints included."""
    inv = torch.linspace(1.0 / depth_max, 1.0 / depth_min, num, dtype=torch.float64)
    return (1.0 / inv).float()


@torch.no_grad()
def plane_sweep(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, depth_min: float,
                depth_max: float, cfg: PlaneSweepConfig | None = None, region: torch.Tensor | None = None
                ) -> dict[str, torch.Tensor]:
    """Winner-take-all depth of the reference view.

    images [V,3,H,W] in [0,1] (reference first), K [V,3,3], cam_from_world [V,4,4]; region [H,W] bool
    (flat schedule): only those pixels are scored (the others get the far plane and confidence -1).
    Returns ``{"depth": [H,W], "confidence": [H,W] (best NCC), "hypotheses_total": int}``.
    """
    cfg = cfg or PlaneSweepConfig()
    images, K, cam_from_world = images.float(), K.float(), cam_from_world.float()
    _, _, H, W = images.shape
    if cfg.schedule == "flat":
        planes = inverse_depth_planes(depth_min, depth_max, cfg.num_planes)
        hyp = planes[:, None, None].expand(-1, H, W)
        if region is not None:
            hyp = torch.where(region.to(hyp.device)[None], hyp, torch.zeros((), dtype=hyp.dtype))
        scores = ncc_scores(images, K, cam_from_world, hyp, cfg.ncc)
        best, idx = scores.max(0)
        if not cfg.subplane or cfg.num_planes < 3:
            return {"depth": planes[idx], "confidence": best, "hypotheses_total": cfg.num_planes}
        inv = torch.linspace(1.0 / depth_max, 1.0 / depth_min, cfg.num_planes, dtype=torch.float64)
        depth = (1.0 / (inv[idx] + subplane_offset(scores, idx).double() * (inv[1] - inv[0]))).float()
        return {"depth": depth, "confidence": best, "hypotheses_total": cfg.num_planes}
    if cfg.schedule != "cascade":
        raise ValueError(f"unknown plane-sweep schedule {cfg.schedule!r}; use flat or cascade")
    inv_lo = torch.full((H, W), 1.0 / depth_max, dtype=torch.float64)
    inv_hi = torch.full((H, W), 1.0 / depth_min, dtype=torch.float64)
    for n in cfg.stage_planes:
        steps = torch.linspace(0, 1, n, dtype=torch.float64)[:, None, None]
        inv = inv_lo[None] + (inv_hi - inv_lo)[None] * steps  # far to near
        scores = ncc_scores(images, K, cam_from_world, (1.0 / inv).float(), cfg.ncc)
        best, idx = scores.max(0)
        inv_best = inv.gather(0, idx[None])[0]
        itv = (inv_hi - inv_lo) / max(n - 1, 1)
        # stay inside the given range: the far half-bin of a wide range would reach infinite depth
        inv_lo = (inv_best - 0.5 * itv).clamp(min=1.0 / depth_max)
        inv_hi = (inv_best + 0.5 * itv).clamp(max=1.0 / depth_min)
    depth = (1.0 / inv_best).float()
    return {"depth": depth, "confidence": best, "hypotheses_total": int(sum(cfg.stage_planes))}


def downscale_views(images: torch.Tensor, K: torch.Tensor, factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(images [V,3,H//f,W//f], K [V,3,3]) at 1/``factor`` of the size: pixels area-averaged, K moved to the
    new pixel centres (x' = (x + 0.5) / f - 0.5), so a point projects to the same place in the picture.

    >>> K = torch.tensor([[[100.0, 0, 63.5], [0, 100.0, 31.5], [0, 0, 1]]])
    >>> x, K4 = downscale_views(torch.zeros(1, 3, 64, 128), K, 4)
    >>> tuple(x.shape), K4[0, 0].tolist(), K4[0, 1, 2].item()
    ((1, 3, 16, 32), [25.0, 0.0, 15.5], 7.5)
    """
    if factor < 1:
        raise ValueError(f"downscale factor must be >= 1, got {factor}")
    H, W = images.shape[-2:]
    small = F.interpolate(images, size=(H // factor, W // factor), mode="area")
    K = K.clone()
    K[:, :2, :2] /= factor
    K[:, :2, 2] = (K[:, :2, 2] + 0.5) / factor - 0.5
    return small, K


@torch.no_grad()
def coarse_plane_sweep(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, depth_min: float,
                       depth_max: float, num_planes: int, factor: int = 2, ncc: NCCConfig | None = None,
                       region: torch.Tensor | None = None) -> torch.Tensor:
    """Depth [H,W] of a flat plane sweep of ``num_planes`` planes run at 1/``factor`` of the size of
    images [V,3,H,W] (K [V,3,3], cam_from_world [V,4,4]), its inverse depth upsampled bilinearly; the
    factor is lowered where the small images would be narrower than the NCC window.

    At half the size a plane costs a quarter of a full-size one and the NCC window covers four times
    the surface, so it finds the right depth over a large surface that another start got wrong
    (:func:`~.refinement.photometric_refine`'s second start), though not its detail. With ``region``
    [H,W] bool only the small pixels that cover some of it are swept.
    """
    ncc = ncc or NCCConfig()
    H, W = images.shape[-2:]
    if H // factor < ncc.window or W // factor < ncc.window:
        factor = max(1, min(H, W) // ncc.window)
    small, Ks = downscale_views(images.float(), K.float(), factor)
    sweep = PlaneSweepConfig(schedule="flat", num_planes=num_planes, subplane=True, ncc=ncc)
    small_region = None
    if region is not None:
        small_region = F.interpolate(region[None, None].float(), size=small.shape[-2:], mode="area")[0, 0] > 0
    depth = plane_sweep(small, Ks, cam_from_world, depth_min, depth_max, sweep, small_region)["depth"]
    inv = F.interpolate((1.0 / depth)[None, None], size=(H, W), mode="bilinear", align_corners=False)[0, 0]
    return 1.0 / inv

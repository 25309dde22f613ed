"""Classical plane-sweep stereo with windowed NCC over inverse-depth hypotheses, winner-take-all.

The learned model's reference point: the same inputs (reference first), the same depth range and
inverse-depth sampling, no learning. Two schedules:

* ``flat``: D fronto-parallel planes uniform in inverse depth over [depth_min, depth_max];
* ``cascade``: MVSTER's own schedule (default 8, 8, 4, 4 hypotheses, each stage subdividing the
  winning inverse-depth bin of the previous one), here all at full resolution.

Shape key: V views, D hypotheses, H, W. Vectorised torch; planes are processed in chunks.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F

from ..geometry import pixel_grid


@dataclass
class PlaneSweepConfig:
    """Options of the NCC plane-sweep baseline."""

    schedule: str = "flat"
    """'flat' (num_planes planes) or 'cascade' (MVSTER's per-stage hypotheses at full resolution)."""
    num_planes: int = 192
    """Planes of the flat schedule."""
    stage_planes: list[int] = field(default_factory=lambda: [8, 8, 4, 4])
    """Hypotheses per stage of the cascade schedule."""
    window: int = 7
    """NCC window side (odd)."""
    top_k: int = 2
    """Average the best k source views per pixel and hypothesis (occlusion robustness)."""
    chunk: int = 16
    """Hypotheses warped at once (memory vs speed)."""
    subplane: bool = True
    """Flat schedule: refine the winning plane by a parabola through its NCC and its two neighbours'
    (in inverse depth), so depth is not quantised to the plane spacing (which is several percent of the
    depth at the far end of a wide range)."""


def _gray(images: torch.Tensor) -> torch.Tensor:
    w = torch.tensor([0.299, 0.587, 0.114], dtype=images.dtype, device=images.device)
    return (images * w[None, :, None, None]).sum(1, keepdim=True)


def _box(x: torch.Tensor, window: int) -> torch.Tensor:
    """Window mean over [N,C,H,W] ignoring the zero padding (normalised by the in-image count;
    the count_include_pad=True kernel is several times faster on CPU than the False one)."""
    H, W = x.shape[-2:]
    ones = torch.ones(1, 1, H, W, dtype=x.dtype, device=x.device)
    pool = F.avg_pool2d(ones, window, stride=1, padding=window // 2)
    return F.avg_pool2d(x, window, stride=1, padding=window // 2) / pool


def inverse_depth_planes(depth_min: float, depth_max: float, num: int) -> torch.Tensor:
    """[D] depths uniform in inverse depth, far to near (index 0 = depth_max), endpoints included."""
    inv = torch.linspace(1.0 / depth_max, 1.0 / depth_min, num, dtype=torch.float64)
    return (1.0 / inv).float()


def ncc_bytes_per_pixel(num_views: int, hypotheses: int, chunk: int) -> int:
    """Peak bytes per reference pixel of :func:`ncc_scores`: the warped chunk of hypotheses for every
    source plus their windowed statistics (float32), and the score volume."""
    return 4 * (chunk * num_views * 8 + hypotheses + 32)


def ncc_scores(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, hyp: torch.Tensor,
               cfg: PlaneSweepConfig) -> torch.Tensor:
    """Aggregated NCC [D,H,W] in [-1,1] of per-pixel depth hypotheses hyp [D,H,W] for the reference
    view of images [V,3,H,W] (K [V,3,3], cam_from_world [V,4,4]); -1 where a source sees nothing."""
    V, _, H, W = images.shape
    gray = _gray(images)
    ref = gray[:1]
    mu_r = _box(ref, cfg.window)
    var_r = (_box(ref * ref, cfg.window) - mu_r ** 2).clamp(min=0)
    rays = torch.linalg.inv(K[0].double()) @ pixel_grid(H, W, dtype=torch.float64).reshape(3, -1)
    R0, t0 = cam_from_world[0, :3, :3].double(), cam_from_world[0, :3, 3].double()
    out = torch.empty(hyp.shape, dtype=torch.float32)
    for c0 in range(0, hyp.shape[0], cfg.chunk):
        d = hyp[c0:c0 + cfg.chunk].float().reshape(-1, 1, H * W)  # [Dc,1,HW]
        per_src = []
        for j in range(1, V):
            R_rel = cam_from_world[j, :3, :3].double() @ R0.T
            t_rel = cam_from_world[j, :3, 3].double() - R_rel @ t0
            A = (K[j].double() @ R_rel @ rays).float()  # [3,HW]
            b = (K[j].double() @ t_rel).float()
            p = A[None] * d + b[None, :, None]  # [Dc,3,HW]
            z = p[:, 2]
            ok = z > 1e-6
            u = p[:, 0] / z.clamp(min=1e-6)
            v = p[:, 1] / z.clamp(min=1e-6)
            grid = torch.stack([2 * u / (W - 1) - 1, 2 * v / (H - 1) - 1], dim=-1).reshape(-1, H, W, 2)
            warped = F.grid_sample(gray[j:j + 1].expand(grid.shape[0], -1, -1, -1), grid, mode="bilinear",
                                   padding_mode="zeros", align_corners=True)
            inside = (ok & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)).reshape(-1, 1, H, W).float()
            stats = _box(torch.cat([warped, warped * warped, warped * ref, inside], dim=1), cfg.window)
            mu_s, inside = stats[:, :1], stats[:, 3:]
            var_s = (stats[:, 1:2] - mu_s ** 2).clamp(min=0)
            cov = stats[:, 2:3] - mu_s * mu_r
            ncc = cov / torch.sqrt((var_s + 1e-7) * (var_r + 1e-7))
            valid = inside > 0.99
            per_src.append(torch.where(valid, ncc, torch.full_like(ncc, -1.0))[:, 0])
        stack = torch.stack(per_src, 0)  # [S,Dc,H,W]
        k = max(1, min(cfg.top_k, stack.shape[0]))
        out[c0:c0 + cfg.chunk] = stack.topk(k, dim=0).values.mean(0)
    return out


def subplane_offset(scores: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Offset [H,W] in (-0.5, 0.5) plane steps of the peak of the parabola through the scores [D,H,W]
    at idx - 1, idx, idx + 1 (idx [H,W] the winners); 0 at the first and last plane, and where the
    three scores do not form a peak.

    >>> s = torch.tensor([0.0, 1.0, 0.5])[:, None, None]
    >>> round(float(subplane_offset(s, torch.ones(1, 1, dtype=torch.long))), 4)
    0.1667
    """
    D = scores.shape[0]
    lo = (idx - 1).clamp(min=0)
    hi = (idx + 1).clamp(max=D - 1)
    s0 = scores.gather(0, idx[None])[0]
    sm = scores.gather(0, lo[None])[0]
    sp = scores.gather(0, hi[None])[0]
    curv = sm - 2 * s0 + sp
    offset = torch.where(curv < -1e-6, 0.5 * (sm - sp) / curv.clamp(max=-1e-6), torch.zeros_like(s0))
    offset = torch.where((idx > 0) & (idx < D - 1), offset, torch.zeros_like(offset))
    return offset.clamp(-0.5, 0.5)


@torch.no_grad()
def plane_sweep(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, depth_min: float,
                depth_max: float, cfg: PlaneSweepConfig | None = None) -> dict[str, torch.Tensor]:
    """Winner-take-all depth of the reference view.

    images [V,3,H,W] in [0,1] (reference first), K [V,3,3], cam_from_world [V,4,4].
    Returns ``{"depth": [H,W], "confidence": [H,W] (best NCC), "hypotheses_total": int}``.
    """
    cfg = cfg or PlaneSweepConfig()
    images, K, cam_from_world = images.float(), K.float(), cam_from_world.float()
    _, _, H, W = images.shape
    if cfg.schedule == "flat":
        planes = inverse_depth_planes(depth_min, depth_max, cfg.num_planes)
        hyp = planes[:, None, None].expand(-1, H, W)
        scores = ncc_scores(images, K, cam_from_world, hyp, cfg)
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
        scores = ncc_scores(images, K, cam_from_world, (1.0 / inv).float(), cfg)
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
                       depth_max: float, num_planes: int, factor: int = 2, cfg: PlaneSweepConfig | None = None
                       ) -> torch.Tensor:
    """Depth [H,W] of a flat plane sweep of ``num_planes`` planes run at 1/``factor`` of the size of
    images [V,3,H,W] (K [V,3,3], cam_from_world [V,4,4]), its inverse depth upsampled bilinearly; the
    factor is lowered where the small images would be narrower than the NCC window.

    At half the size a plane costs a quarter of a full-size one and the NCC window covers four times
    the surface, so it finds the right depth over a large surface that another start got wrong
    (:func:`~.refinement.photometric_refine`'s second start), though not its detail.
    """
    cfg = cfg or PlaneSweepConfig()
    H, W = images.shape[-2:]
    if H // factor < cfg.window or W // factor < cfg.window:
        factor = max(1, min(H, W) // cfg.window)
    small, Ks = downscale_views(images.float(), K.float(), factor)
    sweep = replace(cfg, schedule="flat", num_planes=num_planes, subplane=True)
    depth = plane_sweep(small, Ks, cam_from_world, depth_min, depth_max, sweep)["depth"]
    inv = F.interpolate((1.0 / depth)[None, None], size=(H, W), mode="bilinear", align_corners=False)[0, 0]
    return 1.0 / inv


@torch.no_grad()
def refine_depth(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, depth: torch.Tensor,
                 rel_range: float, steps: int, cfg: PlaneSweepConfig | None = None, smooth: int = 5
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Photometric refinement of a depth map: (depth [H,W], best NCC [H,W]).

    images [V,3,H,W] in [0,1] (reference first), K [V,3,3], cam_from_world [V,4,4], depth [H,W] (> 0;
    0 = invalid, kept 0 with score -1). Per pixel, ``steps`` hypotheses uniform in inverse depth over
    inverse depth (1 +- rel_range) / base are scored by the plane sweep's aggregated NCC, and the winner
    is refined by a parabola through its neighbours' scores (as the flat schedule's ``subplane``). The
    base is ``depth`` median-filtered over ``smooth`` x ``smooth`` pixels (1 = none): the NCC window
    averages per-pixel warps, which measure a surface only where neighbours share their hypotheses.
    """
    cfg = cfg or PlaneSweepConfig()
    if steps < 3 or not 0 < rel_range < 1 or smooth < 1 or smooth % 2 == 0:
        raise ValueError(f"refine_depth needs steps >= 3, 0 < rel_range < 1 and an odd smooth >= 1, got "
                         f"{steps}, {rel_range}, {smooth}")
    valid = depth > 0
    base = depth
    if smooth > 1:
        H, W = depth.shape
        patches = F.unfold(F.pad(depth[None, None].float(), [smooth // 2] * 4, mode="replicate"), smooth)
        base = patches[0].median(dim=0).values.reshape(H, W).to(depth.dtype)
        base = torch.where(base > 0, base, depth)
    inv0 = 1.0 / torch.where(valid, base, torch.ones_like(base)).double()
    factors = torch.linspace(1.0 - rel_range, 1.0 + rel_range, steps, dtype=torch.float64, device=depth.device)
    inv = inv0[None] * factors[:, None, None]  # far to near
    scores = ncc_scores(images.float(), K.float(), cam_from_world.float(), (1.0 / inv).float(), cfg)
    scores = scores.to(depth.device)
    best, idx = scores.max(0)
    inv_best = inv.gather(0, idx[None])[0] + subplane_offset(scores, idx).double() * (inv[1] - inv[0])
    refined = torch.where(valid, (1.0 / inv_best).float(), torch.zeros_like(depth))
    return refined, torch.where(valid, best, torch.full_like(best, -1.0))

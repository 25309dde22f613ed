"""Windowed NCC of per-pixel depth hypotheses: the photometric measure of the refinement and the plane sweep.

A reference pixel at a hypothesised depth is projected into each source and sampled there (bilinear);
over a ``window`` x ``window`` window around each reference pixel the samples (each pixel at its own
hypothesis) are compared with the reference by normalised cross-correlation, and the ``top_k`` best
sources are averaged (occlusion robustness). A source that does not see the whole window (it falls
outside the source's frame or behind it) takes no part: where fewer than ``top_k`` sources see it, the
score is the mean of those that do, and -1 where none does. (Counting an unseen source as -1 in the
mean, as before 2026-12-18, scored every surface that only one source frames at <= 0, so the borders of
the frame and the far ground of an orbit were lost: docs/dense.md, "Sources that do not see a pixel".)

Two implementations of the same scores: on the CPU a fused kernel (:mod:`._kernels`, one pass over
the pixels per hypothesis and source, window sums in float64), elsewhere (CUDA) whole-image tensor
operations (:func:`ncc_scores_torch`). They agree to float32 rounding on textured windows; in nearly
uniform windows (variance ~1e-6) the tensor version's float32 box sums lose the covariance to
cancellation, and its score there is noise.

Shape key: V views (reference first), S = V - 1 sources, D hypotheses, H, W.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import pixel_grid


@dataclass(frozen=True)
class NCCConfig:
    """Options of the scores: the plane sweep (``PlaneSweepConfig.ncc``), the local search and the
    refinement (``Refinement.ncc``) all take one of these."""

    window: int = 7
    """Window side in pixels (odd)."""
    top_k: int = 2
    """Average the best k sources per pixel and hypothesis (occlusion robustness); of fewer where fewer
    see the window."""
    chunk: int = 16
    """Hypotheses scored at once (memory against speed)."""


def gray(images: torch.Tensor) -> torch.Tensor:
    """Luma [V,1,H,W] of images [V,3,H,W] (Rec. 601 weights)."""
    w = torch.tensor([0.299, 0.587, 0.114], dtype=images.dtype, device=images.device)
    return (images * w[None, :, None, None]).sum(1, keepdim=True)


def box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    """Window mean over [N,C,H,W] ignoring the zero padding (normalised by the in-image count;
    the count_include_pad=True kernel is several times faster on CPU than the False one)."""
    H, W = x.shape[-2:]
    ones = torch.ones(1, 1, H, W, dtype=x.dtype, device=x.device)
    pool = F.avg_pool2d(ones, window, stride=1, padding=window // 2)
    return F.avg_pool2d(x, window, stride=1, padding=window // 2) / pool


def ncc_bytes_per_pixel(num_views: int, hypotheses: int, chunk: int) -> int:
    """Peak bytes per reference pixel of :func:`ncc_scores` (the tensor version, the larger): the warped
    chunk of hypotheses for every source plus their windowed statistics (float32), and the score volume."""
    return 4 * (chunk * num_views * 8 + hypotheses + 32)


def source_homographies(K: torch.Tensor, cam_from_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(M [S,3,3], b [S,3]) float64: the reference pixel (x, y) at depth d lands at the homogeneous pixel
    M[s] (x, y, 1) d + b[s] of source s (K [V,3,3], cam_from_world [V,4,4], reference first).

    >>> K = torch.eye(3)[None].repeat(2, 1, 1); T = torch.eye(4)[None].repeat(2, 1, 1); T[1, 0, 3] = 1.0
    >>> M, b = source_homographies(K, T)
    >>> M[0].tolist() == torch.eye(3).tolist(), b[0].tolist()
    (True, [1.0, 0.0, 0.0])
    """
    R0, t0 = cam_from_world[0, :3, :3].double(), cam_from_world[0, :3, 3].double()
    R_rel = cam_from_world[1:, :3, :3].double() @ R0.T
    t_rel = cam_from_world[1:, :3, 3].double() - R_rel @ t0
    Ks = K[1:].double()
    return Ks @ R_rel @ torch.linalg.inv(K[0].double()), (Ks @ t_rel[..., None])[..., 0]


def ncc_scores(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, hyp: torch.Tensor,
               cfg: NCCConfig) -> torch.Tensor:
    """Aggregated NCC [D,H,W] in [-1,1] of per-pixel depth hypotheses hyp [D,H,W] for the reference
    view of images [V,3,H,W] (K [V,3,3], cam_from_world [V,4,4]); -1 where no source sees the window.

    On the CPU the fused kernel, elsewhere :func:`ncc_scores_torch`.
    """
    if images.shape[0] < 2 or hyp.shape[-2:] != images.shape[-2:]:
        raise ValueError(f"ncc_scores needs a reference and >= 1 source and hypotheses of the image size, got "
                         f"images {tuple(images.shape)}, hypotheses {tuple(hyp.shape)}")
    if images.device.type != "cpu":
        return ncc_scores_torch(images, K, cam_from_world, hyp, cfg)
    return _ncc_scores_cpu(images, K, cam_from_world, hyp, cfg)


_JOBS = 32  # jobs a call of the CPU kernel is cut into, when its hypotheses are fewer (_ncc_scores_cpu)


def _ncc_scores_cpu(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, hyp: torch.Tensor,
                    cfg: NCCConfig) -> torch.Tensor:
    import numba

    from . import _kernels

    V, _, H, W = images.shape
    D = hyp.shape[0]
    half = cfg.window // 2
    threads = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(threads)
    g = gray(images.float())[:, 0].contiguous().numpy()
    mu_r, rs_r, inv_n = _kernels.window_stats(g[0], half)
    M, b = source_homographies(K.cpu(), cam_from_world.cpu())
    # about _JOBS jobs, to keep many threads busy to the end; a band re-warps 2 x half rows of its
    # neighbours. The split must not depend on the thread count: a band's running sums start at its first
    # row, so another split rounds differently (and Ray workers with one thread must match a local run).
    bands = int(min(max(1, -(-_JOBS // D)), max(1, H // (8 * cfg.window))))
    out = np.empty((D, H, W), np.float32)
    _kernels.ncc_volume(g[0], mu_r, rs_r, inv_n, g[1:], M.numpy(), b.float().numpy(),
                        hyp.float().contiguous().numpy(), half, max(1, min(cfg.top_k, V - 1)), bands, out)
    return torch.from_numpy(out)


def ncc_scores_torch(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, hyp: torch.Tensor,
                     cfg: NCCConfig) -> torch.Tensor:
    """:func:`ncc_scores` from whole-image tensor operations, ``cfg.chunk`` hypotheses at a time (any device)."""
    V, _, H, W = images.shape
    g = gray(images)
    ref = g[:1]
    mu_r = box_mean(ref, cfg.window)
    var_r = (box_mean(ref * ref, cfg.window) - mu_r ** 2).clamp(min=0)
    M, b = source_homographies(K, cam_from_world)
    A_all = (M @ pixel_grid(H, W, dtype=torch.float64, device=K.device).reshape(3, -1)).float()  # [S,3,HW]
    b_all = b.float()
    out = torch.empty(hyp.shape, dtype=torch.float32, device=images.device)
    for c0 in range(0, hyp.shape[0], cfg.chunk):
        d = hyp[c0:c0 + cfg.chunk].float().reshape(-1, 1, H * W)  # [Dc,1,HW]
        per_src = []
        for j in range(1, V):
            p = A_all[j - 1][None] * d + b_all[j - 1][None, :, None]  # [Dc,3,HW]
            z = p[:, 2]
            ok = (z > 1e-6) & (d[:, 0] > 0)  # a hypothesis <= 0 marks a pixel outside the worked region
            u = p[:, 0] / z.clamp(min=1e-6)
            v = p[:, 1] / z.clamp(min=1e-6)
            grid = torch.stack([2 * u / (W - 1) - 1, 2 * v / (H - 1) - 1], dim=-1).reshape(-1, H, W, 2)
            warped = F.grid_sample(g[j:j + 1].expand(grid.shape[0], -1, -1, -1), grid, mode="bilinear",
                                   padding_mode="zeros", align_corners=True)
            inside = (ok & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)).reshape(-1, 1, H, W).float()
            stats = box_mean(torch.cat([warped, warped * warped, warped * ref, inside], dim=1), cfg.window)
            mu_s, inside = stats[:, :1], stats[:, 3:]
            var_s = (stats[:, 1:2] - mu_s ** 2).clamp(min=0)
            cov = stats[:, 2:3] - mu_s * mu_r
            ncc = cov / torch.sqrt((var_s + 1e-7) * (var_r + 1e-7))
            valid = inside > 0.99
            per_src.append(torch.where(valid, ncc, torch.full_like(ncc, -1.0))[:, 0])
        stack = torch.stack(per_src, 0)  # [S,Dc,H,W]
        k = max(1, min(cfg.top_k, stack.shape[0]))
        best = stack.topk(k, dim=0).values
        seen = best > -1.0
        count = seen.sum(0)
        mean = torch.where(seen, best, torch.zeros_like(best)).sum(0) / count.clamp(min=1)
        out[c0:c0 + cfg.chunk] = torch.where(count > 0, mean, torch.full_like(mean, -1.0))
    return out


def subplane_offset(scores: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Offset [H,W] in (-0.5, 0.5) hypothesis steps of the peak of the parabola through the scores [D,H,W]
    at idx - 1, idx, idx + 1 (idx [H,W] the winners); 0 at the first and last hypothesis, and where the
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

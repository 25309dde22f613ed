"""Epipolar-transformer aggregation of source volumes into one cost volume (no learned parameters).

Shape key: B batch, V views, C channels, G groups, D hypotheses, H, W stage size.

For each source view i: warp its features onto the reference hypotheses, group-wise correlation
s_i [B,G,D,H,W] = mean over each group's C/G channels of ref * warped; attention over depth
w_i = softmax_D(sum_g s_i / t_e) / sqrt(C); cost = sum_i w_i s_i / (sum_i w_i + 1e-8).
(The 1/sqrt(C) cancels except against the 1e-8; kept so outputs match the official code.)
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..geometry.warping import grid_from_rays, reference_rays, warp_grid, warp_grid_straight


def group_correlation(ref: torch.Tensor, warped: torch.Tensor, groups: int, inplace: bool = False
                      ) -> torch.Tensor:
    """ref [B,C,H,W], warped [B,C,D,H,W] -> group-wise mean correlation [B,G,D,H,W]."""
    B, C, D, H, W = warped.shape
    if C % groups:
        raise ValueError(f"{C} channels cannot be split into {groups} groups")
    prod = warped.mul_(ref.unsqueeze(2)) if inplace else warped * ref.unsqueeze(2)
    return prod.view(B, groups, C // groups, D, H, W).mean(2)


def group_correlation_accumulate(ref: torch.Tensor, warped: torch.Tensor, groups: int,
                                 out: torch.Tensor | None = None) -> torch.Tensor:
    """Inference form of :func:`group_correlation`: ref [B,C,*S], warped [B,C,d,*S] -> [B,G,d,*S]
    (S: spatial dims, usually H, W), accumulated channel by channel (no full-size product temporary),
    into ``out`` when given. Any strides."""
    B, C, d = warped.shape[:3]
    k = C // groups
    r = ref.unflatten(1, (groups, k)).unsqueeze(3)
    w = warped.unflatten(1, (groups, k))
    out = torch.mul(r[:, :, 0], w[:, :, 0], out=out)
    for i in range(1, k):
        out.addcmul_(r[:, :, i], w[:, :, i])
    return out.mul_(1.0 / k)


def depth_attention(correlation: torch.Tensor, temperature: float) -> torch.Tensor:
    """Attention over hypotheses [B,D,H,W] (sums to 1 over D) from correlation [B,G,D,H,W]."""
    return torch.softmax(correlation.sum(1) / temperature, dim=1)


def aggregate(ref: torch.Tensor, sources: list[torch.Tensor], relative: list[tuple[torch.Tensor, torch.Tensor]],
              hypotheses: torch.Tensor, groups: int, temperature: float = 2.0,
              return_attention: bool = False, straight: bool = False):
    """Cost volume [B,G,D,H,W] from ref features [B,C,H,W] and source features (list of [B,C,h,w]).

    relative: per source view (M [B,3,3], t [B,3]) from ``geometry.warping.relative_projection``;
    hypotheses [B,D,H,W]. With ``return_attention`` also returns the per-view attention list.
    Works under autograd; without gradients it reuses buffers in place. ``straight`` computes it
    as the official code does (whole volume per view, out-of-place): the benchmark baseline.
    """
    B, C, H, W = ref.shape
    D = hypotheses.shape[1]
    inplace = not torch.is_grad_enabled() and not straight
    ref = ref.contiguous()  # grid_sample returns NCHW even for channels-last input
    if inplace and not return_attention:
        return _aggregate_inference(ref, sources, relative, hypotheses, groups, temperature)
    acc = None
    weight_sum = None
    attentions = []
    scale = 1.0 / math.sqrt(C)
    for src, (M, t) in zip(sources, relative, strict=True):
        grid = (warp_grid_straight if straight else warp_grid)(M, t, hypotheses, src.shape[-2:])
        warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        cor = group_correlation(ref, warped.view(B, C, D, H, W), groups, inplace=inplace)
        del warped, grid
        att = depth_attention(cor, temperature)
        if return_attention:
            attentions.append(att)
        w = att * scale
        if acc is None:
            acc = cor.mul_(w.unsqueeze(1)) if inplace else cor * w.unsqueeze(1)
            weight_sum = w
        elif inplace:
            acc.addcmul_(cor, w.unsqueeze(1))
            weight_sum.add_(w)
        else:
            acc = acc + cor * w.unsqueeze(1)
            weight_sum = weight_sum + w
    if acc is None:
        raise ValueError("aggregation needs at least one source view")
    denom = (weight_sum + 1e-8).unsqueeze(1)
    cost = acc.div_(denom) if inplace else acc / denom
    return (cost, attentions) if return_attention else cost


# Hypotheses per warping chunk are chosen so one chunk of warped features has about this many
# elements (16 MB of float32: stays in this CPU's 32 MB L3 while it is correlated).
_CHUNK_ELEMENTS = 4 * 1024 * 1024


def _row_bands(n: int, height: int) -> int:
    """Bands of rows per hypothesis so that n hypotheses x bands keep every torch thread busy."""
    bands = max(1, -(-torch.get_num_threads() // n))
    while height % bands:
        bands -= 1
    return bands


def _aggregate_inference(ref: torch.Tensor, sources: list[torch.Tensor],
                         relative: list[tuple[torch.Tensor, torch.Tensor]], hypotheses: torch.Tensor, groups: int,
                         temperature: float) -> torch.Tensor:
    """Same result as :func:`aggregate` without autograd, a few hypotheses at a time so the warped
    features stay in cache, with buffers reused across views."""
    B, C, H, W = ref.shape
    D = hypotheses.shape[1]
    step = max(1, min(D, _CHUNK_ELEMENTS // max(1, B * C * H * W)))
    parts = {n: _row_bands(n, H) for n in {step, D % step or step}} if B == 1 else {}
    depth = hypotheses.reshape(B, D, H * W)
    cor = ref.new_empty(B, groups, D, H, W)
    acc = weight_sum = None
    scale = 1.0 / math.sqrt(C)
    for src, (M, t) in zip(sources, relative, strict=True):
        rays = reference_rays(M, H, W)
        for d0 in range(0, D, step):
            n = min(step, D - d0)
            grid = grid_from_rays(rays, t, depth[:, d0:d0 + n], src.shape[-2:])
            if parts:
                # grid_sample's CPU kernel gives each batch item to one thread: with one image, sample
                # n hypotheses x `parts` bands of rows as a batch (the source broadcast, not copied)
                p = parts[n]
                warped = F.grid_sample(src.expand(n * p, -1, -1, -1), grid.view(n * p, H // p, W, 2),
                                       mode="bilinear", padding_mode="zeros", align_corners=True)
                warped = warped.view(n, p, C, H // p, W).permute(2, 0, 1, 3, 4)[None]  # [1,C,n,p,H/p,W]
                group_correlation_accumulate(ref.unflatten(2, (p, H // p)), warped, groups,
                                             out=cor[:, :, d0:d0 + n].unflatten(3, (p, H // p)))
            else:
                warped = F.grid_sample(src, grid.view(B, n * H, W, 2), mode="bilinear", padding_mode="zeros",
                                       align_corners=True).view(B, C, n, H, W)
                group_correlation_accumulate(ref, warped, groups, out=cor[:, :, d0:d0 + n])
        w = torch.softmax(cor.sum(1).div_(temperature), dim=1).mul_(scale)
        if acc is None:  # the first view initialises the sums (no zero-filled buffers)
            acc, weight_sum = cor.mul(w.unsqueeze(1)), w
        else:
            acc.addcmul_(cor, w.unsqueeze(1))
            weight_sum.add_(w)
    if acc is None:
        raise ValueError("aggregation needs at least one source view")
    return acc.div_(weight_sum.add_(1e-8).unsqueeze(1))

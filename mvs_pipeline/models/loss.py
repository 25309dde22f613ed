"""MVSTER training loss: per-stage Wasserstein distance by entropic optimal transport, plus mono L1.

Shape key: B batch, D hypotheses, H, W full size, h, w stage size.

The ground-truth distribution of a pixel is one-hot on the hypothesis nearest to the GT depth (in
depth, as the official code); the cost between bins i and j is |i - j| in bin units. The transport
plan is found with log-domain Sinkhorn iterations (eps = 1, 10 iterations as the official training).
For a one-hot target the marginal constraints force the plan, so the loss equals E_p[|i - gt_bin|]
exactly (the official code's kernel sign exp(+C/eps) therefore does not matter either).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# log(0) stand-in: exp() of it is exactly 0 in float32/64, and gradients stay finite.
_LOG_ZERO = -1e4


def sinkhorn_plan(log_p: torch.Tensor, log_q: torch.Tensor, cost: torch.Tensor, eps: float = 1.0,
                  iters: int = 10) -> torch.Tensor:
    """Entropic OT plan [N,D,M] between distributions with log-weights log_p [N,D] (rows) and log_q
    [N,M] (columns) for cost [D,M] or [N,D,M]: log-domain Sinkhorn, ``iters`` (row, column) updates."""
    log_p = log_p.clamp_min(_LOG_ZERO)
    log_q = log_q.clamp_min(_LOG_ZERO)
    log_k = -cost / eps
    if log_k.dim() == 2:
        log_k = log_k.unsqueeze(0)
    f = torch.zeros_like(log_p)
    g = torch.zeros_like(log_q)
    for _ in range(iters):
        f = log_p - torch.logsumexp(log_k + g.unsqueeze(1), dim=2)
        g = log_q - torch.logsumexp(log_k + f.unsqueeze(2), dim=1)
    return torch.exp(f.unsqueeze(2) + g.unsqueeze(1) + log_k)


def sinkhorn_wasserstein(log_p: torch.Tensor, log_q: torch.Tensor, eps: float = 1.0, iters: int = 10
                         ) -> torch.Tensor:
    """Transport cost [N] (bin units, cost |i - j|) between log_p [N,D] and log_q [N,D].

    >>> p = torch.log(torch.tensor([[0.0, 1.0, 0.0]]))
    >>> q = torch.log(torch.tensor([[0.0, 0.0, 1.0]]))
    >>> round(sinkhorn_wasserstein(p, q).item(), 4)
    1.0
    """
    D = log_p.shape[-1]
    idx = torch.arange(D, device=log_p.device, dtype=log_p.dtype)
    cost = (idx[:, None] - idx[None, :]).abs()
    plan = sinkhorn_plan(log_p, log_q, cost, eps, iters)
    return (plan * cost).sum(dim=(1, 2))


def sinkhorn_wasserstein_to_bin(log_p: torch.Tensor, bins: torch.Tensor, eps: float = 1.0, iters: int = 10
                                ) -> torch.Tensor:
    """Transport cost [N] from log_p [N,D] to one-hot targets at ``bins`` [N] (bin-unit cost).

    The same entropic OT problem as :func:`sinkhorn_wasserstein` with a one-hot target, solved on
    the target's support (columns with zero mass carry no plan), so each iteration costs O(D)
    instead of O(D^2) per pixel: this is what keeps the training loss cheap on a CPU.
    """
    D = log_p.shape[-1]
    idx = torch.arange(D, device=log_p.device, dtype=log_p.dtype)
    cost = (idx[None, :, None] - bins.to(log_p.dtype)[:, None, None]).abs()  # [N,D,1]
    log_q = log_p.new_zeros(log_p.shape[0], 1)
    plan = sinkhorn_plan(log_p, log_q, cost, eps, iters)
    return (plan * cost).sum(dim=(1, 2))


def _resize_nearest(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    if x.shape[-2:] == size:
        return x
    return F.interpolate(x[:, None].float(), size=size, mode="nearest")[:, 0]


def gt_bins(hypotheses: torch.Tensor, depth_gt: torch.Tensor) -> torch.Tensor:
    """Index [B,h,w] of the hypothesis [B,D,h,w] nearest (in depth) to depth_gt [B,h,w]."""
    return (hypotheses - depth_gt.unsqueeze(1)).abs().argmin(dim=1)


def mvster_loss(out: dict, depth_gt: torch.Tensor, mask: torch.Tensor, mono_weight: float = 0.0,
                stage_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0), ot_eps: float = 1.0,
                ot_iters: int = 10) -> tuple[torch.Tensor, dict]:
    """Total loss and its terms for a forward output ``out`` of :class:`MVSTER`.

    depth_gt [B,H,W], mask [B,H,W] bool (valid GT). GT and mask are resized to each stage by nearest
    neighbour. Per stage: mean over valid pixels of the OT distance; total = sum of weighted stage
    terms + ``mono_weight`` * mean L1 of the mono depths (stages 2-4, when present; the paper's
    lambda is 3e-4, the official code effectively uses 0).

    Terms (floats): ``stage{1..4}``, ``ot``, ``mono``, ``out_of_range`` (fraction of valid pixels whose
    GT is more than one hypothesis step outside every stage-s hypothesis, averaged over stages;
    logged, not used), ``valid_pixels`` (full resolution).
    """
    stages = out["stages"]
    if len(stage_weights) < len(stages):
        raise ValueError(f"need {len(stages)} stage weights, got {len(stage_weights)}")
    total = depth_gt.new_zeros(())
    terms: dict[str, float] = {}
    ot_sum = depth_gt.new_zeros(())
    mono_sum = depth_gt.new_zeros(())
    oor = []
    for s, st in enumerate(stages):
        hyp = st["hypotheses"]
        size = tuple(hyp.shape[-2:])
        gt = _resize_nearest(depth_gt, size)
        valid = _resize_nearest(mask.float(), size) > 0.5
        if "log_probabilities" in st:
            log_p = st["log_probabilities"]
        else:
            log_p = torch.log(st["probabilities"].clamp_min(1e-30))
        n_valid = int(valid.sum())
        if n_valid == 0:
            stage_loss = log_p.sum() * 0.0
            oor.append(0.0)
        else:
            with torch.no_grad():
                bins = gt_bins(hyp, gt)
                step = (hyp[:, 1] - hyp[:, 0]).abs()
                lo = hyp.min(dim=1).values - step
                hi = hyp.max(dim=1).values + step
                oor.append(float(((gt < lo) | (gt > hi))[valid].float().mean()))
            lp = log_p.permute(0, 2, 3, 1)[valid]  # [N,D]
            stage_loss = sinkhorn_wasserstein_to_bin(lp, bins[valid], ot_eps, ot_iters).mean()
        terms[f"stage{s + 1}"] = float(stage_loss.detach())
        ot_sum = ot_sum + stage_weights[s] * stage_loss
        if "mono_depth" in st:
            md = st["mono_depth"]
            if n_valid:
                mono_sum = mono_sum + (md[valid] - gt[valid]).abs().mean()
            else:
                mono_sum = mono_sum + md.sum() * 0.0
    total = ot_sum + mono_weight * mono_sum
    terms["ot"] = float(ot_sum.detach())
    terms["mono"] = float(mono_sum.detach())
    terms["out_of_range"] = sum(oor) / max(len(oor), 1)
    terms["valid_pixels"] = int(mask.sum())
    return total, terms

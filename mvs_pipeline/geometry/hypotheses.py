"""Depth hypotheses for the MVSTER cascade: inverse-depth sampling and range propagation.

Shape key: B batch, D hypotheses, H, W map size. Hypotheses are ordered far to near (index 0 is
the largest depth) and include both ends of their inverse-depth range, as in the official code.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Smallest inverse depth a propagated range may reach: keeps hypotheses finite and positive when a
# far winning bin's lower bound would cross zero (a very wide depth range). Official code has no guard.
MIN_INVERSE_DEPTH = 1e-8


def inverse_depth_hypotheses(depth_min: torch.Tensor, depth_max: torch.Tensor, num: int, height: int,
                             width: int) -> torch.Tensor:
    """``num`` depths [B,D,H,W] uniform in inverse depth from depth_max (index 0) to depth_min.

    depth_min, depth_max [B].

    >>> d = inverse_depth_hypotheses(torch.tensor([1.0]), torch.tensor([4.0]), 4, 1, 1)
    >>> [round(x, 4) for x in d.flatten().tolist()]
    [4.0, 2.0, 1.3333, 1.0]
    """
    if num < 2:
        raise ValueError(f"need at least 2 depth hypotheses, got {num}")
    inv_far = (1.0 / depth_max).reshape(-1, 1, 1, 1)
    inv_near = (1.0 / depth_min).reshape(-1, 1, 1, 1)
    steps = torch.arange(num, device=depth_min.device, dtype=depth_min.dtype).reshape(1, -1, 1, 1) / (num - 1)
    inv = inv_far + (inv_near - inv_far) * steps
    return (1.0 / inv).expand(-1, -1, height, width).contiguous()


def propagate_inverse_range(depth: torch.Tensor, hypotheses: torch.Tensor, ratio: float
                            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Next stage's inverse-depth range around the chosen depth: (inv_near [B,H,W], inv_far [B,H,W]).

    depth [B,H,W] (the winning hypothesis), hypotheses [B,D,H,W]. The half-width is ``ratio`` times
    this stage's inverse step (hypothesis 1 minus hypothesis 0 in inverse depth), so with ratio 0.5
    the next stage exactly subdivides the winning bin. Detached, as in the official code.
    """
    with torch.no_grad():
        step = 1.0 / hypotheses[:, 1] - 1.0 / hypotheses[:, 0]
        inv = 1.0 / depth
        inv_near = inv + ratio * step
        inv_far = (inv - ratio * step).clamp_min(MIN_INVERSE_DEPTH)
    return inv_near, inv_far


def range_hypotheses(inv_near: torch.Tensor, inv_far: torch.Tensor, num: int, height: int, width: int
                     ) -> torch.Tensor:
    """``num`` depths [B,D,height,width] uniform in inverse depth between inv_far and inv_near [B,h,w].

    Sampled at the input resolution (h, w), then the inverse-depth volume is resized bilinearly
    (align_corners=True) to (height, width), far to near.
    """
    steps = torch.arange(num, device=inv_near.device, dtype=inv_near.dtype).reshape(1, -1, 1, 1) / (num - 1)
    inv = inv_far[:, None] + (inv_near - inv_far)[:, None] * steps
    if inv.shape[-2:] != (height, width):
        inv = F.interpolate(inv, size=(height, width), mode="bilinear", align_corners=True)
    return 1.0 / inv

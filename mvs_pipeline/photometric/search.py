"""Local photometric search: each pixel's depth re-chosen among hypotheses around it by the windowed NCC.

The step of the refinement (:mod:`.refinement`) that sharpens a depth that is already close: the
first search around the start, and the narrower search after each propagation round.

Shape key: V views (reference first), D hypotheses, H, W.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .ncc import NCCConfig, ncc_scores, subplane_offset


def median_filter(depth: torch.Tensor, size: int) -> torch.Tensor:
    """depth [H,W] median-filtered over size x size pixels (odd size; borders repeated).

    >>> d = torch.ones(3, 3); d[1, 1] = 9.0
    >>> median_filter(d, 3)[1, 1].item()
    1.0
    """
    if size in (3, 5) and depth.device.type == "cpu":  # OpenCV's float median: ~50x torch's unfold + median
        import cv2

        out = cv2.medianBlur(np.ascontiguousarray(depth.float().numpy()), size)
        return torch.from_numpy(out).to(depth.dtype)
    H, W = depth.shape
    patches = F.unfold(F.pad(depth[None, None].float(), [size // 2] * 4, mode="replicate"), size)
    return patches[0].median(dim=0).values.reshape(H, W).to(depth.dtype)


@torch.no_grad()
def refine_depth(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, depth: torch.Tensor,
                 rel_range: float, steps: int, cfg: NCCConfig | None = None, smooth: int = 5
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Photometric refinement of a depth map: (depth [H,W], best NCC [H,W]).

    images [V,3,H,W] in [0,1] (reference first), K [V,3,3], cam_from_world [V,4,4], depth [H,W] (> 0;
    0 = invalid, kept 0 with score -1). Per pixel, ``steps`` hypotheses uniform in inverse depth over
    inverse depth (1 +- rel_range) / base are scored by the aggregated NCC (:func:`~.ncc.ncc_scores`), and the winner
    is refined by a parabola through its neighbours' scores (as the flat schedule's ``subplane``). The
    base is ``depth`` median-filtered over ``smooth`` x ``smooth`` pixels (1 = none): the NCC window
    averages per-pixel warps, which measure a surface only where neighbours share their hypotheses.
    """
    cfg = cfg or NCCConfig()
    if steps < 3 or not 0 < rel_range < 1 or smooth < 1 or smooth % 2 == 0:
        raise ValueError(f"refine_depth needs steps >= 3, 0 < rel_range < 1 and an odd smooth >= 1, got "
                         f"{steps}, {rel_range}, {smooth}")
    valid = depth > 0
    base = depth
    if smooth > 1:
        base = median_filter(depth, smooth)
        base = torch.where(base > 0, base, depth)
    inv0 = 1.0 / torch.where(valid, base, torch.ones_like(base)).double()
    factors = torch.linspace(1.0 - rel_range, 1.0 + rel_range, steps, dtype=torch.float64, device=depth.device)
    inv = inv0[None] * factors[:, None, None]  # far to near
    # an invalid pixel's hypotheses are 0: the scores skip it (and a window reaching it is not seen)
    hyp = torch.where(valid[None], (1.0 / inv).float(), torch.zeros((), dtype=torch.float32, device=depth.device))
    scores = ncc_scores(images.float(), K.float(), cam_from_world.float(), hyp, cfg)
    scores = scores.to(depth.device)
    best, idx = scores.max(0)
    inv_best = inv.gather(0, idx[None])[0] + subplane_offset(scores, idx).double() * (inv[1] - inv[0])
    refined = torch.where(valid, (1.0 / inv_best).float(), torch.zeros_like(depth))
    return refined, torch.where(valid, best, torch.full_like(best, -1.0))

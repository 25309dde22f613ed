"""Visibility tests on depth maps as pure torch functions: free-space violations of a point against
another view's surface, and the pixels of a depth map near a depth discontinuity or its valid region's edge.

Shape key: N reference pixels, H, W map size. Pixel centres are at integer coordinates, as everywhere in
:mod:`mvs_pipeline.geometry`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .consistency import Reprojection, sample_depth


def sees_past(rep: Reprojection, depth_src: torch.Tensor, margin: float = 0.01) -> torch.Tensor:
    """Free-space violations [N] bool: the source sees a surface behind the reference point.

    ``rep`` is :func:`~mvs_pipeline.geometry.consistency.forward_backward`'s result for the N points and
    this source; depth_src [H,W] (0 = no evidence: invalid or untrusted depth) or its ``prepare_depth``
    form [1,2,H,W]. A point is a violation when it lies in front of the source camera, lands inside the
    map on valid depth (every bilinear neighbour valid) and that depth is farther than the point's own
    depth in the source by more than ``margin`` (relative): had the point been there, the source would
    have seen it, not the surface behind it. A point behind the source's surface (occluded) is never one.

    >>> from mvs_pipeline.geometry.consistency import forward_backward
    >>> K = torch.tensor([[10.0, 0, 5], [0, 10.0, 5], [0, 0, 1]])
    >>> uv = torch.tensor([[5.0, 5.0], [5.0, 5.0]]); d = torch.tensor([2.0, 4.0])
    >>> rep = forward_backward(uv, d, K, K, torch.eye(4), torch.full((11, 11), 3.0))
    >>> sees_past(rep, torch.full((11, 11), 3.0)).tolist()
    [True, False]
    """
    if margin < 0:
        raise ValueError(f"sees_past needs margin >= 0, got {margin}")
    z = rep.depth_in_src
    d, ok = sample_depth(depth_src, rep.uv_src[:, 0], rep.uv_src[:, 1])
    return ok & (z > 1e-9) & (d > z * (1.0 + margin))


def depth_edges(depth: torch.Tensor, max_jump: float = 0.03, quiet: torch.Tensor | None = None) -> torch.Tensor:
    """Edge pixels [H,W] bool of a depth map [H,W] (0 = invalid): valid pixels with an invalid
    8-neighbour or a valid 8-neighbour whose depth differs from theirs by more than ``max_jump`` relative
    to the nearer of the two (``inf``: no jump makes an edge). The map's own border is not an edge (it is
    no silhouette). ``quiet`` [H,W] bool: invalid pixels that make no edge (known to be no background seen
    past a silhouette: the unconfident pixels inside an object mask); valid ones are unaffected.

    >>> d = torch.ones(5, 5); d[:, 3:] = 2.0
    >>> depth_edges(d)[2].tolist()
    [False, False, True, True, False]
    >>> d = torch.ones(3, 5); d[:, 3:] = 0.0
    >>> depth_edges(d)[1].tolist(), depth_edges(d, quiet=d == 0)[1].tolist()
    ([False, False, True, False, False], [False, False, False, False, False])
    """
    if depth.ndim != 2:
        raise ValueError(f"depth_edges expects a [H,W] map, got {tuple(depth.shape)}")
    if max_jump < 0:
        raise ValueError(f"depth_edges needs max_jump >= 0, got {max_jump}")
    valid = depth > 0
    if quiet is not None and quiet.shape != depth.shape:
        raise ValueError(f"depth_edges: quiet is {tuple(quiet.shape)} but the map is {tuple(depth.shape)}")
    silent = ~valid & quiet if quiet is not None else torch.zeros_like(valid)

    def pool(x: torch.Tensor) -> torch.Tensor:  # 3x3 max, the border replicated (so it makes no edge)
        return F.max_pool2d(F.pad(x[None, None], (1, 1, 1, 1), mode="replicate"), 3, stride=1)[0, 0]

    hole = pool((~valid & ~silent).to(depth.dtype)) > 0
    dmax = pool(torch.where(valid, depth, torch.zeros_like(depth)))
    dmin = -pool(torch.where(valid, -depth, torch.full_like(depth, -torch.finfo(depth.dtype).max)))
    jump = (dmax > depth * (1.0 + max_jump)) | (dmin * (1.0 + max_jump) < depth)
    return valid & (hole | jump)


def near_edges(depth: torch.Tensor, radius: int, max_jump: float = 0.03, quiet: torch.Tensor | None = None
               ) -> torch.Tensor:
    """Valid pixels [H,W] bool of a depth map [H,W] within ``radius`` pixels (Chebyshev) of one of its
    :func:`depth_edges` (``quiet``: its invalid pixels that make no edge); radius 0 gives the edges themselves.

    >>> d = torch.ones(3, 9); d[:, 5:] = 0.0
    >>> near_edges(d, 2)[1].int().tolist()
    [0, 0, 1, 1, 1, 0, 0, 0, 0]
    """
    if radius < 0:
        raise ValueError(f"near_edges needs radius >= 0, got {radius}")
    edges = depth_edges(depth, max_jump, quiet)
    if radius == 0:
        return edges
    grown = F.max_pool2d(edges[None, None].float(), 2 * radius + 1, stride=1, padding=radius)[0, 0] > 0
    return grown & (depth > 0)

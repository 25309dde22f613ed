"""Multi-view depth consistency as pure torch functions: forward-backward reprojection between a
reference and a source depth map, and the static and dynamic agreement tests built on it.

Shape key: N reference pixels (a flat list, usually only the ones still alive after earlier
filters), S source views, L dynamic levels, H, W source map size. Pixel centres are at integer
coordinates (u = fx x / z + cx), as everywhere in :mod:`mvs_pipeline.geometry`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Reprojection:
    """Result of :func:`forward_backward` for N reference pixels and one source view.

    dist [N]: pixel distance between the reference pixel and its round trip; rel [N]: relative depth
    difference |d_back - d_ref| / d_ref; depth_back [N]: the source depth carried back into the
    reference camera (z); valid [N] bool: the point projected inside the source map onto valid depth;
    uv_src [N,2]: where the reference point lands in the source map; depth_in_src [N]: its z in the
    source camera (<= 0 where it is behind the source).
    """

    dist: torch.Tensor
    rel: torch.Tensor
    depth_back: torch.Tensor
    valid: torch.Tensor
    uv_src: torch.Tensor
    depth_in_src: torch.Tensor


def sample_bilinear(image: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear samples of a map [H,W] at float pixel coords u, v [N] -> (values [N], inside [N] bool).

    A sample is ``inside`` only when all four neighbours lie in the map and are non-zero, so a
    depth of 0 (invalid) never blends into a sampled depth.

    >>> img = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    >>> sample_bilinear(img, torch.tensor([0.5]), torch.tensor([0.5]))[0].tolist()
    [2.5]
    """
    if image.ndim != 2:
        raise ValueError(f"sample_bilinear expects a [H,W] map, got {tuple(image.shape)}")
    H, W = image.shape
    if H < 2 or W < 2:
        raise ValueError(f"sample_bilinear needs a map of at least 2x2, got {H}x{W}")
    inside = (u >= 0) & (v >= 0) & (u <= W - 1) & (v <= H - 1)
    u = torch.where(inside, u, torch.zeros_like(u))  # also removes NaN/inf before indexing
    v = torch.where(inside, v, torch.zeros_like(v))
    # the cell's top-left corner, kept one short of the last row/column so 2x2 neighbours exist
    u0 = torch.floor(u).clamp(0, W - 2)
    v0 = torch.floor(v).clamp(0, H - 2)
    du = (u - u0).clamp(0, 1)
    dv = (v - v0).clamp(0, 1)
    u0 = u0.long()
    v0 = v0.long()
    flat = image.reshape(-1)
    i00 = v0 * W + u0
    a = flat[i00]
    b = flat[i00 + 1]
    c = flat[i00 + W]
    d = flat[i00 + W + 1]
    value = (a * (1 - du) + b * du) * (1 - dv) + (c * (1 - du) + d * du) * dv
    inside = inside & (a > 0) & (b > 0) & (c > 0) & (d > 0)
    return value, inside


def prepare_depth(depth: torch.Tensor) -> torch.Tensor:
    """Depth [H,W] stacked with its validity (depth > 0) as [1,2,H,W], the input :func:`sample_depth`
    and :func:`forward_backward` take to avoid rebuilding it for every reference."""
    return torch.stack([depth, (depth > 0).to(depth.dtype)])[None]


def sample_depth(depth: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear samples of a depth map [H,W] at float pixel coords u, v [N] -> (values [N], ok [N] bool).

    One fused ``grid_sample`` over the depth and its validity (depth > 0): a sample is ``ok`` when every
    neighbour with non-zero weight is valid and it lies inside the map, so invalid depth (0) never
    blends into a sample. Same values as :func:`sample_bilinear` where both are defined.

    >>> d = torch.tensor([[1.0, 2.0], [3.0, 0.0]])
    >>> val, ok = sample_depth(d, torch.tensor([0.5, 0.0]), torch.tensor([0.0, 0.5]))
    >>> val.tolist(), ok.tolist()
    ([1.5, 2.0], [True, True])
    """
    stack = prepare_depth(depth) if depth.ndim == 2 else depth
    if stack.ndim != 4 or stack.shape[:2] != (1, 2):
        raise ValueError(f"sample_depth expects a [H,W] map or prepare_depth's [1,2,H,W], got {tuple(depth.shape)}")
    H, W = stack.shape[-2:]
    grid = torch.stack([u * (2.0 / max(W - 1, 1)) - 1.0, v * (2.0 / max(H - 1, 1)) - 1.0], -1)
    grid = torch.nan_to_num(grid, nan=-2.0, posinf=-2.0, neginf=-2.0).to(stack.dtype)
    out = torch.nn.functional.grid_sample(stack, grid[None, None], mode="bilinear", padding_mode="zeros",
                                          align_corners=True)[0, :, 0]  # [2,N]
    inside = (u >= 0) & (v >= 0) & (u <= W - 1) & (v <= H - 1)
    return out[0], inside & (out[1] > 1.0 - 1e-4)


def forward_backward(uv_ref: torch.Tensor, depth_ref: torch.Tensor, K_ref: torch.Tensor,
                     K_src: torch.Tensor, src_from_ref: torch.Tensor, depth_src: torch.Tensor) -> Reprojection:
    """Carry reference pixels into a source view and back through the source's depth.

    uv_ref [N,2] pixel coordinates with depths depth_ref [N] (> 0); K_ref, K_src [3,3] at the
    resolution of their maps; src_from_ref [4,4] = src cam_from_world @ ref world_from_cam;
    depth_src [H,W] (0 = invalid) or its :func:`prepare_depth` form [1,2,H,W]. The reference point
    is projected into the source, the source depth is sampled there (bilinear, :func:`sample_depth`),
    that source point is projected back into the reference. ``dist``, ``rel`` and ``depth_back``
    are meaningful only where ``valid``.

    >>> K = torch.tensor([[10.0, 0, 5], [0, 10.0, 5], [0, 0, 1]])
    >>> uv = torch.tensor([[5.0, 5.0]]); d = torch.tensor([2.0])
    >>> r = forward_backward(uv, d, K, K, torch.eye(4), torch.full((11, 11), 2.0))
    >>> r.dist.tolist(), r.rel.tolist(), r.valid.tolist()
    ([0.0], [0.0], [True])
    """
    if uv_ref.ndim != 2 or uv_ref.shape[1] != 2 or depth_ref.shape != uv_ref.shape[:1]:
        raise ValueError(f"forward_backward expects uv [N,2] and depth [N], got {tuple(uv_ref.shape)}, "
                         f"{tuple(depth_ref.shape)}")
    T = src_from_ref.double()
    # ref pixel -> src: p = d * (K_src R K_ref^-1) [u v 1] + K_src t; back: q = d_s * (K_ref R^T K_src^-1) [us vs 1]
    # + K_ref (-R^T t). Composite 3x3s are folded in double once; per-pixel work is a few fused passes.
    A = (K_src.double() @ T[:3, :3] @ torch.linalg.inv(K_ref.double())).tolist()
    a = (K_src.double() @ T[:3, 3]).tolist()
    R_inv = T[:3, :3].T
    B = (K_ref.double() @ R_inv @ torch.linalg.inv(K_src.double())).tolist()
    b = (K_ref.double() @ (-R_inv @ T[:3, 3])).tolist()
    u = uv_ref[:, 0].contiguous()
    v = uv_ref[:, 1].contiguous()
    d = depth_ref

    def affine(row: list[float], x: torch.Tensor, y: torch.Tensor, scale: torch.Tensor, offset: float):
        out = x * row[0]
        out.add_(y, alpha=row[1]).add_(row[2]).mul_(scale).add_(offset)
        return out

    zs = affine(A[2], u, v, d, a[2])
    front = zs > 1e-9
    depth_in_src = zs.clone()
    inv_z = zs.clamp_(min=1e-9).reciprocal_()
    us = affine(A[0], u, v, d, a[0]).mul_(inv_z)
    vs = affine(A[1], u, v, d, a[1]).mul_(inv_z)
    d_src, ok = sample_depth(depth_src, us, vs)
    zr = affine(B[2], us, vs, d_src, b[2])
    back = zr > 1e-9
    inv_zr = zr.clamp(min=1e-9).reciprocal_()
    du = affine(B[0], us, vs, d_src, b[0]).mul_(inv_zr).sub_(u)
    dv = affine(B[1], us, vs, d_src, b[1]).mul_(inv_zr).sub_(v)
    dist = du.mul_(du).addcmul_(dv, dv).sqrt_()
    rel = (zr - d).abs_().div_(d)
    return Reprojection(dist, rel, zr, front & ok & back, torch.stack([us, vs], 1), depth_in_src)


def static_agreement(rep: Reprojection, max_reproj_px: float = 1.0, max_rel_depth: float = 0.01) -> torch.Tensor:
    """Per-pixel agreement [N] bool with one source: dist < max_reproj_px and rel < max_rel_depth."""
    return rep.valid & (rep.dist < max_reproj_px) & (rep.rel < max_rel_depth)


def dynamic_levels(rep: Reprojection, levels: torch.Tensor, px_per_level: float = 0.25,
                   rel_per_level: float = 1.0 / 1300.0) -> torch.Tensor:
    """Agreement with one source at each dynamic level n: [L,N] bool for levels [L] (e.g. 2..10).

    Level n accepts dist < n * px_per_level and rel < n * rel_per_level; the dynamic test keeps a
    pixel when some level n has at least n agreeing sources (:func:`dynamic_keep`).
    """
    lv = levels.to(rep.dist.dtype)[:, None]
    return rep.valid[None] & (rep.dist[None] < lv * px_per_level) & (rep.rel[None] < lv * rel_per_level)


def dynamic_keep(level_counts: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
    """Dynamic consistency decision [N] bool from per-level agreeing-source counts [L,N], levels [L].

    >>> dynamic_keep(torch.tensor([[2, 1], [2, 2], [3, 2]]), torch.tensor([2, 3, 4])).tolist()
    [True, False]
    """
    if level_counts.shape[0] != levels.shape[0]:
        raise ValueError(f"{level_counts.shape[0]} level counts for {levels.shape[0]} levels")
    return (level_counts >= levels.to(level_counts.dtype)[:, None]).any(0)

"""Surface normals from depth maps, as pure torch functions.

Shape key: H height, W width. Normals are unit vectors in the camera frame, oriented towards the
camera (n . p < 0 for the camera-frame point p).
"""

from __future__ import annotations

import torch

from .camera import backproject_depth


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-frame normals [H,W,3] and validity [H,W] of a depth map [H,W] with intrinsics K [3,3].

    Cross product of central differences of the back-projected points; at depth discontinuities the
    one-sided difference with the smaller depth jump is used. Pixels whose neighbourhood has no valid
    depth get the direction towards the camera (-ray) and validity False.

    >>> K = torch.tensor([[10.0, 0, 2], [0, 10.0, 2], [0, 0, 1]])
    >>> n, ok = normals_from_depth(torch.full((5, 5), 3.0), K)
    >>> [round(x, 4) for x in n[2, 2].tolist()], bool(ok[2, 2])
    ([0.0, 0.0, -1.0], True)
    """
    if depth.ndim != 2 or K.shape != (3, 3):
        raise ValueError(f"normals_from_depth expects depth [H,W] and K [3,3], got {tuple(depth.shape)}, "
                         f"{tuple(K.shape)}")
    H, W = depth.shape
    P = backproject_depth(depth[None], K[None].to(depth.dtype))[0]  # [H,W,3]
    valid = depth > 0
    pad_p = torch.nn.functional.pad(P.permute(2, 0, 1), (1, 1, 1, 1), mode="replicate").permute(1, 2, 0)
    pad_v = torch.nn.functional.pad(valid[None].float(), (1, 1, 1, 1))[0] > 0
    pad_z = pad_p[..., 2]
    z = P[..., 2]

    def one_sided(fwd_p, bwd_p, fwd_ok, bwd_ok, fwd_z, bwd_z):
        # prefer the side whose depth is closer to the centre's (keeps edges of foreground objects flat)
        jf = torch.where(fwd_ok, (fwd_z - z).abs(), torch.full_like(z, float("inf")))
        jb = torch.where(bwd_ok, (bwd_z - z).abs(), torch.full_like(z, float("inf")))
        use_f = (jf <= jb)[..., None]
        diff = torch.where(use_f, fwd_p - P, P - bwd_p)
        ok = fwd_ok | bwd_ok
        return diff, ok

    dx, okx = one_sided(pad_p[1:-1, 2:], pad_p[1:-1, :-2], pad_v[1:-1, 2:], pad_v[1:-1, :-2],
                        pad_z[1:-1, 2:], pad_z[1:-1, :-2])
    dy, oky = one_sided(pad_p[2:, 1:-1], pad_p[:-2, 1:-1], pad_v[2:, 1:-1], pad_v[:-2, 1:-1],
                        pad_z[2:, 1:-1], pad_z[:-2, 1:-1])
    n = torch.cross(dx, dy, dim=-1)
    norm = n.norm(dim=-1, keepdim=True)
    ok = valid & okx & oky & (norm[..., 0] > 1e-12)
    n = n / norm.clamp(min=1e-12)
    flip = (n * P).sum(-1, keepdim=True) > 0
    n = torch.where(flip, -n, n)
    ray = backproject_depth(torch.ones_like(depth)[None], K[None].to(depth.dtype))[0]
    ray = -ray / ray.norm(dim=-1, keepdim=True)
    n = torch.where(ok[..., None], n, ray)
    return n, ok

"""Surface normals from depth maps, as pure torch functions.

Shape key: H height, W width. Normals are unit vectors in the camera frame, oriented towards the
camera (n . p < 0 for the camera-frame point p).
"""

from __future__ import annotations

import torch


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-frame normals [H,W,3] and validity [H,W] of a depth map [H,W] with intrinsics K [3,3].

    Cross product of one-sided differences of the back-projected points along x and y, each taken
    on the side with the smaller depth jump (so object edges do not bend towards the background).
    Pixels whose neighbourhood has no valid depth get the direction towards the camera (-ray) and
    validity False.

    >>> K = torch.tensor([[10.0, 0, 2], [0, 10.0, 2], [0, 0, 1]])
    >>> n, ok = normals_from_depth(torch.full((5, 5), 3.0), K)
    >>> [round(x, 4) + 0.0 for x in n[2, 2].tolist()], bool(ok[2, 2])
    ([0.0, 0.0, -1.0], True)
    """
    if depth.ndim != 2 or K.shape != (3, 3):
        raise ValueError(f"normals_from_depth expects depth [H,W] and K [3,3], got {tuple(depth.shape)}, "
                         f"{tuple(K.shape)}")
    H, W = depth.shape
    Kd = K.to(depth.dtype)
    fx, fy, cx, cy = float(Kd[0, 0]), float(Kd[1, 1]), float(Kd[0, 2]), float(Kd[1, 2])
    # channel planes [H,W] of the camera-frame points (contiguous planes keep every pass fast)
    u = torch.arange(W, dtype=depth.dtype).sub_(cx).div_(fx)[None, :]
    v = torch.arange(H, dtype=depth.dtype).sub_(cy).div_(fy)[:, None]
    X, Y, Z = u * depth, v * depth, depth
    valid = depth > 0
    inf = torch.tensor(float("inf"), dtype=depth.dtype)

    def diffs(axis: int):
        """One-sided differences along ``axis``: the side with the smaller depth jump (keeps
        foreground edges from bending towards the background)."""
        def shift(t, step, fill):
            out = torch.full_like(t, fill)
            if axis == 1:
                (out[:, :-1].copy_(t[:, 1:]) if step > 0 else out[:, 1:].copy_(t[:, :-1]))
            else:
                (out[:-1].copy_(t[1:]) if step > 0 else out[1:].copy_(t[:-1]))
            return out
        vf = shift(valid, 1, False)
        vb = shift(valid, -1, False)
        jf = torch.where(vf, (shift(Z, 1, 0.0) - Z).abs(), inf)
        jb = torch.where(vb, (Z - shift(Z, -1, 0.0)).abs(), inf)
        use_f = jf <= jb
        comps = [torch.where(use_f, shift(c, 1, 0.0) - c, c - shift(c, -1, 0.0)) for c in (X, Y, Z)]
        return comps, vf | vb

    (ax, ay, az), okx = diffs(1)
    (bx, by, bz), oky = diffs(0)
    nx = ay * bz - az * by
    ny = az * bx - ax * bz
    nz = ax * by - ay * bx
    norm = (nx * nx + ny * ny + nz * nz).sqrt_()
    ok = valid & okx & oky & (norm > 1e-12)
    # orient towards the camera: n . p < 0
    sign = torch.where(nx * X + ny * Y + nz * Z > 0, -1.0, 1.0).to(depth.dtype) / norm.clamp(min=1e-12)
    rnorm = (u * u + v * v + 1).sqrt_()
    out = torch.stack([torch.where(ok, nx * sign, -u / rnorm), torch.where(ok, ny * sign, -v / rnorm),
                       torch.where(ok, nz * sign, -1 / rnorm)], -1)
    return out, ok

"""Plane-sweep homography warping of source-view features onto reference depth hypotheses.

Shape key: B batch, C channels, D depth hypotheses, H, W reference feature size, h, w source
feature size. Pixel centres sit at integer coordinates (u = fx x / z + cx) and sampling uses
``align_corners=True`` so pixel 0 maps to -1 and pixel W-1 to +1, as the official MVSTER code does.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .camera import pixel_grid


def relative_projection(K_src: torch.Tensor, src_from_world: torch.Tensor, K_ref: torch.Tensor,
                        ref_from_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Map reference pixels with depth to source pixels: returns (M [B,3,3], t [B,3]).

    A reference pixel p = (u, v, 1) at depth d lands at source homogeneous coordinates
    ``M @ p * d + t`` with M = K_src R_src R_ref^T K_ref^-1 and t = K_src (t_src - R_src R_ref^T t_ref).
    Computed in float64 and returned in the dtype of ``K_src``.

    >>> K = torch.eye(3)[None]; T = torch.eye(4)[None]
    >>> M, t = relative_projection(K, T, K, T)
    >>> M[0].tolist() == torch.eye(3).tolist(), t[0].tolist()
    (True, [0.0, 0.0, 0.0])
    """
    dt = K_src.dtype
    Ks, Kr = K_src.double(), K_ref.double()
    Rs, ts = src_from_world[:, :3, :3].double(), src_from_world[:, :3, 3].double()
    Rr, tr = ref_from_world[:, :3, :3].double(), ref_from_world[:, :3, 3].double()
    R_rel = Rs @ Rr.transpose(1, 2)
    t_rel = ts - (R_rel @ tr[..., None])[..., 0]
    M = Ks @ R_rel @ torch.linalg.inv(Kr)
    t = (Ks @ t_rel[..., None])[..., 0]
    return M.to(dt), t.to(dt)


def reference_rays(M: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """M @ (u, v, 1) for every reference pixel: [B,3,H*W] (the depth-1 source point, homogeneous)."""
    pix = pixel_grid(height, width, device=M.device, dtype=M.dtype).reshape(3, height * width)
    return M @ pix


def grid_from_rays(rays: torch.Tensor, t: torch.Tensor, depth: torch.Tensor, src_hw: tuple[int, int]
                   ) -> torch.Tensor:
    """Sampling grid [B,D,N,2] for depths [B,D,N] along rays [B,3,N] (see :func:`warp_grid`)."""
    h, w = src_hw
    # planar [B,D,N] arithmetic (vectorises well), one interleave at the end. The normalisation
    # g = x * s / z - 1 is folded into the ray: g = (x * s - z) / z, so each coordinate is one
    # addcmul and one multiply.
    z = torch.addcmul(t[:, 2, None, None], rays[:, None, 2], depth)
    inv_z = z.masked_fill_(z == 0, 1e-4).reciprocal_()
    sx, sy = 2.0 / (w - 1), 2.0 / (h - 1)
    gx = torch.addcmul((t[:, 0] * sx - t[:, 2])[:, None, None], (rays[:, 0] * sx - rays[:, 2])[:, None], depth)
    gy = torch.addcmul((t[:, 1] * sy - t[:, 2])[:, None, None], (rays[:, 1] * sy - rays[:, 2])[:, None], depth)
    return torch.stack([gx.mul_(inv_z), gy.mul_(inv_z)], dim=-1)


def warp_grid(M: torch.Tensor, t: torch.Tensor, hypotheses: torch.Tensor, src_hw: tuple[int, int]) -> torch.Tensor:
    """Normalised sampling grid [B,D*H,W,2] for ``grid_sample`` (align_corners=True).

    M [B,3,3], t [B,3] from :func:`relative_projection`; hypotheses [B,D,H,W] reference depths;
    src_hw the source feature size (h, w). Points with z == 0 get z = 1e-4 (the official guard);
    points behind the camera are not masked (also as the official code).
    """
    B, D, H, W = hypotheses.shape
    rays = reference_rays(M, H, W)
    return grid_from_rays(rays, t, hypotheses.reshape(B, D, H * W), src_hw).view(B, D * H, W, 2)


def warp_grid_straight(M: torch.Tensor, t: torch.Tensor, hypotheses: torch.Tensor, src_hw: tuple[int, int]
                       ) -> torch.Tensor:
    """:func:`warp_grid` computed the way the official code does (points [B,3,D,HW] by broadcasting,
    then divide and normalise); same values, kept as the straight-port baseline."""
    B, D, H, W = hypotheses.shape
    pix = pixel_grid(H, W, device=hypotheses.device, dtype=hypotheses.dtype).reshape(1, 3, H * W).expand(B, 3, -1)
    rot = torch.matmul(M, pix)  # [B,3,HW]
    xyz = rot.unsqueeze(2).repeat(1, 1, D, 1) * hypotheses.reshape(B, 1, D, H * W) + t.reshape(B, 3, 1, 1)
    z = xyz[:, 2:3]
    z = torch.where(z == 0, torch.full_like(z, 1e-4), z)
    xy = xyz[:, :2] / z
    h, w = src_hw
    gx = xy[:, 0] / ((w - 1) / 2) - 1
    gy = xy[:, 1] / ((h - 1) / 2) - 1
    return torch.stack([gx, gy], dim=3).reshape(B, D * H, W, 2)


def homography_warp(src_feat: torch.Tensor, M: torch.Tensor, t: torch.Tensor,
                    hypotheses: torch.Tensor) -> torch.Tensor:
    """Warp source features [B,C,h,w] onto reference hypotheses [B,D,H,W] -> [B,C,D,H,W].

    Bilinear sampling with zero padding outside the source image.
    """
    B, C, h, w = src_feat.shape
    _, D, H, W = hypotheses.shape
    grid = warp_grid(M, t, hypotheses, (h, w))
    out = F.grid_sample(src_feat, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.view(B, C, D, H, W)

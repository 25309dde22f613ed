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


def warp_grid(M: torch.Tensor, t: torch.Tensor, hypotheses: torch.Tensor, src_hw: tuple[int, int]) -> torch.Tensor:
    """Normalised sampling grid [B,D*H,W,2] for ``grid_sample`` (align_corners=True).

    M [B,3,3], t [B,3] from :func:`relative_projection`; hypotheses [B,D,H,W] reference depths;
    src_hw the source feature size (h, w). Points with z == 0 get z = 1e-4 (the official guard);
    points behind the camera are not masked (also as the official code).
    """
    B, D, H, W = hypotheses.shape
    pix = pixel_grid(H, W, device=hypotheses.device, dtype=hypotheses.dtype).reshape(3, H * W)
    rays = M @ pix  # [B,3,HW]
    xyz = rays[:, :, None, :] * hypotheses.reshape(B, 1, D, H * W) + t[:, :, None, None]  # [B,3,D,HW]
    z = xyz[:, 2]
    z = torch.where(z == 0, torch.full_like(z, 1e-4), z)
    h, w = src_hw
    gx = xyz[:, 0] / z / ((w - 1) / 2) - 1
    gy = xyz[:, 1] / z / ((h - 1) / 2) - 1
    return torch.stack([gx, gy], dim=-1).reshape(B, D * H, W, 2)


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

"""Pinhole camera geometry as batched torch functions.

Shape key: B batch, N points, H height, W width. Pixel centres are at integer coordinates
(COLMAP's convention shifted by 0.5 is not used: u = fx * x / z + cx with pixel (0, 0) centred at 0).
"""

from __future__ import annotations

import torch


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel coordinates [3,H,W] (u, v, 1) with u along width.

    >>> pixel_grid(2, 3)[:, 1, 2].tolist()
    [2.0, 1.0, 1.0]
    """
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                          torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u, v, torch.ones_like(u)], dim=0)


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms [...,4,4] (R^T, -R^T t), exact for rotations."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R.transpose(-1, -2)
    out[..., :3, 3:] = -R.transpose(-1, -2) @ t
    out[..., 3, 3] = 1
    return out


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply transforms T [B,4,4] to points [B,N,3] -> [B,N,3]."""
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def backproject_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points [B,H,W,3] of depth maps [B,H,W] (z-depth) with intrinsics K [B,3,3].

    >>> K = torch.tensor([[[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]]])
    >>> backproject_depth(torch.full((1, 2, 2), 4.0), K)[0, 1, 1].tolist()
    [0.0, 0.0, 4.0]
    """
    B, H, W = depth.shape
    pix = pixel_grid(H, W, device=depth.device, dtype=depth.dtype).reshape(3, -1)
    rays = torch.linalg.inv(K) @ pix  # [B,3,HW]
    return (rays * depth.reshape(B, 1, -1)).transpose(1, 2).reshape(B, H, W, 3)


def backproject_pixels(uv: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points [N,3] of pixels uv [N,2] with z-depths [N] and intrinsics K [3,3].

    >>> K = torch.tensor([[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]])
    >>> backproject_pixels(torch.tensor([[3.0, 1.0]]), torch.tensor([4.0]), K)[0].tolist()
    [4.0, 0.0, 4.0]
    """
    rays = torch.linalg.inv(K.double()).to(uv.dtype) @ torch.cat([uv, torch.ones_like(uv[:, :1])], 1).T
    return (rays * depth[None]).T


def depth_to_world_points(depth: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor) -> torch.Tensor:
    """World points [B,H,W,3] of depth maps [B,H,W], intrinsics [B,3,3], poses [B,4,4]."""
    B, H, W = depth.shape
    cam = backproject_depth(depth, K).reshape(B, -1, 3)
    return transform_points(invert_pose(cam_from_world), cam).reshape(B, H, W, 3)


def project_points(points_cam: torch.Tensor, K: torch.Tensor, eps: float = 1e-8
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points [B,N,3] with K [B,3,3] -> (uv [B,N,2], z [B,N]).

    Points with z <= eps get uv from a clamped z; callers mask them with ``z > eps``.
    """
    z = points_cam[..., 2]
    proj = points_cam @ K.transpose(-1, -2)
    uv = proj[..., :2] / z.clamp(min=eps).unsqueeze(-1)
    return uv, z


def camera_centers(cam_from_world: torch.Tensor) -> torch.Tensor:
    """Camera centres in world coordinates [B,3] from poses [B,4,4]."""
    R = cam_from_world[..., :3, :3]
    t = cam_from_world[..., :3, 3:]
    return (-R.transpose(-1, -2) @ t)[..., 0]

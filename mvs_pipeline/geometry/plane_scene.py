"""Analytic textured-plane scenes rendered by ray casting: images with exact depth, for tests and
smoke training of the depth network (no files, no renderer dependency).

Shape key: V views, H, W image size, P planes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .camera import invert_pose, pixel_grid


@dataclass
class PlaneScene:
    """Rendered views: images [V,3,H,W] in [0,1], depth [V,H,W] (0 = no surface), K [V,3,3],
    cam_from_world [V,4,4], depth_min / depth_max (floats bounding the visible depths)."""

    images: torch.Tensor
    depth: torch.Tensor
    K: torch.Tensor
    cam_from_world: torch.Tensor
    depth_min: float
    depth_max: float


def _look_at(center: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """cam_from_world [4,4] of a camera at ``center`` looking at ``target`` (y down, z forward)."""
    z = target - center
    z = z / z.norm()
    up = torch.tensor([0.0, -1.0, 0.0], dtype=center.dtype)
    x = torch.linalg.cross(up, z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    world_from_cam = torch.eye(4, dtype=center.dtype)
    world_from_cam[:3, :3] = torch.stack([x, y, z], dim=1)
    world_from_cam[:3, 3] = center
    return invert_pose(world_from_cam)


def _texture(points: torch.Tensor, gen: torch.Generator, octaves: int = 6) -> torch.Tensor:
    """Procedural colour [...,3] in [0,1] at world points [...,3]: sums of random oriented sinusoids."""
    out = torch.zeros(*points.shape[:-1], 3, dtype=points.dtype)
    for o in range(octaves):
        freq = 2.0 * (1.7 ** o)
        direction = torch.randn(3, 3, generator=gen, dtype=points.dtype)
        phase = torch.rand(3, generator=gen, dtype=points.dtype) * 6.283
        out += torch.sin(points @ direction.T * freq + phase) / (1.0 + 0.5 * o)
    return torch.sigmoid(1.5 * out)


def render_plane_scene(height: int = 128, width: int = 160, num_views: int = 3, seed: int = 0,
                       baseline: float = 0.3) -> PlaneScene:
    """A tilted back wall, a floor and two floating rectangles seen by ``num_views`` cameras.

    View 0 looks down +z from the origin; the others sit on a small arc of radius ``baseline``
    around it, all looking at the scene centre ~3.5 units away.
    """
    gen = torch.Generator().manual_seed(seed)
    dt = torch.float64
    f = 0.9 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=dt)
    target = torch.tensor([0.0, 0.0, 3.5], dtype=dt)
    poses = []
    for v in range(num_views):
        if v == 0:
            center = torch.zeros(3, dtype=dt)
        else:
            ang = 2 * torch.pi * (v - 1) / max(num_views - 1, 1) + 0.3 * torch.rand(1, generator=gen, dtype=dt).item()
            center = baseline * torch.tensor([torch.cos(torch.tensor(ang)), 0.6 * torch.sin(torch.tensor(ang)), 0.0],
                                             dtype=dt)
        poses.append(_look_at(center, target) if v else torch.eye(4, dtype=dt))
    jitter = lambda s: (torch.rand(1, generator=gen, dtype=dt).item() - 0.5) * s  # noqa: E731
    # planes: (point, normal, axis_u, axis_v, half extents or None for unbounded)
    planes = [
        (torch.tensor([0.0, 0.0, 5.0 + jitter(0.5)], dtype=dt), torch.tensor([0.15 + jitter(0.2), 0.1, -1.0], dtype=dt),
         None, None, None),
        (torch.tensor([0.0, 1.2, 0.0], dtype=dt), torch.tensor([0.0, -1.0, 0.05], dtype=dt), None, None, None),
        (torch.tensor([-0.7 + jitter(0.3), -0.2, 3.0 + jitter(0.4)], dtype=dt),
         torch.tensor([0.3, 0.0, -1.0], dtype=dt), torch.tensor([1.0, 0.0, 0.3], dtype=dt),
         torch.tensor([0.0, 1.0, 0.0], dtype=dt), (0.5, 0.6)),
        (torch.tensor([0.8 + jitter(0.3), 0.3, 2.4 + jitter(0.3)], dtype=dt),
         torch.tensor([-0.2, 0.2, -1.0], dtype=dt), torch.tensor([1.0, 0.0, -0.2], dtype=dt),
         torch.tensor([0.0, 1.0, 0.2], dtype=dt), (0.35, 0.35)),
    ]
    tex_gen = torch.Generator().manual_seed(seed + 1000)
    images, depths = [], []
    pix = pixel_grid(height, width, dtype=dt).reshape(3, -1)
    for T in poses:
        world_from_cam = invert_pose(T)
        dirs_cam = torch.linalg.inv(K) @ pix  # [3,N], z = 1
        dirs = (world_from_cam[:3, :3] @ dirs_cam).T  # [N,3]
        origin = world_from_cam[:3, 3]
        best = torch.full((dirs.shape[0],), float("inf"), dtype=dt)
        best_pid = torch.full((dirs.shape[0],), -1, dtype=torch.long)
        for pid, (p0, n, au, av, ext) in enumerate(planes):
            n = n / n.norm()
            denom = dirs @ n
            s = ((p0 - origin) @ n) / denom  # ray parameter = camera z (dirs have z_cam = 1)
            ok = (s > 0.1) & torch.isfinite(s)
            if ext is not None:
                hit = origin + s[:, None] * dirs - p0
                ok &= ((hit @ (au / au.norm())).abs() <= ext[0]) & ((hit @ (av / av.norm())).abs() <= ext[1])
            closer = ok & (s < best)
            best = torch.where(closer, s, best)
            best_pid = torch.where(closer, torch.full_like(best_pid, pid), best_pid)
        hit = origin + best.clamp(max=1e6)[:, None] * dirs
        gen_t = torch.Generator().manual_seed(tex_gen.initial_seed())
        color = _texture(hit, gen_t)
        color = color * (0.75 + 0.25 * (best_pid[:, None].to(dt) / len(planes)))  # per-plane shading
        valid = torch.isfinite(best)
        color[~valid] = 0.0
        images.append(color.T.reshape(3, height, width))
        depths.append(torch.where(valid, best, torch.zeros_like(best)).reshape(height, width))
    depth = torch.stack(depths)
    vis = depth[depth > 0]
    return PlaneScene(images=torch.stack(images).float(), depth=depth.float(), K=K.expand(num_views, 3, 3).float(),
                      cam_from_world=torch.stack(poses).float(), depth_min=float(vis.min()) * 0.9,
                      depth_max=float(vis.max()) * 1.1)

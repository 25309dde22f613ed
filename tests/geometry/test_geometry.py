import numpy as np
import torch

from mvs_pipeline.geometry import (
    apply_similarity,
    backproject_depth,
    camera_centers,
    depth_to_world_points,
    invert_pose,
    project_points,
    transform_points,
    umeyama,
)


def _pose(seed=0):
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    if torch.det(q) < 0:
        q[:, 0] *= -1
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = q
    T[:3, 3] = torch.randn(3, generator=g, dtype=torch.float64)
    return T


def test_backproject_project_roundtrip():
    K = torch.tensor([[[100.0, 0, 16], [0, 120, 12], [0, 0, 1]]], dtype=torch.float64)
    depth = torch.rand(1, 24, 32, dtype=torch.float64) + 1
    pts = backproject_depth(depth, K).reshape(1, -1, 3)
    uv, z = project_points(pts, K)
    v, u = torch.meshgrid(torch.arange(24.0), torch.arange(32.0), indexing="ij")
    assert torch.allclose(uv[0, :, 0], u.flatten().double()) and torch.allclose(uv[0, :, 1], v.flatten().double())
    assert torch.allclose(z, depth.reshape(1, -1))


def test_world_points_and_centers():
    T = _pose()[None]
    assert torch.allclose(invert_pose(T) @ T, torch.eye(4, dtype=torch.float64)[None])
    K = torch.tensor([[[50.0, 0, 4], [0, 50, 4], [0, 0, 1]]], dtype=torch.float64)
    depth = torch.full((1, 8, 8), 3.0, dtype=torch.float64)
    world = depth_to_world_points(depth, K, T).reshape(1, -1, 3)
    back = transform_points(T, world)
    assert torch.allclose(back[..., 2], depth.reshape(1, -1))
    c = camera_centers(T)
    assert torch.allclose(transform_points(T, c[:, None])[0, 0], torch.zeros(3, dtype=torch.float64), atol=1e-12)


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    R = _pose(3)[:3, :3].numpy()
    dst = apply_similarity(3.5, R, np.array([1.0, -2, 0.5]), src)
    s, R2, t2 = umeyama(src, dst)
    assert abs(s - 3.5) < 1e-9 and np.allclose(R2, R) and np.allclose(t2, [1, -2, 0.5])

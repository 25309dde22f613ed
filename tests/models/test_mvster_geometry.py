import pytest
import torch

from mvs_pipeline.geometry.hypotheses import (
    inverse_depth_hypotheses,
    propagate_inverse_range,
    range_hypotheses,
)
from mvs_pipeline.geometry.warping import homography_warp, relative_projection, warp_grid


def _pose(angle: float, t) -> torch.Tensor:
    c, s = torch.cos(torch.tensor(angle)), torch.sin(torch.tensor(angle))
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    T[:3, 3] = torch.tensor(t)
    return T


def test_warp_matches_hand_projection():
    H, W = 12, 16
    K_ref = torch.tensor([[20.0, 0, 7.5], [0, 22.0, 5.5], [0, 0, 1]])
    K_src = torch.tensor([[18.0, 0, 8.0], [0, 19.0, 6.0], [0, 0, 1]])
    T_ref = _pose(0.05, [0.1, -0.05, 0.0])
    T_src = _pose(-0.08, [-0.3, 0.02, 0.1])
    depth = 6.0
    # features that are affine in the source pixel coordinates: bilinear sampling reproduces them exactly
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    feat = torch.stack([u, v, torch.ones_like(u)])[None]
    M, t = relative_projection(K_src[None], T_src[None], K_ref[None], T_ref[None])
    hyp = torch.full((1, 1, H, W), depth)
    warped = homography_warp(feat, M, t, hyp)[0, :, 0]  # [3,H,W]
    # hand computation: back-project, to world, to source, project
    for (py, px) in [(0, 0), (3, 7), (11, 15), (6, 2)]:
        ray = torch.linalg.inv(K_ref) @ torch.tensor([float(px), float(py), 1.0])
        X_ref = ray * depth
        R, tr = T_ref[:3, :3], T_ref[:3, 3]
        X_world = R.T @ (X_ref - tr)
        X_src = T_src[:3, :3] @ X_world + T_src[:3, 3]
        uv = (K_src @ X_src)[:2] / X_src[2]
        inside = 0 <= uv[0] <= W - 1 and 0 <= uv[1] <= H - 1
        if inside:
            assert torch.allclose(warped[:2, py, px], uv, atol=1e-3), (py, px, warped[:2, py, px], uv)
            assert warped[2, py, px] == pytest.approx(1.0, abs=1e-5)
        else:
            assert warped[2, py, px] < 1.0  # zero padding outside the source
    assert warped[2].gt(0.999).float().mean() > 0.5  # most pixels land inside in this set-up


def test_warp_identity_same_camera():
    feat = torch.rand(1, 4, 8, 10)
    K = torch.tensor([[[10.0, 0, 4.5], [0, 10.0, 3.5], [0, 0, 1]]])
    T = torch.eye(4)[None]
    M, t = relative_projection(K, T, K, T)
    hyp = torch.rand(1, 3, 8, 10) + 1
    warped = homography_warp(feat, M, t, hyp)
    assert warped.shape == (1, 4, 3, 8, 10)
    assert torch.allclose(warped, feat[:, :, None].expand_as(warped), atol=1e-5)


def test_warp_grid_shape_and_gradcheck():
    K = torch.tensor([[[6.0, 0, 2.5], [0, 6.0, 2.0], [0, 0, 1]]], dtype=torch.float64)
    M, t = relative_projection(K, _pose(0.1, [0.2, 0, 0])[None].double(), K, torch.eye(4, dtype=torch.float64)[None])
    hyp = (torch.rand(1, 2, 5, 6, dtype=torch.float64) + 2).requires_grad_()
    assert warp_grid(M, t, hyp, (5, 6)).shape == (1, 10, 6, 2)
    feat = torch.rand(1, 2, 5, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, d: homography_warp(f, M, t, d), (feat, hyp), eps=1e-6, atol=1e-4)


def test_inverse_hypotheses_endpoints_and_order():
    dmin, dmax = torch.tensor([2.0, 425.0]), torch.tensor([10.0, 931.15])
    hyp = inverse_depth_hypotheses(dmin, dmax, 8, 3, 4)
    assert hyp.shape == (2, 8, 3, 4)
    assert torch.allclose(hyp[:, 0], dmax[:, None, None].expand(2, 3, 4))  # far first
    assert torch.allclose(hyp[:, -1], dmin[:, None, None].expand(2, 3, 4))
    assert (hyp[:, 1:] < hyp[:, :-1]).all()  # strictly far to near
    inv_steps = (1 / hyp[:, 1:] - 1 / hyp[:, :-1])[:, :, 0, 0]
    assert torch.allclose(inv_steps, inv_steps[:, :1].expand_as(inv_steps), rtol=1e-4)  # uniform in 1/d
    with pytest.raises(ValueError):
        inverse_depth_hypotheses(dmin, dmax, 1, 3, 4)


def test_range_propagation_subdivides_winning_bin():
    dmin, dmax = torch.tensor([425.0]), torch.tensor([931.15])
    hyp = inverse_depth_hypotheses(dmin, dmax, 8, 2, 2)
    win = torch.tensor([[[0, 3], [7, 5]]])
    depth = torch.gather(hyp, 1, win[:, None]).squeeze(1)
    inv_near, inv_far = propagate_inverse_range(depth, hyp, 0.5)
    step = (1 / hyp[0, 1, 0, 0] - 1 / hyp[0, 0, 0, 0]).item()
    assert step == pytest.approx(1.83e-4, rel=0.01)  # the DTU figure in the official notes
    assert torch.allclose(inv_near - inv_far, torch.full_like(inv_near, step), rtol=1e-4)  # width = one bin
    nxt = range_hypotheses(inv_near, inv_far, 8, 2, 2)
    inv_next = 1 / nxt
    assert torch.allclose(inv_next[:, 0], 1 / depth - step / 2, rtol=1e-5)  # endpoints included
    assert torch.allclose(inv_next[:, -1], 1 / depth + step / 2, rtol=1e-5)
    assert (nxt[:, 1:] < nxt[:, :-1]).all()
    assert torch.allclose(inv_next[:, 1] - inv_next[:, 0], torch.full_like(inv_near, step / 7), rtol=1e-3)
    # upsampled to the next resolution: bilinear, corners kept (align_corners=True)
    up = range_hypotheses(inv_near, inv_far, 4, 4, 4)
    assert up.shape == (1, 4, 4, 4)
    assert torch.allclose(up[:, :, 0, 0], range_hypotheses(inv_near, inv_far, 4, 2, 2)[:, :, 0, 0])


def test_straight_and_fast_warp_grids_agree():
    from mvs_pipeline.geometry.warping import warp_grid_straight

    K = torch.tensor([[[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]])
    M, t = relative_projection(K, _pose(0.1, [0.3, 0.05, 0.0])[None], K, torch.eye(4)[None])
    hyp = torch.rand(1, 3, 24, 32) * 4 + 1
    assert torch.allclose(warp_grid(M, t, hyp, (24, 32)), warp_grid_straight(M, t, hyp, (24, 32)), atol=1e-5)

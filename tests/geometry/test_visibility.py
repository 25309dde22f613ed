import pytest
import torch

from mvs_pipeline.geometry.consistency import forward_backward, prepare_depth
from mvs_pipeline.geometry.visibility import depth_edges, near_edges, sees_past

K = torch.tensor([[20.0, 0, 10], [0, 20.0, 10], [0, 0, 1]])


def _pose(tx: float) -> torch.Tensor:
    T = torch.eye(4)
    T[0, 3] = tx
    return T


def test_sees_past_free_space_and_occlusion():
    # the source, shifted 0.5 along x, looks at a wall at depth 4; points at depth 2 float in front of it
    # (the source sees the wall through them), points at depth 6 lie behind it (occluded: no violation)
    uv = torch.tensor([[10.0, 10.0], [10.0, 10.0], [12.0, 8.0]])
    d = torch.tensor([2.0, 6.0, 3.96])
    wall = torch.full((21, 21), 4.0)
    rep = forward_backward(uv, d, K, K, _pose(0.5), wall)
    out = sees_past(rep, wall, margin=0.02)
    assert out.shape == (3,) and out.dtype == torch.bool
    # 3.96 is within the 2 % margin of the wall: the same surface, not a violation
    assert out.tolist() == [True, False, False]
    assert sees_past(rep, prepare_depth(wall), margin=0.02).tolist() == out.tolist()


def test_sees_past_needs_evidence():
    uv = torch.tensor([[10.0, 10.0], [10.0, 10.0]])
    d = torch.tensor([2.0, 2.0])
    rep = forward_backward(uv, d, K, K, _pose(0.5), torch.full((21, 21), 4.0))
    # untrusted depth (0) around where the point lands, or a point that leaves the map: no violation
    holes = torch.full((21, 21), 4.0)
    holes[:, 13:17] = 0.0
    assert sees_past(rep, holes).tolist() == [False, False]
    far = forward_backward(uv, d, K, K, _pose(30.0), torch.full((21, 21), 4.0))
    assert not sees_past(far, torch.full((21, 21), 4.0)).any()
    with pytest.raises(ValueError):
        sees_past(rep, holes, margin=-0.1)


def test_depth_edges_jumps_and_invalid():
    d = torch.full((6, 8), 2.0)
    d[:, 5:] = 2.1  # a 5 % step: an edge at 3 % but not at 10 %
    d[0, 0] = 0.0   # an invalid pixel: its valid neighbours are edges, itself is not
    e = depth_edges(d, 0.03)
    assert e.shape == (6, 8) and e.dtype == torch.bool
    assert e[3, 4] and e[3, 5] and not e[3, 3] and not e[3, 6]
    assert e[0, 1] and e[1, 1] and e[1, 0] and not e[0, 0]
    assert not depth_edges(d, 0.10)[3, 4]
    # no jump makes an edge at inf; the invalid pixel's neighbours still are
    assert depth_edges(d, float("inf")).nonzero().tolist() == [[0, 1], [1, 0], [1, 1]]
    # the map's border is no silhouette
    assert not depth_edges(torch.ones(4, 4)).any()
    with pytest.raises(ValueError):
        depth_edges(torch.ones(2, 3, 3))


def test_depth_edges_quiet_pixels_make_no_edge():
    d = torch.full((6, 14), 2.0)
    d[2:4, 2:4] = 0.0  # an unconfident patch inside an object mask
    d[:, 11:] = 0.0    # what lies outside the mask
    d[:, 8] = 2.2      # a 10 % step: a depth jump
    inside = torch.zeros(6, 14, dtype=torch.bool)
    inside[:, :11] = True
    plain = depth_edges(d, 0.03)
    quiet = depth_edges(d, 0.03, quiet=inside)
    assert plain[1, 1] and plain[4, 4] and plain[2, 10]  # around the patch, and beside the outside
    assert not quiet[1:5, 1:5].any()  # the patch inside the mask borders no edge
    assert quiet[2, 10]  # the mask's border stays an edge
    assert quiet[0, 7] and quiet[0, 8] and quiet[0, 9]  # a jump among valid pixels is one whatever quiet says
    assert not (quiet & ~plain).any()
    assert not (near_edges(d, 1, 0.03, inside) & ~near_edges(d, 1, 0.03)).any()
    assert near_edges(d, 1, 0.03)[1, 0] and not near_edges(d, 1, 0.03, inside)[1, 0]
    with pytest.raises(ValueError, match="quiet"):
        depth_edges(d, 0.03, quiet=inside[:, :5])


def test_near_edges_radius():
    d = torch.ones(5, 12)
    d[:, 8:] = 0.0
    for radius in (0, 1, 3):
        row = near_edges(d, radius)[2]
        # the edge is column 7 (beside the invalid region); invalid pixels are never returned
        assert row.nonzero().flatten().tolist() == list(range(7 - radius, 8))
    with pytest.raises(ValueError):
        near_edges(d, -1)

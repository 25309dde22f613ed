"""Trimming the Poisson surface where nothing was seen (stages/mesh/trim.py, geometry/free_space.py)."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
from scenes import render_scene, write_workspace

from mvs_pipeline.geometry import free_space
from mvs_pipeline.stages.mesh.trim import unseen_vertices


def _grid(lo: float, hi: float, z: float, step: float) -> np.ndarray:
    t = np.arange(lo, hi + 1e-9, step)
    x, y = np.meshgrid(t, t)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)


def test_doctests():
    assert doctest.testmod(free_space).failed == 0


def test_free_space_bad_input():
    with pytest.raises(ValueError):
        free_space.free_space_votes(np.zeros((2, 3)), np.ones(4), np.eye(3), np.eye(4), 0.1)
    with pytest.raises(ValueError):
        free_space.distance_to_cloud(np.zeros((2, 3)), np.zeros((2, 3)), 0.0)
    assert np.isinf(free_space.distance_to_cloud(np.zeros((2, 3)), np.zeros((0, 3)), 1.0)).all()


@pytest.fixture(scope="module")
def table_ws(tmp_path_factory):
    scene = render_scene("table", num_cams=8, width=160, height=120)
    ws = write_workspace(scene, tmp_path_factory.mktemp("trim") / "ws")  # with the exact depth maps
    return scene, ws


def test_skirt_and_bubble_are_trimmed_the_seen_ground_kept(table_ws):
    """A surface over [-2,2]^2 at the plate's height (the plate is [-1,1]^2) and a bubble floating
    above the plate's corner whose vertices are in the cloud (floaters): the skirt past the plate's
    edge goes for its distance to the cloud, the bubble because the depth maps see the plate through
    it, the open plate stays."""
    scene, ws = table_ws
    ground = _grid(-2.0, 2.0, 0.0, 0.02)
    bubble = _grid(0.6, 0.9, 0.3, 0.02) + [0.0, -0.1, 0.0]
    vertices = np.concatenate([ground, bubble])
    cloud = np.concatenate([scene.visible_surface_points(n=60_000, min_views=2), bubble])
    remove, info = unseen_vertices(ws, vertices, cloud, 0.05, carve_views=2)
    g, b = remove[:len(ground)], remove[len(ground):]
    skirt = np.abs(ground[:, :2]).max(1) > 1.1
    open_plate = (np.abs(ground[:, 0]) < 0.9) & (ground[:, 1] > 0.6) & (ground[:, 1] < 0.9)
    assert g[skirt].all()
    assert g[open_plate].mean() < 0.02
    assert b.mean() > 0.9 and info["carved_vertices"] >= 0.9 * len(bubble) and info["carve_depth_maps"] == 8
    # without carving the bubble stays: its vertices are near cloud points
    remove, info = unseen_vertices(ws, vertices, cloud, 0.05, carve_views=0)
    assert not remove[len(ground):].any() and "carved_vertices" not in info


def test_thin_parts_seen_by_the_photos_are_kept(table_ws):
    """The torus (a thin part, 0.08 tube radius) sampled as vertices: nothing of it is trimmed."""
    scene, ws = table_ws
    cloud = scene.visible_surface_points(n=60_000, min_views=2)
    torus = cloud[(np.linalg.norm(cloud[:, :2] - [-0.1, -0.55], axis=1) < 0.36) & (cloud[:, 2] > 0.02)]
    remove, _ = unseen_vertices(ws, torus[::3], cloud, 0.05, carve_views=2)
    assert len(torus) > 300 and remove.mean() < 0.01


def test_sparse_surface_is_kept_only_where_the_pixel_footprint_explains_it():
    """A grid of points 0.5 apart and vertices halfway between them (0.35 from the nearest point):
    kept without a footprint (sparse: the spacing allows up to cap x distance = 0.4), kept where each
    pixel covers 0.3 (a far surface, sampled as finely as the photos can), removed where a pixel covers
    0.01 (stray points near the cameras: the surface between them was never seen)."""
    cloud = _grid(0.0, 5.0, 0.0, 0.5)
    between = _grid(0.25, 4.75, 0.0, 0.5)
    assert not free_space.far_from_cloud(between, cloud, 0.1).any()
    assert not free_space.far_from_cloud(between, cloud, 0.1, footprint=np.full(len(between), 0.3)).any()
    assert free_space.far_from_cloud(between, cloud, 0.1, footprint=np.full(len(between), 0.01)).all()
    # points on the grid itself stay whatever the footprint
    assert not free_space.far_from_cloud(cloud, cloud, 0.1, footprint=np.full(len(cloud), 0.01)).any()
    with pytest.raises(ValueError, match="footprint"):
        free_space.far_from_cloud(between, cloud, 0.1, footprint=np.ones(3))


def test_pixel_footprint_is_the_finest_view():
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1]])
    near, far = np.eye(4), np.eye(4)
    far[2, 3] = 3.0  # the same axis, 3 farther back
    pts = np.array([[0.0, 0, 1], [0.0, 0, -1], [100.0, 0, 1]])  # framed by both; only the far one; none
    fp = free_space.pixel_footprint(pts, np.stack([K, K]), np.stack([near, far]), np.array([[100, 100]] * 2))
    np.testing.assert_allclose(fp[:2], [0.01, 0.02])
    assert np.isinf(fp[2])
    with pytest.raises(ValueError):
        free_space.pixel_footprint(pts, K, near, np.array([100, 100]))


def test_one_projection_gives_the_footprint_and_the_votes(table_ws):
    """view_evidence (each depth map projected once) equals pixel_footprint and carve_votes apart."""
    from mvs_pipeline.stages.mesh.trim import carve_votes, depth_views, view_evidence

    scene, ws = table_ws
    rng = np.random.default_rng(0)
    vertices = np.concatenate([_grid(-2.0, 2.0, 0.0, 0.05), rng.uniform(-1.5, 1.5, (2000, 3))])
    footprint, free, seen, used = view_evidence(ws, vertices, 0.05)
    K, T, sizes = depth_views(ws)
    np.testing.assert_array_equal(footprint, free_space.pixel_footprint(vertices, K, T, sizes))
    want_free, want_seen, want_used = carve_votes(ws, vertices, 0.05)
    np.testing.assert_array_equal(free, want_free)
    np.testing.assert_array_equal(seen, want_seen)
    assert used == want_used == 8 and free.any() and seen.any() and np.isfinite(footprint).any()
    fp2, free2, _, used2 = view_evidence(ws, vertices, 0.05, carve=False)
    np.testing.assert_array_equal(fp2, footprint)
    assert not free2.any() and used2 == 8

"""geometry.object_region: view-cone counts, the fitted region of an orbit, depth spans, mask misses."""

from __future__ import annotations

import numpy as np
from frame_fixtures import look_at

from mvs_pipeline.geometry.object_region import (
    ObjectRegion,
    depth_span,
    fit_object_region,
    frame_counts,
    mask_misses,
    needed_cameras,
)

W, H, F = 320, 240, 300.0
K1 = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])


def orbit(n=12, radius=4.0):
    T = np.stack([look_at(np.array([radius * np.sin(a), -1.0, -radius * np.cos(a)]), np.zeros(3))
                  for a in np.linspace(0, 2 * np.pi, n, endpoint=False)])
    return np.repeat(K1[None], n, 0), T, np.tile([W, H], (n, 1))


def test_frame_counts_known_values():
    K, T, sizes = orbit()
    counts = frame_counts(np.array([[0.0, 0, 0], [0.0, -30.0, 0]]), K, T, sizes)  # the origin; high above it
    assert counts[0] == 12 and counts[1] == 0
    ranges = np.tile([1.0, 2.0], (12, 1))  # the origin is 4.1 away: outside every depth range
    assert frame_counts(np.zeros((1, 3)), K, T, sizes, ranges)[0] == 0


def test_orbit_region_holds_the_object_and_cuts_the_room():
    K, T, sizes = orbit()
    rng = np.random.default_rng(0)
    statue = rng.uniform(-0.4, 0.4, (300, 3))
    room = rng.uniform(-10, 10, (300, 3))
    room = room[np.linalg.norm(room, axis=1) > 6]
    region, info = fit_object_region(K, T, sizes, np.tile([1.0, 8.0], (12, 1)), 0.8,
                                     np.concatenate([statue, room]))
    assert info["from"] == "view cones and sparse points"
    assert region.contains(statue, K, T, sizes).mean() > 0.95
    assert region.contains(room, K, T, sizes).mean() < 0.02
    assert np.all(region.box_max - region.box_min < 1.5)
    near, far = depth_span(region, K[0], T[0], (W, H))
    assert 2.5 < near < 4.0 < far < 5.5
    assert ObjectRegion.from_dict(region.to_dict()).need == region.need == needed_cameras(12, 0.8) == 10


def test_cameras_looking_apart_have_no_region():
    K, T, sizes = orbit(n=4)
    T = np.stack([look_at(np.array([0.0, 0, 0]), np.array(d, float)) for d in
                  ([1, 0, 0], [-1, 0, 0], [0, 0, 1], [0, 0, -1])])
    try:
        fit_object_region(K, T, sizes, np.tile([0.5, 3.0], (4, 1)), 0.8)
    except ValueError as exc:
        assert "framed" in str(exc)
    else:
        raise AssertionError("cameras looking away from each other share no region")


def test_mask_misses_counts_views_whose_silhouette_a_point_leaves():
    K, T, sizes = orbit(n=6)
    masks = [np.zeros((H, W), bool) for _ in range(6)]
    for m in masks:
        m[90:150, 130:190] = True  # the middle of each frame: where the origin projects
    pts = np.array([[0.0, 0, 0], [1.5, 0, 0], [50.0, 0, 0]])
    misses = mask_misses(pts, K, T, masks)
    assert misses[0] == 0 and misses[1] > 0 and misses[2] == 0  # the last is framed by none

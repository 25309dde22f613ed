"""GPS to a local frame, robust similarity of camera centres to it, and the cameras' up vector."""

from __future__ import annotations

import numpy as np
import pytest

from mvs_pipeline.geometry.georef import (
    ecef_from_geodetic,
    enu_from_geodetic,
    mean_up,
    robust_similarity,
    rotation_between,
)
from mvs_pipeline.geometry.lookat import look_at


def test_ecef_known_values():
    pole = ecef_from_geodetic(np.array([90.0]), np.array([0.0]), np.array([0.0]))[0]
    assert pole == pytest.approx([0, 0, 6356752.314], abs=1e-3)  # the WGS84 polar radius
    assert ecef_from_geodetic(np.zeros(2), np.array([90.0, 0.0]), np.array([0.0, 10.0])).shape == (2, 3)


def test_enu_axes_and_distances():
    lat0, lon0 = 47.3769, 8.5417
    dlat = 100.0 / 111_132.0  # ~100 m north
    enu = enu_from_geodetic(np.array([lat0, lat0 + dlat, lat0]), np.array([lon0, lon0, lon0]),
                            np.array([400.0, 400.0, 450.0]), origin=(lat0, lon0, 400.0))
    assert enu[0] == pytest.approx([0, 0, 0], abs=1e-6)
    assert enu[1, 1] == pytest.approx(100.0, rel=2e-3) and abs(enu[1, 0]) < 1e-6
    assert enu[2] == pytest.approx([0, 0, 50.0], abs=1e-6)


def test_rotation_between_is_a_rotation_and_handles_opposites():
    rng = np.random.default_rng(0)
    for a, b in [rng.normal(size=(2, 3)) for _ in range(5)] + [(np.array([0, 0, 1.0]), np.array([0, 0, -2.0]))]:
        R = rotation_between(a, b)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
        assert R @ (a / np.linalg.norm(a)) == pytest.approx(b / np.linalg.norm(b), abs=1e-9)


def test_mean_up_of_level_cameras_in_a_ring():
    """Cameras on a ring at eye height, held level (image +y down = world -z): up is +z, spread 0."""
    rotations = []
    for a in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        center = np.array([5 * np.cos(a), 5 * np.sin(a), 1.6])
        cam_from_world = look_at(center, np.array([0, 0, 1.6]), up=np.array([0, 0, 1.0]))
        rotations.append(cam_from_world[:3, :3].T)
    up, spread = mean_up(np.stack(rotations))
    assert up == pytest.approx([0, 0, 1], abs=1e-9) and spread == pytest.approx(0, abs=1e-6)
    with pytest.raises(ValueError):
        mean_up(np.zeros((0, 3, 3)))


def test_robust_similarity_recovers_scale_with_gps_noise_and_outliers():
    """Camera centres of a 50 m scene in an SfM frame (scale 0.02, rotated), GPS with 3 m noise and two
    fixes 40 m off: the scale within 1 %, the outliers rejected, the residual about the noise."""
    rng = np.random.default_rng(4)
    enu = np.column_stack([rng.uniform(-25, 25, 40), rng.uniform(-25, 25, 40), rng.uniform(0, 5, 40)])
    R = rotation_between(np.array([0, 0, 1.0]), np.array([0.3, -0.8, 0.5]))
    sfm = 0.02 * (enu - [3, 4, 0]) @ R.T
    gps = enu + rng.normal(scale=3.0 / np.sqrt(3), size=enu.shape)
    gps[[5, 17]] += [40.0, -30.0, 0.0]
    fit = robust_similarity(sfm, gps, threshold=10.0)
    assert fit.scale == pytest.approx(50.0, rel=0.01)
    assert not fit.inliers[[5, 17]].any() and fit.inliers.sum() == 38
    assert 1.5 < fit.rms < 4.5
    assert abs(fit.scale / 50 - 1) < 3 * fit.scale_uncertainty(sfm) and fit.scale_uncertainty(sfm) < 0.02
    with pytest.raises(ValueError):
        robust_similarity(sfm[:2], gps[:2], threshold=1.0)

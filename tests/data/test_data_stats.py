import numpy as np
import pytest

from mvs_pipeline.data.camera_sim import (
    CaptureLook,
    ViewLook,
    auto_exposures,
    develop,
    sample_capture,
    sample_view,
    vignette,
)
from mvs_pipeline.data.stats import (
    axis_neighbour_angles,
    axis_neighbours,
    local_std,
    source_angles,
    texture_level,
    triangulation_angles,
)
from mvs_pipeline.geometry.lookat import look_at
from mvs_pipeline.runtime.process import single_thread_blas


def test_local_std_known_values():
    assert np.allclose(local_std(np.full((20, 20), 0.3)), 0.0, atol=1e-7)
    stripes = np.tile(np.array([0.0, 1.0]), (20, 10))  # alternating columns
    s = local_std(stripes)
    # a 7-wide window holds 3 and 4 of the two values: std = sqrt(12) / 7
    assert np.allclose(s[5:-5, 5:-5], np.sqrt(12) / 7, atol=1e-6)


def test_texture_level_resizes_to_320_and_uses_the_mask():
    rng = np.random.default_rng(0)
    noise = (rng.random((240, 320, 3)) * 255).astype(np.uint8)
    img = noise.copy()
    img[:, :160] = 128  # left half flat
    mask = np.zeros((240, 320), bool)
    mask[:, :150] = True
    assert texture_level(img, mask) < 1e-6 < texture_level(img, ~mask)
    big = np.kron(noise[..., 0], np.ones((5, 5), np.uint8))  # 1600 px wide: measured at 320
    assert abs(texture_level(big) - texture_level(noise[..., 0])) < 0.01
    assert np.isnan(texture_level(img, np.zeros((240, 320), bool)))


def test_triangulation_and_source_angles():
    assert np.allclose(triangulation_angles(np.zeros((1, 3)), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])), 90.0)
    # three cameras on a circle of radius 1000 around a plane at the origin, 10 and 20 degrees apart
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    poses, depths = [], []
    for a in np.deg2rad([0.0, 10.0, 20.0]):
        eye = 1000 * np.array([np.sin(a), -np.cos(a), 0.0])
        poses.append(look_at(eye, np.zeros(3)))
        depths.append(np.full((48, 64), 1000.0))  # roughly the plane's depth: only the angles matter
    poses, depths = np.stack(poses), np.stack(depths)
    pairs = {0: [(1, 1.0), (2, 0.5)], 1: [(0, 1.0)], 2: []}
    ang = source_angles(np.stack([K] * 3), poses, depths, pairs, ranks=2)
    assert ang.shape == (3, 2)
    assert abs(ang[0, 0] - 10) < 1 and abs(ang[0, 1] - 20) < 2 and abs(ang[1, 0] - 10) < 1
    assert np.isnan(ang[1, 1]) and np.isnan(ang[2]).all()
    near = axis_neighbour_angles(poses, ranks=2)
    assert np.allclose(near[1], [10, 10]) and np.allclose(near[0], [10, 20])


def test_photometric_camera_is_deterministic_and_moderate():
    rng = np.random.default_rng(3)
    linear = rng.uniform(0.02, 0.6, (48, 64, 3)).astype(np.float32)
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])

    def photo(seed, strength=1.0):
        r = np.random.default_rng(seed)
        look = sample_capture(r, strength)
        return develop(linear, K, look, sample_view(r, look), r), look

    a, look = photo(1)
    b, _ = photo(1)
    assert a.dtype == np.uint8 and a.shape == (48, 64, 3) and np.array_equal(a, b)
    assert 0 < look.vignetting <= 0.35 and look.jpeg_quality <= 95
    assert not np.array_equal(a, photo(2)[0])
    # auto-exposure puts the median luminance near the target (sRGB 0.18 -> ~118)
    ideal = CaptureLook()
    flat_view = ViewLook(1.0, np.ones(3), 0.0, 95)
    grey = develop(linear, K, ideal, flat_view, np.random.default_rng(0)).mean(axis=2)
    assert 105 < np.median(grey) < 130
    # a capture's views differ a little (exposure, white balance) but not a lot
    r = np.random.default_rng(7)
    look = sample_capture(r)
    views = [develop(linear, K, look, sample_view(r, look), r).astype(float) for _ in range(4)]
    diffs = [np.abs(views[0].mean((0, 1)) - v.mean((0, 1))).max() for v in views[1:]]
    assert max(diffs) < 40


def test_zero_strength_camera_has_no_noise():
    linear = np.full((16, 16, 3), 0.18, np.float32)
    K = np.array([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]])
    look = sample_capture(np.random.default_rng(0), 0.0)
    view = sample_view(np.random.default_rng(0), look)
    a = develop(linear, K, look, view, np.random.default_rng(1))
    b = develop(linear, K, look, view, np.random.default_rng(2))
    assert np.array_equal(a, b) and a.std() == 0


def test_vignette_corners():
    K = np.array([[50.0, 0, 39.5], [0, 50.0, 29.5], [0, 0, 1]])
    v = vignette(60, 80, K, 0.3)
    assert np.isclose(v[0, 0], 0.7, atol=1e-3) and v.max() <= 1.0 and v[30, 40] > 0.99


@pytest.mark.parametrize("repeat", [1, 2])
def test_single_thread_blas_is_harmless(repeat):
    assert single_thread_blas() in (True, False)
    a = np.arange(12.0).reshape(4, 3)
    assert np.allclose(a @ np.eye(3), a)


def test_auto_exposure_follows_views_only_partly():
    look = CaptureLook(adaptation=0.5)
    e = auto_exposures([0.09, 0.36], look)  # one view 4x brighter than the other
    assert np.isclose(e[0] / e[1], 2.0)  # half the 4x difference is compensated
    assert np.isclose(np.sqrt(e[0] * e[1]), 0.18 / 0.18)  # the capture's median maps to the target
    assert np.allclose(auto_exposures([0.09, 0.36], CaptureLook(adaptation=0.0)), 1.0)


def test_axis_neighbours_rank_by_optical_axis_angle():
    poses = np.tile(np.eye(4), (4, 1, 1))
    for i, deg in enumerate([0.0, 30.0, 5.0, 12.0]):  # rotations about y: axes 0, 30, 5, 12 degrees off
        a = np.radians(deg)
        poses[i, :3, :3] = [[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]]
    got = axis_neighbours(poses, 0, 2)
    assert [i for i, _ in got] == [2, 3]
    assert got[0][1] == pytest.approx(np.cos(np.radians(5.0)))
    assert [i for i, _ in axis_neighbours(poses, 1, 5)] == [3, 2, 0]  # itself excluded, k capped

"""Putting an SfM model into metres and upright: GPS to a local east-north-up frame, a robust similarity
of camera centres to those positions, and the rotation that turns the cameras' mean up vector to +z.

Pure numpy functions. Shapes: N points; positions and centres are [N,3].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .similarity import umeyama

WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def ecef_from_geodetic(lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray) -> np.ndarray:
    """WGS84 latitude, longitude (degrees) and ellipsoidal height (m), each [N], to ECEF [N,3] metres.

    >>> np.round(ecef_from_geodetic(np.array([0.0]), np.array([0.0]), np.array([0.0])), 3).tolist()
    [[6378137.0, 0.0, 0.0]]
    """
    lat, lon = np.radians(np.asarray(lat_deg, np.float64)), np.radians(np.asarray(lon_deg, np.float64))
    alt = np.asarray(alt_m, np.float64)
    n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack([(n + alt) * np.cos(lat) * np.cos(lon), (n + alt) * np.cos(lat) * np.sin(lon),
                     (n * (1 - WGS84_E2) + alt) * np.sin(lat)], axis=-1)


def enu_from_geodetic(lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray,
                      origin: tuple[float, float, float] | None = None) -> np.ndarray:
    """Positions [N,3] (east, north, up in metres) of GPS fixes (each [N]) around ``origin`` (lat, lon,
    alt; default: the mean fix).

    >>> enu = enu_from_geodetic(np.array([47.0, 47.0]), np.array([8.0, 8.001]), np.array([400.0, 400.0]),
    ...                         origin=(47.0, 8.0, 400.0))
    >>> round(float(enu[1, 0]), 1), abs(float(enu[1, 1])) < 0.01
    (76.1, True)
    """
    lat, lon, alt = (np.asarray(v, np.float64) for v in (lat_deg, lon_deg, alt_m))
    if origin is None:
        origin = (float(lat.mean()), float(lon.mean()), float(alt.mean()))
    lat0, lon0 = np.radians(origin[0]), np.radians(origin[1])
    d = ecef_from_geodetic(lat, lon, alt) - ecef_from_geodetic(np.array([origin[0]]), np.array([origin[1]]),
                                                                np.array([origin[2]]))
    R = np.array([[-np.sin(lon0), np.cos(lon0), 0.0],
                  [-np.sin(lat0) * np.cos(lon0), -np.sin(lat0) * np.sin(lon0), np.cos(lat0)],
                  [np.cos(lat0) * np.cos(lon0), np.cos(lat0) * np.sin(lon0), np.sin(lat0)]])
    return d @ R.T


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation R [3,3] with R @ a parallel to b (a, b [3], any length, non-zero).

    >>> np.round(rotation_between(np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0])) @ [0, -1, 0], 6).tolist()
    [0.0, 0.0, 1.0]
    """
    a = np.asarray(a, np.float64) / np.linalg.norm(a)
    b = np.asarray(b, np.float64) / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-12:  # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def mean_up(world_from_cam_rotations: np.ndarray) -> tuple[np.ndarray, float]:
    """The cameras' mean up vector in the world [3] (unit) and its spread: the mean angle in degrees
    between each camera's up and it. Cameras look along +z with +y down in the image (COLMAP), so a
    camera's up is -y; ``world_from_cam_rotations`` [N,3,3].

    >>> up, spread = mean_up(np.stack([np.eye(3)] * 3))
    >>> up.tolist(), round(spread, 6)
    ([0.0, -1.0, 0.0], 0.0)
    """
    R = np.asarray(world_from_cam_rotations, np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or len(R) == 0:
        raise ValueError(f"mean_up needs rotations [N,3,3] with N >= 1, got {R.shape}")
    ups = -R[:, :, 1]
    mean = ups.mean(0)
    norm = np.linalg.norm(mean)
    if norm < 1e-9:
        raise ValueError("the cameras' up vectors cancel out: no mean up direction")
    mean /= norm
    spread = float(np.degrees(np.arccos(np.clip(ups @ mean, -1, 1))).mean())
    return mean, spread


@dataclass
class RobustSimilarity:
    """dst ~ scale * R @ src + t fitted to the inliers; residuals of every point in dst units."""

    scale: float
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    """bool [N]"""
    residuals: np.ndarray
    """[N], distance of each transformed src point to its dst"""

    @property
    def rms(self) -> float:
        """Root-mean-square residual of the inliers."""
        return float(np.sqrt(np.mean(self.residuals[self.inliers] ** 2)))

    def scale_uncertainty(self, src: np.ndarray) -> float:
        """Relative standard error of the scale for ``src`` (the points fitted): the inliers' residual
        per axis (rms / sqrt 3) over their spread in dst units (rms distance to their centroid), divided
        by sqrt(number of inliers), as for a least-squares fit under isotropic noise."""
        pts = np.asarray(src)[self.inliers] * self.scale
        spread = float(np.sqrt(((pts - pts.mean(0)) ** 2).sum(1).mean()))
        return self.rms / np.sqrt(3) / max(spread, 1e-12) / np.sqrt(max(1, int(self.inliers.sum())))


def robust_similarity(src: np.ndarray, dst: np.ndarray, threshold: float, iterations: int = 500,
                      seed: int = 0) -> RobustSimilarity:
    """A similarity dst ~ s R src + t (src, dst [N,3], N >= 3) robust to outliers: RANSAC over triples
    (the one that keeps most points within ``threshold`` of their dst, dst units), refitted on them.

    >>> rng = np.random.default_rng(1)
    >>> src = rng.normal(size=(12, 3)); dst = 3 * src + 5; dst[0] += 40
    >>> fit = robust_similarity(src, dst, threshold=0.5)
    >>> round(fit.scale, 6), fit.inliers.tolist()[:3], int(fit.inliers.sum())
    (3.0, [False, True, True], 11)
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"robust_similarity needs two [N,3] arrays with N >= 3, got {src.shape} and {dst.shape}")
    rng = np.random.default_rng(seed)
    best = np.ones(len(src), bool)
    best_count = -1
    for _ in range(iterations if len(src) > 3 else 1):
        pick = rng.choice(len(src), 3, replace=False)
        try:
            s, R, t = umeyama(src[pick], dst[pick])
        except np.linalg.LinAlgError:
            continue
        if not np.isfinite(s) or s <= 0:
            continue
        inliers = np.linalg.norm(s * src @ R.T + t - dst, axis=1) <= threshold
        if inliers.sum() > best_count:
            best, best_count = inliers, int(inliers.sum())
    if best.sum() < 3:
        best = np.ones(len(src), bool)
    for _ in range(3):  # refit on the inliers, then take the points within threshold of that fit
        s, R, t = umeyama(src[best], dst[best])
        residuals = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
        inliers = residuals <= threshold
        if inliers.sum() < 3 or np.array_equal(inliers, best):
            break
        best = inliers
    return RobustSimilarity(float(s), R, t, best, residuals)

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


def geodetic_from_enu(enu: np.ndarray, origin: tuple[float, float, float]) -> np.ndarray:
    """The inverse of :func:`enu_from_geodetic`: positions enu [N,3] (metres east, north, up of
    ``origin`` (lat, lon, alt)) to [N,3] latitude, longitude (degrees) and ellipsoidal height (m), by
    the local radii of curvature refined with a few Newton steps (sub-millimetre within kilometres).

    >>> ll = geodetic_from_enu(np.array([[76.0, -40.0, 12.0]]), (47.0, 8.0, 400.0))
    >>> bool(np.abs(enu_from_geodetic(*ll.T, origin=(47.0, 8.0, 400.0)) - [76.0, -40.0, 12.0]).max() < 1e-6)
    True
    """
    enu = np.asarray(enu, np.float64).reshape(-1, 3)
    lat0 = np.radians(origin[0])
    n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(lat0) ** 2)
    m = n * (1 - WGS84_E2) / (1 - WGS84_E2 * np.sin(lat0) ** 2)
    step = np.array([np.degrees(1 / m), np.degrees(1 / (n * np.cos(lat0))), 1.0])
    out = np.array(origin, np.float64) + enu[:, [1, 0, 2]] * step
    for _ in range(4):
        err = enu - enu_from_geodetic(out[:, 0], out[:, 1], out[:, 2], origin=origin)
        out += err[:, [1, 0, 2]] * step
    return out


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

    @property
    def sigma_axis(self) -> float:
        """The noise per axis the inliers' residuals imply: their sum of squares over its degrees of
        freedom (3 per point less the similarity's 7), so that 3 or 4 points that happen to fit well do
        not pass for precise ones; inf below 3 points."""
        n = int(self.inliers.sum())
        if 3 * n <= 7:
            return float("inf")
        return float(np.sqrt(np.sum(self.residuals[self.inliers] ** 2) / (3 * n - 7)))

    def scale_uncertainty(self, src: np.ndarray) -> float:
        """Relative standard error of the scale for ``src`` (the points fitted): the noise per axis
        (:attr:`sigma_axis`) over the inliers' spread in dst units (rms distance to their centroid),
        divided by sqrt(number of inliers), as for a least-squares fit under isotropic noise."""
        pts = np.asarray(src)[self.inliers] * self.scale
        spread = float(np.sqrt(((pts - pts.mean(0)) ** 2).sum(1).mean()))
        return self.sigma_axis / max(spread, 1e-12) / np.sqrt(max(1, int(self.inliers.sum())))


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


def level_up(world_from_cam_rotations: np.ndarray, min_spread_deg: float = 10.0) -> tuple[np.ndarray, float]:
    """The up direction [3] (unit) of cameras held level, and their roll: the rms angle in degrees
    between each camera's x axis and the plane normal to that up. ``world_from_cam_rotations`` [N,3,3].

    A level camera (no roll) has its x axis horizontal whatever its pitch, so up is the direction most
    nearly normal to every x axis (the least eigenvector of sum x x^T), signed to agree with the mean
    camera up (-y). The mean -y itself (:func:`mean_up`) leans towards where the cameras look when they
    all look down or up at a scene (an aerial arc, a facade from the street); this does not. When the x
    axes span less than ``min_spread_deg`` (cameras all facing one way) up is only known to lie in the
    plane normal to their mean x axis: it is the mean -y projected into that plane.

    >>> from mvs_pipeline.geometry.lookat import look_at
    >>> Rs = [look_at(np.array([30 * np.cos(a), 30 * np.sin(a), 40.0]), np.zeros(3))[:3, :3].T
    ...       for a in np.linspace(0, 1.2, 8)]  # an arc looking down at 53 degrees
    >>> up, roll = level_up(np.stack(Rs))
    >>> np.round(up, 6).tolist(), round(roll, 6)
    ([0.0, 0.0, 1.0], 0.0)
    """
    R = np.asarray(world_from_cam_rotations, np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or len(R) == 0:
        raise ValueError(f"level_up needs rotations [N,3,3] with N >= 1, got {R.shape}")
    xs = R[:, :, 0]
    mean_y_up, _ = mean_up(R)
    evals, evecs = np.linalg.eigh(xs.T @ xs / len(xs))  # ascending
    # the middle eigenvalue is the mean squared sine of the x axes' spread about their main direction
    if np.degrees(np.arcsin(np.sqrt(np.clip(evals[1], 0, 1)))) >= min_spread_deg:
        up = evecs[:, 0]
    else:
        axis = evecs[:, 2]
        up = mean_y_up - (mean_y_up @ axis) * axis
        up /= np.linalg.norm(up)
    if up @ mean_y_up < 0:
        up = -up
    roll = float(np.degrees(np.sqrt(np.mean(np.arcsin(np.clip(xs @ up, -1, 1)) ** 2))))
    return up, roll


def spread(points: np.ndarray) -> np.ndarray:
    """The rms extent [3] of points [N,3] along their principal axes, largest first (metres for ENU
    positions): the first says how far apart they are, the second whether they lie on a line.

    >>> np.round(spread(np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0], [2, 2, 0]])), 6).tolist()
    [1.0, 1.0, 0.0]
    """
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"spread needs points [N,3] with N >= 1, got {p.shape}")
    return np.linalg.svd(p - p.mean(0), compute_uv=False) / np.sqrt(len(p))


def tilt_uncertainty_deg(sigma_axis: float, horizontal_spread: float, n: int) -> float:
    """Standard error in degrees of the up direction of a similarity fitted to ``n`` positions with
    noise ``sigma_axis`` per axis, which spread ``horizontal_spread`` rms about their centre in the
    level plane (the smaller of the two horizontal :func:`spread` values, the axis a tilt is least
    constrained about): the noise over the lever arm, over sqrt(n).

    >>> round(tilt_uncertainty_deg(1.0, 10.0, 100), 4)
    0.573
    """
    return float(np.degrees(sigma_axis / max(horizontal_spread, 1e-12) / np.sqrt(max(n, 1))))


def combine_up(ups: np.ndarray, sigmas_deg: np.ndarray) -> np.ndarray:
    """Unit directions ups [K,3] with standard errors sigmas_deg [K] merged into one [3] (unit), each
    weighted by 1 / sigma^2 (small-angle: the estimates are close).

    >>> np.round(combine_up(np.array([[0, 0, 1.0], [0, 0.02, 1]]), np.array([1.0, 1.0])), 4).tolist()
    [0.0, 0.01, 1.0]
    """
    u = np.asarray(ups, np.float64)
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    w = 1.0 / np.maximum(np.asarray(sigmas_deg, np.float64), 1e-9) ** 2
    out = (w[:, None] * u).sum(0)
    return out / np.linalg.norm(out)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two directions [3].

    >>> round(angle_deg(np.array([1.0, 0, 0]), np.array([0, 2.0, 0])), 6)
    90.0
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))

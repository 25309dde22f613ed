"""Similarity alignment (Umeyama 1991) between two point sets, e.g. SfM and calibrated camera centres."""

from __future__ import annotations

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity with dst ~ s * R @ src + t for src, dst [N,3] (N >= 3).

    Returns (s, R [3,3], t [3]).

    >>> p = np.random.default_rng(0).normal(size=(5, 3))
    >>> s, R, t = umeyama(p, 2 * p + 1)
    >>> round(s, 6), np.allclose(R, np.eye(3)), np.allclose(t, 1)
    (2.0, True, True)
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"umeyama needs two [N,3] arrays with N >= 3, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s)
    t = mu_d - s * R @ mu_s
    return s, R, t


def apply_similarity(s: float, R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """s * R @ p + t for points [N,3]."""
    return s * np.asarray(points) @ np.asarray(R).T + np.asarray(t)

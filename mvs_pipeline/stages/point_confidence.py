"""The calibrated confidence of a fused point: the probability that it lies within tau of the true
surface, tau being 1 % of the scene's diagonal (the tolerance bench/suite.py scores precision at).

It is a logistic model on five features fusion has per point, each in a monotone transform, so the
probability rises with the depth confidence and the number of agreeing views, drops for a point that one
source alone confirmed (the one-source rule, ``fuse.pair_factor``), and falls with the spread of the fused
depths and the pixel footprint, both measured in tau (:data:`FEATURES`). The
coefficients are fitted once, on the tuning half of the rendered suite, by
``bench/calibrate_confidence.py fit --write``; they ship as ``mvs_pipeline/weights/point_confidence_v1.json``
with the command that produced them and are never fitted at run time.

The scene's size at run time is :func:`scene_scale` (the diagonal of the SfM points' 5-95 percentile box),
which stands for the suite's diagonal of the true surface (bench/calibrate_confidence.py prints their
ratio per scene). Shape key: N points, F features.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

MODEL_NAME = "point_confidence_v1.json"
MODEL_PATH = Path(__file__).resolve().parent.parent / "weights" / MODEL_NAME
TAU_SHARE = 0.01
"""tau as a share of the scene's diagonal."""

FEATURES = (
    ("logit_conf", "logit of the reference pixel's depth confidence (clipped to [1e-4, 1 - 1e-4])"),
    ("log_views", "log of the views that saw the point (1 + agreeing sources)"),
    ("one_source", "1 when one source alone agrees (views = 2: kept by the one-source rule), else 0"),
    ("log_spread", "log10 of (spread of the fused depths in tau + 0.001): the relative standard deviation of "
                   "the reference and agreeing source depths times the depth, over tau"),
    ("log_footprint", "log10 of the pixel footprint at the point's depth (depth / focal length) over tau"),
)


def scene_scale(points: np.ndarray) -> float:
    """The scene's diagonal from sparse points [N,3]: of the box of their 5th to 95th percentiles per axis
    (stray SfM points and a far ground do not stretch it; on the suite's tuning half it is 0.5-0.9 times
    the diagonal of the true surface's box, the 1-99 box 0.6-2.4 times); nan for fewer than 20 points.

    >>> round(scene_scale(np.stack([np.linspace(0, 1, 101)] * 3, 1)), 3)
    1.559
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) < 20:
        return float("nan")
    lo, hi = np.percentile(points, [5, 95], axis=0)
    return float(np.linalg.norm(hi - lo))


def features(confidence: np.ndarray, views: np.ndarray, spread: np.ndarray, depth: np.ndarray,
             footprint: np.ndarray | float, scale: float) -> np.ndarray:
    """[N,F] features (:data:`FEATURES`) of N points: depth confidence [N], views [N], relative depth spread
    [N], fused depth [N], footprint at depth 1 (1 / focal length) [N] or a scalar, and the scene's diagonal
    ``scale`` (> 0)."""
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"scene scale must be a positive number, got {scale}")
    tau = TAU_SHARE * scale
    conf = np.clip(np.asarray(confidence, np.float64), 1e-4, 1 - 1e-4)
    depth = np.asarray(depth, np.float64)
    views = np.asarray(views, np.float64)
    return np.stack([
        np.log(conf / (1 - conf)),
        np.log(np.maximum(views, 1)),
        (views == 2).astype(np.float64),
        np.log10(np.asarray(spread, np.float64) * depth / tau + 1e-3),
        np.log10(np.maximum(np.asarray(footprint, np.float64) * depth / tau, 1e-9)),
    ], 1)


@dataclass(frozen=True)
class ConfidenceModel:
    """p = sigmoid(intercept + weights . features)."""

    weights: tuple[float, ...]
    intercept: float

    def predict_features(self, X: np.ndarray) -> np.ndarray:
        """Probabilities [N] float32 of features [N,F]."""
        z = self.intercept + np.asarray(X, np.float64) @ np.asarray(self.weights, np.float64)
        return (1 / (1 + np.exp(-np.clip(z, -50, 50)))).astype(np.float32)

    def predict(self, confidence: np.ndarray, views: np.ndarray, spread: np.ndarray, depth: np.ndarray,
                footprint: np.ndarray | float, scale: float) -> np.ndarray:
        """Probabilities [N] float32 that the points are within tau of the surface (see :func:`features`)."""
        return self.predict_features(features(confidence, views, spread, depth, footprint, scale))


def fit_logistic(X: np.ndarray, y: np.ndarray, w: np.ndarray | None = None, ridge: float = 1e-3,
                 iterations: int = 50) -> np.ndarray:
    """Weighted logistic regression by Newton's method: [1 + F] coefficients (intercept first) of features
    X [N,F], labels y [N] in {0, 1}, weights w [N]; an L2 penalty ``ridge`` on the standardised slopes."""
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64)
    w = np.ones(len(y)) if w is None else np.asarray(w, np.float64)
    mu, sd = X.mean(0), X.std(0)
    sd = np.where(sd > 0, sd, 1)
    A = np.concatenate([np.ones((len(X), 1)), (X - mu) / sd], 1)
    beta = np.zeros(A.shape[1])
    penalty = np.full(A.shape[1], ridge * w.sum())
    penalty[0] = 0
    for _ in range(iterations):
        p = 1 / (1 + np.exp(-np.clip(A @ beta, -50, 50)))
        grad = A.T @ (w * (p - y)) + penalty * beta
        hess = (A * (w * p * (1 - p))[:, None]).T @ A + np.diag(penalty)
        step = np.linalg.solve(hess, grad)
        beta -= step
        if np.abs(step).max() < 1e-8:
            break
    slopes = beta[1:] / sd
    return np.concatenate([[beta[0] - slopes @ mu], slopes])


def write_model(model: ConfidenceModel, path: Path, meta: dict[str, Any]) -> None:
    from ..io.atomic import write_text_atomic

    doc = {"about": __doc__.split("\n\n")[0].replace("\n", " "), "tau_share": TAU_SHARE,
           "features": [{"name": n, "meaning": m, "weight": w} for (n, m), w in zip(FEATURES, model.weights,
                                                                                 strict=True)],
           "intercept": model.intercept, **meta}
    write_text_atomic(path, json.dumps(doc, indent=1) + "\n")


def load_model() -> ConfidenceModel:
    """The shipped table (``mvs_pipeline/weights/point_confidence_v1.json``)."""
    doc = json.loads(resources.files("mvs_pipeline").joinpath("weights", MODEL_NAME).read_text(encoding="utf-8"))
    names = [f["name"] for f in doc["features"]]
    if names != [n for n, _ in FEATURES]:
        raise ValueError(f"{MODEL_NAME} has features {names}, this code computes {[n for n, _ in FEATURES]}")
    return ConfidenceModel(tuple(float(f["weight"]) for f in doc["features"]), float(doc["intercept"]))


CURVE_THRESHOLDS = (0.0, 0.5, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99, 0.993, 0.995, 0.997, 0.998, 0.999, 0.9995, 0.9999)
"""Thresholds at which fusion records the curve (share kept, expected precision) in its summary."""


class CurveTally:
    """Counts and sums of calibrated confidences at or above each threshold, added chunk by chunk (the
    cloud is streamed), so the curve of the whole cloud needs no second pass.

    >>> t = CurveTally((0.0, 0.8, 0.95)); t.add(np.array([0.5, 0.9])); t.add(np.array([1.0]))
    >>> [(r["kept"], r["expected_precision"]) for r in t.rows()]
    [(1.0, 0.8), (0.6667, 0.95), (0.3333, 1.0)]
    """

    def __init__(self, thresholds: tuple[float, ...] = CURVE_THRESHOLDS):
        self.thresholds = np.asarray(thresholds, np.float64)
        self.counts = np.zeros(len(self.thresholds), np.int64)
        self.sums = np.zeros(len(self.thresholds), np.float64)
        self.total = 0

    def add(self, p: np.ndarray) -> None:
        p = np.sort(np.asarray(p, np.float64).reshape(-1))
        first = np.searchsorted(p, self.thresholds, side="left")  # the first value >= each threshold
        tail = np.concatenate([[0.0], np.cumsum(p)])
        self.counts += len(p) - first
        self.sums += tail[-1] - tail[first]
        self.total += len(p)

    def rows(self) -> list[dict[str, float]]:
        """Per threshold: the share of points kept and their mean calibrated confidence (1 when none)."""
        return [{"threshold": float(t), "kept": round(int(c) / max(self.total, 1), 4),
                 "expected_precision": round(float(s / c), 6) if c else 1.0}
                for t, c, s in zip(self.thresholds, self.counts, self.sums, strict=True)]


def confidence_curve(p: np.ndarray, thresholds: tuple[float, ...] = CURVE_THRESHOLDS) -> list[dict[str, float]]:
    """Share of points kept and expected precision (the mean calibrated confidence of the kept points) per
    threshold, from calibrated confidences p [N]: what ``--min-point-confidence`` would give, no ground
    truth needed.

    >>> [r["kept"] for r in confidence_curve(np.array([0.5, 0.9, 1.0]), (0.0, 0.8, 0.95))]
    [1.0, 0.6667, 0.3333]
    """
    tally = CurveTally(thresholds)
    tally.add(p)
    return tally.rows()

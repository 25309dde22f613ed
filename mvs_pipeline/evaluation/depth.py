"""Depth-map metrics against ground truth: EPE, e1/e3 (absolute thresholds in depth units, as in
the BlendedMVS table of the paper) and relative thresholds (error above 1 % / 3 % of the depth).

Shape key: B batch, H, W. Metrics are pixel-weighted over all valid ground-truth pixels of a set
(accumulated with :class:`DepthMetrics`), in percent for the thresholds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError

METRIC_NAMES = ("epe", "e1", "e3", "rel1", "rel3")


def depth_errors(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> dict[str, float]:
    """Sums over valid pixels for pred, gt [...,H,W] and mask [...,H,W] bool:
    ``{"n", "abs", "gt1", "gt3", "rel1", "rel3"}`` (add them up across batches, then :func:`finish`)."""
    if pred.shape != gt.shape:
        pred = resize_nearest(pred, gt.shape[-2:])
    m = mask & (gt > 0)
    err = (pred - gt).abs()[m]
    g = gt[m]
    return {"n": float(m.sum()), "abs": float(err.sum()), "gt1": float((err > 1).sum()),
            "gt3": float((err > 3).sum()), "rel1": float((err > 0.01 * g).sum()),
            "rel3": float((err > 0.03 * g).sum())}


def finish(sums: dict[str, float]) -> dict[str, float]:
    """Turn summed errors into ``{"epe", "e1", "e3", "rel1", "rel3", "pixels"}`` (thresholds in %)."""
    n = max(sums.get("n", 0.0), 1.0)
    return {"epe": sums.get("abs", 0.0) / n, "e1": 100 * sums.get("gt1", 0.0) / n,
            "e3": 100 * sums.get("gt3", 0.0) / n, "rel1": 100 * sums.get("rel1", 0.0) / n,
            "rel3": 100 * sums.get("rel3", 0.0) / n, "pixels": sums.get("n", 0.0)}


def resize_nearest(x: torch.Tensor, size) -> torch.Tensor:
    """Nearest resize of maps [...,h,w] to size (H, W)."""
    lead = x.shape[:-2]
    y = F.interpolate(x.reshape(-1, 1, *x.shape[-2:]).float(), size=tuple(size), mode="nearest")
    return y.reshape(*lead, *size).to(x.dtype)


@dataclass
class DepthMetrics:
    """Accumulates final and per-stage errors over a set of predictions."""

    sums: dict[str, dict[str, float]] = field(default_factory=dict)

    def add(self, key: str, pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> None:
        """Add pred [...,h,w] (resized to gt by nearest when smaller) against gt/mask [...,H,W]."""
        e = depth_errors(pred.detach().float(), gt.float(), mask.bool())
        acc = self.sums.setdefault(key, {})
        for k, v in e.items():
            acc[k] = acc.get(k, 0.0) + v

    def add_output(self, out: dict, gt: torch.Tensor, mask: torch.Tensor) -> None:
        """Add a model output dict (``depth`` and ``stages[i]["depth"]``); stage GT is the
        nearest-downsampled full-resolution GT, as in the official training."""
        self.add("final", out["depth"], gt, mask)
        for i, st in enumerate(out.get("stages", [])):
            h, w = st["depth"].shape[-2:]
            g = resize_nearest(gt, (h, w))
            m = resize_nearest(mask.float(), (h, w)) > 0.5
            self.add(f"stage{i + 1}", st["depth"], g, m)

    def result(self) -> dict[str, dict[str, float]]:
        return {k: finish(v) for k, v in self.sums.items()}


def format_table(rows: dict[str, dict[str, float]], title: str = "") -> str:
    """A plain text table of ``{row_name: metrics}``."""
    lines = [title] if title else []
    width = max([28, *map(len, rows)])
    lines.append(f"{'':{width}s} {'EPE':>9s} {'e1 %':>7s} {'e3 %':>7s} {'>1% %':>7s} {'>3% %':>7s} {'pixels':>10s}")
    for name, m in rows.items():
        lines.append(f"{name:{width}s} {m['epe']:9.3f} {m['e1']:7.2f} {m['e3']:7.2f} {m['rel1']:7.2f} "
                     f"{m['rel3']:7.2f} {int(m['pixels']):10d}")
    return "\n".join(lines)


def evaluate_dirs(pred_dir: Path, gt_dir: Path) -> dict[str, dict[str, float]]:
    """Compare every ``<name>.npy`` (or .pfm) depth in pred_dir with the same name in gt_dir
    (GT 0 = invalid). Predictions at a lower resolution are compared at GT resolution (nearest)."""
    from ..io.mvsnet import read_pfm

    pred_dir, gt_dir = Path(pred_dir), Path(gt_dir)
    if not pred_dir.is_dir() or not gt_dir.is_dir():
        raise InputError(f"both {pred_dir} and {gt_dir} must be folders of depth maps (.npy or .pfm)")

    def load(p: Path) -> np.ndarray:
        return read_pfm(p) if p.suffix == ".pfm" else np.load(p)

    gts = {p.stem: p for p in sorted(gt_dir.iterdir()) if p.suffix in (".npy", ".pfm")}
    metrics = DepthMetrics()
    matched = 0
    for p in sorted(pred_dir.iterdir()):
        if p.suffix not in (".npy", ".pfm") or p.stem not in gts:
            continue
        pred = torch.from_numpy(np.nan_to_num(load(p).astype(np.float32)))
        gt = torch.from_numpy(np.nan_to_num(load(gts[p.stem]).astype(np.float32)))
        if pred.ndim != 2 or gt.ndim != 2:
            raise InputError(f"{p.name}: depth maps must be [H,W]")
        metrics.add("final", pred, gt, gt > 0)
        matched += 1
    if not matched:
        raise InputError(f"no depth map in {pred_dir} has a ground-truth file of the same name in {gt_dir}")
    res = metrics.result()
    res["final"]["maps"] = matched
    return res

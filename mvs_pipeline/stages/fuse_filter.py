"""``fuse.min_point_confidence``: keep in ``OUT/fused/fused.ply`` only the points whose calibrated
confidence (``point_confidence``, :mod:`~mvs_pipeline.stages.point_confidence`) is at or above a
threshold, without fusing again.

Where the clouds are: ``fused.ply`` is always the cloud the later stages (mesh, report, eval) read. With a
threshold above 0 every fused point is kept in ``fused_unfiltered.ply`` (a hard link to the fusion's
output, so no copy; a copy where the file system has no links) and ``fused.ply`` is rewritten atomically
with the points at or above it; a new threshold filters ``fused_unfiltered.ply`` again, and threshold 0
renames it back onto ``fused.ply``. At every moment one of the two names holds every fused point.
"""

from __future__ import annotations

import os
import shutil
from typing import Any

from ..errors import InputError
from ..io.atomic import atomic_path
from ..io.ply import filter_point_ply, read_point_ply_header
from ..log import logger
from ..workspace import Workspace

FIELD = "point_confidence"


def _keep_all(ws: Workspace) -> None:
    """Give every fused point a second name (fused_unfiltered.ply) before fused.ply is rewritten."""
    target = ws.fused_unfiltered_ply_path
    if target.is_file():
        return
    with atomic_path(target) as tmp:
        tmp.unlink()
        try:
            os.link(ws.fused_ply_path, tmp)
        except OSError:
            shutil.copyfile(ws.fused_ply_path, tmp)


def apply_min_point_confidence(ws: Workspace, threshold: float) -> dict[str, Any]:
    """Filter the fused cloud of ``ws`` at ``threshold`` (0 <= threshold < 1; 0 restores every point);
    returns what it did (points kept, removed, the files)."""
    if not 0 <= threshold < 1:
        raise InputError(f"--min-point-confidence must be in [0, 1), got {threshold}")
    full = ws.fused_unfiltered_ply_path if ws.fused_unfiltered_ply_path.is_file() else ws.fused_ply_path
    if not full.is_file():
        raise InputError(f"no fused cloud in {ws.fused_dir}; run the fuse stage first (mvs-recon fuse {ws.root})")
    if threshold == 0:
        if full != ws.fused_ply_path:
            os.replace(full, ws.fused_ply_path)
            logger.info("fuse: min_point_confidence 0: every fused point is back in %s", ws.fused_ply_path)
        return {"threshold": 0.0, "unfiltered": str(ws.fused_ply_path)}
    if FIELD not in (read_point_ply_header(full)[0].names or ()):
        raise InputError(f"{full} has no {FIELD} (fused by an earlier version); rerun fusion with --overwrite "
                         "to filter it")
    _keep_all(ws)
    kept, total = filter_point_ply(ws.fused_unfiltered_ply_path, ws.fused_ply_path, FIELD, threshold)
    logger.info("fuse: min_point_confidence %g: removed %d of %d points (%.2f%%) whose calibrated confidence is "
                "below it; %d in %s, all %d kept in %s", threshold, total - kept, total,
                100 * (total - kept) / max(total, 1), kept, ws.fused_ply_path, total, ws.fused_unfiltered_ply_path)
    return {"threshold": float(threshold), "kept": kept, "removed": total - kept,
            "unfiltered": str(ws.fused_unfiltered_ply_path)}


def refresh(ws: Workspace, cfg: Any, summary: dict[str, Any]) -> dict[str, Any]:
    """The fuse stage after only ``min_point_confidence`` changed: filter the existing cloud again and
    update the recorded summary (the fusion's counts stay)."""
    result = apply_min_point_confidence(ws, cfg.min_point_confidence)
    total = summary.get("totals", {}).get("after_mask_bbox", summary.get("points", 0))
    return {**summary, "point_filter": result, "points": result.get("kept", total)}

"""Geometric verification of matched pairs: pycolmap's two-view geometry options of this run
(:func:`verification_options`) and what verification decided for a round of pairs (:func:`outcome`).

A pair that fails verification costs its RANSAC's whole trial budget: no model reaches the inlier
ratio that would stop it early. On DTU's 49 photos at 800 px (3,657 SIFT per photo) a failing pair
took 349 ms at COLMAP's cap of 10,000 trials, 128 ms at 2,000 and 68 ms at 1,000, a verified pair 23 ms
at any of them (its inlier ratio stops the RANSAC long before the cap), with the same pairs of a
sample of 50 verified. ``sfm.verify_max_trials`` sets the cap.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .colmap import set_options
from .config import SfmConfig


def verification_options(cfg: SfmConfig):
    """pycolmap TwoViewGeometryOptions of this run: ``sfm.verify_max_trials`` as the RANSAC cap and
    ``sfm.seed`` as its seed, then the ``sfm.verification`` overrides (checked)."""
    import pycolmap

    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.max_num_trials = cfg.verify_max_trials
    options.ransac.random_seed = cfg.seed
    set_options(options, cfg.verification, "sfm.verification")
    return options


@dataclass
class Outcome:
    """What matching and verification made of a round of pairs."""

    pairs: int
    verified: int
    """Pairs with at least the inlier floor of inliers (kept for mapping)."""
    failed: int
    """Pairs that went through RANSAC and were rejected."""
    below_floor: int
    """Pairs rejected without a RANSAC: fewer putative matches than the inlier floor."""

    def record(self) -> dict:
        return {"pairs": self.pairs, "verified": self.verified, "failed": self.failed,
                "below_floor": self.below_floor}


def outcome(database: Path, pairs: list[tuple[str, str]], min_inliers: int) -> Outcome:
    """Count what the database says of ``pairs`` (names): verified (``min_inliers`` inliers or more),
    rejected by RANSAC, or rejected before it (fewer than ``min_inliers`` putative matches).

    Opened with pycolmap's own SQLite, after pycolmap has written it."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        pair_ids, counts = db.read_two_view_geometry_num_inliers()
        inliers = dict(zip(pair_ids, counts, strict=True))
        pair_ids, counts = db.read_num_matches()
        putative = dict(zip(pair_ids, counts, strict=True))
    finally:
        db.close()
    verified = failed = below = 0
    for a, b in pairs:
        key = pycolmap.image_pair_to_pair_id(ids[a], ids[b])
        if inliers.get(key, 0) >= min_inliers:
            verified += 1
        elif putative.get(key, 0) < min_inliers:
            below += 1
        else:
            failed += 1
    return Outcome(len(pairs), verified, failed, below)

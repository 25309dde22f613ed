"""Verification options and outcome counts (stages/sfm/verify.py)."""

from __future__ import annotations

import numpy as np
import pytest

from mvs_pipeline.config import from_dict
from mvs_pipeline.errors import ConfigError
from mvs_pipeline.stages.sfm import verify
from mvs_pipeline.stages.sfm.config import SfmConfig


def test_verification_options_from_config():
    opts = verify.verification_options(from_dict(SfmConfig, {"verify_max_trials": 777, "seed": 3,
                                                             "verification": {"ransac.max_error": 2.5}}))
    assert opts.ransac.max_num_trials == 777 and opts.ransac.random_seed == 3
    assert opts.ransac.max_error == pytest.approx(2.5)
    assert verify.verification_options(SfmConfig()).ransac.max_num_trials == SfmConfig().verify_max_trials
    with pytest.raises(ConfigError, match="unknown pycolmap option 'ransac.nope'"):
        verify.verification_options(from_dict(SfmConfig, {"verification": {"ransac.nope": 1}}))
    with pytest.raises(ConfigError, match="verify_max_trials"):
        from_dict(SfmConfig, {"verify_max_trials": 0})


def test_outcome_counts_verified_failed_and_below_floor(tmp_path):
    """Pairs with enough inliers are verified; without, failed when they had enough putative matches for
    a RANSAC, below the floor when not (or never matched)."""
    import pycolmap

    path = tmp_path / "database.db"
    db = pycolmap.Database.open(str(path))
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=100, height=100, params=[80, 50, 50, 0])
    camera_id = db.write_camera(camera)
    names = ["a.png", "b.png", "c.png", "d.png", "e.png"]
    ids = {}
    for name in names:
        image = pycolmap.Image(name=name, camera_id=camera_id)
        ids[name] = db.write_image(image)
        db.write_keypoints(ids[name], np.random.default_rng(0).uniform(0, 100, (60, 2)).astype(np.float32))

    def pair(a: str, b: str, matches: int, inliers: int) -> None:
        m = np.stack([np.arange(matches), np.arange(matches)], axis=1).astype(np.uint32)
        db.write_matches(ids[a], ids[b], m)
        tvg = pycolmap.TwoViewGeometry()
        if inliers:
            tvg.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
            tvg.inlier_matches = m[:inliers]
        db.write_two_view_geometry(ids[a], ids[b], tvg)

    pair("a.png", "b.png", 50, 40)  # verified
    pair("a.png", "c.png", 40, 0)  # RANSAC found nothing
    pair("c.png", "b.png", 10, 0)  # too few matches for a RANSAC
    pair("d.png", "a.png", 30, 20)  # verified, given as (d, a)
    db.close()
    got = verify.outcome(path, [("a.png", "b.png"), ("a.png", "c.png"), ("b.png", "c.png"), ("d.png", "a.png"),
                                ("d.png", "e.png")], 15)
    assert got.record() == {"pairs": 5, "verified": 2, "failed": 1, "below_floor": 2}
    assert verify.outcome(path, [("a.png", "b.png"), ("d.png", "a.png")], 25).record() == \
        {"pairs": 2, "verified": 1, "failed": 1, "below_floor": 0}

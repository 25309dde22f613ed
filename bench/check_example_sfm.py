"""Check that pycolmap SIFT SfM registers every photo of an example folder (default: the bundled
examples/toy_orbit/images). Prints registered views, 3D points and mean reprojection error."""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import pycolmap


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("images", nargs="?", default="examples/toy_orbit/images")
    args = ap.parse_args()
    images = Path(args.images)
    names = sorted(p.name for p in images.iterdir() if p.suffix.lower() in (".jpg", ".png"))
    work = Path(tempfile.mkdtemp(prefix="sfm_check_"))
    t0 = time.perf_counter()
    try:
        db = work / "database.db"
        pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE)
        pycolmap.match_exhaustive(db)
        recs = pycolmap.incremental_mapping(db, images, work / "sparse")
        best = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
        wall = time.perf_counter() - t0
        if best is None:
            print(f"{images}: no reconstruction ({len(names)} images) in {wall:.0f} s")
            raise SystemExit(1)
        print(f"{images}: {best.num_reg_images()}/{len(names)} images registered, "
              f"{best.num_points3D()} points, mean reprojection error {best.compute_mean_reprojection_error():.3f} px, "
              f"{len(recs)} model(s), {wall:.0f} s")
        raise SystemExit(0 if best.num_reg_images() == len(names) else 1)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

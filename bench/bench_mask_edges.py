"""The silhouette band with object masks (``fuse.edge_holes_in_mask``), fusion alone, scored against the
exact geometry of rendered suite scenes: each scene's finished ``default`` run (bench/suite.py: its depth
maps, made without masks) is fused again with the scene's masks (its pixels with true surface, so what a
mask cuts is the sky) once with the unconfident pixels inside the masks bordering edges as without masks
(``true``, the rule before) and once not (``false``, the default). Prints per scene and setting the
points, the suite's precision / recall / F at tau and tau / 2 and the median error (bench/suite.py),
and the share of points within tau of the truth among those that only ``false`` keeps.

    python bench/bench_mask_edges.py [--suite data/suite] [--scenes object-0,thin-0] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
from bench_dense import gt_similarity
from suite import Truth, score

from mvs_pipeline.errors import MVSError
from mvs_pipeline.evaluation.pointcloud import load_points
from mvs_pipeline.geometry.similarity import apply_similarity
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.masks import load_mask, write_mask
from mvs_pipeline.log import setup_console
from mvs_pipeline.pipeline import load_pipeline_config, open_workspace, run_stage


def fail(message: str) -> None:
    print(f"bench_mask_edges: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def masked_copy(src: Path, scene_dir: Path, dest: Path) -> None:
    """``dest``: the run ``src`` (its images, sfm, views and depth maps, linked) with the scene's masks staged
    as the sfm stage stages ``--masks`` (OUT/masks/<stem>.png at the undistorted images' size)."""
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    for part in ("images", "sfm", "views", "depth"):
        (dest / part).symlink_to((src / part).resolve())
    (dest / "masks").mkdir()
    for name, cam in read_sparse_model(src / "sfm" / "sparse", with_points=False).cameras.items():
        path = scene_dir / "masks" / f"{Path(name).stem}.png"
        if not path.is_file():
            fail(f"{scene_dir} has no mask {path.name} for image {name}")
        write_mask(dest / "masks" / f"{Path(name).stem}.png", load_mask(path, (cam.height, cam.width)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", type=Path, default=Path("data/suite"), help="bench/suite.py's data folder")
    ap.add_argument("--scenes", default="object-0,thin-0")
    ap.add_argument("--out", type=Path, default=Path("data/bench_mask_edges"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    setup_console()
    results: dict = {}
    for scene in [s for s in args.scenes.split(",") if s]:
        scene_dir, runs = args.suite / "scenes" / scene, args.suite / "runs" / scene
        if not (runs / "default" / "depth").is_dir() or not (scene_dir / "masks").is_dir():
            fail(f"{scene}: needs {scene_dir}/masks and the depth maps of {runs}/default (bench/suite.py run)")
        s, R, t = gt_similarity(runs / "base", scene_dir)
        truth = Truth(scene_dir)
        clouds = {}
        for holes in (True, False):
            dest = args.out / scene / f"holes_{str(holes).lower()}"
            masked_copy(runs / "default", scene_dir, dest)
            try:
                with open_workspace(dest) as ws:
                    cfg = load_pipeline_config("default", {"fuse.edge_holes_in_mask": holes})["fuse"]
                    summary = run_stage("fuse", ws, cfg)
            except MVSError as exc:
                fail(f"{scene}: {exc}")
            clouds[holes] = apply_similarity(s, R, t, load_points(dest / "fused" / "fused.ply"))
            row = {"removed_at_edges": summary["totals"].get("removed_at_edges", 0),
                   **score(clouds[holes], truth)}
            results[f"{scene}/holes_{str(holes).lower()}"] = row
            print(scene, f"edge_holes_in_mask={holes}", json.dumps(row), flush=True)
        # the points only the new rule keeps: those farther than half a voxel of tau from every old point
        from scipy.spatial import cKDTree

        gap, _ = cKDTree(clouds[True]).query(clouds[False], distance_upper_bound=truth.tau / 4, workers=2)
        extra = clouds[False][~np.isfinite(gap)]
        near = float((truth.distance(extra) < truth.tau).mean()) if len(extra) else float("nan")
        results[f"{scene}/extra"] = {"points": int(len(extra)), "precision": round(near, 4)}
        print(scene, f"points only edge_holes_in_mask=false keeps: {len(extra)}, within tau {near:.4f}", flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    cv2.setNumThreads(1)
    main()

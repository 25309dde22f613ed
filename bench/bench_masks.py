"""Object masks and object mode on DTU scan24, one run: the same photos (an MVSNet folder with its
object masks in ``masks/``, from bench/prepare_dtu.py) reconstructed three ways up to fusion:

- ``none``: no masks (the cloud holds the table and the background);
- ``masks``: ``--masks SCAN/masks`` (depth only in the dilated masks, fusion in the masks);
- ``object``: ``--object`` without masks (the region most cameras frame).

Prints, per run, the depth stage's and fusion's wall time, points, and the mask-based figures of
bench/bench_dense.py (precision: share of points inside the masks of every view that frames them;
coverage: share of mask pixels some point lands on; ``coverage_correct``: the same counting only the points
that pass the precision test, since a wrong point landing on a mask pixel of some view counts in the
plain coverage), then the depth time of ``none`` over ``masks``. ``--rescore`` recomputes the figures of
the workspaces of an earlier run (no pipeline run; its timings are kept from the JSON).
Timings are only meaningful on a quiet machine: run it alone (``flock /tmp/heavy.lock ...``).

    python bench/prepare_dtu.py ../shared/datasets/dtu_scan24 data/dtu24_25 --views 0-48:2
    python bench/bench_masks.py data/dtu24_25 [--config fast] [--out data/bench_masks]
        [--json bench/results/masks_dtu24.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
from bench_dense import mask_figures

from mvs_pipeline.errors import MVSError
from mvs_pipeline.evaluation.pointcloud import load_points
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.masks import load_folder_mask
from mvs_pipeline.log import setup_console
from mvs_pipeline.pipeline import run_pipeline

RUNS = ("none", "masks", "object")


def fail(message: str) -> None:
    print(f"bench_masks: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def correct(points: np.ndarray, ws: Path, masks: Path) -> np.ndarray:
    """[N] bool: the points inside the mask of every view of workspace ``ws`` that frames them (the
    precision test of bench_dense.mask_figures)."""
    ok = np.ones(len(points), bool)
    for name, cam in read_sparse_model(ws / "sfm" / "sparse", with_points=False).cameras.items():
        p = points @ cam.cam_from_world[:3, :3].T + cam.cam_from_world[:3, 3]
        front = np.flatnonzero(p[:, 2] > 1e-9)
        uv = (p[front, :2] / p[front, 2:3]) @ cam.K[:2, :2].T + cam.K[:2, 2]
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        seen = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        mask = load_folder_mask(masks, name, (cam.height, cam.width))
        ok[front[seen]] &= mask[v[seen], u[seen]]
    return ok


def figures(ply: Path, ws: Path, masks: Path, prefix: str = "") -> dict:
    points = load_points(ply)
    row = {k: round(v, 4) for k, v in mask_figures(points, ws, masks).items()}
    right = points[correct(points, ws, masks)]
    row["mask_coverage_correct"] = round(mask_figures(right, ws, masks)["mask_coverage"], 4) if len(right) else 0.0
    return {f"{prefix}{k}": v for k, v in row.items()}


def run_one(scan: Path, out: Path, config: str, overrides: dict, mesh: bool) -> dict:
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    try:
        summaries = run_pipeline(scan, out, config=config, overrides=overrides, until_stage="mesh" if mesh else "fuse")
    except MVSError as exc:
        fail(str(exc))
    row = {"wall_s": round(time.perf_counter() - t0, 1)}
    for stage in ("depth", "fuse", *(["mesh"] if mesh else [])):
        row[f"{stage}_s"] = summaries[stage]["timing"]["wall_s"]
    depth = summaries["depth"]
    row["views"] = depth["num_images"]
    fractions = [e["region_fraction"] for e in depth["images"].values() if "region_fraction" in e]
    if fractions:
        row["depth_region_fraction"] = round(sum(fractions) / len(fractions), 4)
    fuse = summaries["fuse"]
    row["points"] = fuse["points"]
    if "outside_object" in fuse["totals"]:
        row["cut_outside_object"] = fuse["totals"]["outside_object"]
    if summaries.get("views", {}).get("object"):
        region = summaries["views"]["object"]
        row["object_box"] = [region["box_min"], region["box_max"]]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scan", type=Path, help="MVSNet folder with masks/ (bench/prepare_dtu.py)")
    ap.add_argument("--config", default="fast")
    ap.add_argument("--out", type=Path, default=Path("data/bench_masks"))
    ap.add_argument("--runs", default=",".join(RUNS))
    ap.add_argument("--mesh", action="store_true", help="also run the mesh stage (with its texture)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--rescore", action="store_true", help="recompute the figures of --out's workspaces")
    args = ap.parse_args()
    masks = args.scan / "masks"
    if not masks.is_dir():
        fail(f"{args.scan} has no masks/ folder; prepare it with bench/prepare_dtu.py")
    runs = [r for r in args.runs.split(",") if r]
    if unknown := sorted(set(runs) - set(RUNS)):
        fail(f"unknown runs {unknown}; choose from {','.join(RUNS)}")
    setup_console()
    overrides = {"none": {}, "masks": {"sfm.mask_dir": str(masks.resolve())}, "object": {"views.object": True}}
    results: dict = {"scan": str(args.scan), "config": args.config}
    if args.rescore:
        if not (args.json and args.json.is_file()):
            fail("--rescore needs --json of the earlier run")
        results = json.loads(args.json.read_text())
    for key in runs:
        ws = args.out / key
        row = results[key] if args.rescore else run_one(args.scan.resolve(), ws, args.config, overrides[key],
                                                         args.mesh)
        row.update(figures(ws / "fused" / "fused.ply", ws, masks))
        if args.mesh or (ws / "mesh" / "mesh.ply").is_file():
            row.update(figures(ws / "mesh" / "mesh.ply", ws, masks, "mesh_"))
        results[key] = row
        print(key, json.dumps(row), flush=True)
    cols = ("depth_s", "fuse_s", "points", "mask_precision", "mask_coverage", "mask_coverage_correct",
            "mesh_mask_precision")
    print(f"\n{args.scan} ({args.config})")
    print(f"{'run':8s} " + " ".join(f"{c:>15s}" for c in cols))
    for key in runs:
        print(f"{key:8s} " + " ".join(f"{results[key].get(c, '-')!s:>15s}" for c in cols))
    if "none" in results and "masks" in results:
        n, m = results["none"], results["masks"]
        results["depth_speedup_masks"] = round(n["depth_s"] / max(m["depth_s"], 1e-9), 3)
        print(f"depth stage without masks / with masks: {results['depth_speedup_masks']:.2f}x "
              f"({n['depth_s']} s / {m['depth_s']} s); mask precision {n['mask_precision']} -> {m['mask_precision']}, "
              f"coverage {n['mask_coverage']} -> {m['mask_coverage']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()

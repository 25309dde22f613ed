"""Object masks and object mode on DTU scan24, one run: the same photos (an MVSNet folder with its
object masks in ``masks/``, from bench/prepare_dtu.py) reconstructed three ways up to fusion:

- ``none``: no masks (the cloud holds the table and the background);
- ``masks``: ``--masks SCAN/masks`` (depth only in the dilated masks, fusion in the masks);
- ``object``: ``--object`` without masks (the region most cameras frame).

Prints, per run, the depth stage's and fusion's wall time, points, and the mask-based figures of
bench/bench_dense.py (precision: share of points inside the masks of every view that frames them;
coverage: share of mask pixels some point lands on), then the depth time of ``none`` over ``masks``.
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

from bench_dense import mask_figures

from mvs_pipeline.errors import MVSError
from mvs_pipeline.evaluation.pointcloud import load_points
from mvs_pipeline.log import setup_console
from mvs_pipeline.pipeline import run_pipeline

RUNS = ("none", "masks", "object")


def fail(message: str) -> None:
    print(f"bench_masks: error: {message}", file=sys.stderr)
    raise SystemExit(2)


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
    for key in runs:
        ws = args.out / key
        row = run_one(args.scan.resolve(), ws, args.config, overrides[key], args.mesh)
        row.update({k: round(v, 4) for k, v in mask_figures(load_points(ws / "fused" / "fused.ply"), ws,
                                                                 masks).items()})
        if args.mesh:
            row.update({f"mesh_{k}": round(v, 4) for k, v in
                        mask_figures(load_points(ws / "mesh" / "mesh.ply"), ws, masks).items()})
        results[key] = row
        print(key, json.dumps(row), flush=True)
    cols = ("depth_s", "fuse_s", "points", "mask_precision", "mask_coverage", "mask_f")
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

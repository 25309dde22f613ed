"""SfM accuracy and time on real photos with calibrated cameras (../shared/datasets).

For each dataset: run the sfm stage into a temporary (or given) workspace, align the SfM camera
centres to the calibrated ones with a similarity (Umeyama), and print registered/total, the centre
error as % of the camera ring radius (RMS and max), the wall time and what each step of SfM took
(features, matching and verification per round with the pairs it rejected, mapping, undistortion).
The time is also given in forwards of the official MVSTER on 5 views of 512x640, timed in the same run
(bench_model.py's reference implementation, default allocator), a unit that does not depend on how
fast the machine is. Rows and steps go to ``bench/results/sfm_<config>.json`` (``--json``).

    python bench/bench_sfm.py                       # templeSparseRing, dtu_scan24, strecha_herzjesu_p25
    python bench/bench_sfm.py --datasets temple     # one of them (also: buddha, buddha_gray's given cameras;
                                                    # skull: no calibration, registered count only)
    python bench/bench_sfm.py --config fast --keep out_dir --no-forward

Timings are only meaningful on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from mvs_pipeline.geometry.similarity import apply_similarity, umeyama  # noqa: E402
from mvs_pipeline.io.colmap import read_sparse_model  # noqa: E402
from mvs_pipeline.io.idr import read_idr_cameras  # noqa: E402
from mvs_pipeline.io.middlebury import read_middlebury_par  # noqa: E402
from mvs_pipeline.pipeline import load_pipeline_config, open_workspace, run_stage  # noqa: E402

DATASETS = REPO.parent / "shared" / "datasets"


def middlebury_centers(par_file: Path) -> dict[str, np.ndarray]:
    """Camera centres [3] by image name from a Middlebury ``*_par.txt`` (name K R t, P = K[R|t])."""
    return {name: -R.T @ t for name, _, R, t in read_middlebury_par(par_file)}


def dtu_centers(npz_file: Path, names: list[str]) -> dict[str, np.ndarray]:
    """Camera centres from ``cameras_sphere.npz`` ``world_mat_i`` (top 3x4 = K[R|t]), image i = sorted name i."""
    poses = read_idr_cameras(npz_file)[1]
    return {name: -poses[i, :3, :3].T @ poses[i, :3, 3] for i, name in enumerate(sorted(names))}


def strecha_centers(camera_dir: Path, names: list[str]) -> dict[str, np.ndarray]:
    """Camera centres from Strecha ``NAME.camera`` files (K 3 lines, distortion 1, R 3, centre C 1, size 1)."""
    centers = {}
    for name in names:
        path = camera_dir / f"{name}.camera"
        if path.is_file():
            rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
            centers[name] = np.array([float(v) for v in rows[7]])
    return centers


def projection_centers(camera_dir: Path, names: list[str]) -> dict[str, np.ndarray]:
    """Camera centres from 3x4 projection matrices P = K[R|t] in ``STEM_P.txt`` (buddha_gray's
    ``00001_P.txt`` for ``00001._g.png``): the null vector of P."""
    centers = {}
    for name in names:
        path = camera_dir / f"{name.split('.')[0]}_P.txt"
        if path.is_file():
            P = np.loadtxt(path).reshape(3, 4)
            c = np.linalg.svd(P)[2][-1]
            centers[name] = c[:3] / c[3]
    return centers


def center_errors(sparse_dir: Path, reference: dict[str, np.ndarray]) -> dict[str, float]:
    """Similarity-align SfM centres onto ``reference`` (by name); errors relative to the ring radius
    (mean distance of the reference centres from their centroid)."""
    model = read_sparse_model(sparse_dir, with_points=False)
    names = sorted(set(model.cameras) & set(reference))
    src = np.stack([model.cameras[n].center for n in names])
    dst = np.stack([reference[n] for n in names])
    s, R, t = umeyama(src, dst)
    err = np.linalg.norm(apply_similarity(s, R, t, src) - dst, axis=1)
    all_ref = np.stack(list(reference.values()))
    radius = float(np.linalg.norm(all_ref - all_ref.mean(0), axis=1).mean())
    return {"matched": len(names), "radius": radius, "rms_pct": 100 * float(np.sqrt((err ** 2).mean())) / radius,
            "max_pct": 100 * float(err.max()) / radius}


def run_dataset(name: str, photos: Path, reference_fn, config: str, out: Path) -> dict:
    cfgs = load_pipeline_config(config)
    with open_workspace(out) as ws:
        t0 = time.perf_counter()
        summary = run_stage("sfm", ws, cfgs["sfm"], overwrite=True, photos=photos)
        wall = time.perf_counter() - t0
    reference = reference_fn(summary["registered"] + summary["left_out"])
    errors = center_errors(ws.sparse_dir, reference) if reference else {}
    return {"dataset": name, "registered": summary["num_registered"], "total": summary["num_images"],
            "points": summary["num_points"], "time_s": wall, **errors, "steps_s": summary.get("steps_s"),
            "matching": summary.get("matching_steps"), "pairs": (summary.get("pairing") or {}).get("pairs")}


def official_forward_s(size: str = "512x640", views: int = 5) -> float | None:
    """Median wall time of one forward of the official MVSTER (bench_model.py's reference port, default
    allocator, all cores) on ``views`` views of ``size``, in a fresh process; None when it fails."""
    cmd = [sys.executable, str(REPO / "bench" / "bench_model.py"), "--worker", "--size", size, "--impl", "reference",
           "--views", str(views), "--malloc", "default", "--repeats", "2", "--warmup", "1",
           "--threads", str(os.cpu_count() or 1)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"official MVSTER forward failed: {proc.stderr.strip().splitlines()[-1:]}")
        return None
    return float(json.loads(proc.stdout.strip().splitlines()[-1])["median_s"])


def print_steps(row: dict) -> None:
    steps = row.get("steps_s") or {}
    print(f"{row['dataset']}: " + ", ".join(f"{k.replace('_', ' ')} {v:.1f} s" for k, v in steps.items()))
    for what, st in (row.get("matching") or {}).items():
        print(f"  {what}: {st['pairs']} pairs matched and verified in {st['time_s']:.1f} s "
              f"({1000 * st['time_s'] / max(1, st['pairs']):.0f} ms a pair{', guided' if st.get('guided') else ''}): "
              f"{st['verified']} verified, {st['failed']} rejected by RANSAC, {st['below_floor']} below the "
              "inlier floor")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--datasets", nargs="+", default=["temple", "dtu", "herzjesu"],
                        choices=["temple", "dtu", "herzjesu", "buddha", "skull"])
    parser.add_argument("--config", default="default", help="preset or YAML file (sfm section is used)")
    parser.add_argument("--keep", type=Path, help="keep workspaces under this folder")
    parser.add_argument("--no-forward", action="store_true", help="skip timing the official MVSTER forward")
    parser.add_argument("--json", type=Path, help="results file (default bench/results/sfm_<config>.json)")
    args = parser.parse_args(argv)
    from mvs_pipeline.log import setup_console

    setup_console()
    specs = {
        "temple": ("middlebury_templeSparseRing",
                   lambda d: d, lambda d, names: middlebury_centers(d / "templeSR_par.txt")),
        "dtu": ("dtu_scan24", lambda d: d / "images", lambda d, names: dtu_centers(d / "cameras_sphere.npz", names)),
        "herzjesu": ("strecha_herzjesu_p25", lambda d: d / "images",
                     lambda d, names: strecha_centers(d / "cameras", names)),
        "buddha": ("buddha_gray", lambda d: d / "images", lambda d, names: projection_centers(d / "cameras", names)),
        "skull": ("skull_cameramoves_flash", lambda d: d / "images", lambda d, names: {}),
    }
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        for key in args.datasets:
            folder, photos_fn, ref_fn = specs[key]
            data = DATASETS / folder
            if not data.is_dir():
                print(f"{key}: dataset {data} not found, skipped")
                continue
            rows.append(run_dataset(key, photos_fn(data), lambda names, d=data, f=ref_fn: f(d, names),
                                    args.config, root / key))
    forward = None if args.no_forward else official_forward_s()
    print(f"\n{'dataset':8s} {'registered':>10s} {'points':>7s} {'rms % radius':>12s} {'max % radius':>12s} "
          f"{'time s':>7s} {'forwards':>8s}")
    for r in rows:
        r["forwards"] = r["time_s"] / forward if forward else None
        print(f"{r['dataset']:8s} {r['registered']:>5d}/{r['total']:<4d} {r['points']:>7d} "
              f"{r.get('rms_pct', math.nan):>12.3f} {r.get('max_pct', math.nan):>12.3f} {r['time_s']:>7.1f} "
              f"{r['forwards'] or math.nan:>8.1f}")
    if forward:
        print(f"official MVSTER forward, 5 views 512x640: {forward:.2f} s (this run)")
    out = args.json or REPO / "bench" / "results" / f"sfm_{Path(args.config).stem}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"config": args.config, "official_forward_s": forward, "rows": rows}, indent=1))
    for r in rows:
        print_steps(r)
    print(f"results: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

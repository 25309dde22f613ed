"""Benchmark of the fuse stage: 49 views of 1600x1200 with 10 source views each (DTU-sized).

Synthetic but realistic input: a table scene (plate, sphere, box, torus) raycast with Open3D from 49
cameras on a ring, depth with 0.1% noise and 5% outliers, confidences in [0.3, 1]. The data are
written once to a work folder, then the fuse stage runs in a fresh subprocess so wall time and peak
memory (RSS) are those of fusion alone. Targets: < 60 s and < 6 GB on the project's 2-core machine.

    python bench/bench_fusion.py [--views 49] [--width 1600] [--height 1200] [--sources 10]
                                 [--threads 2] [--workdir DIR] [--keep]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

TARGET_S = 60.0
TARGET_GB = 6.0

_CHILD = """
import json, resource, sys, time
sys.path.insert(0, {repo!r})
import torch
torch.set_num_threads({threads})
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages.fuse import FuseConfig
from mvs_pipeline.workspace import Workspace
ws = Workspace({root!r})
ws.clear_done("fuse")  # a finished fusion with the same config would be skipped
t = time.perf_counter()
summary = run_stage("fuse", ws, FuseConfig(max_sources={sources}, write_masks=True), overwrite=True)
wall = time.perf_counter() - t
print(json.dumps({{"wall_s": wall, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "points": summary["points"], "totals": summary["totals"]}}))
"""


def make_workspace(root: Path, views: int, width: int, height: int, sources: int) -> None:
    """Render the scene and write a workspace with depth maps at full image resolution."""
    import cv2
    from scenes import rank_sources, render_scene, write_sparse

    from mvs_pipeline.io.depthmap import save_map
    from mvs_pipeline.io.views import ViewInfo, write_views
    from mvs_pipeline.workspace import Workspace

    scene = render_scene("table", num_cams=views, width=width, height=height)
    ws = Workspace(root)
    write_sparse(scene, ws.sparse_dir, num_points=200)
    ws.images_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    infos = {}
    for ref, srcs in rank_sources(scene, sources).items():
        d = scene.depths[ref]
        valid = d > 0
        noisy = d * (1 + rng.normal(0, 0.001, d.shape)).astype(np.float32)
        out = valid & (rng.random(d.shape) < 0.05)
        noisy[out] = rng.uniform(d[valid].min(), d[valid].max(), out.sum())
        noisy[~valid] = 0
        conf = np.where(valid, rng.uniform(0.3, 1.0, d.shape), 0).astype(np.float32)
        save_map(ws.depth_path(ref), noisy.astype(np.float32))
        save_map(ws.conf_path(ref), conf)
        cv2.imwrite(str(ws.images_dir / ref), cv2.cvtColor(scene.images[ref], cv2.COLOR_RGB2BGR))
        infos[ref] = ViewInfo(srcs, [1.0] * len(srcs), float(d[valid].min()), float(d[valid].max()))
    ws.views_dir.mkdir(parents=True, exist_ok=True)
    write_views(ws.pairs_json_path, infos)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=49)
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1200)
    ap.add_argument("--sources", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: robust on a shared machine; OpenMP oversubscription stalls at 2)")
    ap.add_argument("--workdir", type=Path, default=None, help="Reuse / keep the generated workspace here.")
    ap.add_argument("--keep", action="store_true", help="Keep the generated workspace.")
    args = ap.parse_args()

    tmp = None
    if args.workdir is not None:
        root = args.workdir
    elif args.keep:
        root = Path(tempfile.mkdtemp(prefix="bench_fusion_")) / "ws"
    else:
        tmp = tempfile.TemporaryDirectory(prefix="bench_fusion_")
        root = Path(tmp.name) / "ws"
    if not (root / "views" / "pairs.json").is_file():
        t = time.perf_counter()
        make_workspace(root, args.views, args.width, args.height, args.sources)
        print(f"generated {args.views} views of {args.width}x{args.height} in {time.perf_counter() - t:.1f} s "
              f"at {root}", file=sys.stderr)
    child = _CHILD.format(repo=str(REPO), threads=args.threads, root=str(root), sources=args.sources)
    proc = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True)
    if proc.returncode != 0:
        print(proc.stderr[-3000:], file=sys.stderr)
        raise SystemExit(f"fusion failed with exit code {proc.returncode}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    pixels = args.views * args.width * args.height
    rows = [
        ("views x size x sources", f"{args.views} x {args.width}x{args.height} x {args.sources}"),
        ("torch threads", str(args.threads)),
        ("pixels / after photometric / geometric",
         f"{res['totals']['pixels']} / {res['totals']['after_photometric']} / {res['totals']['after_geometric']}"),
        ("points written", str(res["points"])),
        ("wall time (s)", f"{res['wall_s']:.1f}  (target < {TARGET_S:.0f}: "
                          f"{'met' if res['wall_s'] < TARGET_S else 'NOT met'})"),
        ("per view (s)", f"{res['wall_s'] / args.views:.2f}"),
        ("throughput (Mpx-source checks / s)",
         f"{pixels * args.sources / 1e6 / res['wall_s']:.1f} (upper bound: all pixels x sources)"),
        ("peak RSS (GB)", f"{res['peak_rss_mb'] / 1024:.2f}  (target < {TARGET_GB:.0f}: "
                          f"{'met' if res['peak_rss_mb'] / 1024 < TARGET_GB else 'NOT met'})"),
    ]
    width = max(len(k) for k, _ in rows)
    print("bench_fusion")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    if tmp is not None:
        tmp.cleanup()
    elif args.keep:
        print(f"workspace kept at {root}", file=sys.stderr)


if __name__ == "__main__":
    main()

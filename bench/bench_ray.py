"""Benchmark of the depth stage's executors on this machine: the local executor, and a Ray cluster of
this machine's 2 CPUs as 1 worker x 2 threads and as 2 workers x 1 thread, so the executor's overhead
is measured, not guessed.

Input: the rendered table scene of tests/scenes.py (12 cameras on a ring), plane sweep depth. Each
configuration computes every map of a fresh copy of the workspace; the wall time is the depth stage's
(actor start and method build included, the cluster's own start not: it is printed apart). The maps of
every configuration are compared with the local executor's, byte for byte.

    python bench/bench_ray.py [--images 12] [--width 512] [--height 384] [--max-image-size 384]
                              [--planes 48] [--num-views 4] [--workdir DIR]

Needs Ray (pip install 'mvs_pipeline[ray]'); the cluster it starts listens on 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))


def start_cluster(cpus: int) -> float:
    """A Ray cluster of ``cpus`` CPUs on 127.0.0.1 only (see tests/stages/depth/test_ray_executor.py); its start
    time."""
    import ray
    from ray._private import ray_constants

    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # worker processes: stay on loopback
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    ray_constants.ENABLE_RAY_CLUSTER = False  # this process: Ray is imported already
    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
             logging_level="warning")
    return time.perf_counter() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=12)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=384)
    parser.add_argument("--max-image-size", type=int, default=384)
    parser.add_argument("--planes", type=int, default=48)
    parser.add_argument("--num-views", type=int, default=4)
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()
    try:
        import ray  # noqa: F401
    except ImportError:
        print("bench_ray needs Ray: pip install 'mvs_pipeline[ray]'", file=sys.stderr)
        return 2
    import torch
    from scenes import render_scene, write_workspace

    from mvs_pipeline.pipeline import run_stage
    from mvs_pipeline.stages.depth.config import DepthConfig

    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_ray_"))
    scene = render_scene("table", num_cams=args.images, width=args.width, height=args.height)
    base = dict(num_views=args.num_views, max_image_size=args.max_image_size, method="planesweep",
                planes=args.planes, device="cpu")
    configs = [("local, 2 threads", dict(executor="local", num_threads=2)),
               ("ray, 1 worker x 2 threads", dict(executor="ray", ray_workers=1, ray_threads=2)),
               ("ray, 2 workers x 1 thread", dict(executor="ray", ray_workers=2, ray_threads=1))]
    cluster_s = start_cluster(cpus=2)
    print(f"{args.images} images {args.width}x{args.height} -> {args.max_image_size} px, plane sweep "
          f"{args.planes} planes, {args.num_views} views; {os.cpu_count()} CPUs; Ray cluster start {cluster_s:.1f} s")
    rows, reference = [], None
    for label, extra in configs:
        ws = write_workspace(scene, work / label.split(",")[0].replace(" ", "") / str(len(rows)), with_depth=False)
        torch.set_num_threads(2)
        t0 = time.perf_counter()
        summary = run_stage("depth", ws, DepthConfig(**base, **extra))
        wall = time.perf_counter() - t0
        maps = {p.name: p.read_bytes() for p in sorted(ws.depth_dir.glob("*.npy"))}
        reference = reference or maps
        task_s = sum(e["seconds"] for e in summary["images"].values())
        workers = summary.get("ray", {}).get("workers", {"this process": summary["computed"]})
        rows.append((label, wall, 60 * summary["computed"] / wall, task_s / summary["computed"], maps == reference,
                     " ".join(str(n) for n in workers.values())))
    print(f"{'configuration':28s} {'wall s':>7s} {'img/min':>8s} {'s/img in task':>14s} {'maps = local':>12s}  "
          f"images per worker")
    for label, wall, ipm, per, same, counts in rows:
        print(f"{label:28s} {wall:7.1f} {ipm:8.1f} {per:14.2f} {'yes' if same else 'NO':>12s}  {counts}")
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

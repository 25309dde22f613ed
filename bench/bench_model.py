"""Inference speed and memory of MVSTER on this machine: straight port vs the optimised path.

Each (size, implementation) runs in a fresh subprocess so peak RSS values do not mix. Prints, per
size: median wall time of one forward pass after warm-up (5 views, float32, torch threads = cores
unless --threads), peak RSS of the process, parameter count, and the speed ratio reference/fast.
Random weights (BN statistics randomised) on a rendered plane scene; times do not depend on weights.

    python bench/bench_model.py                      # 512x640, 832x1152, 1152x1600
    python bench/bench_model.py --sizes 512x640 --repeats 3
    python bench/bench_model.py --malloc reuse       # the straight port with the allocator setting too
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
OFFICIAL = {"512x640": (4.85, 1.2), "832x1152": (12.3, 1.9), "1152x1600": (25.0, 3.2)}  # notes sec. 9


def _worker(args: argparse.Namespace) -> None:
    import importlib
    import resource

    sys.path.insert(0, str(REPO))
    importlib.import_module("mvs_pipeline")  # first, so any process-level setting of the package applies
    from mvs_pipeline.runtime.process import reuse_freed_memory

    # the fast path runs the way DepthPredictor runs it (freed memory kept for reuse); the straight port
    # the way the official code runs (default allocator), unless --malloc says otherwise
    if args.malloc == "reuse" or (args.malloc == "auto" and args.impl == "fast"):
        if not reuse_freed_memory():
            raise SystemExit("could not set the allocator (not Linux/glibc?); use --malloc default")
    import torch
    import torch.nn.functional as F

    from mvs_pipeline.geometry.plane_scene import render_plane_scene
    from mvs_pipeline.models.mvster import MVSTER

    torch.set_num_threads(args.threads)
    H, W = (int(x) for x in args.size.split("x"))
    # render small and upsample: keeps the scene generator's memory out of the peak
    s = render_plane_scene(H // 4, W // 4, args.views, seed=0)
    images = F.interpolate(s.images, size=(H, W), mode="bilinear", align_corners=False)[None].contiguous()
    K = s.K.clone()
    K[:, 0] *= W / (W // 4)
    K[:, 1] *= H / (H // 4)
    inputs = (images, K[None], s.cam_from_world[None], torch.tensor([s.depth_min]), torch.tensor([s.depth_max]))
    del s
    torch.manual_seed(0)
    model = MVSTER(impl=args.impl).eval()
    params = sum(p.numel() for p in model.parameters())
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    times, cpu_times = [], []
    with torch.inference_mode():
        for i in range(args.warmup + args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            out = model(*inputs)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            del out
            if i >= args.warmup:
                times.append(dt)
                cpu_times.append(dc)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"size": args.size, "impl": args.impl, "median_s": statistics.median(times),
                      "min_s": min(times), "cpu_s": statistics.median(cpu_times), "peak_rss_mb": peak,
                      "before_rss_mb": base_rss, "params": params, "threads": args.threads}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="512x640,832x1152,1152x1600", help="comma-separated HxW list")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--impl", default="both", choices=["both", "fast", "reference"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--thp", choices=["inherit", "on", "off"], default="inherit",
                    help="THP_MEM_ALLOC_ENABLE for the workers (huge pages for big tensors; fewer page faults)")
    ap.add_argument("--malloc", choices=["auto", "reuse", "default"], default="auto",
                    help="auto: the fast path keeps freed memory for reuse (mvs_pipeline.runtime.process, as "
                         "DepthPredictor does), the straight port uses the default allocator (as the official "
                         "code); reuse / "
                         "default: the same for both")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--size", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args)
        return
    impls = ["reference", "fast"] if args.impl == "both" else [args.impl]
    env = dict(os.environ)
    if args.thp != "inherit":
        env["THP_MEM_ALLOC_ENABLE"] = "1" if args.thp == "on" else "0"
    print(f"MVSTER inference, {args.views} views, float32, {args.threads} threads, "
          f"median of {args.repeats} after {args.warmup} warm-up, THP_MEM_ALLOC_ENABLE="
          f"{env.get('THP_MEM_ALLOC_ENABLE', 'unset')}, malloc {args.malloc}")
    header = (f"{'size':>10} {'impl':>9} {'median s':>9} {'cpu s':>7} {'peak RSS MB':>12} {'params':>9} "
              f"{'speed-up':>9}  official (notes)")
    print(header)
    print("-" * len(header))
    for size in args.sizes.split(","):
        res = {}
        for impl in impls:
            cmd = [sys.executable, __file__, "--worker", "--size", size, "--impl", impl, "--views", str(args.views),
                   "--malloc", args.malloc,
                   "--repeats", str(args.repeats), "--warmup", str(args.warmup), "--threads", str(args.threads)]
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if proc.returncode != 0:
                print(f"{size:>10} {impl:>9} FAILED: {proc.stderr.strip().splitlines()[-1:]}")
                continue
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            res[impl] = r
            ratio = ""
            if impl == "fast" and "reference" in res:
                ratio = f"{res['reference']['median_s'] / r['median_s']:.2f}x"
            off = OFFICIAL.get(size)
            off_s = f"{off[0]:.2f} s, {off[1]:.1f} GB" if off else "-"
            print(f"{size:>10} {impl:>9} {r['median_s']:9.3f} {r['cpu_s']:7.2f} {r['peak_rss_mb']:12.0f} "
                  f"{r['params']:9d} {ratio:>9}  {off_s}", flush=True)
    print("cpu s = process CPU time per forward (all threads; spin-waiting threads inflate it on a busy machine)")


if __name__ == "__main__":
    main()

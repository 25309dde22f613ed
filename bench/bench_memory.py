"""Peak memory of DepthPredictor.predict, measured in fresh processes, and the linear fit used by
``DepthPredictor.estimate_memory`` (peak RSS = base + h*w*(a + b*V)).

    python bench/bench_memory.py                         # measure the default grid and fit
    python bench/bench_memory.py --check 832x1152:5      # compare the estimate with a measurement
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def _worker(size: str, views: int) -> None:
    import resource

    import torch

    sys.path.insert(0, str(REPO))
    from mvs_pipeline.geometry.plane_scene import render_plane_scene
    from mvs_pipeline.models import MVSTER
    from mvs_pipeline.stages.depth.mvster import DepthPredictor

    torch.set_num_threads(1)
    H, W = (int(x) for x in size.split("x"))
    s = render_plane_scene(64, 80, views, seed=0)
    imgs = (torch.nn.functional.interpolate(s.images, size=(H, W), mode="bilinear") * 255).byte()
    imgs = imgs.permute(0, 2, 3, 1).numpy()
    K = s.K.double().numpy().copy()
    K[:, 0] *= W / 80
    K[:, 1] *= H / 64
    pred = DepthPredictor(MVSTER(), device="cpu", max_image_size=max(H, W))
    idle = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    pred.predict(imgs, K, s.cam_from_world.double().numpy(), s.depth_min, s.depth_max)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"size": size, "views": views, "peak": peak, "idle": idle,
                      "estimate": pred.estimate_memory(H, W, views)}))


def measure(size: str, views: int) -> dict:
    out = subprocess.run([sys.executable, __file__, "--worker", size, str(views)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", default="256x320:3,256x320:5,512x640:3,512x640:5")
    ap.add_argument("--check", default="")
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args.worker[0], int(args.worker[1]))
        return
    if args.check:
        for item in args.check.split(","):
            size, v = item.split(":")
            r = measure(size, int(v))
            print(f"{size} V={v}: measured peak {r['peak'] / 1e6:.0f} MB, estimate {r['estimate'] / 1e6:.0f} MB")
        return
    rows = []
    for item in args.grid.split(","):
        size, v = item.split(":")
        r = measure(size, int(v))
        h, w = (int(x) for x in size.split("x"))
        rows.append((h * w, int(v), r["peak"]))
        print(f"{size} V={v}: peak RSS {r['peak'] / 1e6:.0f} MB (idle {r['idle'] / 1e6:.0f} MB)", flush=True)
    A = np.array([[1.0, hw, hw * v] for hw, v, _ in rows])
    y = np.array([p for _, _, p in rows], dtype=float)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    print(f"fit: base {coef[0] / 1e6:.0f} MB, per pixel {coef[1]:.0f} B, per view-pixel {coef[2]:.0f} B")


if __name__ == "__main__":
    main()

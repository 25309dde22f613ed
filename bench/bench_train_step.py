"""Training step time (forward + backward + Adam) for crop / views / batch options, on a synthetic set.

    python bench/bench_train_step.py data/synth_val [--steps 3] [--quick]

Prints seconds per step and per sample for each setting (the same model and data for all).
``stages`` is model.train_stages (a truncated cascade for a stage-1/2 curriculum).
"""

from __future__ import annotations

import argparse
import time

import torch

from mvs_pipeline.data.datasets import DataConfig
from mvs_pipeline.training import Trainer
from mvs_pipeline.training.config import ModelConfig, TrainConfig, TrainLoopConfig

SETTINGS = [  # (crop, views, batch, train_stages)
    ((128, 192), 3, 2, 4), ((128, 192), 3, 4, 4), ((192, 256), 3, 1, 4), ((256, 320), 3, 1, 4), ((128, 192), 5, 2, 4),
    ((128, 192), 3, 4, 2), ((128, 192), 3, 4, 1),
]
QUICK = [s for s in SETTINGS if s[:3] == ((128, 192), 3, 4)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("root")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="only 128x192, 3 views, batch 4 with 4, 2 and 1 stages")
    args = ap.parse_args()
    print(f"{'crop':>9s} {'views':>5s} {'batch':>5s} {'stages':>6s} {'s/step':>7s} {'s/sample':>8s} "
          f"{'kpix*views/s':>12s}")
    for crop, views, batch, stages in QUICK if args.quick else SETTINGS:
        cfg = TrainConfig(data=DataConfig(root=args.root, num_views=views, crop=list(crop)),
                          model=ModelConfig(train_stages=stages),
                          train=TrainLoopConfig(steps=100, batch_size=batch, out_dir="/tmp/bench_train_step",
                                                threads=args.threads))
        tr = Trainer(cfg, torch.device("cpu"))
        batches = [tr.batch_at(i)[0] for i in range(args.steps + 1)]
        tr.train_step(batches[0])
        t0 = time.perf_counter()
        for b in batches[1:]:
            tr.train_step(b)
        dt = (time.perf_counter() - t0) / args.steps
        print(f"{crop[0]:>4d}x{crop[1]:<4d} {views:5d} {batch:5d} {stages:6d} {dt:7.2f} {dt / batch:8.2f} "
              f"{crop[0] * crop[1] * views * batch / dt / 1000:12.1f}", flush=True)


if __name__ == "__main__":
    main()

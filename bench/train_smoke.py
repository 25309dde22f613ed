"""Is the learning path live? Train MVSTER briefly on rendered plane scenes and compare its depth
error with the randomly initialised network on held-out scenes (known depth).

    python bench/train_smoke.py --steps 60 --size 64x128

Prints the mean absolute relative depth error and the fraction of pixels within 5% of the ground
truth, before and after training. Used by the slow test tests/models/test_mvster_train_smoke.py.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mvs_pipeline.geometry.plane_scene import render_plane_scene  # noqa: E402
from mvs_pipeline.models.loss import mvster_loss  # noqa: E402
from mvs_pipeline.models.mvster import MVSTER  # noqa: E402


def _batch(size: tuple[int, int], views: int, seed: int):
    s = render_plane_scene(size[0], size[1], views, seed=seed)
    return (s.images[None], s.K[None], s.cam_from_world[None], torch.tensor([s.depth_min]),
            torch.tensor([s.depth_max]), s.depth[:1])


def evaluate(model: MVSTER, scenes: list) -> dict:
    model.eval()
    errs, within = [], []
    with torch.inference_mode():
        for images, K, T, dmin, dmax, gt in scenes:
            depth = model(images, K, T, dmin, dmax)["depth"]
            valid = gt > 0
            rel = ((depth - gt).abs() / gt.clamp_min(1e-6))[valid]
            errs.append(rel.mean().item())
            within.append((rel < 0.05).float().mean().item())
    return {"abs_rel": sum(errs) / len(errs), "within_5pct": sum(within) / len(within)}


def run(steps: int = 60, size: tuple[int, int] = (64, 128), views: int = 3, lr: float = 1e-3, seed: int = 0,
        log=print) -> dict:
    torch.manual_seed(seed)
    model = MVSTER()
    train_scenes = [_batch(size, views, s) for s in range(8)]
    val_scenes = [_batch(size, views, 100 + s) for s in range(3)]
    before = evaluate(model, val_scenes)
    log(f"random init : abs_rel {before['abs_rel']:.4f}  within 5% {before['within_5pct']:.3f}")
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    t0 = time.perf_counter()
    for step in range(steps):
        images, K, T, dmin, dmax, gt = train_scenes[step % len(train_scenes)]
        out = model(images, K, T, dmin, dmax)
        loss, terms = mvster_loss(out, gt, gt > 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 20 == 0 or step == steps - 1:
            log(f"step {step:4d} loss {terms['ot']:.3f}")
    train_s = time.perf_counter() - t0
    after = evaluate(model, val_scenes)
    log(f"after {steps} steps ({train_s:.0f} s): abs_rel {after['abs_rel']:.4f}  within 5% {after['within_5pct']:.3f}")
    return {"before": before, "after": after, "train_s": train_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--size", default="64x128")
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    run(args.steps, tuple(int(x) for x in args.size.split("x")), args.views)


if __name__ == "__main__":
    main()

"""Where a rendered scene's surface is lost: recall at 1 % of the object size per kind of region, and the
step that lost each missing ground-truth pixel. Reads a finished mvs-recon workspace (depth and fuse done,
e.g. ``bench/bench_dense.py``'s OUT/default) and the MVSNet folder with ground-truth depth it came from
(``mvs-recon synth``); the cloud is mapped into the truth's frame by the SfM cameras (as bench_dense does).

    python bench/bench_completeness.py SOURCE WORKSPACE [--json FILE]

Every ground-truth pixel of every view is a surface point. Classes: how many of the other views see it
(their own ground-truth depth within 1 % there), how many of its view's depth sources see it, and the
angle between the surface and the view ray (|cos|: < 0.2 grazing). A missing point (no fused point within
1 %) is charged to the first step that lost it in its own view: the depth map (invalid or more than 1 %
off), the confidence (<= fuse.min_confidence), or fusion's geometric test and masks.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import yaml
from bench_adapt import world_points
from bench_dense import gt_similarity
from scipy.spatial import cKDTree

from mvs_pipeline.evaluation.pointcloud import load_points
from mvs_pipeline.geometry.similarity import apply_similarity
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.mvsnet import read_cam_txt
from mvs_pipeline.stages.mesh.texture import project

VIS_BINS = (0, 1, 2, 3, 5, 8, 10_000)
VIS_NAMES = ("0", "1", "2", "3-4", "5-7", ">=8")
COS_BINS = (0.0, 0.2, 0.4, 0.6, 1.01)
COS_NAMES = ("<0.2 (grazing)", "0.2-0.4", "0.4-0.6", ">=0.6")
SRC_NAMES = ("0", "1", "2", ">=3")
STEPS = ("depth", "confidence", "fusion")


def fail(message: str) -> None:
    print(f"bench_completeness: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def scene_run(src: Path, ws: Path) -> tuple:
    """What a per-pixel bench reads of a rendered scene ``src`` (MVSNet folder with depths/) and our
    workspace ``ws`` made from it: (fuse config, sources per view, the similarity (s, R, t) from the SfM
    to the GT frame, the sparse model, {stem: image name}, pairs.json's images, the stems with GT depth,
    {stem: cam}, {stem: GT depth [H,W] float32})."""
    depth_cfg = yaml.safe_load((ws / "depth" / "config.yaml").read_text())
    fuse_cfg = yaml.safe_load((ws / "fused" / "config.yaml").read_text())
    n_sources = int(depth_cfg.get("num_views", 5)) - 1
    sim = gt_similarity(ws, src)
    model = read_sparse_model(ws / "sfm" / "sparse", with_points=False)
    by_stem = {Path(n).stem: n for n in model.cameras}
    pairs = json.loads((ws / "views" / "pairs.json").read_text())["images"]
    stems = sorted(p.stem for p in (src / "depths").glob("*.npy") if p.stem in by_stem)
    cams = {k: read_cam_txt(src / "cams" / f"{k}_cam.txt") for k in stems}
    gts = {k: np.load(src / "depths" / f"{k}.npy").astype(np.float32) for k in stems}
    return fuse_cfg, n_sources, sim, model, by_stem, pairs, stems, cams, gts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source", type=Path)
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    src, ws = args.source, args.workspace
    if not (src / "depths").is_dir():
        fail(f"{src} has no depths/ (ground truth): give the MVSNet folder the workspace was made from")
    for need in (ws / "sfm" / "sparse", ws / "fused" / "fused.ply", ws / "views" / "pairs.json"):
        if not need.exists():
            fail(f"{ws} has no {need.relative_to(ws)}: run its depth and fuse stages first")
    fuse_cfg, n_sources, (s, R, t), model, by_stem, pairs, stems, cams, gts = scene_run(src, ws)
    worlds = {k: world_points(gts[k], cams[k]) for k in stems}
    every = np.concatenate([worlds[k][gts[k] > 0] for k in stems])
    tau = 0.01 * float(np.linalg.norm(every.max(0) - every.min(0)))
    tree = cKDTree(apply_similarity(s, R, t, load_points(ws / "fused" / "fused.ply")))
    tally = {"all": {}, "missing": {}}
    lost = dict.fromkeys(STEPS, 0)

    def add(kind: str, key: str, values: np.ndarray, bins, names) -> None:
        h = np.histogram(values, bins=bins)[0]
        row = tally[kind].setdefault(key, dict.fromkeys(names, 0))
        for name, c in zip(names, h, strict=True):
            row[name] += int(c)

    for k in stems:
        valid = gts[k] > 0
        X = worlds[k][valid]
        dist, _ = tree.query(X, distance_upper_bound=tau)
        miss = ~(dist < tau)
        srcs = [Path(n).stem for n in pairs[by_stem[k]]["sources"][:n_sources]]
        vis = np.zeros(len(X), np.int32)
        svis = np.zeros(len(X), np.int32)
        for j in stems:
            if j == k:
                continue
            H, W = gts[j].shape
            uv, z = project(X, cams[j].K, cams[j].cam_from_world)
            u, v = uv.T
            inside = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
            g = np.zeros(len(X), gts[j].dtype)
            g[inside] = gts[j][np.round(v[inside]).astype(int), np.round(u[inside]).astype(int)]
            seen = inside & (g > 0) & (np.abs(g - z) < 0.01 * z)
            vis += seen
            if j in srcs:
                svis += seen
        c = cams[k]
        centre = -c.cam_from_world[:3, :3].T @ c.cam_from_world[:3, 3]
        w = worlds[k]
        normal = np.cross(np.gradient(w, axis=1), np.gradient(w, axis=0))[valid]
        ray = X - centre
        cos = np.abs((normal * ray).sum(1)) / (np.linalg.norm(normal, axis=1) * np.linalg.norm(ray, axis=1) + 1e-12)
        for kind, m in (("all", np.ones(len(X), bool)), ("missing", miss)):
            add(kind, "views seeing it", vis[m], VIS_BINS, VIS_NAMES)
            add(kind, "depth sources seeing it", svis[m], (0, 1, 2, 3, 10_000), SRC_NAMES)
            add(kind, "|cos| surface-ray", cos[m], COS_BINS, COS_NAMES)
        # the step that lost each missing pixel, in the workspace's own maps (SfM frame)
        sfm = model.cameras[by_stem[k]]
        depth = np.load(ws / "depth" / f"{k}.depth.npy")
        conf = np.load(ws / "depth" / f"{k}.conf.npy")
        kept = cv2.imread(str(ws / "fused" / "masks" / f"{k}.png"), cv2.IMREAD_GRAYSCALE) > 0
        h, w_ = depth.shape
        Y = (X[miss] - t) @ R / s  # back into the SfM frame
        uv, z = project(Y, sfm.K_at(h, w_), sfm.cam_from_world)
        u, v = uv.T
        ui, vi = np.clip(np.round(u).astype(int), 0, w_ - 1), np.clip(np.round(v).astype(int), 0, h - 1)
        d = depth[vi, ui]
        bad = (d <= 0) | (np.abs(d - z) > 0.01 * z)
        low = ~bad & (conf[vi, ui] <= float(fuse_cfg.get("min_confidence", 0.5)))
        lost["depth"] += int(bad.sum())
        lost["confidence"] += int(low.sum())
        lost["fusion"] += int((~bad & ~low & ~kept[vi, ui]).sum())
        print(f"{k}: {int(miss.sum())} of {len(X)} GT pixels missing", flush=True)
    total = sum(tally["all"]["views seeing it"].values())
    missing = sum(tally["missing"]["views seeing it"].values())
    print(f"\nrecall at 1 % ({tau:.4g}): {1 - missing / total:.4f} of {total} GT pixels ({len(stems)} views)")
    for key in tally["all"]:
        print(f"\n{key:26s} {'GT pixels':>12s} {'missing':>10s} {'recall':>8s}")
        for name, n in tally["all"][key].items():
            m = tally["missing"][key][name]
            print(f"  {name:24s} {n:12d} {m:10d} {1 - m / n if n else float('nan'):8.4f}")
    print("\nmissing pixels by the step that lost them (own view): "
          + ", ".join(f"{k} {v}" for k, v in lost.items())
          + f"; others {missing - sum(lost.values())} (kept in their own view, fused farther than 1 %)")
    if args.json:
        args.json.write_text(json.dumps({"tau": tau, "recall": 1 - missing / total, "classes": tally,
                                         "lost_by_step": lost}, indent=1))


if __name__ == "__main__":
    sys.exit(main())

"""Where a rendered scene's wrong points are: per point of a fused cloud, its distance to the true surface,
by class, and for our clouds the step that let it in. The precision counterpart of bench_completeness.py.

    python bench/bench_precision.py SCENE WORKSPACE [--openmvs PLY] [--json FILE]
    python bench/bench_precision.py --suite object-0 [--name default]   # bench/suite.py's folders

SCENE is a rendered scene with ``gt_mesh.ply`` (``bench/suite.py generate``); WORKSPACE a finished
mvs-recon workspace made from its photos (sfm, views, depth, fuse), whose SfM frame is mapped onto the
rendered cameras as bench_dense does. ``--openmvs`` adds OpenMVS's cloud on the same SfM, classed the
same way (its file only: the fusion classes are ours alone).

A point is right when it lies within tau (1 % of the diagonal of the ground-truth points' box) of the
true surface (exact point-to-mesh distance). Classes of every point, for both clouds, in the rendered view
where the point best lies on the visible surface (least relative difference between its depth and that
view's true depth; the same rule for both tools):

* region: ``empty`` (the view's true depth is empty there: the point floats against the sky or over the
  ground's edge), ``silhouette`` (within 2 px of empty), ``depth edge`` (within 2 px of a true depth jump
  > 3 %), ``interior``;
* ``|cos| surface-ray`` (grazing < 0.2), distance from the camera (depth over the view's median true depth),
  texture (grey-level standard deviation of the photo in 7x7 px), the part of the true surface nearest
  to the point (``gt_parts.json``: ground, object, building, wall, thin).

Ours only, from fusion rerun on the workspace's own depth maps with its recorded config (one pass per
rule; the rerun must give the cloud's point count): the rule that kept the point (``min_views`` agreeing
sources; else ``tight``: tight_views within tight_factor; else ``pair``: one source within pair_factor),
the number of agreeing sources, the confidence, the region classes again in the point's own reference
view, and which step let a wrong point in: the reference depth map was already wrong there (its raw
depth's point is farther than tau) or right and moved by fusion's mean.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import fields, replace
from pathlib import Path

import cv2
import numpy as np
import yaml
from bench_adapt import world_points
from bench_completeness import COS_BINS, COS_NAMES
from bench_dense import gt_similarity
from suite import ROOT, Truth

from mvs_pipeline.data.suite_scenes import part_of_triangles
from mvs_pipeline.geometry.similarity import apply_similarity
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.depthmap import load_map
from mvs_pipeline.io.mvsnet import read_cam_txt
from mvs_pipeline.io.views import read_views
from mvs_pipeline.stages.fuse import FuseConfig, filter_reference, load_view
from mvs_pipeline.stages.mesh.texture import project
from mvs_pipeline.workspace import Workspace

REGIONS = ("interior", "depth edge", "silhouette", "empty")
DIST_BINS, DIST_NAMES = (0, 0.8, 1.0, 1.25, 1.6, np.inf), ("<0.8", "0.8-1", "1-1.25", "1.25-1.6", ">=1.6")
TEX_BINS, TEX_NAMES = (0, 2, 5, 10, 20, np.inf), ("<2", "2-5", "5-10", "10-20", ">=20")
ERR_BINS, ERR_NAMES = (0, 1, 2, 5, np.inf), ("<1 (right)", "1-2", "2-5", ">=5")
AGREE_BINS, AGREE_NAMES = (0, 1, 2, 3, 4, 6, 10_000), ("0", "1", "2", "3", "4-5", ">=6")
CONF_BINS, CONF_NAMES = (0, 0.7, 0.9, 0.99, 1.01), ("<0.7", "0.7-0.9", "0.9-0.99", ">=0.99")
RULES = ("min_views", "tight", "pair")
STEPS = ("raw depth wrong", "raw depth right")
ORDER = {n: i for i, n in enumerate(
    REGIONS + COS_NAMES + DIST_NAMES + TEX_NAMES + ERR_NAMES + AGREE_NAMES + CONF_NAMES + RULES
    + tuple(f"{a}, {b}" for a in STEPS for b in RULES) + STEPS)}


def fail(message: str) -> None:
    print(f"bench_precision: error: {message}", file=sys.stderr)
    raise SystemExit(2)


class GTView:
    """One rendered view's maps for classing: true depth, region code, |cos| surface-ray, texture."""

    def __init__(self, scene: Path, stem: str):
        self.cam = read_cam_txt(scene / "cams" / f"{stem}_cam.txt")
        self.depth = np.load(scene / "depths" / f"{stem}.npy").astype(np.float32)
        valid = self.depth > 0
        k = np.ones((5, 5), np.uint8)
        near_empty = cv2.dilate((~valid).astype(np.uint8), k) > 0
        dmax = cv2.dilate(self.depth, k)
        dmin = cv2.erode(np.where(valid, self.depth, np.inf).astype(np.float32), k)
        self.region = np.zeros(self.depth.shape, np.int8)
        with np.errstate(over="ignore", invalid="ignore"):
            self.region[valid & (dmax > 1.03 * dmin)] = 1
        self.region[valid & near_empty] = 2
        self.region[~valid] = 3
        w = world_points(self.depth, self.cam)
        centre = -self.cam.cam_from_world[:3, :3].T @ self.cam.cam_from_world[:3, 3]
        normal = np.cross(np.gradient(w, axis=1), np.gradient(w, axis=0))
        ray = w - centre
        self.cos = np.abs((normal * ray).sum(-1)) / (np.linalg.norm(normal, axis=-1) * np.linalg.norm(ray, axis=-1)
                                                    + 1e-12)
        self.cos[~valid] = 1.0
        self.median_depth = float(np.median(self.depth[valid])) if valid.any() else 1.0
        photo = next(p for p in (scene / "images").iterdir() if p.stem == stem)
        grey = cv2.cvtColor(cv2.imread(str(photo)), cv2.COLOR_BGR2GRAY).astype(np.float32)
        mean, sq = cv2.blur(grey, (7, 7)), cv2.blur(grey * grey, (7, 7))
        self.texture = np.sqrt(np.maximum(sq - mean * mean, 0))

    def pixels(self, points: np.ndarray):
        """(u, v, z, inside) of points [N,3] (GT frame) in this view, pixel indices rounded."""
        uv, z = project(points, self.cam.K, self.cam.cam_from_world)
        h, w = self.depth.shape
        with np.errstate(invalid="ignore"):
            u, v = np.round(uv[:, 0]), np.round(uv[:, 1])
            inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        return np.where(inside, u, 0).astype(int), np.where(inside, v, 0).astype(int), z, inside


def best_views(points: np.ndarray, views: list[GTView]) -> np.ndarray:
    """Per point [N,3] the index of the view where its depth is closest (relatively) to the true depth;
    points that no view sees on a surface get the nearest view they project into (-1: none)."""
    best = np.full(len(points), np.inf)
    pick = np.full(len(points), -1)
    fallback = np.full(len(points), np.inf)
    fall_pick = np.full(len(points), -1)
    for i, view in enumerate(views):
        u, v, z, inside = view.pixels(points)
        g = view.depth[v, u]
        res = np.where(inside & (g > 0), np.abs(g - z) / np.maximum(z, 1e-9), np.inf)
        better = res < best
        best[better], pick[better] = res[better], i
        near = inside & (z < fallback)
        fallback[near], fall_pick[near] = z[near], i
    return np.where(pick >= 0, pick, fall_pick)


def gt_classes(points: np.ndarray, view_of_point: np.ndarray, views: list[GTView]) -> dict[str, np.ndarray]:
    """Class labels [N] of points [N,3] in their given views (index per point; -1: 'unseen')."""
    region = np.full(len(points), "unseen", dtype=object)
    cos = np.full(len(points), np.nan)
    dist = np.full(len(points), np.nan)
    tex = np.full(len(points), np.nan)
    for i, view in enumerate(views):
        m = view_of_point == i
        if not m.any():
            continue
        u, v, z, inside = view.pixels(points[m])
        idx = np.flatnonzero(m)[inside]
        u, v = u[inside], v[inside]
        region[idx] = np.array(REGIONS, dtype=object)[view.region[v, u]]
        cos[idx] = view.cos[v, u]
        dist[idx] = z[inside] / view.median_depth
        tex[idx] = view.texture[v, u]
    return {"region": region, "|cos| surface-ray": binned(cos, COS_BINS, COS_NAMES),
            "depth / view's median": binned(dist, DIST_BINS, DIST_NAMES),
            "texture (grey std, 7 px)": binned(tex, TEX_BINS, TEX_NAMES)}


def binned(values: np.ndarray, bins, names) -> np.ndarray:
    out = np.full(len(values), "unseen", dtype=object)
    ok = np.isfinite(values)
    out[ok] = np.array(names, dtype=object)[np.clip(np.digitize(values[ok], bins[1:-1]), 0, len(names) - 1)]
    return out


def tabulate(labels: dict[str, np.ndarray], err: np.ndarray) -> dict:
    """Per class key and class: points, precision (err < 1), share of the wrong points, median err."""
    wrong_total = max(int((err >= 1).sum()), 1)
    out = {}
    for key, lab in labels.items():
        rows = {}
        for name in dict.fromkeys(lab.tolist()):
            m = lab == name
            rows[str(name)] = {"points": int(m.sum()), "precision": round(float((err[m] < 1).mean()), 4),
                               "wrong_share": round(float((err[m] >= 1).sum() / wrong_total), 4),
                               "median_err_tau": round(float(np.median(err[m])), 4)}
        out[key] = dict(sorted(rows.items(), key=lambda kv: (ORDER.get(kv[0], len(ORDER)), kv[0])))
    return out


def our_points(ws: Workspace) -> dict[str, np.ndarray]:
    """Our fused points (SfM frame) rebuilt by rerunning fusion per reference with the recorded config,
    with per point: the reference index and pixel, agreeing sources, confidence, the rule that kept it
    and the raw reference depth's point."""
    recorded = yaml.safe_load((ws.stage_dir("fuse") / "config.yaml").read_text())
    names = {f.name for f in fields(FuseConfig)}
    cfg = FuseConfig(**{k: v for k, v in recorded.items() if k in names})
    if cfg.bbox or cfg.geometric != "static" or (ws.root / "masks").is_dir():
        fail("the rule classes need a static-mode fusion without masks or box (the suite's runs)")
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    views = read_views(ws.pairs_json_path)
    order = list(json.loads(ws.stage_summary_path("fuse").read_text())["images"])
    strict = replace(cfg, tight_views=0, pair_factor=0.0)
    no_pair = replace(cfg, pair_factor=0.0)
    out: dict[str, list] = {k: [] for k in ("xyz", "raw", "ref", "u", "v", "agree", "confidence", "rule")}
    for r, name in enumerate(order):
        ref = load_view(ws, model.cameras, name)
        conf = load_map(ws.conf_path(name))
        sources = [s for s in (load_view(ws, model.cameras, n) for n in views[name].sources[: cfg.max_sources or None])
                   if s is not None]
        full = filter_reference(ref, conf, sources, cfg)
        rule = np.full(len(full.xyz), RULES[2], dtype=object)
        keep = full.mask.reshape(-1)
        rule[filter_reference(ref, conf, sources, no_pair).mask.reshape(-1)[keep.nonzero()[0]]] = RULES[1]
        rule[filter_reference(ref, conf, sources, strict).mask.reshape(-1)[keep.nonzero()[0]]] = RULES[0]
        h, w = full.mask.shape
        vv, uu = np.divmod(np.flatnonzero(keep), w)
        cam = model.cameras[name]
        K = cam.K_at(h, w)
        d = ref.depth.numpy()[vv, uu].astype(np.float64)
        pc = np.stack([(uu - K[0, 2]) / K[0, 0] * d, (vv - K[1, 2]) / K[1, 1] * d, d], 1)
        R, t = cam.cam_from_world[:3, :3], cam.cam_from_world[:3, 3]
        out["raw"].append((pc - t) @ R)
        for k, val in (("xyz", full.xyz), ("ref", np.full(len(full.xyz), r)), ("u", uu), ("v", vv),
                       ("agree", full.views.astype(int) - 1), ("confidence", full.confidence), ("rule", rule)):
            out[k].append(val)
    res = {k: np.concatenate(v) for k, v in out.items()}
    res["names"] = np.array(order, dtype=object)
    return res


def print_tables(title: str, tables: dict[str, dict], tools: list[str]) -> None:
    print(f"\n{title}")
    keys = list(dict.fromkeys(k for t in tools for k in tables[t]))
    for key in keys:
        print(f"\n  {key:26s} " + " ".join(f"{t + ' ' + c:>16s}" for t in tools
                                         for c in ("points %", "precision", "wrong %")))
        names = list(dict.fromkeys(n for t in tools for n in tables[t].get(key, {})))
        for name in names:
            cells = []
            for t in tools:
                row = tables[t].get(key, {}).get(name)
                total = sum(x["points"] for x in tables[t][key].values()) if key in tables[t] else 1
                cells += ([f"{100 * row['points'] / total:16.1f}", f"{row['precision']:16.4f}",
                           f"{100 * row['wrong_share']:16.1f}"] if row else [f"{'-':>16s}"] * 3)
            print(f"    {name:24s} " + " ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path, nargs="?")
    ap.add_argument("workspace", type=Path, nargs="?")
    ap.add_argument("--openmvs", type=Path, default=None, help="OpenMVS's scene_dense.ply on the workspace's SfM")
    ap.add_argument("--suite", default=None, help="a bench/suite.py scene name: its scene, run and OpenMVS cloud")
    ap.add_argument("--name", default="default", help="with --suite: the run's setting name")
    ap.add_argument("--max-points", type=int, default=400_000, help="points classed per cloud (random sample)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if args.suite:
        args.scene = ROOT / "scenes" / args.suite
        args.workspace = ROOT / "runs" / args.suite / args.name
        om = ROOT / "runs" / args.suite / "openmvs" / "scene_dense.ply"
        args.openmvs = args.openmvs or (om if om.is_file() else None)
    if args.scene is None or args.workspace is None:
        fail("give SCENE and WORKSPACE, or --suite NAME")
    if not (args.scene / "gt_mesh.ply").is_file():
        fail(f"{args.scene} has no gt_mesh.ply: give a scene of bench/suite.py (generate)")
    ws = Workspace(args.workspace)
    if not ws.stage_summary_path("fuse").is_file():
        fail(f"{args.workspace} has no finished fuse stage")
    from mvs_pipeline.evaluation.pointcloud import load_points
    from mvs_pipeline.io.ply import read_point_ply

    truth = Truth(args.scene)
    s, R, t = gt_similarity(args.workspace, args.scene)
    stems = sorted(p.stem for p in (args.scene / "depths").glob("*.npy"))
    views = [GTView(args.scene, k) for k in stems]
    rng = np.random.default_rng(0)
    ours = our_points(ws)
    stored = len(read_point_ply(ws.fused_ply_path)["x"])
    if len(ours["xyz"]) != stored:
        fail(f"fusion rerun gave {len(ours['xyz'])} points but {ws.fused_ply_path} has {stored}")
    pick = rng.permutation(len(ours["xyz"]))[: args.max_points]
    ours = {k: (v[pick] if k != "names" else v) for k, v in ours.items()}
    xyz = apply_similarity(s, R, t, ours["xyz"].astype(np.float64))
    err = truth.distance(xyz) / truth.tau
    raw_err = truth.distance(apply_similarity(s, R, t, ours["raw"])) / truth.tau
    parts_of = {"part of true surface": lambda p: part_of_triangles(truth.parts, truth.closest_triangles(p))}
    labels = {**gt_classes(xyz, best_views(xyz, views), views), **{k: f(xyz) for k, f in parts_of.items()}}
    labels["error / tau"] = binned(err, ERR_BINS, ERR_NAMES)
    stem_index = {k: i for i, k in enumerate(stems)}
    own = np.array([stem_index.get(Path(ours["names"][r]).stem, -1) for r in ours["ref"]])
    own_labels = {f"{k} (own view)": v for k, v in gt_classes(xyz, own, views).items() if k == "region"}
    fusion = {"fusion rule that kept it": ours["rule"],
              "agreeing sources": binned(ours["agree"].astype(float), AGREE_BINS, AGREE_NAMES),
              "confidence": binned(ours["confidence"].astype(float), CONF_BINS, CONF_NAMES),
              **own_labels,
              "step that let it in": np.where(raw_err >= 1, STEPS[0], STEPS[1])}
    steps = zip(fusion["step that let it in"], ours["rule"], strict=True)
    fusion["step x rule that kept it"] = np.array([f"{a}, {b}" for a, b in steps], dtype=object)
    tables = {"ours": tabulate(labels, err)}
    report = {"scene": str(args.scene), "workspace": str(args.workspace), "tau": truth.tau,
              "ours": {"points": stored, "classed": len(xyz), "precision": round(float((err < 1).mean()), 4)}}
    if args.openmvs:
        pts = load_points(args.openmvs)
        pts = pts[rng.permutation(len(pts))[: args.max_points]]
        oxyz = apply_similarity(s, R, t, pts)
        oerr = truth.distance(oxyz) / truth.tau
        olabels = {**gt_classes(oxyz, best_views(oxyz, views), views), **{k: f(oxyz) for k, f in parts_of.items()}}
        olabels["error / tau"] = binned(oerr, ERR_BINS, ERR_NAMES)
        tables["openmvs"] = tabulate(olabels, oerr)
        report["openmvs"] = {"points": len(load_points(args.openmvs)), "classed": len(oxyz),
                             "precision": round(float((oerr < 1).mean()), 4)}
    tools = list(tables)
    print(f"{args.scene.name}: tau {truth.tau:.4g}; " + "; ".join(
        f"{k} precision {report[k]['precision']:.4f} ({report[k]['classed']} of {report[k]['points']} points classed)"
        for k in tools))
    print_tables("classes in the view where the point best lies on the surface (same rule for both)", tables, tools)
    ours_fusion = {"ours": tabulate(fusion, err)}
    print_tables("ours: fusion's classes (rerun with the recorded config)", ours_fusion, ["ours"])
    report["tables"] = tables
    report["ours_fusion"] = ours_fusion["ours"]
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())

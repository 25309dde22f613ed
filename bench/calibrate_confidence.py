"""Calibrate the per-point confidence of fusion (``point_confidence`` in fused.ply) on the suite.

The calibrated confidence is the probability that a fused point lies within tau (1 % of the scene's
diagonal, as bench/suite.py scores) of the true surface. It is a logistic model on a few features that
fusion has per point (mvs_pipeline/stages/point_confidence.py); this script fits it on the tuning half
of the suite (even seeds) and checks it on the check half (odd seeds), never the other way round.

    python bench/calibrate_confidence.py extract --scenes tune [--suite data/suite] [--run edge1px]
    python bench/calibrate_confidence.py fit [--write]      # fit on the extracted tuning scenes
    python bench/calibrate_confidence.py check --scenes check [--scenes tune]

``extract`` fuses every reference view of the finished run ``runs/<scene>/<run>`` of the suite again (read
only, through the fuse stage's own :func:`filter_reference` with the run's recorded fuse config; it refuses
when the point count differs from the run's fused.ply), maps the points into the ground truth's frame
(bench_dense.gt_similarity, as suite.py does), measures each point's exact distance to ``gt_mesh.ply`` and
stores a random subsample of the points' features and distances under ``data/calib/<scene>.npz``.
``fit`` fits the logistic model on the stored tuning scenes (each scene weighted equally) and prints the
coefficients and the reliability table; ``--write`` writes them to the package's table
(``mvs_pipeline/weights/point_confidence_v1.json``) with this command line. ``check`` fuses again, applies
the shipped table to every point and prints the reliability table (predicted against observed share within
tau per bin) and precision / recall (suite.score) as the threshold moves; rows go to
``bench/results/point_confidence.json``.

weak-0 / weak-1 are left out: their SfM is misplaced (suite F 0.27), so their points' distances measure
the SfM, not the depth.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import yaml
from bench_dense import fail, gt_similarity
from suite import Truth, score

from mvs_pipeline.config import from_dict
from mvs_pipeline.data.suite_scenes import split
from mvs_pipeline.geometry.similarity import apply_similarity
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.ply import read_point_ply
from mvs_pipeline.io.views import read_views
from mvs_pipeline.stages import point_confidence as pc
from mvs_pipeline.stages.fuse import FuseConfig, _load_confidence, filter_reference, load_view
from mvs_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parent.parent
DATA = REPO / "data" / "calib"
RESULTS = REPO / "bench" / "results" / "point_confidence.json"
SCENES = {"tune": ["block-0", "facades-0", "object-0", "room-0", "thin-0"],
          "check": ["block-1", "facades-1", "object-1", "room-1", "thin-1"]}
BINS = (0.0, 0.9, 0.95, 0.98, 0.99, 0.995, 0.998, 0.999, 1.0001)
THRESHOLDS = (0.0, 0.9, 0.95, 0.98, 0.99, 0.995, 0.998, 0.999)


def scenes_of(spec: str) -> list[str]:
    out: list[str] = []
    for item in spec.split(","):
        out += SCENES.get(item, [item] if item else [])
    return out


def fuse_features(run: Path) -> dict[str, np.ndarray]:
    """Every fused point of the finished run ``run`` (read only) with its features: the fuse stage's
    filter_reference on each reference, with the run's recorded fuse config."""
    ws = Workspace(run)
    recorded = yaml.safe_load((ws.fused_dir / "config.yaml").read_text())
    known = set(FuseConfig.__dataclass_fields__)
    cfg = from_dict(FuseConfig, {k: v for k, v in recorded.items() if k in known})
    model = read_sparse_model(ws.sparse_dir, with_points=True)
    views = read_views(ws.pairs_json_path)
    names = [n for n in views if ws.depth_path(n).is_file()]
    cache: dict[str, object] = {}

    def view(name: str):
        if name not in cache:
            cache[name] = load_view(ws, model.cameras, name)
        return cache[name]

    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("xyz", "confidence", "views", "spread", "depth",
                                                          "footprint")}
    for name in names:
        ref = view(name)
        conf = _load_confidence(ws, name, tuple(ref.depth.shape))
        sources = [v for v in (view(s) for s in views[name].sources[: cfg.max_sources or None]) if v is not None]
        res = filter_reference(ref, conf, sources, cfg)
        for k in ("xyz", "confidence", "views", "spread", "depth"):
            parts[k].append(getattr(res, k))
        parts["footprint"].append(np.full(len(res.xyz), res.footprint, np.float32))
    out = {k: np.concatenate(v) for k, v in parts.items()}
    out["scale"] = np.float64(pc.scene_scale(model.points))
    written = len(read_point_ply(ws.fused_ply_path)["x"])
    if written != len(out["xyz"]):
        fail(f"{run}: refused: the extraction gives {len(out['xyz'])} points but its fused.ply has {written}; "
             "the run was not fused with this code's rules")
    return out


def label(scene: str, suite: Path, feats: dict[str, np.ndarray]) -> tuple[np.ndarray, float, float]:
    """Distance [N] of each point to the true surface in units of tau, tau, and the SfM frame's tau over the
    run-time scale estimate (how well pc.scene_scale stands for the suite's tau)."""
    s, R, t = gt_similarity(suite / "runs" / scene / "base", suite / "scenes" / scene)
    truth = Truth(suite / "scenes" / scene)
    dist = truth.distance(apply_similarity(s, R, t, feats["xyz"].astype(np.float64)))
    return dist / truth.tau, truth.tau, (truth.tau / s) / float(feats["scale"])


def extract(args) -> None:
    DATA.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for scene in scenes_of(args.scenes):
        t0 = time.perf_counter()
        feats = fuse_features(args.suite / "runs" / scene / args.run)
        err, tau, ratio = label(scene, args.suite, feats)
        n = len(err)
        keep = np.sort(rng.choice(n, min(n, args.points), replace=False))
        np.savez(DATA / f"{scene}.npz", err_tau=err[keep].astype(np.float32), points=n, tau=tau, tau_ratio=ratio,
                 command=np.array(command_line()),
                 **{k: v[keep] for k, v in feats.items() if k not in ("xyz", "scale")}, scale=feats["scale"])
        print(f"{scene}: {n} points, within tau {np.mean(err < 1):.4f}, within tau/2 {np.mean(err < 0.5):.4f}; "
              f"tau / run-time scene diagonal {ratio:.4f}; {len(keep)} stored in {time.perf_counter() - t0:.0f} s",
              flush=True)


def command_line() -> str:
    return "python bench/calibrate_confidence.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def load(scene: str) -> dict[str, np.ndarray]:
    path = DATA / f"{scene}.npz"
    if not path.is_file():
        fail(f"no {path}: run `bench/calibrate_confidence.py extract --scenes {scene}` first")
    return dict(np.load(path))


def reliability(p: np.ndarray, within: np.ndarray) -> list[dict]:
    """Per bin of predicted probability: points, mean predicted, observed share within tau."""
    rows = []
    for lo, hi in zip(BINS[:-1], BINS[1:], strict=True):
        m = (p >= lo) & (p < hi)
        if m.any():
            rows.append({"bin": f"[{lo:g}, {min(hi, 1):g}{')' if hi < 1 else ']'}", "share": round(float(m.mean()), 4),
                         "predicted": round(float(p[m].mean()), 5), "observed": round(float(within[m].mean()), 5),
                         "points": int(m.sum())})
    return rows


def print_reliability(title: str, rows: list[dict]) -> None:
    print(title)
    print(f"  {'bin':16s} {'share':>7s} {'predicted':>10s} {'observed':>10s} {'points':>9s}")
    for r in rows:
        print(f"  {r['bin']:16s} {r['share']:7.4f} {r['predicted']:10.5f} {r['observed']:10.5f} {r['points']:9d}")


def fit(args) -> None:
    names = SCENES["tune"]
    data = [load(s) for s in names]
    X = np.concatenate([pc.features(d["confidence"], d["views"], d["spread"], d["depth"],
                                    d["footprint"], float(d["scale"])) for d in data])
    y = np.concatenate([d["err_tau"] < 1 for d in data]).astype(np.float64)
    w = np.concatenate([np.full(len(d["err_tau"]), 1 / len(d["err_tau"])) for d in data])
    coef = pc.fit_logistic(X, y, w * len(w) / w.sum(), ridge=args.ridge)
    model = pc.ConfidenceModel(tuple(float(c) for c in coef[1:]), float(coef[0]))
    print("coefficients on the features in their units (point_confidence.FEATURES):")
    print(f"  intercept {model.intercept:+.4f}")
    for (name, _), c in zip(pc.FEATURES, model.weights, strict=True):
        print(f"  {name:14s} {c:+.4f}")
    p = model.predict_features(X)
    print_reliability("reliability, tuning half (in sample, the stored subsample of "
                      f"{', '.join(names)}):", reliability(p, y > 0))
    for s, d in zip(names, data, strict=True):
        q = model.predict_features(pc.features(d["confidence"], d["views"], d["spread"], d["depth"],
                                               d["footprint"], float(d["scale"])))
        print(f"  {s}: mean predicted {q.mean():.5f}, observed within tau {np.mean(d['err_tau'] < 1):.5f}")
    if args.write:
        extracted = sorted({str(d["command"]) for d in data})
        pc.write_model(model, pc.MODEL_PATH, {
            "command": "; ".join([*extracted, command_line()]), "scenes": names, "run": args.run,
            "points_per_scene": int(len(data[0]["err_tau"])),
            "ridge": args.ridge,
            "label": "distance to gt_mesh.ply below tau = 1 % of the diagonal of the GT points' box "
                     "(bench/suite.py), the cloud mapped into the GT frame by bench_dense.gt_similarity"})
        print(f"wrote {pc.MODEL_PATH}")


def check(args) -> None:
    model = pc.load_model()
    out = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    out.update(model=str(pc.MODEL_PATH.relative_to(REPO)), run=args.run, thresholds=list(THRESHOLDS))
    pooled_p, pooled_y = [], []
    for scene in scenes_of(args.scenes):
        feats = fuse_features(args.suite / "runs" / scene / args.run)
        p = model.predict(feats["confidence"], feats["views"], feats["spread"], feats["depth"],
                          feats["footprint"], float(feats["scale"]))
        err, tau, ratio = label(scene, args.suite, feats)
        within = err < 1
        pooled_p.append(p)
        pooled_y.append(within)
        s, R, t = gt_similarity(args.suite / "runs" / scene / "base", args.suite / "scenes" / scene)
        truth = Truth(args.suite / "scenes" / scene)
        xyz = apply_similarity(s, R, t, feats["xyz"].astype(np.float64))
        rows = []
        for thr in THRESHOLDS:
            keep = p >= thr
            row = {"threshold": thr, "kept": round(float(keep.mean()), 4),
                   "expected_precision": round(float(p[keep].mean()) if keep.any() else 1.0, 5)}
            if keep.any():
                sc = score(xyz[keep], truth)
                row.update({k: sc[k] for k in ("precision", "recall", "fscore", "points")})
            rows.append(row)
        out.setdefault("scenes", {})[scene] = {"split": split(int(scene.rsplit("-", 1)[1])), "points": len(p),
                                               "tau_ratio": round(ratio, 3), "reliability": reliability(p, within),
                                               "thresholds": rows}
        print(f"{scene} ({out['scenes'][scene]['split']}), {len(p)} points:")
        print(f"  {'threshold':>9s} {'kept':>7s} {'exp. P':>8s} {'P':>7s} {'R':>7s} {'F':>7s} {'points':>9s}")
        for r in rows:
            print(f"  {r['threshold']:9.3f} {r['kept']:7.4f} {r['expected_precision']:8.5f} "
                  f"{r.get('precision', 0):7.4f} {r.get('recall', 0):7.4f} {r.get('fscore', 0):7.4f} "
                  f"{r.get('points', 0):9d}", flush=True)
    halves = sorted({out["scenes"][s]["split"] for s in scenes_of(args.scenes)})
    key = "pooled_" + "_".join(halves)
    out[key] = reliability(np.concatenate(pooled_p), np.concatenate(pooled_y))
    print_reliability(f"reliability, {' + '.join(halves)} half, every point of {args.scenes}:", out[key])
    RESULTS.write_text(json.dumps(out, indent=1) + "\n")
    print(f"rows -> {RESULTS}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", choices=("extract", "fit", "check"))
    ap.add_argument("--scenes", default="tune", help="scene names, 'tune' or 'check' (comma-separated)")
    ap.add_argument("--suite", type=Path, default=REPO / "data" / "suite", help="the suite's folder (read only)")
    ap.add_argument("--run", default="edge1px", help="the finished run of each scene (runs/<scene>/<run>)")
    ap.add_argument("--points", type=int, default=400_000, help="points stored per scene by extract")
    ap.add_argument("--ridge", type=float, default=1e-3, help="L2 penalty of the logistic fit")
    ap.add_argument("--write", action="store_true", help="fit: write the package's table")
    args = ap.parse_args()
    if "weak" in args.scenes:
        fail("weak-0 / weak-1 are left out: their SfM is misplaced (see the docstring)")
    if args.command == "fit" and args.scenes != "tune":
        fail("fit uses the tuning half only (even seeds); give no --scenes")
    {"extract": extract, "fit": fit, "check": check}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())

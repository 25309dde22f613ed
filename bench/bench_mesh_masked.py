"""The mesh on a real scan with object masks (#35: DTU scan24): our mesh and OpenMVS's meshes scored with
the masks, as bench_dense scores the clouds, on the same cameras, in one run.

SOURCE is a finished ``bench/bench_dense.py`` output folder: ``SOURCE/default`` (our workspace, its sfm,
views, depth and fuse stages done with ``--config CONFIG``) and ``SOURCE/openmvs`` (DensifyPointCloud's
``scene_dense.mvs`` / ``.ply`` on the same SfM, with its ``in/`` images). In OUT:

1. **ours**: a copy of SOURCE/default without its mesh; ``mvs-recon mesh OUT/ours --config CONFIG`` in a
   fresh process (the mesh stage with that preset, texture included), its time from the stage summary,
   the depth stage's time from the depth summary (the run that made the depth maps);
2. **OpenMVS 2.3** (../shared/peers/openmvs, a benchmark peer, never a dependency): ReconstructMesh and
   TextureMesh with their defaults (as ``mesh.sh``) on its own dense cloud, each timed;
3. **scores** with the object masks (``bench_dense.mask_figures``: precision = share of points inside the
   mask of every view they project into, coverage = share of mask pixels some point lands on, their F):
   the clouds with their points, the meshes with area-uniform surface samples at one per (2 pixel
   footprints)^2 (the footprint: median depth / focal length of our cloud's points in the first view), the
   same density for every mesh.

    python bench/bench_mesh_masked.py SOURCE --masks MASKS [--config fast] [--out data/meshbench_masked] [--set K=V]

Prints the table and writes ``bench/results/mesh_masked_NAME.json`` (NAME: SOURCE's folder name, or
``--name``). Timings are only meaningful on a quiet machine: run nothing beside it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from bench_dense import fail, mask_figures
from bench_mesh import RESULTS, peer_bin, python_env, run_tool

from mvs_pipeline.evaluation.mesh import load_mesh, sample_surface
from mvs_pipeline.evaluation.pointcloud import load_points
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.workspace import Workspace

FOOTPRINTS = 2.0
"""Mesh samples are spaced this many pixel footprints apart (coverage is counted on a 4-pixel grid)."""


def footprint(ws: Workspace, points: np.ndarray) -> float:
    """Median depth / focal length of ``points`` [N,3] in the first registered view: one pixel's size on
    the surface."""
    cam = next(iter(read_sparse_model(ws.sparse_dir, with_points=False).cameras.values()))
    z = points @ cam.cam_from_world[2, :3] + cam.cam_from_world[2, 3]
    return float(np.median(z[z > 0]) / (0.5 * (cam.K[0, 0] + cam.K[1, 1])))


def mesh_figures(path: Path, ws: Workspace, masks: Path, spacing: float) -> dict:
    if path.suffix == ".glb":  # our textured copy: written +Y up, turned back into the workspace's frame
        from mvs_pipeline.report.data import load_textured_mesh

        tm = load_textured_mesh(path)
        vertices, faces = tm.vertices, tm.faces
    else:
        vertices, faces = load_mesh(path)
    samples, _, used = sample_surface(vertices, faces, spacing, 0)
    row = {k: round(v, 4) for k, v in mask_figures(samples, ws.root, masks).items()}
    return {**row, "samples": len(samples), "spacing": round(used, 6), "triangles": int(len(faces))}


def run_ours(source: Path, dest: Path, config: str, sets: list[str]) -> tuple[Workspace, dict]:
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(source, dest, ignore=shutil.ignore_patterns("mesh", "mvs_pipeline.log"))
    res = subprocess.run([sys.executable, "-m", "mvs_pipeline", "mesh", str(dest), "--config", config,
                          *[a for kv in sets for a in ("--set", kv)]],
                         env=python_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if res.returncode != 0:
        fail(f"our mesh stage failed: {res.stderr.strip().splitlines()[-3:]}")
    ws = Workspace(dest)
    mesh, depth = ws.read_summary("mesh"), ws.read_summary("depth")
    texture = mesh.get("texture") or {}
    return ws, {"depth_s": depth["timing"]["wall_s"], "fuse_s": ws.read_summary("fuse")["timing"]["wall_s"],
                "mesh_s": mesh["timing"]["wall_s"], "poisson_s": mesh.get("poisson_s"),
                "texture_s": (texture.get("seconds") or {}).get("total"), "textured": "failed" not in texture
                and (ws.mesh_dir / "textured.glb").is_file(), "texture_failed": texture.get("failed")}


def run_openmvs(source: Path, dest: Path, bin_dir: Path) -> dict:
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    for f in ("scene_dense.mvs", "scene_dense.ply"):
        shutil.copy(source / f, dest / f)
    (dest / "in").symlink_to((source / "in").resolve())
    return {"reconstruct_s": run_tool(bin_dir, "ReconstructMesh", ["scene_dense.mvs", "-o", "mesh_omvs.mvs"], dest),
            "texture_s": run_tool(bin_dir, "TextureMesh", ["scene_dense.mvs", "--mesh-file", "mesh_omvs.ply",
                                                            "-o", "mesh_omvs_texture.mvs"], dest)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source", type=Path, help="a bench_dense.py output folder (default/ and openmvs/ in it)")
    ap.add_argument("--masks", type=Path, required=True, help="the object masks (MASKS/<image stem>.png)")
    ap.add_argument("--config", default="fast", help="the preset SOURCE/default was made with")
    ap.add_argument("--out", type=Path, default=Path("data/meshbench_masked"))
    ap.add_argument("--name", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a mesh stage option for our run (mesh.depth=9), recorded in the JSON")
    args = ap.parse_args()
    for sub in ("default/fused/fused.ply", "openmvs/scene_dense.mvs"):
        if not (args.source / sub).is_file():
            fail(f"{args.source / sub} is missing: run bench/bench_dense.py on the scan first")
    if not args.masks.is_dir():
        fail(f"no mask folder {args.masks}")
    name = args.name or args.source.name
    out = args.out / name
    bin_dir = peer_bin()

    ws, times = run_ours(args.source / "default", out / "ours", args.config, args.set)
    omvs = run_openmvs(args.source / "openmvs", out / "openmvs", bin_dir)
    cloud = load_points(ws.fused_ply_path)
    spacing = FOOTPRINTS * footprint(ws, cloud)
    row = {
        "source": str(args.source), "masks": str(args.masks), "config": args.config, "sets": args.set,
        "masks_given": "scoring only (neither tool got them)", "sample_spacing": round(spacing, 6),
        "times": times, "openmvs_times": omvs,
        "ours_cloud": {k: round(v, 4) for k, v in mask_figures(cloud, ws.root, args.masks).items()},
        "ours_mesh": mesh_figures(ws.mesh_ply_path, ws, args.masks, spacing),
        "openmvs_cloud": {k: round(v, 4) for k, v in
                          mask_figures(load_points(args.source / "openmvs" / "scene_dense.ply"), ws.root,
                                       args.masks).items()},
        "openmvs_mesh_on_its_cloud": mesh_figures(out / "openmvs" / "mesh_omvs.ply", ws, args.masks, spacing),
    }
    if ws.textured_glb_path.is_file():
        row["ours_textured_mesh"] = mesh_figures(ws.textured_glb_path, ws, args.masks, spacing)
    omvs_s = omvs["reconstruct_s"] + omvs["texture_s"]
    f = row["ours_mesh"]["mask_f"]
    row["must_show"] = {
        "textured": bool(times["textured"]),
        "mesh_f_ge_openmvs_mesh_f": f >= row["openmvs_mesh_on_its_cloud"]["mask_f"],
        "mesh_f_ge_cloud_f_minus_0.01": f >= row["ours_cloud"]["mask_f"] - 0.01,
        "mesh_stage_over_depth": round(times["mesh_s"] / times["depth_s"], 3),
        "mesh_stage_over_openmvs_mesh_texture": round(times["mesh_s"] / omvs_s, 3),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"mesh_masked_{name}.json").write_text(json.dumps(row, indent=1) + "\n")
    print(f"=== {name} (masks score only; {args.config} config; samples every {spacing:.4g}) ===")
    for label in ("ours_cloud", "ours_mesh", "ours_textured_mesh", "openmvs_cloud", "openmvs_mesh_on_its_cloud"):
        if label in row:
            d = row[label]
            print(f"  {label:26s} mask F {d['mask_f']:.4f} (precision {d['mask_precision']:.4f} / coverage "
                  f"{d['mask_coverage']:.4f})" + (f"  {d['triangles']} tris" if "triangles" in d else ""))
    print(f"  times: depth {times['depth_s']} s, mesh stage {times['mesh_s']} s (Poisson {times['poisson_s']} s, "
          f"texture {times['texture_s']} s; textured {times['textured']}); OpenMVS ReconstructMesh "
          f"{omvs['reconstruct_s']} s + TextureMesh {omvs['texture_s']} s = {omvs_s:.1f} s")
    print(f"  must show: {row['must_show']}")


if __name__ == "__main__":
    main()

"""``mvs-recon depth|fuse|mesh|export`` and ``mvs-recon eval cloud``: the dense half of the pipeline."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from . import CONFIG_HELP, EXECUTOR_HELP, METHOD_HELP, RAY_ADDRESS_HELP, SET_HELP, WEIGHTS_HELP, eval_app

OUT_HELP = "Output folder (workspace) of an earlier run."


def register(app: typer.Typer) -> None:
    app.command("adapt")(adapt)
    app.command("depth")(depth)
    app.command("fuse")(fuse)
    app.command("mesh")(mesh)
    app.command("export")(export)
    eval_app.command("cloud")(eval_cloud)
    eval_app.command("mesh")(eval_mesh)


def _run_stage(out: Path, config: str | None, stage: str, overwrite: bool, sets: list[str] | None,
               **options: Any):
    """Run one dense stage through the pipeline helpers (same config checks, log file and
    invalidation of later stages as ``mvs-recon run``); ``options`` as pipeline.OPTION_KEYS names them,
    ``sets`` the ``--set`` values."""
    from ..pipeline import check_run, load_pipeline_config, open_workspace, option_overrides, parse_sets, run_stage

    _check_workspace(out)
    cfgs = load_pipeline_config(config, option_overrides(**options), parse_sets(sets))
    check_run(out, cfgs, [stage], overwrite=overwrite, earlier_done=False)
    with open_workspace(out) as ws:
        return ws, run_stage(stage, ws, cfgs[stage], overwrite)


def _check_workspace(out: Path) -> None:
    from ..errors import InputError
    from ..log import setup_console

    setup_console()
    if not Path(out).is_dir():
        raise InputError(f"workspace {out} does not exist; run `mvs-recon PHOTOS {out}` first")


def _open(out: Path):
    from ..pipeline import open_workspace

    _check_workspace(out)
    return open_workspace(out)


def adapt(
    out: Path = typer.Argument(..., help=OUT_HELP),
    config: str | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo the adaptation if the config changed."),
    device: str | None = typer.Option(None, "--device", help="auto, cpu or cuda."),
    weights: Path | None = typer.Option(None, "--weights", help="Weights the student starts from (default: shipped)."),
    sets: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
) -> None:
    """Stage adapt: fine-tune MVSTER on this workspace's photos and pick the depth method (OUT/adapt/)."""
    from ..pipeline import load_pipeline_config, open_workspace, option_overrides, parse_sets, run_stage

    _check_workspace(out)
    cfgs = load_pipeline_config(config, {**option_overrides(device=device, weights=weights), "depth.adapt": "on"},
                                parse_sets(sets))
    with open_workspace(out) as ws:
        summary = run_stage("adapt", ws, cfgs["adapt"], overwrite, depth_cfg=cfgs["depth"])
    typer.echo(f"self-check winner: {summary['winner']} "
               f"({', '.join(f'{k} {100 * v:.1f}%' for k, v in summary['consistency'].items())} consistent); "
               f"run `mvs-recon depth {out} --adapt` to use it")


def depth(
    out: Path = typer.Argument(..., help=OUT_HELP),
    config: str | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo depth maps if the config changed."),
    max_image_size: int | None = typer.Option(None, "--max-image-size", help="Longest side for inference."),
    device: str | None = typer.Option(None, "--device", help="auto, cpu or cuda."),
    num_views: int | None = typer.Option(None, "--num-views", help="Views per depth map incl. reference."),
    weights: Path | None = typer.Option(None, "--weights", help=WEIGHTS_HELP),
    depth_method: str | None = typer.Option(None, "--depth-method", help=METHOD_HELP),
    adapt: bool | None = typer.Option(None, "--adapt/--no-adapt", help="Use the adapt stage's choice of method."),
    executor: str | None = typer.Option(None, "--executor", help=EXECUTOR_HELP),
    ray_address: str | None = typer.Option(None, "--ray-address", help=RAY_ADDRESS_HELP),
    sets: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
) -> None:
    """Stage depth: a depth + confidence map per image (OUT/depth/)."""
    _run_stage(out, config, "depth", overwrite, sets, max_image_size=max_image_size, device=device, num_views=num_views,
               weights=weights, depth_method=depth_method, adapt=adapt, executor=executor, ray_address=ray_address)


def fuse(
    out: Path = typer.Argument(..., help=OUT_HELP),
    config: str | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo fusion if the config changed."),
    min_confidence: float | None = typer.Option(None, "--min-confidence", help="Photometric threshold."),
    min_views: int | None = typer.Option(None, "--min-views", help="Agreeing source views needed (static)."),
    geometric: str | None = typer.Option(None, "--geometric", help="static or dynamic consistency."),
    bbox: str | None = typer.Option(None, "--bbox", help="xmin,ymin,zmin,xmax,ymax,zmax world crop."),
    min_point_confidence: float | None = typer.Option(
        None, "--min-point-confidence",
        help="Keep in fused.ply only points whose calibrated confidence (probability of lying within 1% of the "
             "scene's size of the surface) is >= this, in [0, 1); 0 = all. Every point stays in "
             "fused_unfiltered.ply; on a fused workspace this filters again without fusing."),
    sets: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
) -> None:
    """Stage fuse: filter the depth maps and fuse them into OUT/fused/fused.ply."""
    from ..errors import ConfigError

    box = None
    if bbox is not None:
        try:
            box = [float(v) for v in bbox.split(",")]
        except ValueError:
            raise ConfigError(f"--bbox must be six comma-separated numbers, got '{bbox}'") from None
    if min_point_confidence is not None and not 0 <= min_point_confidence < 1:
        raise ConfigError(f"--min-point-confidence must be in [0, 1), got {min_point_confidence}")
    ws, summary = _run_stage(out, config, "fuse", overwrite, sets, min_confidence=min_confidence, min_views=min_views,
                             geometric=geometric, bbox=box, min_point_confidence=min_point_confidence)
    kept = summary.get("point_filter", {})
    extra = (f" ({kept['removed']} below point confidence {kept['threshold']:g} removed; every point in "
             f"{ws.fused_unfiltered_ply_path})" if kept.get("removed") is not None else "")
    typer.echo(f"{summary.get('points', 0)} points -> {ws.fused_ply_path}{extra}")


def mesh(
    out: Path = typer.Argument(..., help=OUT_HELP),
    config: str | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo the mesh if the config changed."),
    depth: int | None = typer.Option(None, "--depth", help="Poisson octree depth."),
    formats: list[str] | None = typer.Option(None, "--format", help="Extra format: obj or glb (repeatable)."),
    texture: bool | None = typer.Option(None, "--texture/--no-texture",
                                        help="Bake the textured mesh from the photos (mesh.texture)."),
    sets: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
) -> None:
    """Stage mesh: screened Poisson mesh of the fused cloud (OUT/mesh/mesh.ply) and, by default, a
    textured copy (OUT/mesh/textured.obj/.mtl/.png, textured.glb)."""
    ws, summary = _run_stage(out, config, "mesh", overwrite, sets, mesh_depth=depth, mesh_formats=formats,
                             mesh_texture=texture)
    typer.echo(f"{summary.get('vertices', 0)} vertices, {summary.get('triangles', 0)} triangles -> "
               f"{ws.mesh_ply_path}")
    tex = summary.get("texture")
    if isinstance(tex, dict) and "failed" in tex:
        typer.echo(f"texturing failed ({tex['failed']}); {ws.mesh_ply_path} is the untextured mesh")
    elif tex:
        typer.echo(f"textured: {tex['triangles']} triangles, {tex['texture_size']}x{tex['texture_size']} texture "
                   f"from {len(tex['photos'])} photos -> {ws.textured_obj_path}, {ws.textured_glb_path}")


def export(
    out: Path = typer.Argument(..., help=OUT_HELP),
    fmt: str = typer.Option(..., "--format", "-f",
                            help="ply, obj or glb (cloud and meshes), colmap (dense workspace) or mvsnet (cams/)."),
    to: Path | None = typer.Option(None, "--to", help="Destination folder (default OUT/export/<format>)."),
    min_confidence: float = typer.Option(0.0, "--min-confidence", help="Zero depth where confidence <= this."),
    filtered: bool = typer.Option(False, "--filtered", help="Apply the fuse stage's per-image filter masks."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty destination."),
) -> None:
    """Export the cloud and meshes (ply, obj, glb) or the depth maps (colmap, mvsnet); lists what it wrote."""
    from ..export.layouts import describe_files
    from ..export.layouts import export as run_export

    with _open(out) as ws:
        res = run_export(ws, fmt, to, min_confidence=min_confidence, filtered=filtered, overwrite=overwrite)
    what = f"{res['images']} images" if "images" in res else f"{len(res['files'])} files"
    typer.echo(f"exported {what} as {fmt} -> {res['path']}")
    for line in describe_files(res["path"], res["files"]):
        typer.echo(f"  {line}")


def eval_cloud(
    pred: Path = typer.Argument(..., help="Predicted point cloud (PLY), e.g. OUT/fused/fused.ply."),
    gt: Path = typer.Argument(..., help="Ground-truth cloud or mesh; with --dtu the DTU evaluation folder."),
    threshold: list[float] | None = typer.Option(None, "--threshold", "-t",
                                                    help="F-score distance threshold (repeatable)."),
    max_dist: float | None = typer.Option(None, "--max-dist", help="Leave distances >= this out of the means."),
    pred_cameras: Path | None = typer.Option(None, "--pred-cameras",
                                                help="COLMAP model of the prediction (e.g. OUT/sfm/sparse)."),
    gt_cameras: Path | None = typer.Option(None, "--gt-cameras",
                                              help="GT camera centres: COLMAP model or text 'name x y z' lines."),
    dtu: bool = typer.Option(False, "--dtu", help="DTU protocol: GT is the folder with Points/stl and ObsMask."),
    scan: int | None = typer.Option(None, "--scan", help="DTU scan number (with --dtu)."),
    json_out: Path | None = typer.Option(None, "--json", help="Also write the metrics to this JSON file."),
    samples: int = typer.Option(1_000_000, "--samples", help="Points sampled from a GT mesh."),
) -> None:
    """Point-cloud accuracy / completeness / F-score against a GT cloud or mesh (or DTU's GT)."""
    from ..errors import InputError
    from ..evaluation import pointcloud as pc
    from ..log import setup_console

    setup_console()
    points = pc.load_points(pred)
    info: dict[str, Any] = {"pred": str(pred), "gt": str(gt)}
    points, alignment = _align(points, pred_cameras, gt_cameras)
    if alignment is not None:
        info["alignment"] = alignment
    if dtu:
        if scan is None:
            raise InputError("--dtu needs --scan N (the DTU scan number)")
        metrics = pc.evaluate_dtu(points, pc.load_dtu_gt(gt, scan), max_dist=max_dist or 20.0,
                                  thresholds=tuple(threshold or (1.0, 2.0)))
        info["protocol"] = f"DTU scan {scan} (mm; 0.2 mm reduction, ObsMask, Plane, distances < 20 mm)"
    else:
        gt_points = pc.load_points(gt, mesh_samples=samples)
        if not threshold:
            ext = gt_points.max(0) - gt_points.min(0)
            threshold = [round(float(0.005 * (ext ** 2).sum() ** 0.5), 6)]
            info["threshold_note"] = "default threshold = 0.5% of the GT bounding-box diagonal"
        metrics = pc.cloud_metrics(points, gt_points, threshold, max_dist=max_dist)
    result = {**info, **metrics.as_dict()}
    typer.echo(_format_metrics(metrics))
    if json_out is not None:
        from ..io.atomic import write_text_atomic

        write_text_atomic(json_out, json.dumps(result, indent=2))


def eval_mesh(
    pred: Path = typer.Argument(..., help="Predicted mesh, e.g. OUT/mesh/mesh.ply or OUT/mesh/textured.obj."),
    gt: Path = typer.Argument(..., help="Ground truth: a mesh (sampled like the prediction) or a point cloud."),
    threshold: float | None = typer.Option(None, "--threshold", "-t",
                                           help="Distance threshold (default: 1% of the GT bounding-box diagonal)."),
    gt_mesh: Path | None = typer.Option(None, "--gt-mesh",
                                        help="With a GT cloud of the seen surface: the whole true mesh, for coverage."),
    spacing: float | None = typer.Option(None, "--spacing", help="Surface sample spacing (default: threshold / 4)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the surface samples."),
    pred_cameras: Path | None = typer.Option(None, "--pred-cameras",
                                             help="COLMAP model of the prediction (e.g. OUT/sfm/sparse)."),
    gt_cameras: Path | None = typer.Option(None, "--gt-cameras",
                                           help="GT camera centres: COLMAP model or text 'name x y z' lines."),
    json_out: Path | None = typer.Option(None, "--json", help="Also write the metrics to this JSON file."),
) -> None:
    """Mesh precision / recall / F-score (surface sampled uniformly), normal consistency and coverage."""
    import numpy as np

    from ..errors import InputError
    from ..evaluation import mesh as em
    from ..log import setup_console

    setup_console()
    vertices, faces = em.load_mesh(pred)
    info: dict[str, Any] = {"pred": str(pred), "gt": str(gt)}
    vertices, alignment = _align(vertices, pred_cameras, gt_cameras)
    if alignment is not None:
        info["alignment"] = {k: alignment[k] for k in ("cameras", "scale")}
    truth = None
    if not gt.is_file():
        raise InputError(f"ground truth not found: {gt}")
    try:
        truth = em.load_mesh(gt)
    except InputError:
        truth = None  # a point cloud
    if truth is not None:
        ext = truth[0].max(0) - truth[0].min(0)
    else:
        import open3d as o3d

        cloud = o3d.io.read_point_cloud(str(gt))
        if len(cloud.points) == 0:
            raise InputError(f"{gt} has no points (or is not a point cloud / mesh Open3D can read)")
        gt_points = np.asarray(cloud.points)
        gt_normals = np.asarray(cloud.normals) if cloud.has_normals() else None
        ext = gt_points.max(0) - gt_points.min(0)
    if threshold is None:
        threshold = round(float(0.01 * np.linalg.norm(ext)), 6)
        info["threshold_note"] = "default threshold = 1% of the GT bounding-box diagonal"
    if truth is not None:
        gt_points, gt_normals, _ = em.sample_surface(*truth, spacing or threshold / 4, seed + 1)
    whole = em.load_mesh(gt_mesh) if gt_mesh is not None else truth
    metrics = em.mesh_metrics(vertices, faces, gt_points, threshold, gt_normals=gt_normals, gt_mesh=whole,
                              spacing=spacing, seed=seed)
    typer.echo(em.format_metrics(metrics))
    if json_out is not None:
        from ..io.atomic import write_text_atomic

        write_text_atomic(json_out, json.dumps({**info, **metrics.as_dict()}, indent=2))


def _align(points, pred_cameras: Path | None, gt_cameras: Path | None):
    """``points`` [N,3] mapped into the GT frame by the similarity of the two camera sets (centres, and
    rotations where both have them) and what was fitted, or unchanged and None without cameras."""
    from ..errors import InputError
    from ..evaluation import pointcloud as pc

    if (pred_cameras is None) != (gt_cameras is None):
        raise InputError("alignment needs both --pred-cameras and --gt-cameras")
    if pred_cameras is None:
        return points, None
    common, a, b, rotations = _camera_pairs(pred_cameras, gt_cameras)
    points, (s, _, _) = pc.align_to_cameras(points, a, b, *rotations)
    return points, {"cameras": len(common), "scale": s,
                    "fitted": "centres and rotations" if rotations[0] is not None else "centres"}


def _camera_pairs(pred_cameras: Path, gt_cameras: Path):
    """(common names, centres pred [C,3], centres GT [C,3], (rotations pred, GT) [C,3,3] or (None, None)):
    rotations when both are COLMAP models (text files give centres only)."""
    import numpy as np

    from ..errors import InputError
    from ..io.colmap import read_sparse_model

    def cameras(path: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray] | None]:
        """(centres, rotations or None) by image name, from a COLMAP model or 'name x y z' lines."""
        if path.is_dir():
            model = read_sparse_model(path, with_points=False).cameras
            return ({n: c.center for n, c in model.items()},
                    {n: c.cam_from_world[:3, :3] for n, c in model.items()})
        out = {}
        for line in path.read_text(encoding="utf-8").splitlines():
            parts = line.split()
            if len(parts) >= 4 and not line.startswith("#"):
                try:
                    out[parts[0]] = np.array([float(v) for v in parts[1:4]])
                except ValueError:
                    raise InputError(f"{path}: bad camera line '{line}' (expected 'name x y z')") from None
        return out, None

    (a, rot_a), (b, rot_b) = cameras(pred_cameras), cameras(gt_cameras)
    common = sorted(set(a) & set(b))
    if len(common) < 3:
        raise InputError(f"only {len(common)} camera names in common between {pred_cameras} and {gt_cameras}; "
                         "alignment needs 3")
    rotations = (None, None)
    if rot_a is not None and rot_b is not None:  # cameras on a line leave the roll to the rotations
        rotations = (np.stack([rot_a[n] for n in common]), np.stack([rot_b[n] for n in common]))
    return common, np.stack([a[n] for n in common]), np.stack([b[n] for n in common]), rotations


def _format_metrics(m) -> str:
    lines = [f"accuracy     mean {m.accuracy_mean:.4g}  median {m.accuracy_median:.4g}  ({m.num_pred} points)",
             f"completeness mean {m.completeness_mean:.4g}  median {m.completeness_median:.4g}  ({m.num_gt} points)",
             f"overall      {m.overall:.4g}"]
    for t in m.precision:
        lines.append(f"@{t:g}: precision {m.precision[t]:.4f}  recall {m.recall[t]:.4f}  F {m.fscore[t]:.4f}")
    return "\n".join(lines)

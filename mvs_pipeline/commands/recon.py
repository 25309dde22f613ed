"""``mvs-recon run|sfm|views|info``: the whole pipeline, its first two stages, and what a workspace holds."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ..log import setup_console
from ..workspace import STAGES, Workspace
from . import ADAPT_HELP, CONFIG_HELP, EXECUTOR_HELP, METHOD_HELP, RAY_ADDRESS_HELP, SET_HELP, WEIGHTS_HELP

PHOTOS_HELP = "Folder of photos, a video (mp4, mov, ...), or an MVSNet folder with images/, cams/, pair.txt."
RECURSIVE_HELP = "Also use the photos in subfolders (names keep the subfolder, as COLMAP's)."
MAX_FRAMES_HELP = "Video input: most frames kept for SfM (sfm.max_frames)."
MASKS_HELP = ("Folder of object masks, one per photo (<photo name>.png or the photo's stem, any image format; "
              "white = keep): features, depth, fusion, mesh and texture only inside them (sfm.mask_dir).")
MASKS_OPTIONAL_HELP = "With --masks: keep a photo without a mask whole instead of stopping (sfm.masks_optional)."
OBJECT_HELP = ("Keep only the region most cameras look at (the object of an orbit): depth ranges, fusion and "
               "mesh limited to it (views.object).")
OUT_HELP = "Output folder (workspace); rerunning the same command resumes it."
SCALE_DISTANCE_HELP = ("Scale the model to metres: the camera positions of photos IMG_A and IMG_B are METRES apart "
                       "(sfm.scale_distance; else EXIF GPS scales it when photos carry it).")


def register(app: typer.Typer) -> None:
    app.command("run")(run)
    app.command("sfm")(sfm)
    app.command("views")(views)
    app.command("info")(info)


def run(
    photos: Path = typer.Argument(..., help=PHOTOS_HELP),
    out: Path = typer.Argument(..., help=OUT_HELP),
    config: str | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    from_stage: str | None = typer.Option(None, "--from", help=f"First stage to run ({', '.join(STAGES)})."),
    until_stage: str | None = typer.Option(None, "--until", help="Last stage to run."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo stages whose config changed."),
    max_image_size: int | None = typer.Option(None, "--max-image-size",
                                              help="Longest image side for SfM and depth."),
    device: str | None = typer.Option(None, "--device", help="Depth inference device: auto, cpu or cuda."),
    num_views: int | None = typer.Option(None, "--num-views", help="Views per depth map incl. reference."),
    mesh: bool = typer.Option(True, "--mesh/--no-mesh", help="Run the Poisson mesh stage."),
    sfm_model: Path | None = typer.Option(None, "--sfm-model", help="Existing COLMAP model: skip SfM."),
    weights: Path | None = typer.Option(None, "--weights", help=WEIGHTS_HELP),
    depth_method: str | None = typer.Option(None, "--depth-method", help=METHOD_HELP),
    adapt: bool | None = typer.Option(None, "--adapt/--no-adapt", help=ADAPT_HELP),
    executor: str | None = typer.Option(None, "--executor", help=EXECUTOR_HELP),
    ray_address: str | None = typer.Option(None, "--ray-address", help=RAY_ADDRESS_HELP),
    recursive: bool | None = typer.Option(None, "--recursive/--no-recursive", help=RECURSIVE_HELP),
    max_frames: int | None = typer.Option(None, "--max-frames", help=MAX_FRAMES_HELP),
    scale_distance: tuple[str, str, float] | None = typer.Option(None, "--scale-distance",
                                                                 metavar="IMG_A IMG_B METRES",
                                                                 help=SCALE_DISTANCE_HELP),
    masks: Path | None = typer.Option(None, "--masks", help=MASKS_HELP),
    masks_optional: bool | None = typer.Option(None, "--masks-optional", help=MASKS_OPTIONAL_HELP),
    object_mode: bool | None = typer.Option(None, "--object/--no-object", help=OBJECT_HELP),
    sets: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
    drop_missing: bool = typer.Option(False, "--drop-missing",
                                      help="Photos gone from PHOTOS since OUT was made are taken out of it "
                                           "(default: refused)."),
) -> None:
    """Photos (or a video) to point cloud (and mesh): sfm, views, (adapt,) depth, fuse, mesh. Photos added
    to PHOTOS since OUT was made join it (as `mvs-recon add`)."""
    from ..pipeline import option_overrides, parse_sets, run_pipeline

    setup_console()
    run_pipeline(photos, out, config=config,
                 overrides=option_overrides(max_image_size=max_image_size, device=device, num_views=num_views,
                                            weights=weights, depth_method=depth_method, adapt=adapt,
                                            executor=executor, ray_address=ray_address, recursive=recursive,
                                            max_frames=max_frames, scale_distance=scale_distance, masks=masks,
                                            masks_optional=masks_optional, object=object_mode),
                 sets=parse_sets(sets), from_stage=from_stage, until_stage=until_stage, overwrite=overwrite, mesh=mesh,
                 sfm_model=sfm_model, drop_missing=drop_missing)


def sfm(
    photos: Path = typer.Argument(..., help=PHOTOS_HELP),
    out: Path = typer.Argument(..., help=OUT_HELP),
    config: str | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo the stage if its config changed."),
    max_image_size: int | None = typer.Option(None, "--max-image-size", help="Working resolution (longest side)."),
    sfm_model: Path | None = typer.Option(None, "--sfm-model", help="Existing COLMAP model: skip SfM."),
    recursive: bool | None = typer.Option(None, "--recursive/--no-recursive", help=RECURSIVE_HELP),
    max_frames: int | None = typer.Option(None, "--max-frames", help=MAX_FRAMES_HELP),
    scale_distance: tuple[str, str, float] | None = typer.Option(None, "--scale-distance",
                                                                 metavar="IMG_A IMG_B METRES",
                                                                 help=SCALE_DISTANCE_HELP),
    masks: Path | None = typer.Option(None, "--masks", help=MASKS_HELP),
    masks_optional: bool | None = typer.Option(None, "--masks-optional", help=MASKS_OPTIONAL_HELP),
    sets: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
) -> None:
    """Stage sfm: features, matching, mapping, undistortion (or import known cameras)."""
    from ..errors import InputError
    from ..pipeline import check_run, load_pipeline_config, open_workspace, option_overrides, parse_sets, run_stage

    setup_console()
    cfgs = load_pipeline_config(config, option_overrides(max_image_size=max_image_size, recursive=recursive,
                                                         max_frames=max_frames, scale_distance=scale_distance,
                                                         masks=masks, masks_optional=masks_optional),
                                parse_sets(sets))
    if not photos.exists():
        raise InputError(f"photo folder {photos} does not exist")
    check_run(out, cfgs, ["sfm"], photos=photos, sfm_model=sfm_model, overwrite=overwrite)
    with open_workspace(out) as ws:
        run_stage("sfm", ws, cfgs["sfm"], overwrite, photos=photos, sfm_model=sfm_model)


def views(
    out: Path = typer.Argument(..., help=OUT_HELP),
    config: str | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo the stage if its config changed."),
    sets: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
) -> None:
    """Stage views: source views and depth range per image (OUT/views/pairs.json, pair.txt)."""
    from ..errors import InputError
    from ..pipeline import check_run, load_pipeline_config, open_workspace, parse_sets, run_stage

    setup_console()
    cfgs = load_pipeline_config(config, sets=parse_sets(sets))
    if not Workspace(out).is_done("sfm"):
        raise InputError(f"no finished sfm stage in {out}; run `mvs-recon sfm PHOTOS {out}` first")
    check_run(out, cfgs, ["views"], overwrite=overwrite, earlier_done=False)
    with open_workspace(out) as ws:
        run_stage("views", ws, cfgs["views"], overwrite)


def info(out: Path = typer.Argument(..., help=OUT_HELP),
         images: bool = typer.Option(True, "--images/--no-images", help="List each image's range and views."),
         config: str | None = typer.Option(None, "--config", "-c",
                                           help="Also say what a run with this preset or file would redo."),
         sets: list[str] | None = typer.Option(None, "--set", help="Also say what a run with these settings "
                                                                    "would redo (SECTION.KEY=VALUE)."),
         ) -> None:
    """What is done in OUT and what each stage decided (with --config / --set: what a run would redo)."""
    from ..errors import InputError
    from ..pipeline import added_options, config_drift, load_pipeline_config, parse_sets

    ws = Workspace(out)
    if not ws.root.is_dir():
        raise InputError(f"{out} does not exist")
    text = format_info(ws, images)
    added = added_options(ws)
    if added:
        text += "\nrecorded by an earlier version; options added since, taken at their defaults: " + "; ".join(
            f"{stage} {', '.join(keys)}" for stage, keys in added.items())
    if config is not None or sets:
        values = parse_sets(sets)
        drift = config_drift(ws, load_pipeline_config(config, sets=values))
        text += "\n" + format_drift(ws, drift, config, sets or [])
    typer.echo(text)


def format_drift(ws: Workspace, drift: dict, config: str | None, sets: list[str]) -> str:
    """What a run with other options would keep and redo, from :func:`~mvs_pipeline.pipeline.config_drift`."""
    from ..workspace import describe_changes

    what = " ".join([f"--config {config or 'default'}", *(f"--set {s}" for s in sets)])
    changed = [stage for stage, changes in drift.items() if changes]
    if not changed:
        return f"a run with {what} keeps every finished stage"
    first = changed[0]
    lines = [f"a run with {what} redoes {', '.join(ws.stages_from(first))}:"]
    lines += [f"    {stage}: {describe_changes(drift[stage])}" for stage in changed]
    return "\n".join(lines)


def format_info(ws: Workspace, images: bool = True) -> str:
    """Text of ``mvs-recon info``: per stage done / partial / not run, and its decisions."""
    lines = [f"workspace {ws.root}"]
    for stage in STAGES:
        summary = ws.read_summary(stage)
        if summary is None:
            state = "partial (interrupted or stale; rerun to resume)" if ws.stage_config_path(stage).is_file() \
                else "not run"
            lines.append(f"{stage:6s} {state}")
            continue
        timing = summary.get("timing", {})
        lines.append(f"{stage:6s} done in {timing.get('wall_s', float('nan')):.1f} s, "
                     f"peak {timing.get('peak_rss_mb', float('nan')):.0f} MiB")
        lines += ["    " + s for s in _describe(stage, summary)]
        if stage == "sfm":
            lines += ["    " + s for s in _frame_lines(ws)]
        if stage == "views" and images and ws.pairs_json_path.is_file():
            depth_cfg = ws.read_stage_config("depth") or {}
            lines += ["    " + s for s in _views_table(ws, depth_cfg.get("num_views"))]
    from ..stages.additions import describe

    lines += describe(ws)
    return "\n".join(lines)


def _frame_lines(ws: Workspace) -> list[str]:
    """The output frame (OUT/sfm/frame.json): unit, the scale's source and uncertainty, up, warnings."""
    from ..io.frame import describe_frame, read_frame

    if not ws.frame_json_path.is_file():
        return ["frame: unit unknown, up unknown (no OUT/sfm/frame.json: known cameras, or a run of an earlier "
                "version)"]
    frame = read_frame(ws.frame_json_path)
    return [f"frame: {describe_frame(frame)}"] + [f"  warning: {w}" for w in frame.get("warnings") or []]


def _describe(stage: str, summary: dict) -> list[str]:
    if stage == "sfm":
        out = [f"method {summary.get('method')}: registered {summary.get('num_registered')}/"
               f"{summary.get('num_images')} images, {summary.get('num_points', 0)} sparse points"]
        if summary.get("method") == "video":
            rejected = summary.get("frames_rejected") or {}
            out.append(f"video {summary.get('photos')}: {summary.get('frames_kept')} frames kept of "
                       f"{summary.get('frames_analysed')} analysed, {len(rejected)} rejected as blurred"
                       f"{' (' + ', '.join(sorted(rejected, key=int)[:10]) + ')' if rejected else ''}; "
                       f"see {summary.get('frames_json')}")
        if summary.get("method") in ("sfm", "video"):
            out.append(f"matcher {summary.get('matcher')}, {summary.get('intrinsics')} intrinsics, mean reprojection "
                       f"error {summary.get('mean_reprojection_error')} px, track length "
                       f"{summary.get('mean_track_length')}")
        cams = summary.get("cameras")
        if isinstance(cams, list) and len(cams) > 1:
            out.append(f"{len(cams)} cameras: " + "; ".join(
                f"{c.get('device') or 'unknown device'} {c['size'][0]}x{c['size'][1]}"
                + (f" f {c['focal_px']:.0f} px (EXIF)" if c.get("focal_px") else "") + f": {c['photos']} photos"
                for c in cams[:6]) + (" ..." if len(cams) > 6 else ""))
        models = summary.get("models") or []
        if len(models) > 1 or summary.get("left_out_reasons"):
            stopped = summary.get("mapping_stopped")
            out.append(f"models found: {', '.join(map(str, models))} photos; kept the largest "
                       f"({models[0] if models else 0})" + (f"; mapping stopped early: {stopped}" if stopped else ""))
        reasons = summary.get("left_out_reasons") or {}
        if reasons:
            out.append(f"left out ({len(reasons)}):")
            out += [f"  {name}: {r['reason']}" for name, r in sorted(reasons.items())[:20]]
            if len(reasons) > 20:
                out.append(f"  ... and {len(reasons) - 20} more (OUT/sfm/summary.json)")
        elif summary.get("left_out"):
            out.append(f"left out: {', '.join(summary['left_out'])}")
        if summary.get("unreadable"):
            out.append(f"unreadable: {', '.join(summary['unreadable'])}")
        if summary.get("masks"):
            black = summary.get("masked_out") or []
            out.append(f"object masks from {summary['masks']} (OUT/masks)"
                       + (f"; left out, all black: {', '.join(black)}" if black else ""))
        return out
    if stage == "adapt":
        cons = summary.get("consistency") or {}
        train = summary.get("train") or {}
        return [f"self-check winner {summary.get('winner')} (used by depth): "
                + ", ".join(f"{k} {100 * v:.1f}%" for k, v in cons.items()) + " of withheld pixels consistent",
                f"{train.get('steps')} fine-tuning steps, mean label coverage "
                f"{100 * (summary.get('mean_label_coverage') or 0):.1f}%, times {summary.get('times')}"]
    if stage == "views":
        out = [f"{summary.get('num_images')} images, {summary.get('mean_sources')} ranked sources on average; "
               f"score {summary.get('score')}",
               f"depth ranges {summary.get('range_sources')}, overall [{summary.get('depth_min')}, "
               f"{summary.get('depth_max')}]"]
        if summary.get("fallback_ranges"):
            out.append(f"fallback ranges: {', '.join(summary['fallback_ranges'])}")
        region = summary.get("object")
        if region:
            out.append(f"object region ({region.get('from')}): box {region['box_min']} .. {region['box_max']}, "
                       f"framed by >= {region['need']} of {region['cameras']} cameras; "
                       f"{region.get('ranges_narrowed', 0)} depth ranges narrowed")
        return out
    skip = {"timing"}
    return [f"{k}: {json.dumps(v) if not isinstance(v, str) else v}" for k, v in summary.items()
            if k not in skip and not (isinstance(v, (list, dict)) and len(json.dumps(v)) > 200)]


def _views_table(ws: Workspace, num_views: int | None) -> list[str]:
    """Each image's range and sources: those the depth stage uses when it has run, else all listed."""
    from ..io.views import read_views

    out = []
    for name, v in read_views(ws.pairs_json_path).items():
        used = v.sources[:num_views - 1] if num_views else v.sources
        out.append(f"{name}: depth [{v.depth_min:.4g}, {v.depth_max:.4g}] ({v.range_source}, {v.num_points} pts), "
                   f"sources {', '.join(used) or 'none'}")
    return out

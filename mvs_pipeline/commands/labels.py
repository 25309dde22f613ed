"""``mvs-recon pseudo-labels OUT DEST``: a finished workspace as a training scene (real photos as
training data without ground truth)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command("pseudo-labels")(pseudo_labels)


def pseudo_labels(
    out: Path = typer.Argument(..., help="Workspace with a finished depth stage."),
    dest: Path = typer.Argument(..., help="Folder for the training scene (MVSNet layout)."),
    method: str | None = typer.Option(None, "--method",
                                      help="Depth method the maps must come from (planesweep or mvster)."),
    min_views: int = typer.Option(3, "--min-views", help="Sources that must agree with a labelled pixel."),
    max_reproj_px: float = typer.Option(1.0, "--max-reproj-px", help="Reprojection limit in pixels."),
    max_rel_depth: float = typer.Option(0.01, "--max-rel-depth", help="Relative depth difference limit."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty DEST."),
) -> None:
    """Keep each depth map's pixels that >= MIN_VIEWS other views agree with, as a training scene."""
    import shutil

    from ..errors import ConfigError, InputError
    from ..io.colmap import read_sparse_model
    from ..io.depthmap import load_map
    from ..io.views import read_views
    from ..log import setup_console
    from ..stages.adapt.pseudo_labels import LabelConfig, write_label_scene
    from ..stages.depth.config import METHODS
    from ..workspace import Workspace

    setup_console()
    ws = Workspace(out)
    if not (ws.sparse_dir.is_dir() and ws.pairs_json_path.is_file()):
        raise InputError(f"{out} is not an mvs-recon workspace with cameras and views; "
                         f"run `mvs-recon PHOTOS {out}` first")
    if method is not None and method not in METHODS:
        raise ConfigError(f"unknown depth method '{method}'; methods: {', '.join(METHODS)}")
    depth = ws.read_summary("depth")
    if depth is None:
        raise InputError(f"{out} has no finished depth stage; run `mvs-recon depth {out}` first")
    if method is not None and depth.get("method") != method:
        raise InputError(f"the depth maps in {ws.depth_dir} come from {depth.get('method')}, not {method}; "
                         f"run `mvs-recon depth {out} --depth-method {method} --overwrite` first")
    try:
        cfg = LabelConfig(min_views=min_views, max_reproj_px=max_reproj_px, max_rel_depth=max_rel_depth)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    dest = Path(dest)
    if dest.resolve() == ws.root.resolve() or ws.root.resolve() in dest.resolve().parents:
        raise InputError(f"DEST {dest} must be outside the workspace {out}")
    if dest.exists() and any(dest.iterdir()):
        if not overwrite:
            raise InputError(f"{dest} is not empty; choose another folder or add --overwrite")
        shutil.rmtree(dest)
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    views = read_views(ws.pairs_json_path)
    names = [n for n in views if ws.depth_path(n).is_file() and ws.conf_path(n).is_file()]
    summary = write_label_scene(dest, ws.images_dir, names, views, model.cameras,
                                lambda n: (load_map(ws.depth_path(n)), load_map(ws.conf_path(n))), cfg,
                                info={"source": str(ws.root.resolve()), "method": depth.get("method")})
    typer.echo(f"{len(summary['image_names'])} images, {100 * summary['mean_coverage']:.1f}% of pixels labelled "
               f"-> {dest}")

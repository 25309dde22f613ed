"""``mvs-recon add OUT PHOTOS...``: photos added to a finished reconstruction, redoing only what they change."""

from __future__ import annotations

from pathlib import Path

import typer

from ..log import setup_console

OUT_HELP = "Output folder of a finished run (`mvs-recon PHOTOS OUT`)."
PHOTOS_HELP = "Photos to add: files or folders (none: finish an interrupted add)."


def register(app: typer.Typer) -> None:
    app.command("add")(add)


def add(
    out: Path = typer.Argument(..., help=OUT_HELP),
    photos: list[Path] | None = typer.Argument(None, help=PHOTOS_HELP),
    refine_existing: bool = typer.Option(False, "--refine-existing",
                                         help="Let bundle adjustment move the existing cameras too (default: "
                                              "fixed); the model is brought back onto their old centres."),
    drop: list[str] | None = typer.Option(None, "--drop", help="Also take this photo (name) out (repeatable)."),
    range_tolerance: float = typer.Option(0.05, "--range-tolerance",
                                          help="An old depth map is kept while its depth range moves by at most "
                                               "this fraction of its span (and its sources stay)."),
    mesh: bool = typer.Option(True, "--mesh/--no-mesh", help="Redo the mesh too (when the run made one)."),
    recursive: bool | None = typer.Option(None, "--recursive/--no-recursive",
                                          help="Also take the photos in the given folders' subfolders (default: "
                                               "as the run did)."),
    executor: str | None = typer.Option(None, "--executor",
                                        help="Where the depth maps are computed: local or ray (default: as the "
                                             "run did)."),
    ray_address: str | None = typer.Option(None, "--ray-address",
                                           help="executor ray: the cluster's HOST:PORT (default: as the run did, "
                                                "or RAY_ADDRESS)."),
) -> None:
    """Add photos to a finished reconstruction: register them into its model (existing poses fixed),
    compute their depth maps and those of the old photos whose views changed, fuse and mesh again.
    PHOTOS may also be video clips (their frames are chosen as a run chooses a video's) and, for a
    reconstruction made from known cameras, MVSNet folders (images/ and cams/: poses taken as given)."""
    from dataclasses import replace

    from ..errors import InputError
    from ..pipeline import _write_report, open_workspace
    from ..stages.additions import add_photos, recorded_configs
    from ..workspace import Workspace

    setup_console()
    if not Workspace(out).stage_config_path("sfm").is_file():
        raise InputError(f"{out} holds no reconstruction; run `mvs-recon PHOTOS {out}` first")
    if not 0 <= range_tolerance <= 1:
        raise InputError(f"--range-tolerance {range_tolerance}: give a fraction between 0 and 1")
    if executor not in (None, "local", "ray"):
        raise InputError(f"--executor {executor}: give local or ray")
    with open_workspace(out) as ws:
        cfgs = recorded_configs(ws)
        if recursive is not None:
            cfgs["sfm"] = replace(cfgs["sfm"], recursive=recursive)
        depth = {k: v for k, v in (("executor", executor), ("ray_address", ray_address)) if v is not None}
        if depth:
            cfgs["depth"] = replace(cfgs["depth"], **depth)
        record = add_photos(ws, cfgs, list(photos or []), drop=list(drop or []),
                            refine_existing=refine_existing, range_tolerance=range_tolerance,
                            until=None if mesh else "fuse")
        if record["redone"] and record["redone"][-1] in ("fuse", "mesh"):
            _write_report(ws)

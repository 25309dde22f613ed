"""CLI command modules. Each defines ``register(app)`` adding its commands to the typer app;
``eval_app`` is the shared ``mvs-recon eval ...`` group."""

from __future__ import annotations

import importlib

import typer

CONFIG_HELP = "Preset (fast, default, high) or a YAML file with sections sfm, views, depth, fuse, mesh."

eval_app = typer.Typer(help="Evaluate depth maps or point clouds against ground truth.", no_args_is_help=True)

# recon: run, sfm, views, info | dense: depth, fuse, mesh, export, eval cloud |
# training: synth, train, eval depth | report: report
MODULES = ("recon", "dense", "training", "report")


def register_all(app: typer.Typer) -> None:
    for name in MODULES:
        try:
            module = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"{__name__}.{name}":
                continue
            raise
        module.register(app)

"""Every command module's commands added to the typer app, in help order (apart from the package's
``__init__``, which the command modules import for their shared help texts)."""

from __future__ import annotations

import typer


def register_all(app: typer.Typer) -> None:
    # recon: run, sfm, views, info | add: add | dense: depth, fuse, mesh, export, eval cloud |
    # training: synth, train, eval depth | labels: pseudo-labels | report: report | settings: config
    from . import add, dense, labels, recon, report, settings, training

    for module in (recon, add, dense, training, labels, report, settings):
        module.register(app)

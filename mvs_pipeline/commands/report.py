"""``mvs-recon report OUT``: (re)build the run report from whatever OUT contains."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command("report")
    def report(
        out: Path = typer.Argument(..., metavar="OUT", help="Output folder of a (possibly partial) run."),
        inline: bool = typer.Option(False, "--inline", help="Put the images inside report.html "
                                    "(one file to share) instead of OUT/report/."),
    ) -> None:
        """Write OUT/report.html: cameras, depth maps, filter masks, cloud and mesh previews, timings."""
        from ..log import add_file_log, logger, setup_console
        from ..report import build_report
        from ..workspace import Workspace

        setup_console()
        ws = Workspace(out)
        if ws.root.is_dir():
            add_file_log(ws.log_path)
        path = build_report(ws, inline=inline)
        logger.info("open %s in a browser", path)

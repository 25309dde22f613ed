"""``mvs-recon config``: the merged configuration a run would use, each value with its origin."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
import yaml

from . import CONFIG_HELP, SET_HELP


def register(app: typer.Typer) -> None:
    app.command("config")(config)


def config(
    config_file: str | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    sets: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
    show: bool = typer.Option(True, "--show/--no-show", help="Print every option with its value and origin."),
    write: Path | None = typer.Option(None, "--write",
                                      help="Also write the merged configuration as a YAML file to edit and "
                                           "pass back with --config (refuses to replace an existing file)."),
) -> None:
    """The configuration a run with these options uses: every option of every stage, its value and where
    it comes from (default, preset NAME, file PATH, --set)."""
    from ..config import to_dict
    from ..errors import InputError
    from ..io.atomic import write_text_atomic
    from ..pipeline import config_origins, load_pipeline_config, parse_sets

    values = parse_sets(sets)
    cfgs = load_pipeline_config(config_file, sets=values)
    merged = {stage: to_dict(cfg) for stage, cfg in cfgs.items()}
    if show:
        typer.echo(format_config(merged, config_origins(config_file, sets=values)))
    if write is not None:
        if write.exists():
            raise InputError(f"{write} already exists; choose another file name")
        header = f"# mvs-recon config --write: every option as a run with --config {config_file or 'default'}"
        header += "".join(f" --set {s}" for s in sets or ()) + " uses\n"
        write_text_atomic(write, header + yaml.safe_dump(merged, sort_keys=False))
        typer.echo(f"wrote {write}")


def format_config(merged: dict[str, dict[str, Any]], origins: dict[str, dict[str, str]]) -> str:
    """One line per option, grouped by stage: ``  key: value   # origin``, aligned."""
    lines = []
    for stage, values in merged.items():
        lines.append(f"{stage}:")
        shown = {key: yaml.safe_dump(value, default_flow_style=True, width=10_000).strip().removesuffix("...")
                 .strip() for key, value in values.items()}
        width = max((len(k) + len(v) for k, v in shown.items()), default=0) + 4
        for key, text in shown.items():
            lines.append(f"  {f'{key}: {text}':<{width}}# {origins[stage].get(key, 'default')}")
    return "\n".join(lines)

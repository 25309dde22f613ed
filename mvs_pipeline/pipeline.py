"""The whole pipeline as a readable sequence of stage calls, plus the helpers every CLI command uses.

The stages and their order are the registry in :mod:`mvs_pipeline.stages`; each runs through the one
lifecycle of :func:`mvs_pipeline.stages.base.execute`.

Helpers for command modules:

- :func:`load_pipeline_config` (preset or YAML file + overrides + ``--set`` -> one config per stage),
- :func:`parse_sets` (``--set SECTION.KEY=VALUE`` as overrides, checked against the stage configs),
- :func:`config_origins` (where each merged value comes from, for ``mvs-recon config --show``),
- :func:`option_overrides` (the command-line options, by name, as config overrides; one table for
  every command),
- :func:`run_stage` (run one stage, invalidating later stages when it produced new output),
- :func:`~mvs_pipeline.stages.preflight.check_run` (the whole run checked before the first stage; re-exported),
- :func:`open_workspace` (context manager: checked, writable workspace logging to OUT/mvs_pipeline.log).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .config import (
    check_sections,
    field_defaults,
    from_dict,
    load_config_chain,
    merge_sections,
    nearest,
    parse_value,
)
from .errors import ConfigError, InputError
from .log import add_file_log, logger
from .stages import STAGES, execute, stage_inputs
from .stages.preflight import check_run
from .workspace import Workspace, config_changes

# command-line option -> the config keys it sets
OPTION_KEYS: dict[str, tuple[str, ...]] = {
    "max_image_size": ("sfm.max_image_size", "depth.max_image_size"),
    "recursive": ("sfm.recursive",),
    "max_frames": ("sfm.max_frames",),
    "scale_distance": ("sfm.scale_distance",),
    "device": ("depth.device",),
    "num_views": ("depth.num_views",),
    "weights": ("depth.weights",),
    "depth_method": ("depth.method",),
    "adapt": ("depth.adapt",),
    "executor": ("depth.executor",),
    "ray_address": ("depth.ray_address",),
    "min_confidence": ("fuse.min_confidence",),
    "min_views": ("fuse.min_views",),
    "min_point_confidence": ("fuse.min_point_confidence",),
    "geometric": ("fuse.geometric",),
    "masks": ("sfm.mask_dir",),
    "masks_optional": ("sfm.masks_optional",),
    "object": ("views.object",),
    "bbox": ("fuse.bbox",),
    "mesh_depth": ("mesh.depth",),
    "mesh_formats": ("mesh.exports",),
    "mesh_texture": ("mesh.texture",),
}


def option_overrides(**options: Any) -> dict[str, Any]:
    """Command-line options (names of :data:`OPTION_KEYS`) as ``{"section.key": value}`` overrides.

    Options left at None (or an empty list) are not set; paths become strings.

    >>> option_overrides(max_image_size=640, device=None)
    {'sfm.max_image_size': 640, 'depth.max_image_size': 640}
    """
    out: dict[str, Any] = {}
    for name, value in options.items():
        if name not in OPTION_KEYS:
            raise ConfigError(f"unknown option '{name}'; options: {', '.join(OPTION_KEYS)}")
        if value is None or (isinstance(value, (list, tuple)) and not value):
            continue
        if isinstance(value, Path):
            value = str(value)
        if isinstance(value, bool) and name == "adapt":
            value = "on" if value else "off"
        for key in OPTION_KEYS[name]:
            out[key] = list(value) if isinstance(value, tuple) else value
    return out


def parse_sets(values: list[str] | tuple[str, ...] | None) -> dict[str, Any]:
    """``--set SECTION.KEY=VALUE`` options as ``{"section.key": value}``, each value read as YAML and
    checked against the stage config's type (:func:`~mvs_pipeline.config.parse_value`); an unknown
    section or key is refused naming the nearest valid one.

    >>> parse_sets(["depth.refine=false", "fuse.min_views=3"])
    {'depth.refine': False, 'fuse.min_views': 3}
    """
    out: dict[str, Any] = {}
    for item in values or ():
        key, sep, text = item.partition("=")
        key = key.strip()
        section, dot, option = key.partition(".")
        if not sep or not dot or not section or not option:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. --set fuse.min_views=3")
        if section not in STAGES:
            hint = nearest(section, list(STAGES))
            raise ConfigError(f"--set {key}: unknown section '{section}'"
                              + (f" (did you mean {hint}.{option}?)" if hint else "")
                              + f"; sections: {', '.join(STAGES)}")
        cls = STAGES[section].config
        fields = list(field_defaults(cls))
        if option not in fields:
            hint = nearest(option, fields)
            raise ConfigError(f"--set {key}: unknown key"
                              + (f" (did you mean {section}.{hint}?)" if hint else "")
                              + f"; `mvs-recon config --show` lists every key of {section}")
        out[key] = parse_value(cls, option, text, f"--set {key}")
    return out


def load_pipeline_config(config: str | Path | None = None, overrides: dict[str, Any] | None = None,
                         sets: dict[str, Any] | None = None) -> dict[str, Any]:
    """Stage configs from a preset name or YAML path (default: ``default``) plus ``overrides`` (the
    dedicated command-line options) plus ``sets`` (``--set``, applied last).

    Both map ``"section.key"`` (or a section name to a dict) to values, e.g.
    ``{"depth.device": "cpu", "depth.num_views": 3}``. Returns ``{stage: config dataclass}`` for every
    stage. Unknown sections or keys and bad values raise ConfigError naming the valid ones.
    """
    where = f"config '{config or 'default'}'"
    data, _ = load_config_chain(config)
    check_sections(data, list(STAGES), where)
    sections = {name: _section(data.get(name), f"{where}: {name}") for name in STAGES}
    sections = merge_sections(sections, _override_sections(overrides or {}))
    sections = merge_sections(sections, _override_sections(sets or {}))
    out: dict[str, Any] = {}
    for name, stage in STAGES.items():
        try:
            out[name] = from_dict(stage.config, sections[name], where=name)
        except ConfigError as exc:
            source = f"{where} or the command-line options" if overrides or sets else where
            raise ConfigError(f"{exc} (in {source})") from None
    return out


def config_origins(config: str | Path | None = None, overrides: dict[str, Any] | None = None,
                   sets: dict[str, Any] | None = None) -> dict[str, dict[str, str]]:
    """Where each value of :func:`load_pipeline_config`'s result comes from:
    ``{stage: {key: origin}}`` with origin ``default``, ``preset NAME``, ``file PATH`` (the last layer of
    a ``base:`` chain that sets it), ``option`` (a dedicated command-line option) or ``--set``."""
    _, layers = load_config_chain(config)
    out = {name: dict.fromkeys(stage.defaults(), "default") for name, stage in STAGES.items()}
    for origin, data in layers:
        for section, values in data.items():
            if section in out and isinstance(values, dict):
                out[section].update(dict.fromkeys((k for k in values if k in out[section]), origin))
    for origin, extra in (("option", overrides or {}), ("--set", sets or {})):
        for section, values in _override_sections(extra).items():
            out[section].update(dict.fromkeys((k for k in values if k in out[section]), origin))
    return out


def config_drift(ws: Workspace, cfgs: dict[str, Any]) -> dict[str, dict[str, tuple[Any, Any]]]:
    """Per stage recorded in ``ws``, the options a run with ``cfgs`` would change (``{key: (old, new)}``,
    empty when the stage would be kept), with the lifecycle's rules (:func:`~mvs_pipeline.workspace.
    config_changes`): what ``mvs-recon info OUT --config/--set`` reports."""
    out: dict[str, dict[str, tuple[Any, Any]]] = {}
    for name, stage in STAGES.items():
        previous = ws.read_stage_config(name)
        if previous is None:
            continue
        try:
            resolved = stage.recorded(ws, cfgs[name], **stage_inputs(name, cfgs))
        except InputError:  # e.g. the recorded photo folder is gone: nothing to compare with
            continue
        out[name] = config_changes(previous, resolved, stage.volatile, stage.defaults())
    return out


def added_options(ws: Workspace) -> dict[str, list[str]]:
    """Per stage recorded in ``ws``, the options of this version that its record lacks (the stage was
    run by an earlier version; they are taken at their defaults when it resumes)."""
    out: dict[str, list[str]] = {}
    for name, stage in STAGES.items():
        previous = ws.read_stage_config(name)
        if previous is not None:
            missing = sorted(set(stage.defaults()) - set(previous) - set(stage.volatile)
                             - set(stage.unrecorded))
            if missing:
                out[name] = missing
    return out


def _section(value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be a mapping of option names to values, got {value!r}")
    return dict(value)


def _override_sections(overrides: dict[str, Any]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        if "." in key:
            section, option = key.split(".", 1)
            out.setdefault(section, {})[option] = value
        elif isinstance(value, dict):
            out.setdefault(key, {}).update(value)
        else:
            raise ConfigError(f"override '{key}' must be 'section.key'; sections: {', '.join(STAGES)}")
    check_sections(out, list(STAGES), "overrides")
    return out


@contextlib.contextmanager
def open_workspace(out: Path | str) -> Iterator[Workspace]:
    """``with open_workspace(OUT) as ws:`` a checked, writable workspace whose package log goes to
    OUT/mvs_pipeline.log while the block runs."""
    ws = Workspace(Path(out))
    ws.check_writable()
    handler = add_file_log(ws.log_path)
    try:
        yield ws
    except Exception as exc:
        # into the log file only: the CLI prints the one-line error on stderr itself
        handler.handle(logger.makeRecord(logger.name, logging.ERROR, __file__, 0, "stopped: %s: %s",
                                         (type(exc).__name__, exc), None))
        raise
    finally:
        handler.flush()
        if isinstance(handler, logging.FileHandler):
            logger.removeHandler(handler)
            handler.close()


def run_stage(name: str, ws: Workspace, cfg: Any = None, overwrite: bool = False, **inputs: Any) -> dict:
    """Run stage ``name`` through the lifecycle (:func:`~mvs_pipeline.stages.base.execute`).

    ``cfg`` is the stage's config dataclass, a dict of its options, or None for its defaults. When the
    stage produced new output (it was not skipped as done), the stages after it are marked stale
    (their summary and recorded config removed), so they recompute from the new input.
    """
    if name not in STAGES:
        raise ConfigError(f"unknown stage '{name}'; stages: {', '.join(STAGES)}")
    stage = STAGES[name]
    if not isinstance(cfg, stage.config):
        cfg = from_dict(stage.config, cfg, where=f"section '{name}'")
    logger.info("== stage %s ==", name)
    summary, computed = execute(stage, ws, cfg, overwrite, **inputs)
    if computed:
        invalidate_after(ws, name)
    return summary


def invalidate_after(ws: Workspace, stage: str) -> list[str]:
    """Mark every stage after ``stage`` as stale; returns the names that were."""
    stale = []
    names = list(STAGES)
    for later in names[names.index(stage) + 1:]:
        had = [p for p in (ws.stage_summary_path(later), ws.stage_config_path(later)) if p.is_file()]
        for path in had:
            path.unlink()
        if had:
            stale.append(later)
    if stale:
        logger.info("%s produced new output: %s will be recomputed", stage, ", ".join(stale))
    return stale


def stage_range(from_stage: str | None, until_stage: str | None, mesh: bool = True) -> list[str]:
    """Stages to run, in order, for --from / --until / --no-mesh."""
    for value, flag in ((from_stage, "--from"), (until_stage, "--until")):
        if value is not None and value not in STAGES:
            raise ConfigError(f"{flag} {value}: unknown stage; stages: {', '.join(STAGES)}")
    order = list(STAGES)
    start = order.index(from_stage) if from_stage else 0
    stop = order.index(until_stage) if until_stage else len(order) - 1
    if start > stop:
        raise ConfigError(f"--from {from_stage} comes after --until {until_stage}")
    names = order[start:stop + 1]
    if not mesh and "mesh" in names:
        names.remove("mesh")
    return names


def run_pipeline(photos: Path | str | None, out: Path | str, config: str | Path | None = None,
                 overrides: dict[str, Any] | None = None, sets: dict[str, Any] | None = None,
                 from_stage: str | None = None, until_stage: str | None = None, overwrite: bool = False,
                 mesh: bool = True, sfm_model: Path | str | None = None, drop_missing: bool = False) -> dict[str, dict]:
    """``mvs-recon PHOTOS OUT``: run the selected stages in order, skipping what is already done.

    On a finished workspace, photos PHOTOS gained since are added to it and photos gone from it are
    refused unless ``drop_missing`` (:func:`~mvs_pipeline.stages.additions.update_from_folder`).

    Returns ``{stage: summary}`` of the stages that ran. Expected failures raise MVSError subclasses.
    """
    names = stage_range(from_stage, until_stage, mesh)
    cfgs = load_pipeline_config(config, overrides, sets)
    adapting = cfgs["depth"].adapt == "on"
    if not adapting:
        if names == ["adapt"]:
            raise ConfigError("the adapt stage runs only with --adapt (depth.adapt: on)")
        names = [n for n in names if n != "adapt"]
    if "sfm" in names and photos is not None and not Path(photos).exists():
        raise InputError(f"photo folder {photos} does not exist")
    estimate = check_run(out, cfgs, names, photos=photos, sfm_model=sfm_model, overwrite=overwrite)
    with open_workspace(out) as ws:
        logger.info("mvs-recon: %s -> %s, stages %s", photos, ws.root, ", ".join(names))
        if sets:
            logger.info("settings from --set: %s", ", ".join(f"{k}={v!r}" for k, v in sets.items()))
        logger.info("preflight: options, inputs and weights checked; this run writes about %s, %.1f GB free",
                    estimate.describe(), estimate.free / 1e9)
        summaries: dict[str, dict] = {}
        if "sfm" in names and photos is not None and sfm_model is None and ws.is_done("sfm"):
            from .stages.additions import update_from_folder

            update_from_folder(ws, cfgs, Path(photos), drop_missing, until=names[-1], overwrite=overwrite)
        for name in names:
            summaries[name] = run_stage(name, ws, cfgs[name], overwrite,
                                        **stage_inputs(name, cfgs, photos, sfm_model))
        if names[-1] in ("fuse", "mesh"):
            _write_report(ws)
        logger.info("mvs-recon: done (%s); see `mvs-recon info %s`", ", ".join(summaries), ws.root)
    return summaries


def _write_report(ws: Workspace) -> None:
    """OUT/report.html at the end of a full run; a report problem never fails the reconstruction."""
    from .report import build_report

    try:
        path = build_report(ws)
    except Exception as exc:  # noqa: BLE001 - the reconstruction is done; say why the report is missing
        logger.warning("report: could not write the run report: %s", exc)
        return
    logger.info("report: %s", path)

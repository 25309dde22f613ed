"""The whole pipeline as a readable sequence of stage calls, plus the helpers every CLI command uses.

    sfm    photos -> OUT/images, OUT/sfm/sparse          (mvs_pipeline.sfm)
    views  sparse model -> OUT/views/pairs.json          (mvs_pipeline.views)
    depth  images + views -> OUT/depth/*.npy             (mvs_pipeline.depth)
    fuse   depth maps -> OUT/fused/fused.ply             (mvs_pipeline.fusion)
    mesh   fused cloud -> OUT/mesh/mesh.ply              (mvs_pipeline.mesh)

Every stage module has a config dataclass and ``run(ws, cfg, overwrite) -> summary``. Stage modules
are imported lazily, so a build without one of them still runs the stages before it.

Helpers for command modules:

- :func:`load_pipeline_config` (preset or YAML file + overrides -> one config per stage),
- :func:`run_stage` (run one stage, invalidating later stages when it produced new output),
- :func:`cli_overrides` (the shared CLI options as config overrides),
- :func:`open_workspace` (context manager: checked, writable workspace logging to OUT/mvs_pipeline.log).
"""

from __future__ import annotations

import contextlib
import importlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .config import check_sections, from_dict, load_config_file, merge_sections
from .errors import ConfigError, InputError, StageError
from .log import add_file_log, logger
from .workspace import STAGES, Workspace

# stage name -> (module, config class)
STAGE_MODULES: dict[str, tuple[str, str]] = {
    "sfm": ("mvs_pipeline.sfm", "SfmConfig"),
    "views": ("mvs_pipeline.views", "ViewsConfig"),
    "depth": ("mvs_pipeline.depth", "DepthConfig"),
    "fuse": ("mvs_pipeline.fusion", "FuseConfig"),
    "mesh": ("mvs_pipeline.mesh", "MeshConfig"),
}


class StageUnavailable(StageError):
    """A stage's module is not part of this build."""


def stage_module(name: str):
    """The module implementing stage ``name``, or None when it is not in this build."""
    if name not in STAGE_MODULES:
        raise ConfigError(f"unknown stage '{name}'; stages: {', '.join(STAGES)}")
    module_name = STAGE_MODULES[name][0]
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            return None
        raise


def load_pipeline_config(config: str | Path | None = None, overrides: dict[str, Any] | None = None
                         ) -> dict[str, Any]:
    """Stage configs from a preset name or YAML path (default: ``default``) plus ``overrides``.

    ``overrides`` maps ``"section.key"`` (or a section name to a dict) to values, e.g.
    ``{"depth.device": "cpu", "views.num_views": 3}``. Returns ``{stage: config dataclass}`` for every
    stage; a stage whose module is not in this build gets its raw dict. Unknown sections or keys and
    bad values raise ConfigError naming the valid ones.
    """
    where = f"config '{config or 'default'}'"
    data = load_config_file(config)
    check_sections(data, list(STAGES), where)
    sections = {name: _section(data.get(name), f"{where}: {name}") for name in STAGES}
    sections = merge_sections(sections, _override_sections(overrides or {}))
    out: dict[str, Any] = {}
    for name in STAGES:
        module = stage_module(name)
        if module is None:
            out[name] = dict(sections[name])
            continue
        cls = getattr(module, STAGE_MODULES[name][1])
        try:
            out[name] = from_dict(cls, sections[name], where=name)
        except ConfigError as exc:
            source = f"{where} or the command-line options" if overrides else where
            raise ConfigError(f"{exc} (in {source})") from None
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


def cli_overrides(max_image_size: int | None = None, device: str | None = None, num_views: int | None = None,
                  weights: Path | str | None = None, depth_method: str | None = None) -> dict[str, Any]:
    """The shared CLI options as overrides: --max-image-size sets sfm and depth, --device and --weights
    the depth section, --num-views the views and depth sections. Options left at None are not set."""
    out: dict[str, Any] = {}
    if max_image_size is not None:
        out["sfm.max_image_size"] = max_image_size
        out["depth.max_image_size"] = max_image_size
    if device is not None:
        out["depth.device"] = device
    if weights is not None:
        out["depth.weights"] = str(weights)
    if depth_method is not None:
        out["depth.method"] = depth_method
    if num_views is not None:
        out["views.num_views"] = num_views
        out["depth.num_views"] = num_views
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


def run_stage(name: str, ws: Workspace, cfg: Any, overwrite: bool = False, **kwargs: Any) -> dict:
    """Run stage ``name`` through its module's ``run(ws, cfg, overwrite, **kwargs)``.

    When the stage produced new output (it was not skipped as done), the stages after it are marked
    stale (their summary and recorded config removed), so they recompute from the new input.
    Raises StageUnavailable when the stage's module is not in this build.
    """
    module = stage_module(name)
    if module is None:
        raise StageUnavailable(f"stage '{name}' is not available in this build "
                               f"({STAGE_MODULES[name][0].replace('.', '/')}.py is missing)")
    if isinstance(cfg, dict):
        cfg = from_dict(getattr(module, STAGE_MODULES[name][1]), cfg, where=f"section '{name}'")
    before = ws.read_summary(name)
    logger.info("== stage %s ==", name)
    summary = module.run(ws, cfg, overwrite=overwrite, **kwargs)
    if summary != before:
        invalidate_after(ws, name)
    return summary


def invalidate_after(ws: Workspace, stage: str) -> list[str]:
    """Mark every stage after ``stage`` as stale; returns the names that were."""
    stale = []
    for later in STAGES[STAGES.index(stage) + 1:]:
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
    start = STAGES.index(from_stage) if from_stage else 0
    stop = STAGES.index(until_stage) if until_stage else len(STAGES) - 1
    if start > stop:
        raise ConfigError(f"--from {from_stage} comes after --until {until_stage}")
    names = list(STAGES[start:stop + 1])
    if not mesh and "mesh" in names:
        names.remove("mesh")
    return names


def run_pipeline(photos: Path | str | None, out: Path | str, config: str | Path | None = None,
                 overrides: dict[str, Any] | None = None, from_stage: str | None = None,
                 until_stage: str | None = None, overwrite: bool = False, mesh: bool = True,
                 sfm_model: Path | str | None = None) -> dict[str, dict]:
    """``mvs-recon PHOTOS OUT``: run the selected stages in order, skipping what is already done.

    Returns ``{stage: summary}`` of the stages that ran. Expected failures raise MVSError subclasses.
    """
    names = stage_range(from_stage, until_stage, mesh)
    cfgs = load_pipeline_config(config, overrides)
    if "sfm" in names and photos is not None and not Path(photos).exists():
        raise InputError(f"photo folder {photos} does not exist")
    with open_workspace(out) as ws:
        logger.info("mvs-recon: %s -> %s, stages %s", photos, ws.root, ", ".join(names))
        for earlier in STAGES[:STAGES.index(names[0])]:
            if not ws.is_done(earlier):
                raise InputError(f"--from {names[0]}: stage '{earlier}' is not done in {ws.root}; "
                                 f"run it first (or start earlier)")
        summaries: dict[str, dict] = {}
        for name in names:
            kwargs = {"photos": photos, "sfm_model": sfm_model} if name == "sfm" else {}
            try:
                summaries[name] = run_stage(name, ws, cfgs[name], overwrite, **kwargs)
            except StageUnavailable as exc:
                last = names[names.index(name) - 1] if summaries else "start"
                raise StageUnavailable(f"stopped after {last} ({', '.join(summaries) or 'nothing'} done): {exc}; "
                                       f"results so far are in {ws.root}") from None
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

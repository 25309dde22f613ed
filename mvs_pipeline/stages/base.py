"""The one lifecycle every stage goes through, and the :class:`Stage` record that describes a stage.

A stage module is its config dataclass plus ``run(ws, cfg, **inputs) -> summary`` doing only its own
work. :func:`execute` wraps it the same way for every stage:

1. ``record`` turns the config (and inputs such as the photo folder) into the dict stored in
   ``OUT/<stage>/config.yaml``;
2. it is compared with the recorded one: a changed config is refused unless ``overwrite`` (keys in
   ``volatile`` never count as a change, nor options a newer version added at their defaults or
   removed, so a workspace of an earlier version resumes);
3. a stage that is done with the same config and still has its ``outputs`` is skipped; one that is done
   and whose config changed only in its ``refresh_keys`` is brought up to date by ``refresh`` (cheap, from
   its own outputs: fusion's ``min_point_confidence`` filters the fused cloud again), no ``overwrite`` needed;
4. ``prepare`` does what must succeed before anything is written (loading weights, checking the
   input folder), so a failed start never locks a stage to a config;
5. the config is recorded, the stage marked not done, and on a fresh start (first run or changed
   config) ``clear`` removes earlier outputs;
6. ``run`` works (resuming per item where the stage can), timed; its summary gets the timing and is
   written last, which marks the stage done.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import field_defaults, to_dict
from ..log import StageTimer, logger
from ..workspace import Workspace, config_changes


def _no_outputs(ws: Workspace) -> list[Path]:
    return []


@dataclass(frozen=True)
class Stage:
    """What the lifecycle needs to know about one stage.

    run(ws, cfg, **inputs) -> summary dict: the stage's own work (required).
    record(ws, cfg, **inputs) -> dict: the config as stored and compared (default: all fields).
    prepare(ws, cfg, **inputs) -> inputs: checks and loading before the config is recorded.
    outputs(ws) -> paths a finished stage must still have to be skipped.
    clear(ws): removes earlier outputs before a fresh start (first run or changed config).
    volatile: config keys that do not change the output (threads, caches, previews).
    unrecorded: config keys ``record`` may leave out by design (sfm's video options in a run on
        photos): their absence from a record never reads as "an option added since".
    refresh(ws, cfg, summary) -> summary: updates a done stage's outputs when only ``refresh_keys`` changed.
    """

    name: str
    config: type
    run: Callable[..., dict[str, Any]]
    summary: str
    record: Callable[..., dict[str, Any]] | None = None
    prepare: Callable[..., dict[str, Any]] | None = None
    outputs: Callable[[Workspace], list[Path]] = _no_outputs
    clear: Callable[[Workspace], None] | None = None
    volatile: tuple[str, ...] = ()
    unrecorded: tuple[str, ...] = ()
    refresh: Callable[..., dict[str, Any]] | None = None
    refresh_keys: tuple[str, ...] = ()

    def recorded(self, ws: Workspace, cfg: Any, **inputs: Any) -> dict[str, Any]:
        """The config as stored in ``OUT/<stage>/config.yaml`` and compared on a rerun."""
        return self.record(ws, cfg, **inputs) if self.record else to_dict(cfg)

    def defaults(self) -> dict[str, Any]:
        """Every option's default (an option missing from an older record counts at this value)."""
        return field_defaults(self.config)

    def refresh_changes(self, ws: Workspace, resolved: dict[str, Any]) -> dict[str, tuple[Any, Any]] | None:
        """The changed options {key: (recorded, new)} when the done stage's outputs only need ``refresh`` for
        config ``resolved`` (some option changed and every changed option is one of ``refresh_keys``); else
        None."""
        if self.refresh is None or not ws.is_done(self.name) or not all(p.exists() for p in self.outputs(ws)):
            return None
        previous = ws.read_stage_config(self.name)
        if previous is None:
            return None
        changes = config_changes(previous, resolved, self.volatile, self.defaults())
        return changes if changes and set(changes) <= set(self.refresh_keys) else None


def execute(stage: Stage, ws: Workspace, cfg: Any, overwrite: bool = False, **inputs: Any
            ) -> tuple[dict[str, Any], bool]:
    """Run ``stage`` through the lifecycle; returns (summary, whether it computed anything)."""
    resolved = stage.recorded(ws, cfg, **inputs)
    changed = stage.refresh_changes(ws, resolved)
    if changed is not None:
        previous = ws.read_summary(stage.name) or {}
        logger.info("%s: only %s changed: updating its outputs without recomputing", stage.name,
                    ", ".join(f"{k} {a} -> {b}" for k, (a, b) in changed.items()))
        ws.clear_done(stage.name)
        ws.record_stage_config(stage.name, resolved)
        with StageTimer() as timer:
            summary = stage.refresh(ws, cfg, previous)
        summary["timing"] = {**previous.get("timing", {}), "refresh": timer.as_dict()}
        ws.write_summary(stage.name, summary)
        return summary, True
    fresh = ws.check_stage_config(stage.name, resolved, overwrite, ignore_keys=stage.volatile,
                                  defaults=stage.defaults())
    if not fresh and ws.is_done(stage.name) and all(p.exists() for p in stage.outputs(ws)):
        logger.info("%s: already done with this config, skipping (%s)", stage.name,
                    ws.stage_summary_path(stage.name))
        return ws.read_summary(stage.name) or {}, False
    if stage.prepare is not None:
        inputs = stage.prepare(ws, cfg, **inputs)
    ws.clear_done(stage.name)  # until the new summary is written: an interrupted run is 'partial'
    ws.record_stage_config(stage.name, resolved)
    if fresh and stage.clear is not None:
        stage.clear(ws)
    logger.info("%s: config %s", stage.name, resolved)
    with StageTimer() as timer:
        summary = stage.run(ws, cfg, **inputs)
    summary["timing"] = timer.as_dict()
    ws.write_summary(stage.name, summary)
    return summary, True

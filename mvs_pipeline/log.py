"""One package logger, a log file in the workspace, and progress bars for per-item loops."""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TypeVar

from tqdm import tqdm

LOGGER_NAME = "mvs_pipeline"
logger = logging.getLogger(LOGGER_NAME)
T = TypeVar("T")

_FORMAT = "%(asctime)s %(levelname)s [%(module)s] %(message)s"


def setup_console(level: int = logging.INFO) -> None:
    """Log to stderr once (idempotent), in a tqdm-friendly way."""
    if any(getattr(h, "_mvs_console", False) for h in logger.handlers):
        return
    handler = _TqdmHandler()
    handler._mvs_console = True  # type: ignore[attr-defined]
    handler.setFormatter(logging.Formatter("%(levelname).1s %(message)s"))
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False


def add_file_log(path: Path) -> logging.Handler:
    """Append the package log to ``path`` (e.g. OUT/mvs_pipeline.log); returns the handler."""
    path.parent.mkdir(parents=True, exist_ok=True)
    for h in logger.handlers:
        if isinstance(h, logging.FileHandler) and Path(h.baseFilename) == path.resolve():
            return h
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter(_FORMAT))
    logger.addHandler(handler)
    if logger.level == logging.NOTSET or logger.level > logging.INFO:
        logger.setLevel(logging.INFO)
    return handler


def progress(items: Iterable[T], desc: str, total: int | None = None, unit: str = "img") -> Iterator[T]:
    """A progress bar on stderr for per-item work (hidden when stderr is not a terminal and quiet)."""
    yield from tqdm(items, desc=desc, total=total, unit=unit, file=sys.stderr, dynamic_ncols=True,
                    leave=False, disable=None)


class Steps:
    """A progress bar over the named steps of one long call sequence (e.g. the mesh stage: Poisson, then
    texturing), in the style of :func:`progress`: ``steps = Steps("mesh", ["poisson", "texture"])``, then
    ``steps.start("poisson")`` before each step and ``steps.close()`` at the end. The bar shows the step
    running and how many are done; hidden when stderr is not a terminal."""

    def __init__(self, desc: str, names: list[str]) -> None:
        self.desc = desc
        self.names = list(names)
        self._bar = tqdm(total=len(self.names), desc=desc, unit="step", file=sys.stderr, dynamic_ncols=True,
                         leave=False, disable=None)
        self.done = 0
        self.current: str | None = None

    def start(self, name: str) -> None:
        if self.current is not None:
            self.done += 1
            self._bar.update(1)
        self.current = name
        self._bar.set_description(f"{self.desc}: {name}")

    def close(self) -> None:
        self._bar.update(len(self.names) - self.done)
        self.done, self.current = len(self.names), None
        self._bar.close()


class _TqdmHandler(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # noqa: BLE001 - logging must never raise
            self.handleError(record)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MiB (Linux ru_maxrss is in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class StageTimer:
    """Measures a stage: ``with StageTimer() as t: ...`` then ``t.as_dict()`` gives
    ``{"wall_s", "peak_rss_mb"}`` for the stage summary (the report shows them)."""

    def __enter__(self) -> StageTimer:
        import time

        self._t0 = time.perf_counter()
        self.wall_s = 0.0
        return self

    def __exit__(self, *exc) -> None:
        import time

        self.wall_s = time.perf_counter() - self._t0

    def as_dict(self) -> dict[str, float]:
        import time

        wall = self.wall_s or (time.perf_counter() - self._t0)
        return {"wall_s": round(wall, 3), "peak_rss_mb": round(peak_rss_mb(), 1)}

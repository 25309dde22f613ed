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


class _TqdmHandler(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # noqa: BLE001 - logging must never raise
            self.handleError(record)

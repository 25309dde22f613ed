"""pycolmap plumbing for the sfm stage: its log into ``OUT/sfm/colmap.log``, a progress bar for its
calls that report none, and ``{"a.b": value}`` overrides checked against its option objects."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from ...errors import ConfigError
from ...log import progress


def set_options(target: Any, overrides: dict[str, Any], where: str) -> None:
    """Apply ``{"a.b": value}`` onto a pycolmap options object, checking each name exists."""
    for key, value in overrides.items():
        obj = target
        parts = key.split(".")
        for part in parts[:-1]:
            if not hasattr(obj, part):
                raise ConfigError(f"unknown pycolmap option '{key}' in {where}; valid: {_option_names(obj)}")
            obj = getattr(obj, part)
        if parts[-1].startswith("_") or not hasattr(obj, parts[-1]):
            raise ConfigError(f"unknown pycolmap option '{key}' in {where}; valid: {_option_names(obj)}")
        try:
            setattr(obj, parts[-1], value)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"bad value for pycolmap option '{key}' in {where}: {value!r} ({exc})") from None


def _option_names(obj: Any) -> str:
    return ", ".join(n for n in dir(obj) if not n.startswith("_") and not callable(getattr(obj, n)))


@contextlib.contextmanager
def watch_progress(count: Callable[[], int], total: int, desc: str, interval: float = 0.25) -> Iterator[None]:
    """A progress bar for a call that does ``total`` items without reporting progress itself: ``count()``
    (how many are done) is polled while it runs (pycolmap releases the GIL)."""
    stop = threading.Event()

    def watch() -> None:
        bar = progress(range(total), desc=desc, total=total)
        seen = 0
        while True:
            done = stop.wait(interval)
            current = total if done else min(total, count())
            for _ in range(current - seen):
                next(bar, None)
            seen = max(seen, current)
            if done:
                for _ in bar:
                    pass
                return

    thread = threading.Thread(target=watch, name="progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


@contextlib.contextmanager
def colmap_log(path: Path) -> Iterator[None]:
    """Send everything pycolmap (glog) writes to stderr into ``path`` while the block runs.

    Only the file descriptor is redirected: for the block, ``sys.stderr`` is a copy of the terminal's
    descriptor, so this package's log lines and progress bars (created inside the block, as the matching
    bar is) still reach the terminal instead of the log file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sys.stderr.flush()
    saved = os.dup(2)
    encoding = getattr(sys.stderr, "encoding", None) or "utf-8"
    terminal = os.fdopen(os.dup(saved), "w", buffering=1, encoding=encoding, errors="replace")
    previous = sys.stderr
    with open(path, "ab") as log:
        os.dup2(log.fileno(), 2)
        sys.stderr = terminal
        try:
            yield
        finally:
            terminal.flush()
            sys.stderr = previous
            os.dup2(saved, 2)
            os.close(saved)
            terminal.close()


class CallbackProgress:
    """A progress bar advanced by a callback that pycolmap calls once per item (e.g. the incremental
    mapper's ``next_image_callback``, once per registered image); ``total`` caps it."""

    def __init__(self, total: int, desc: str) -> None:
        self.total = total
        self._bar = progress(range(total), desc=desc, total=total)
        self.count = 0

    def __call__(self) -> None:
        if self.count < self.total:
            self.count += 1
            next(self._bar, None)

    def close(self) -> None:
        for _ in self._bar:
            pass

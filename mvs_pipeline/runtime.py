"""Process-level settings for the tensor-heavy stages (depth inference, training).

PyTorch's CPU allocator takes every tensor from ``malloc``. glibc serves blocks above its mmap
threshold (at most 32 MB) with a fresh ``mmap`` and unmaps them on free, so every large temporary
(a cost volume, an upsampled feature map) is page-faulted in again at each use. On MVSTER inference
at 832x1152 that was about a fifth of the wall time on a 2-core CPU (``bench/bench_model.py
--malloc default`` / ``--malloc reuse`` show the difference). :func:`reuse_freed_memory` keeps freed blocks in the heap
for reuse instead; peak RSS grows a little through fragmentation (the bench prints it).
"""

from __future__ import annotations

import ctypes
import os
import sys

from .log import logger

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
TRIM_THRESHOLD = 1 << 30  # keep up to 1 GiB of freed memory at the top of the heap
OPT_OUT = "MVS_PIPELINE_DEFAULT_MALLOC"

_state: bool | None = None


def reuse_freed_memory() -> bool:
    """Make glibc's malloc reuse freed memory instead of mapping and unmapping large blocks.

    Idempotent, process-wide, Linux with glibc only (elsewhere, or with the environment variable
    ``MVS_PIPELINE_DEFAULT_MALLOC=1``, it does nothing). Returns whether the setting is active.
    Numerical results do not depend on it.
    """
    global _state
    if _state is not None:
        return _state
    _state = False
    if not sys.platform.startswith("linux") or os.environ.get(OPT_OUT, "") not in ("", "0"):
        return _state
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return _state
    _state = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    logger.debug("runtime: glibc malloc keeps freed memory for reuse: %s", _state)
    return _state

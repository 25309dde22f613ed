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

from ..log import logger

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


_BLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                 "openblas_set_num_threads64_", "openblas_set_num_threads")


def single_thread_blas() -> bool:
    """Run numpy's OpenBLAS on one thread in this process (Linux; best effort).

    The synthetic-data renderer does millions of tiny [N,3] x [3,3] products; with OpenBLAS's
    default thread pool on a shared or oversubscribed CPU each one waits on busy threads (measured
    on the 2-core machine: 0.37 s against 0.017 s for one view's camera rays). Generation runs one
    process per core instead, so one BLAS thread each is right. Results do not depend on it (the
    products' inner dimension is 3, which is never split). Returns whether a setter was found.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        with open("/proc/self/maps", encoding="utf-8") as maps:
            libs = sorted({line.split()[-1] for line in maps if "openblas" in line.lower() and ".so" in line})
    except OSError:
        return False
    done = False
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _BLAS_SETTERS:
            setter = getattr(lib, name, None)
            if setter is not None:
                setter(1)
                done = True
                break
    logger.debug("runtime: single-threaded OpenBLAS: %s", done)
    return done

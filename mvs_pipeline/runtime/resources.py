"""What the machine offers the stages right now: threads for per-item work that releases the GIL, and
the memory free for a tensor-heavy step (depth inference, texture baking)."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from typing import Any


def in_threads(fn: Callable[[Any], Any], items: list, threads: int | None = None) -> Iterator[Any]:
    """``fn`` of each item, in order, on a few threads (``threads``, default one per core up to 8;
    decoding, resizing and encoding release the GIL). Stops submitting when the consumer stops (an
    error, an interrupt); started items finish (atomic writes)."""
    from concurrent.futures import ThreadPoolExecutor

    workers = max(1, min(threads if threads and threads > 0 else min(8, os.cpu_count() or 1), len(items)))
    with ThreadPoolExecutor(workers) as pool:
        pending = [pool.submit(fn, item) for item in items[:2 * workers]]
        try:
            for i in range(len(items)):
                result = pending[i].result()
                if i + 2 * workers < len(items):
                    pending.append(pool.submit(fn, items[i + 2 * workers]))
                yield result
        finally:
            for future in pending:
                future.cancel()


def available_memory_bytes(device: str) -> int:
    """Memory available now for inference: free GPU memory on CUDA, else MemAvailable from /proc/meminfo."""
    if device.startswith("cuda"):
        import torch

        free, _ = torch.cuda.mem_get_info()
        return int(free)
    try:
        for line in open("/proc/meminfo", encoding="ascii"):
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))

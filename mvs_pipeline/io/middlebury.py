"""Cameras of the Middlebury multi-view sets (``*_par.txt``: a count line, then one line per image
``name k11 .. k33 r11 .. r33 t1 t2 t3`` with the projection P = K [R | t]).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


def read_middlebury_par(path: Path | str) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(image name, K [3,3], R [3,3], t [3]) per image of ``path``, in file order."""
    path = Path(path)
    try:
        lines = path.read_text().split("\n")
        rows = [line.split() for line in lines[1:1 + int(lines[0])]]
        cams = [(p[0], np.array(p[1:22], dtype=np.float64)) for p in rows]
        return [(name, v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:21]) for name, v in cams]
    except (OSError, ValueError, IndexError) as exc:
        raise InputError(f"cannot read Middlebury cameras {path}: {exc}") from None

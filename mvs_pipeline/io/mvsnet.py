"""MVSNet dataset formats: ``cams/<id>_cam.txt``, ``pair.txt`` and PFM depth maps.

cam.txt::

    extrinsic
    <4x4 cam_from_world, row-major>

    intrinsic
    <3x3 K>

    depth_min depth_interval [depth_num depth_max]
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import write_bytes_atomic, write_text_atomic


@dataclass
class MVSNetCam:
    """One MVSNet camera: K [3,3], cam_from_world [4,4], and the depth range line."""

    K: np.ndarray
    cam_from_world: np.ndarray
    depth_min: float
    depth_interval: float
    depth_num: int | None = None
    depth_max: float | None = None

    def depth_range(self, default_num: int = 192) -> tuple[float, float]:
        """(min, max) depth: explicit max if given, else min + interval * (num - 1)."""
        if self.depth_max is not None and self.depth_max > self.depth_min:
            return self.depth_min, self.depth_max
        num = self.depth_num or default_num
        return self.depth_min, self.depth_min + self.depth_interval * (num - 1)


def read_cam_txt(path: Path | str) -> MVSNetCam:
    path = Path(path)
    try:
        words = path.read_text(encoding="utf-8").split()
        i = words.index("extrinsic")
        extr = np.array([float(w) for w in words[i + 1:i + 17]], dtype=np.float64).reshape(4, 4)
        j = words.index("intrinsic")
        K = np.array([float(w) for w in words[j + 1:j + 10]], dtype=np.float64).reshape(3, 3)
        rest = [float(w) for w in words[j + 10:]]
    except (ValueError, IndexError, OSError) as exc:
        raise InputError(f"cannot read MVSNet camera file {path}: {exc}") from None
    if len(rest) < 2:
        raise InputError(f"MVSNet camera file {path} has no depth range line (depth_min depth_interval)")
    num = int(rest[2]) if len(rest) >= 3 else None
    dmax = rest[3] if len(rest) >= 4 else None
    return MVSNetCam(K=K, cam_from_world=extr, depth_min=rest[0], depth_interval=rest[1],
                     depth_num=num, depth_max=dmax)


def write_cam_txt(path: Path | str, cam: MVSNetCam) -> None:
    lines = ["extrinsic"]
    lines += [" ".join(f"{v:.10g}" for v in row) for row in np.asarray(cam.cam_from_world).reshape(4, 4)]
    lines += ["", "intrinsic"]
    lines += [" ".join(f"{v:.10g}" for v in row) for row in np.asarray(cam.K).reshape(3, 3)]
    depth = [f"{cam.depth_min:.10g}", f"{cam.depth_interval:.10g}"]
    if cam.depth_num is not None:
        depth.append(str(int(cam.depth_num)))
        if cam.depth_max is not None:
            depth.append(f"{cam.depth_max:.10g}")
    lines += ["", " ".join(depth), ""]
    write_text_atomic(path, "\n".join(lines))


def read_pair_txt(path: Path | str) -> dict[int, list[tuple[int, float]]]:
    """``{ref_id: [(src_id, score), ...]}`` in file order (best first)."""
    path = Path(path)
    try:
        words = path.read_text(encoding="utf-8").split()
        n = int(words[0])
        pos = 1
        pairs: dict[int, list[tuple[int, float]]] = {}
        for _ in range(n):
            ref = int(words[pos])
            m = int(words[pos + 1])
            vals = words[pos + 2:pos + 2 + 2 * m]
            if len(vals) != 2 * m:
                raise ValueError("truncated source list")
            pairs[ref] = [(int(vals[2 * k]), float(vals[2 * k + 1])) for k in range(m)]
            pos += 2 + 2 * m
    except (ValueError, IndexError, OSError) as exc:
        raise InputError(f"cannot read MVSNet pair file {path}: {exc}") from None
    return pairs


def write_pair_txt(path: Path | str, pairs: dict[int, list[tuple[int, float]]]) -> None:
    lines = [str(len(pairs))]
    for ref, srcs in pairs.items():
        lines.append(str(ref))
        lines.append(" ".join([str(len(srcs))] + [f"{s} {score:.6g}" for s, score in srcs]))
    write_text_atomic(path, "\n".join(lines) + "\n")


def read_pfm(path: Path | str) -> np.ndarray:
    """PFM image as float32 [H,W] (or [H,W,3]), rows top to bottom."""
    path = Path(path)
    with open(path, "rb") as f:
        header = f.readline().decode("latin-1").strip()
        if header not in ("Pf", "PF"):
            raise InputError(f"{path} is not a PFM file")
        dims = f.readline().decode("latin-1")
        while dims.startswith("#"):
            dims = f.readline().decode("latin-1")
        match = re.match(r"^\s*(\d+)\s+(\d+)\s*$", dims)
        if not match:
            raise InputError(f"{path}: malformed PFM size line")
        width, height = int(match.group(1)), int(match.group(2))
        scale = float(f.readline().decode("latin-1").strip())
        dtype = "<f4" if scale < 0 else ">f4"
        channels = 3 if header == "PF" else 1
        data = np.frombuffer(f.read(), dtype=dtype, count=width * height * channels)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.flipud(data.reshape(shape)).astype(np.float32)


def write_pfm(path: Path | str, image: np.ndarray) -> None:
    image = np.asarray(image, dtype=np.float32)
    color = image.ndim == 3 and image.shape[2] == 3
    if not color and image.ndim != 2:
        raise ValueError(f"PFM needs [H,W] or [H,W,3], got {image.shape}")
    scale = -1.0 if sys.byteorder == "little" or image.dtype.byteorder == "<" else 1.0
    header = f"{'PF' if color else 'Pf'}\n{image.shape[1]} {image.shape[0]}\n{scale}\n".encode("latin-1")
    write_bytes_atomic(path, header + np.ascontiguousarray(np.flipud(image)).astype("<f4").tobytes())

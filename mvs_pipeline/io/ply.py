"""Binary little-endian PLY for point clouds with arbitrary per-vertex properties.

Files open in MeshLab, Blender, CloudCompare and Open3D: standard names ``x y z``, ``nx ny nz``,
``red green blue`` (uchar); extra scalar properties (e.g. ``confidence``, ``views``) follow.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import write_bytes_atomic

_PLY_TYPES = {
    np.dtype("float32"): "float", np.dtype("float64"): "double", np.dtype("uint8"): "uchar",
    np.dtype("int32"): "int", np.dtype("uint32"): "uint", np.dtype("int16"): "short",
    np.dtype("uint16"): "ushort", np.dtype("int8"): "char",
}
_NP_TYPES = {v: k for k, v in _PLY_TYPES.items()}
_NP_TYPES.update({"float32": np.dtype("float32"), "float64": np.dtype("float64"), "uint8": np.dtype("uint8"),
                  "int32": np.dtype("int32")})


def write_point_ply(path: Path | str, xyz: np.ndarray, colors: np.ndarray | None = None,
                    normals: np.ndarray | None = None, **scalars: np.ndarray) -> None:
    """Write points xyz [N,3] with optional colors [N,3] uint8, normals [N,3], scalars [N]."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    n = len(xyz)
    fields: list[tuple[str, np.ndarray]] = [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2])]
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float32).reshape(n, 3)
        fields += [("nx", nrm[:, 0]), ("ny", nrm[:, 1]), ("nz", nrm[:, 2])]
    if colors is not None:
        col = np.asarray(colors).reshape(n, 3)
        col = np.clip(col * 255 if col.dtype.kind == "f" else col, 0, 255).astype(np.uint8)
        fields += [("red", col[:, 0]), ("green", col[:, 1]), ("blue", col[:, 2])]
    for name, values in scalars.items():
        values = np.asarray(values).reshape(n)
        if values.dtype not in _PLY_TYPES:
            values = values.astype(np.float32)
        fields.append((name, values))
    dtype = np.dtype([(name, arr.dtype.newbyteorder("<")) for name, arr in fields])
    rec = np.empty(n, dtype=dtype)
    for name, arr in fields:
        rec[name] = arr
    header = ["ply", "format binary_little_endian 1.0", "comment written by mvs_pipeline",
              f"element vertex {n}"]
    header += [f"property {_PLY_TYPES[arr.dtype]} {name}" for name, arr in fields]
    header.append("end_header")
    write_bytes_atomic(path, ("\n".join(header) + "\n").encode("ascii") + rec.tobytes())


def read_point_ply(path: Path | str) -> dict[str, np.ndarray]:
    """Read a binary little-endian vertex-only PLY written by :func:`write_point_ply`.

    Returns a dict of per-vertex arrays keyed by property name.
    """
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path} is not a PLY file")
        props: list[tuple[str, np.dtype]] = []
        count = 0
        in_vertex = False
        while True:
            line = f.readline().decode("ascii").strip()
            if line == "end_header":
                break
            parts = line.split()
            if parts[:1] == ["format"] and parts[1] != "binary_little_endian":
                raise ValueError(f"{path}: only binary_little_endian PLY is supported")
            if parts[:1] == ["element"]:
                in_vertex = parts[1] == "vertex"
                if in_vertex:
                    count = int(parts[2])
            elif parts[:1] == ["property"] and in_vertex:
                props.append((parts[2], _NP_TYPES[parts[1]].newbyteorder("<")))
        data = np.frombuffer(f.read(count * np.dtype(props).itemsize), dtype=np.dtype(props), count=count)
    return {name: np.array(data[name]) for name, _ in props}

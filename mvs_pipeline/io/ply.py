"""Binary little-endian PLY for point clouds with arbitrary per-vertex properties.

Files open in MeshLab, Blender, CloudCompare and Open3D: standard names ``x y z``, ``nx ny nz``,
``red green blue`` (uchar); extra scalar properties (e.g. ``confidence``, ``views``) follow.
"""

from __future__ import annotations

from collections.abc import Sequence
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


def _comment_lines(comments: Sequence[str]) -> list[str]:
    for c in comments:
        if "\n" in c or "\r" in c or not c.isascii():
            raise ValueError(f"a PLY comment is one ASCII line, got {c!r}")
    return [f"comment {c}" for c in comments]


def add_header_comments(path: Path | str, comments: Sequence[str]) -> None:
    """Insert ``comments`` after the format line of the PLY at ``path`` (one another program wrote, e.g.
    Open3D's mesh), in place: call it on a temporary file before it is renamed."""
    if not comments:
        return
    import shutil

    path = Path(path)
    tmp = path.with_name(path.name + ".comments")
    with open(path, "rb") as src, open(tmp, "wb") as out:
        out.write(src.readline())  # ply
        out.write(src.readline())  # format ...
        out.write(("\n".join(_comment_lines(comments)) + "\n").encode("ascii"))
        shutil.copyfileobj(src, out, 16 << 20)
    tmp.replace(path)


def read_header_comments(path: Path | str) -> list[str]:
    """The comment lines of a PLY header (without ``comment``)."""
    out = []
    with open(path, "rb") as f:
        for _ in range(200):
            line = f.readline().decode("ascii", "replace").strip()
            if line == "end_header" or not line:
                break
            if line.startswith("comment "):
                out.append(line[len("comment "):])
    return out


def write_point_ply(path: Path | str, xyz: np.ndarray, colors: np.ndarray | None = None,
                    normals: np.ndarray | None = None, comments: Sequence[str] = (), **scalars: np.ndarray) -> None:
    """Write points xyz [N,3] with optional colors [N,3] uint8, normals [N,3], scalars [N]; ``comments``
    (one line each, e.g. ``unit metre``) go into the header."""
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
              *_comment_lines(comments), f"element vertex {n}"]
    header += [f"property {_PLY_TYPES[arr.dtype]} {name}" for name, arr in fields]
    header.append("end_header")
    write_bytes_atomic(path, ("\n".join(header) + "\n").encode("ascii") + rec.tobytes())


def read_point_ply_header(path: Path | str) -> tuple[np.dtype, int, int, list[str]]:
    """(record dtype, vertex count, byte offset of the body, comment lines) of a binary little-endian
    vertex-only PLY written by :func:`write_point_ply` or :class:`PointPlyWriter`."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path} is not a PLY file")
        props: list[tuple[str, np.dtype]] = []
        comments: list[str] = []
        count = 0
        in_vertex = False
        while True:
            raw = f.readline()
            if not raw:
                raise ValueError(f"{path}: the PLY header has no end_header")
            line = raw.decode("ascii").strip()
            if line == "end_header":
                break
            parts = line.split()
            if parts[:1] == ["format"] and parts[1] != "binary_little_endian":
                raise ValueError(f"{path}: only binary_little_endian PLY is supported")
            if parts[:1] == ["comment"]:
                comments.append(line[len("comment "):])
            elif parts[:1] == ["element"]:
                in_vertex = parts[1] == "vertex"
                if in_vertex:
                    count = int(parts[2])
            elif parts[:1] == ["property"] and in_vertex:
                props.append((parts[2], _NP_TYPES[parts[1]].newbyteorder("<")))
        return np.dtype(props), count, f.tell(), comments


def read_vertex_records(path: Path | str) -> np.ndarray:
    """The vertices [N] of a binary little-endian vertex-only PLY written by :func:`write_point_ply`, as one
    structured array (a field per property) over the file's bytes: no per-property copies."""
    dtype, count, offset, _ = read_point_ply_header(path)
    with open(path, "rb") as f:
        f.seek(offset)
        return np.frombuffer(f.read(count * dtype.itemsize), dtype=dtype, count=count)


def read_point_ply(path: Path | str, names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Read a binary little-endian vertex-only PLY written by :func:`write_point_ply`.

    Returns a dict of per-vertex arrays keyed by property name: every property, or only ``names``
    (a name the file lacks is a ValueError).
    """
    data = read_vertex_records(path)
    have = data.dtype.names or ()
    missing = sorted(set(names or ()) - set(have))
    if missing:
        raise ValueError(f"{path} has no vertex properties {missing}")
    return {name: np.array(data[name]) for name in have if names is None or name in names}


def filter_point_ply(src: Path | str, dst: Path | str, field: str, minimum: float,
                     chunk: int = 1 << 20) -> tuple[int, int]:
    """Write to ``dst`` (atomically) the points of the PLY ``src`` whose property ``field`` is >= ``minimum``,
    same layout and comments, streamed in chunks of points; returns (kept, total). ``src`` is only read."""
    from .atomic import atomic_path

    dtype, count, offset, comments = read_point_ply_header(src)
    if field not in (dtype.names or ()):
        raise KeyError(field)
    body = np.memmap(src, dtype=dtype, mode="r", offset=offset, shape=(count,)) if count else np.zeros(0, dtype)
    kept = 0
    header_lines = None
    with atomic_path(dst) as tmp:
        with open(tmp, "wb") as out:
            for start in range(0, count, chunk):  # first pass: the count the header needs
                kept += int((body[start:start + chunk][field] >= minimum).sum())
            header_lines = ["ply", "format binary_little_endian 1.0", *_comment_lines(comments),
                            f"element vertex {kept}"]
            header_lines += [f"property {_PLY_TYPES[dtype[name].newbyteorder('=')]} {name}" for name in dtype.names]
            header_lines.append("end_header")
            out.write(("\n".join(header_lines) + "\n").encode("ascii"))
            for start in range(0, count, chunk):
                rec = np.asarray(body[start:start + chunk])
                out.write(rec[rec[field] >= minimum].tobytes())
    del body
    return kept, count


class PointPlyWriter:
    """Stream point chunks into a binary PLY (same layout as :func:`write_point_ply`) without holding
    the whole cloud in memory: chunks go to a spill file beside ``path``; :meth:`close` writes the
    header and the body atomically. Use as a context manager; on an exception nothing is written.

    ``scalars`` maps extra property names to numpy dtypes, in file order.
    """

    def __init__(self, path: Path | str, colors: bool = True, normals: bool = True,
                 scalars: dict[str, np.dtype | str] | None = None, comments: Sequence[str] = ()) -> None:
        import tempfile

        self.path = Path(path)
        self.comments = list(comments)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fields: list[tuple[str, np.dtype]] = [(n, np.dtype("<f4")) for n in ("x", "y", "z")]
        if normals:
            fields += [(n, np.dtype("<f4")) for n in ("nx", "ny", "nz")]
        if colors:
            fields += [(n, np.dtype("u1")) for n in ("red", "green", "blue")]
        for name, dt in (scalars or {}).items():
            fields.append((name, np.dtype(dt).newbyteorder("<")))
        self.dtype = np.dtype(fields)
        self._colors, self._normals, self._scalars = colors, normals, list(scalars or {})
        self.count = 0
        self._spill = tempfile.NamedTemporaryFile(prefix=f".{self.path.name}.", suffix=".body",
                                                  dir=self.path.parent, delete=False)

    def append(self, xyz: np.ndarray, colors: np.ndarray | None = None, normals: np.ndarray | None = None,
               **scalars: np.ndarray) -> None:
        xyz = np.asarray(xyz).reshape(-1, 3)
        rec = np.empty(len(xyz), dtype=self.dtype)
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if self._normals:
            nrm = np.asarray(normals).reshape(-1, 3)
            rec["nx"], rec["ny"], rec["nz"] = nrm[:, 0], nrm[:, 1], nrm[:, 2]
        if self._colors:
            col = np.asarray(colors).reshape(-1, 3)
            col = np.clip(col * 255 if col.dtype.kind == "f" else col, 0, 255)
            rec["red"], rec["green"], rec["blue"] = col[:, 0], col[:, 1], col[:, 2]
        missing = set(self._scalars) - set(scalars)
        if missing:
            raise ValueError(f"PointPlyWriter.append: missing scalar(s) {sorted(missing)}")
        for name in self._scalars:
            rec[name] = np.asarray(scalars[name]).reshape(-1)
        self._spill.write(rec.tobytes())
        self.count += len(rec)

    def close(self) -> int:
        """Write the PLY (header + streamed body) atomically; returns the number of points."""
        import shutil

        from .atomic import atomic_path

        self._spill.close()
        header = ["ply", "format binary_little_endian 1.0", "comment written by mvs_pipeline",
                  *_comment_lines(self.comments), f"element vertex {self.count}"]
        header += [f"property {_PLY_TYPES[self.dtype[name]]} {name}" for name in self.dtype.names]
        header.append("end_header")
        try:
            with atomic_path(self.path) as tmp:
                with open(tmp, "wb") as out, open(self._spill.name, "rb") as body:
                    out.write(("\n".join(header) + "\n").encode("ascii"))
                    shutil.copyfileobj(body, out, 16 << 20)
        finally:
            Path(self._spill.name).unlink(missing_ok=True)
        return self.count

    def abort(self) -> None:
        self._spill.close()
        Path(self._spill.name).unlink(missing_ok=True)

    def __enter__(self) -> PointPlyWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

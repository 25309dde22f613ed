"""Make a triangle mesh manifold by cutting it, not by deleting it: what a UV unwrapper needs.

Poisson surfaces trimmed by density and decimated by quadric collapse carry a few edges shared by
three or more triangles, vertices where two fans of triangles touch (bow ties), edges whose two
triangles disagree on orientation, and degenerate or duplicated triangles. UVAtlas refuses the whole
mesh for any one of them. Deleting the triangles around them (Open3D's ``remove_non_manifold_edges``
and ``get_non_manifold_vertices`` in a loop) can eat large pieces and still leave bow ties behind;
here every vertex is instead split into one copy per fan of triangles joined through clean edges (an
edge with exactly two triangles that traverse it in opposite directions). The positions stay, so the
cut is invisible; only triangles that are degenerate, duplicated or still on an edge with three or
more triangles after the split are dropped.

Shape key: N vertices, F faces, M vertices after the split.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


@dataclass
class ManifoldSplit:
    """The split mesh and what was done to get it."""

    vertices: np.ndarray  # [M,3] float64
    faces: np.ndarray  # [F',3] int64, F' <= F
    source: np.ndarray  # [M] the input vertex each vertex copies
    kept_faces: np.ndarray  # [F'] the input face each face is
    degenerate: int  # faces dropped: repeated vertex or (near) zero area
    duplicated: int  # faces dropped: the same three vertices as an earlier face
    overshared: int  # faces dropped: on an edge of >= 3 faces even after the split
    split_vertices: int  # input vertices that became two or more

    def as_dict(self) -> dict[str, int]:
        return {"degenerate_faces": self.degenerate, "duplicated_faces": self.duplicated,
                "overshared_faces": self.overshared, "split_vertices": self.split_vertices}


def _edge_keys(faces: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-edges of faces [F,3]: start [3F], end [3F] (half-edge 3f+k runs from corner k to k+1)
    and the undirected key [3F] of each."""
    start = faces.reshape(-1)
    end = np.roll(faces, -1, axis=1).reshape(-1)
    key = np.minimum(start, end) * np.int64(num_vertices) + np.maximum(start, end)
    return start, end, key


def _edge_runs(key: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-edges sorted by undirected key: order [3F], the first position of each edge's run and its
    length (faces on the edge)."""
    order = np.argsort(key, kind="stable")
    k = key[order]
    first = np.r_[0, np.nonzero(k[1:] != k[:-1])[0] + 1]
    counts = np.diff(np.r_[first, len(k)])
    return order, first, counts


def overshared_faces(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """[F] bool: faces on an edge that three or more faces share.

    >>> overshared_faces(np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [2, 1, 5]]), 6).tolist()
    [True, True, True, False]
    """
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    bad = np.zeros(len(faces), bool)
    if len(faces) == 0:
        return bad
    _, _, key = _edge_keys(faces, num_vertices)
    order, first, counts = _edge_runs(key)
    run_of = np.repeat(np.arange(len(first)), counts)  # run index of each sorted half-edge
    bad[order[counts[run_of] >= 3] // 3] = True
    return bad


def _split_fans(faces: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """One new vertex per fan: corners [3F] of faces [F,3] at the same vertex are joined when their
    faces share a clean edge through it. Returns new faces [F,3] and source [M]."""
    F = len(faces)
    start, end, key = _edge_keys(faces, num_vertices)
    order, first, counts = _edge_runs(key)
    two = first[counts == 2]
    h1, h2 = order[two], order[two + 1]
    clean = (start[h1] == end[h2]) & (end[h1] == start[h2])  # opposite directions: consistently oriented
    h1, h2 = h1[clean], h2[clean]
    nxt = lambda h: (h // 3) * 3 + (h % 3 + 1) % 3  # noqa: E731  (the corner where half-edge h ends)
    # half-edge h starts at corner h; h1's start is h2's end and the other way round
    rows = np.r_[h1, nxt(h1)]
    cols = np.r_[nxt(h2), h2]
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(3 * F, 3 * F))
    count, label = connected_components(graph, directed=False)
    source = np.zeros(count, np.int64)
    source[label] = start
    return label.reshape(F, 3).astype(np.int64), source


def split_non_manifold(vertices: np.ndarray, faces: np.ndarray, min_area: float = 0.0,
                       max_rounds: int = 5) -> ManifoldSplit:
    """A manifold copy of the mesh vertices [N,3], faces [F,3]: every edge has at most two faces and
    every vertex one fan. Faces with a repeated vertex or an area <= ``min_area`` and duplicates (the
    same vertex set) are dropped first; vertices are then split per fan (see the module docstring);
    faces still on an edge of three or more faces (rare: their corners are joined around both ends
    through other clean edges) are dropped and the split redone (at most ``max_rounds`` times).

    >>> v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 0, 0], [-1, -1, 0]], float)
    >>> s = split_non_manifold(v, np.array([[0, 1, 2], [0, 3, 4]]))  # a bow tie at vertex 0
    >>> s.faces.tolist(), s.source.tolist(), s.split_vertices
    ([[0, 1, 2], [3, 4, 5]], [0, 1, 2, 0, 3, 4], 1)
    """
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"faces index vertices 0..{len(vertices) - 1}, got {faces.min()}..{faces.max()}")
    idx = np.arange(len(faces))
    f = faces
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    p = vertices[f]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    ok = ~repeated & (area > min_area)
    degenerate = int((~ok).sum())
    f, idx = f[ok], idx[ok]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    duplicated = len(f) - len(first)
    first = np.sort(first)
    f, idx = f[first], idx[first]
    empty = (np.zeros((0, 3), np.int64), np.zeros(0, np.int64))
    new_faces, source = _split_fans(f, len(vertices)) if len(f) else empty
    overshared = 0
    for _ in range(max_rounds):  # a drop can turn another edge of 3+ faces into a clean one: redo
        bad = overshared_faces(new_faces, len(source))
        if not bad.any():
            break
        overshared += int(bad.sum())
        f, idx = f[~bad], idx[~bad]
        new_faces, source = _split_fans(f, len(vertices)) if len(f) else empty
    copies = np.bincount(source, minlength=len(vertices))
    return ManifoldSplit(vertices[source], new_faces, source, idx, degenerate, duplicated, overshared,
                         int((copies > 1).sum()))


def is_manifold(faces: np.ndarray, num_vertices: int) -> bool:
    """Whether faces [F,3] have no edge with three or more faces and no vertex with two or more fans
    (the checks UVAtlas makes; orientation is not checked).

    >>> is_manifold(np.array([[0, 1, 2], [0, 3, 4]]), 5), is_manifold(np.array([[0, 1, 2], [2, 1, 3]]), 4)
    (False, True)
    """
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return True
    if overshared_faces(faces, num_vertices).any():
        return False
    # fans through any edge with two faces (whatever their orientation): one per vertex
    F = len(faces)
    start, end, key = _edge_keys(faces, num_vertices)
    order, first, counts = _edge_runs(key)
    two = first[counts == 2]
    h1, h2 = order[two], order[two + 1]
    nxt = lambda h: (h // 3) * 3 + (h % 3 + 1) % 3  # noqa: E731
    same = start[h1] == start[h2]  # same direction: h1's start is h2's start
    rows = np.r_[h1, nxt(h1)]
    cols = np.r_[np.where(same, h2, nxt(h2)), np.where(same, nxt(h2), h2)]
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(3 * F, 3 * F))
    count, _ = connected_components(graph, directed=False)
    return count == len(np.unique(faces))

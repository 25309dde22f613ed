"""A texture atlas cut from the photos themselves (part of the mesh stage's texturing).

Every triangle takes its colour from one photo: the one that sees it largest (its projected area in
pixels), traded against the photo its neighbours use (a Potts smoothness, a few rounds of iterated
conditional modes), so neighbouring triangles share a photo and seams are few. Connected triangles
of one photo form a chart; a chart's texture is the crop of that photo around it, copied at the
photo's own resolution (scaled down only when the crops do not fit the atlas) and packed on shelves.
A triangle's UVs are then its projection into its photo, shifted and scaled into the atlas: no
unwrapping, no rasterisation, any mesh (non-manifold, many pieces, a single triangle) works, and
texels carry photo pixels without resampling. Triangles no photo sees get one small cell each,
filled with their vertex colour.

Shape key: N vertices, F faces, V photos, E adjacent face pairs, R rectangles, H, W photo height and
width, S atlas side.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

GUTTER = 2
"""Photo pixels kept around each chart's crop, so filtering at a chart's edge reads its own photo."""
FALLBACK_CELL = 4
"""Side in texels of the cell of a triangle no photo sees."""


def face_adjacency(faces: np.ndarray) -> np.ndarray:
    """Pairs [E,2] of faces [F,3] that share an edge (on an edge of k faces, k-1 consecutive pairs).

    >>> face_adjacency(np.array([[0, 1, 2], [2, 1, 3], [4, 5, 6]])).tolist()
    [[0, 1]]
    """
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    a = faces.reshape(-1)
    b = np.roll(faces, -1, axis=1).reshape(-1)
    n = np.int64(max(int(faces.max()) + 1, 1)) if len(faces) else np.int64(1)
    key = np.minimum(a, b) * n + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    same = key[order[1:]] == key[order[:-1]]
    pairs = np.stack([order[:-1][same] // 3, order[1:][same] // 3], 1)
    return pairs[pairs[:, 0] != pairs[:, 1]]


def projected_area(corners: np.ndarray) -> np.ndarray:
    """Area [F] in pixels of triangles given by their projected corners [F,3,2].

    >>> projected_area(np.array([[[0.0, 0], [2, 0], [0, 2]]])).tolist()
    [2.0]
    """
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def select_labels(quality: np.ndarray, pairs: np.ndarray, smoothness: float = 0.5, rounds: int = 6,
                  seed: int = 0) -> np.ndarray:
    """The photo of each face [F] (-1 where quality is 0 for every photo) from quality [F,V] (0 = the
    photo does not see the face) and adjacent pairs [E,2]: each face's cost of photo v is
    ``-log(q_v / q_best) + smoothness * (neighbours using another photo)``, lowered by ``rounds``
    rounds of iterated conditional modes (each round updates a random half of the faces, so pairs
    do not swap back and forth).

    >>> q = np.array([[1.0, 0.9], [0.8, 1.0], [1.0, 0.9]])
    >>> select_labels(q, np.array([[0, 1], [1, 2]]), smoothness=0.5).tolist()
    [0, 0, 0]
    """
    F, V = quality.shape
    best = quality.max(1)
    seen = best > 0
    with np.errstate(divide="ignore"):
        data = np.where(quality > 0, -np.log(quality / np.where(seen, best, 1)[:, None]), np.inf)
    labels = np.where(seen, np.argmax(quality, 1), -1)
    if len(pairs) == 0 or smoothness <= 0 or V < 2:
        return labels
    src = np.r_[pairs[:, 0], pairs[:, 1]]
    dst = np.r_[pairs[:, 1], pairs[:, 0]]
    degree = np.bincount(src, minlength=F)
    rng = np.random.default_rng(seed)
    for _ in range(rounds):
        lab = labels[dst]
        ok = lab >= 0
        agree = np.bincount(src[ok] * V + lab[ok], minlength=F * V).reshape(F, V)  # np.add.at at 1/10 the time
        cost = data + smoothness * (degree[:, None] - agree)
        new = np.where(seen, np.argmin(cost, 1), -1)
        if np.array_equal(new, labels):
            break
        labels = np.where(rng.random(F) < 0.5, new, labels)
    return labels


def chart_ids(labels: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, int]:
    """Chart [F] of each face: connected faces of one label (faces labelled -1 get -1), and the count.

    >>> chart_ids(np.array([0, 0, 1, -1]), np.array([[0, 1], [1, 2], [2, 3]]))[0].tolist()
    [0, 0, 1, -1]
    """
    F = len(labels)
    p = np.asarray(pairs, np.int64).reshape(-1, 2)
    p = p[(labels[p[:, 0]] == labels[p[:, 1]]) & (labels[p[:, 0]] >= 0)]
    graph = coo_matrix((np.ones(len(p), np.int8), (p[:, 0], p[:, 1])), shape=(F, F))
    _, comp = connected_components(graph, directed=False)
    out = np.full(F, -1, np.int64)
    seen = labels >= 0
    uniq, out[seen] = np.unique(comp[seen], return_inverse=True)
    return out, len(uniq)


def pack_shelves(sizes: np.ndarray, width: int, height: int, spacing: int = 1) -> np.ndarray | None:
    """Top-left corners [R,2] (x, y) of rectangles sizes [R,2] (w, h) packed on shelves in a
    width x height area, ``spacing`` pixels apart, tallest first; None if they do not fit.

    >>> pack_shelves(np.array([[2, 2], [3, 1], [2, 2]]), 5, 4, spacing=0).tolist()
    [[0, 0], [0, 2], [2, 0]]
    """
    sizes = np.asarray(sizes, np.int64).reshape(-1, 2)
    pos = np.zeros((len(sizes), 2), np.int64)
    order = np.lexsort((-sizes[:, 0], -sizes[:, 1]))
    x = y = shelf = 0
    for i in order:
        w, h = int(sizes[i, 0]), int(sizes[i, 1])
        if w > width:
            return None
        if x + w > width:
            x, y, shelf = 0, y + shelf + spacing, 0
        if y + h > height:
            return None
        pos[i] = (x, y)
        x += w + spacing
        shelf = max(shelf, h)
    return pos


@dataclass
class Atlas:
    """A packed texture and the UVs of every face corner."""

    texture: np.ndarray  # [H',S,3] uint8, row 0 at the top
    corner_uvs: np.ndarray  # [F,3,2] float64, u right, v up (v = 0 at the texture's bottom row)
    labels: np.ndarray  # [F] photo of each face, -1 = no photo (vertex colour)
    charts: int
    scale: float  # atlas texels per photo pixel
    photo_area_fraction: float  # share of the surface area textured from a photo


def build_atlas(vertices: np.ndarray, faces: np.ndarray, corners: list[np.ndarray], labels: np.ndarray,
                pairs: np.ndarray, images: list[np.ndarray], face_colors: np.ndarray, size: int) -> Atlas:
    """Charts of faces [F,3] (vertices [N,3]) labelled with photos (labels [F], -1 = none) cut from
    images [H,W,3] uint8 and packed into an atlas at most ``size`` texels wide and high.

    corners[v] [F,3,2] are the faces' corners projected into photo v (pixel centres at integers;
    only rows of faces labelled v are read); face_colors [F,3] uint8 fill the cells of unlabelled
    faces; pairs [E,2] are adjacent faces (:func:`face_adjacency`)."""
    F = len(faces)
    chart, count = chart_ids(labels, pairs)
    # per chart: its photo and the box of its corners in that photo
    lo = np.full((count, 2), np.inf)
    hi = np.full((count, 2), -np.inf)
    chart_view = np.zeros(count, np.int64)
    face_px = np.zeros((F, 3, 2))
    for v in np.unique(labels[labels >= 0]):
        idx = np.nonzero(labels == v)[0]
        px = corners[v][idx]
        face_px[idx] = px
        c = chart[idx]
        np.minimum.at(lo, c, px.min(1))
        np.maximum.at(hi, c, px.max(1))
        chart_view[c] = v
    x0 = np.floor(lo).astype(np.int64) - GUTTER if count else np.zeros((0, 2), np.int64)
    x1 = np.ceil(hi).astype(np.int64) + GUTTER if count else np.zeros((0, 2), np.int64)
    crop = x1 - x0 + 1  # [R,2] crop sizes in photo pixels (w, h)
    unseen = np.nonzero(labels < 0)[0]
    cols = int(np.ceil(np.sqrt(len(unseen)))) if len(unseen) else 0
    rows = int(np.ceil(len(unseen) / cols)) if cols else 0
    cell_block = np.array([[cols * FALLBACK_CELL, rows * FALLBACK_CELL]]) if cols else np.zeros((0, 2), np.int64)

    # the largest scale (<= 1 texel per photo pixel) at which everything fits
    area = float((crop[:, 0] * crop[:, 1]).sum() + (cell_block.prod(1).sum() if cols else 0))
    scale = min(1.0, np.sqrt(0.9 * size * size / max(area, 1.0)))
    while True:
        dims = np.maximum(np.ceil(crop * scale).astype(np.int64), 1)
        pos = pack_shelves(np.concatenate([dims, cell_block]), size, size)
        if pos is not None:
            break
        if scale < 1e-3:
            raise ValueError(f"the texture atlas cannot hold {count} charts at {size}x{size}")
        scale *= 0.93
    height = int(min(size, ((pos[:, 1] + np.concatenate([dims, cell_block])[:, 1]).max() + 7) // 8 * 8))
    tex = np.zeros((height, size, 3), np.uint8)
    offset = pos[:count].astype(np.float64)
    fx = dims[:, 0] / crop[:, 0]  # texels per photo pixel, per axis, as resized
    fy = dims[:, 1] / crop[:, 1]
    for r in range(count):
        img = images[chart_view[r]]
        h, w = img.shape[:2]
        (ax, ay), (bx, by) = x0[r], x1[r]
        piece = img[max(ay, 0):min(by, h - 1) + 1, max(ax, 0):min(bx, w - 1) + 1]
        piece = cv2.copyMakeBorder(piece, max(0, -ay), max(0, by - (h - 1)), max(0, -ax), max(0, bx - (w - 1)),
                                   cv2.BORDER_REPLICATE)
        dw, dh = int(dims[r, 0]), int(dims[r, 1])
        if (dw, dh) != (piece.shape[1], piece.shape[0]):
            piece = cv2.resize(piece, (dw, dh), interpolation=cv2.INTER_AREA)
        px, py = int(pos[r, 0]), int(pos[r, 1])
        tex[py:py + dh, px:px + dw] = piece
    # texel coordinates of each corner: (photo px - crop origin + 0.5) * texels per px + chart offset
    texel = np.zeros((F, 3, 2))
    seen = labels >= 0
    c = chart[seen]
    texel[seen, :, 0] = offset[c, 0, None] + (face_px[seen, :, 0] - x0[c, 0, None] + 0.5) * fx[c, None]
    texel[seen, :, 1] = offset[c, 1, None] + (face_px[seen, :, 1] - x0[c, 1, None] + 0.5) * fy[c, None]
    if cols:
        bx, by = pos[count]
        k = np.arange(len(unseen))
        cx = bx + (k % cols) * FALLBACK_CELL
        cy = by + (k // cols) * FALLBACK_CELL
        for dy in range(FALLBACK_CELL):
            for dx in range(FALLBACK_CELL):
                tex[cy + dy, cx + dx] = face_colors[unseen]
        inset = np.array([[1.0, 1.0], [FALLBACK_CELL - 1.0, 1.0], [1.0, FALLBACK_CELL - 1.0]])
        texel[unseen] = np.stack([cx, cy], 1)[:, None, :] + inset[None]
    uvs = np.stack([texel[..., 0] / size, 1.0 - texel[..., 1] / height], -1)
    tri = vertices[faces]
    face_area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    fraction = float(face_area[seen].sum() / max(face_area.sum(), 1e-30))
    return Atlas(tex, uvs, labels, count, float(min(fx.min(), fy.min())) if count else 1.0, fraction)

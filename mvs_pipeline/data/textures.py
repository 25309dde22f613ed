"""Solid procedural textures: colour as a function of the 3D surface point, so every view of a
surface sees the same pattern (multi-view consistent by construction).

The materials are built to have the statistics of photographed surfaces (issue #10: the median
7x7 local grey standard deviation at 320 px is 0.04-0.09 on real photos): many octaves of lattice
noise with a photo-like 1/f amplitude spectrum (octave gain 0.72-0.97 instead of 0.5, i.e. nearly
equal variance per octave), sharp-edged patterns (patches, tiles, cells, stripes), contrasted palettes,
a fine multiplicative grain, sparse speckles and blocks of text-like glyphs. A minority of surfaces
stays flat or muted, as in real scenes. Octaves finer than the pixel footprint fade out (analytic
anti-aliasing), so distant surfaces do not alias into view-dependent noise.

Shape key: N points. All functions are vectorised numpy on points [N,3] in scene units;
``footprint`` [N] is the size of one pixel on the surface in scene units (None = no fading).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NOISE_SIDE = 64
"""Side of the periodic random lattice (a power of two)."""
_NOISE_STD = 0.1844
"""Standard deviation of :func:`value_noise` over space (measured), used to normalise fBm."""
KINDS = ("noise", "patches", "stripes", "tiles", "cells", "marble", "checker", "dots", "flat")
_KIND_P = (0.24, 0.19, 0.11, 0.13, 0.11, 0.1, 0.06, 0.06)  # of the patterned kinds (all but "flat")


def _fixed_rotations(n: int = 8) -> np.ndarray:
    """n fixed random rotations [n,3,3]; each octave samples the lattice in its own orientation so
    that octaves do not share lattice planes (no grid artefacts, no common period)."""
    q = np.random.default_rng(20240611).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


_ROTATIONS = _fixed_rotations()


def make_noise_table(rng: np.random.Generator) -> np.ndarray:
    """Random lattice values [S,S,S] float32 in [0,1] (S = NOISE_SIDE) for one scene."""
    return rng.random((NOISE_SIDE,) * 3, dtype=np.float32)


def _check_table(table: np.ndarray) -> int:
    n = table.shape[0]
    if table.ndim != 3 or table.shape != (n, n, n) or n & (n - 1):
        raise ValueError(f"noise table must be [S,S,S] with S a power of two, got {table.shape}")
    return n


def lattice_hash(cells: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Random value in [0,1] [N] per integer lattice cell [N,3] (periodic with the table's side)."""
    n = _check_table(table)
    c = cells.astype(np.int64) & (n - 1)
    return table.ravel()[(c[:, 0] * n + c[:, 1]) * n + c[:, 2]]


def value_noise(points: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Smooth lattice value noise in [0,1] at points [N,3] (one lattice cell = one unit) -> [N]
    float32; trilinear with a smoothstep fade, periodic with the table's side."""
    n = _check_table(table)
    base = np.floor(points)
    f = (points - base).astype(np.float32)
    i = base.astype(np.int64) & (n - 1)
    j = (i + 1) & (n - 1)
    s = f * f * (3.0 - 2.0 * f)
    flat = table.ravel()
    x0, x1 = i[:, 0] * (n * n), j[:, 0] * (n * n)
    y0, y1 = i[:, 1] * n, j[:, 1] * n
    z0, z1 = i[:, 2], j[:, 2]
    sx, sy, sz = s[:, 0], s[:, 1], s[:, 2]

    def lerp_z(xy: np.ndarray) -> np.ndarray:
        a, b = flat[xy + z0], flat[xy + z1]
        return a + sz * (b - a)

    c00, c01 = lerp_z(x0 + y0), lerp_z(x0 + y1)
    c10, c11 = lerp_z(x1 + y0), lerp_z(x1 + y1)
    c0 = c00 + sy * (c01 - c00)
    c1 = c10 + sy * (c11 - c10)
    return c0 + sx * (c1 - c0)


def octave_fade(frequency: float, footprint: np.ndarray | None) -> np.ndarray | float:
    """Weight in [0,1] of a pattern of ``frequency`` cycles/unit seen with pixel ``footprint`` [N]
    units: 1 for periods of 2.5 px and more, 0 at 1.25 px and below (log-linear in between)."""
    if footprint is None:
        return 1.0
    period_px = 1.0 / (frequency * np.maximum(footprint, 1e-9))
    return np.clip(np.log2(period_px / 1.25), 0.0, 1.0).astype(np.float32)


def fbm_signed(points: np.ndarray, table: np.ndarray, frequency: float, octaves: int, gain: float = 0.5,
               footprint: np.ndarray | None = None, offset: float = 0.0) -> np.ndarray:
    """Fractal sum of ``octaves`` octaves of value noise from ``frequency`` cycles/unit up (doubling),
    amplitude ``gain`` ** k, normalised to zero mean and unit variance when nothing fades -> [N]
    float32. Octaves below the pixel ``footprint`` [N] fade out (blur, not aliasing); the variance
    is normalised with the nominal weights, so faded octaves lower it."""
    total = np.zeros(len(points), dtype=np.float32)
    norm2 = 0.0
    for k in range(octaves):
        freq = frequency * 2.0 ** k
        amp = gain ** k
        norm2 += amp * amp
        fade = octave_fade(freq, footprint)
        if np.max(fade) <= 0:
            continue  # finer octaves fade even more
        q = (points @ _ROTATIONS[k % len(_ROTATIONS)]) * freq + (offset + 17.31 * k)
        total += (amp * fade) * (value_noise(q, table) - 0.5)
    return total / np.float32(np.sqrt(norm2) * _NOISE_STD)


def fbm(points: np.ndarray, table: np.ndarray, octaves: int = 4, lacunarity: float = 2.0,
        gain: float = 0.5) -> np.ndarray:
    """Fractal sum of value noise in [0,1] at points [N,3] -> [N]; octave 0 has unit lattice."""
    total = np.zeros(len(points))
    amp, norm = 1.0, 0.0
    for k in range(octaves):
        q = (points @ _ROTATIONS[k % len(_ROTATIONS)]) * lacunarity ** k + 17.31 * k
        total += amp * value_noise(q, table)
        norm += amp
        amp *= gain
    return total / norm


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


@dataclass
class Material:
    """Appearance of one surface: a base pattern, its palette and scale, overlay layers and shading."""

    kind: str
    colors: np.ndarray
    """Palette [K,3] RGB in [0,1], K >= 2, ordered from dark to bright for the ramped kinds."""
    scale: float
    """Base (coarsest) pattern frequency, cycles per scene unit."""
    octaves: int = 4
    """Noise octaves of the base pattern (each doubles the frequency)."""
    gain: float = 0.5
    """Amplitude ratio between octaves (0.5: smooth; 0.7-1: photo-like, near-equal variance per octave)."""
    sharpness: float = 1.5
    """Steepness of the contrast curve applied to the noise (large = hard edges)."""
    direction: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    """Unit vector of stripes, marble veins and the text lines' reading direction."""
    detail: float = 0.3
    """Standard deviation of the fine multiplicative grain (relative brightness)."""
    detail_scale: float = 0.05
    """Coarsest frequency of the grain, cycles per unit (its octaves go down to 1-unit periods)."""
    speckle: float = 0.0
    """Share of speckle lattice cells holding a speckle (0 = none)."""
    speckle_size: float = 6.0
    """Speckle lattice cell size, scene units."""
    text: float = 0.0
    """Opacity of the text-like glyph layer (0 = none)."""
    text_size: float = 10.0
    """Glyph height, scene units."""
    specular: float = 0.0
    """Blinn-Phong specular strength (view-dependent highlights)."""
    shininess: float = 20.0
    """Blinn-Phong exponent (large = small, sharp highlights)."""
    seed_offset: float = 0.0
    """Shift into the noise lattice, so that materials differ."""


def random_palette(rng: np.random.Generator, k: int, contrast: float) -> np.ndarray:
    """[k,3] colours, dark to bright, spanning ``contrast`` in luminance, with random hues."""
    lo = rng.uniform(0.03, max(0.031, 0.97 - contrast))
    lum = np.sort(np.concatenate([[lo, lo + contrast], rng.uniform(lo, lo + contrast, max(0, k - 2))]))
    sat = rng.uniform(0.0, 0.9) * rng.uniform(0.3, 1.0, k)
    hue = rng.uniform(-1.0, 1.0, (k, 3))
    hue -= hue.mean(axis=1, keepdims=True)
    colors = lum[:, None] * (1.0 + sat[:, None] * hue)
    return np.clip(colors, 0.01, 1.0)


def random_material(rng: np.random.Generator, kind: str | None = None, low_texture: bool = False,
                    vivid: bool = False, flat_share: float = 0.05) -> Material:
    """Sample a material with photo-like statistics. ``low_texture`` gives a nearly uniform surface
    (hard for matching), ``vivid`` a high-contrast pattern with extra speckle (more SIFT features:
    used for the demo photos). Otherwise ``flat_share`` of the draws are flat and 12 % muted (low
    contrast), as some real surfaces are."""
    if kind is None:
        if low_texture:
            kind = "flat"
        else:
            kind = str(rng.choice(KINDS[:-1], p=np.array(_KIND_P) / sum(_KIND_P)))
            if not vivid and rng.random() < flat_share:
                kind = "flat"
    muted = not vivid and kind != "flat" and rng.random() < 0.12
    contrast = rng.uniform(0.05, 0.15) if muted else rng.uniform(0.6, 0.9) if vivid else rng.uniform(0.35, 0.9)
    k = int(rng.integers(2, 6)) if kind in ("patches", "tiles", "noise") else 3
    colors = random_palette(rng, k, contrast)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    coarse_period = float(np.exp(rng.uniform(np.log(10.0), np.log(200.0))))
    flat = kind == "flat"
    return Material(
        kind=kind, colors=colors, scale=1.0 / coarse_period,
        octaves=int(np.ceil(np.log2(coarse_period / 1.0))) + 1,
        gain=float(rng.uniform(0.72, 0.97)),
        sharpness=float(np.exp(rng.uniform(np.log(1.5), np.log(12.0)))),
        direction=direction,
        detail=float(rng.uniform(0.01, 0.04) if flat else rng.uniform(0.12, 0.45)),
        detail_scale=float(1.0 / rng.uniform(16.0, 64.0)),
        speckle=0.0 if flat or rng.random() > (0.7 if vivid else 0.35) else float(rng.uniform(0.1, 0.6)),
        speckle_size=float(rng.uniform(3.0, 14.0)),
        text=0.0 if flat or rng.random() > 0.2 else float(rng.uniform(0.6, 1.0)),
        text_size=float(rng.uniform(5.0, 22.0)),
        specular=float(rng.uniform(0.1, 0.5)) if rng.random() < 0.45 else 0.0,
        shininess=float(np.exp(rng.uniform(np.log(8.0), np.log(150.0)))),
        seed_offset=float(rng.uniform(0, 1000)),
    )


def _ramp(colors: np.ndarray, t: np.ndarray, hard: bool = False) -> np.ndarray:
    """Palette [K,3] looked up at t [N] in [0,1] -> [N,3] (linear between entries, or nearest)."""
    x = np.clip(t, 0.0, 1.0) * (len(colors) - 1)
    if hard:
        return colors[np.rint(x).astype(np.int64)]
    i = np.minimum(np.floor(x).astype(np.int64), len(colors) - 2)
    f = (x - i)[:, None]
    return colors[i] * (1 - f) + colors[i + 1] * f


def _frame(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to each other, the first being ``direction``."""
    d1 = direction / np.linalg.norm(direction)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d1[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    d2 = np.cross(d1, helper)
    return d1, d2 / np.linalg.norm(d2)


def _base_pattern(m: Material, points: np.ndarray, table: np.ndarray, footprint: np.ndarray | None) -> np.ndarray:
    """Albedo [N,3] of the material's base pattern (before the overlays)."""
    c = m.colors
    off = m.seed_offset
    kind = m.kind
    if kind == "flat":
        return np.broadcast_to(c[len(c) // 2], (len(points), 3)).copy()
    if kind in ("noise", "patches", "cells"):
        z = fbm_signed(points, table, m.scale, m.octaves, m.gain, footprint, off)
        if kind == "noise":
            return _ramp(c, _sigmoid(m.sharpness * z))
        if kind == "patches":  # posterised noise: regions of one colour with sharp borders
            return _ramp(c, _sigmoid(1.2 * z), hard=True)
        return np.where((z > 0)[:, None], c[-1], c[0])
    if kind in ("stripes", "marble"):
        warp = fbm_signed(points, table, m.scale * 0.5, max(2, m.octaves - 1), m.gain, footprint, off + 5.0)
        freq = m.scale * (1.0 if kind == "stripes" else 0.6)
        phase = 2 * np.pi * freq * (points @ m.direction) + (0.8 if kind == "stripes" else 2.5) * warp
        wave = np.sin(phase) * octave_fade(freq, footprint)
        return _ramp(c, _sigmoid(m.sharpness * 1.5 * wave))
    if kind in ("tiles", "checker"):
        d1, d2 = _frame(m.direction)
        freq = m.scale * 4.0
        u, v = (points @ d1) * freq, (points @ d2) * freq * (2.0 if kind == "tiles" else 1.0)
        row = np.floor(v)
        if kind == "checker":
            t = ((np.floor(u) + row) % 2).astype(np.float32)
            fade = octave_fade(freq, footprint)
            return _ramp(c, 0.5 + (t - 0.5) * fade)
        u = u + 0.5 * (row % 2)  # running bond
        col = np.floor(u)
        cells = np.stack([col, row, np.full_like(col, 3.0)], 1)
        tile = _ramp(c[:-1], lattice_hash(cells, table))
        tile *= (0.85 + 0.3 * lattice_hash(cells + 11, table))[:, None]
        grout = ((u - col) < 0.07) | ((v - row) < 0.12)
        grout_w = (grout * np.broadcast_to(octave_fade(freq * 5, footprint), grout.shape))[:, None]
        return tile * (1 - grout_w) + c[-1] * grout_w
    if kind == "dots":
        freq = m.scale * 3.0
        q = (points @ _ROTATIONS[3]) * freq + off
        d = np.linalg.norm(q - np.floor(q) - 0.5, axis=1)
        dot = _sigmoid((0.3 - d) * 40.0) * octave_fade(freq * 2, footprint)
        return _ramp(c, 1.0 - dot)
    raise ValueError(f"unknown material kind {kind!r}; use one of {', '.join(KINDS)}")


def _speckle(m: Material, points: np.ndarray, table: np.ndarray, footprint: np.ndarray | None):
    """(alpha [N], colour [N,3]) of sparse round speckles, one at most per lattice cell."""
    q = (points @ _ROTATIONS[5]) / m.speckle_size + m.seed_offset
    cell = np.floor(q)
    present = lattice_hash(cell, table) < m.speckle
    centre = 0.3 + 0.4 * np.stack([lattice_hash(cell + [13, 0, 0], table), lattice_hash(cell + [0, 29, 0], table),
                                   lattice_hash(cell + [0, 0, 41], table)], 1)
    radius = 0.12 + 0.16 * lattice_hash(cell + [3, 5, 7], table)
    d = np.linalg.norm(q - cell - centre, axis=1)
    alpha = present * _sigmoid((radius - d) * 30.0)
    if footprint is not None:  # speckles below ~1 px average out to their mean colour
        alpha = alpha * np.clip(radius * m.speckle_size / np.maximum(footprint, 1e-9) - 0.3, 0.0, 1.0)
    colour = _ramp(m.colors, lattice_hash(cell + [17, 19, 23], table), hard=True)
    return alpha, colour


def _text(m: Material, points: np.ndarray, table: np.ndarray, footprint: np.ndarray | None):
    """(alpha [N], colour [N,3]) of rectangular labels filled with lines of 3x5-bitmap glyphs."""
    d1, d2 = _frame(m.direction)
    h = m.text_size
    a = (points @ d1) / (0.7 * h) + m.seed_offset
    b = (points @ d2) / (1.5 * h) + m.seed_offset
    col, row = np.floor(a), np.floor(b)
    block = np.stack([np.floor(col / 24), np.floor(row / 8), np.full_like(col, 5.0)], 1)
    in_label = (lattice_hash(block, table) < 0.45) & ((col % 24) >= 1) & ((col % 24) < 23) & ((row % 8) >= 1) & (
        (row % 8) < 7)
    fa, fb = a - col, b - row
    gx = np.floor((fa - 0.12) / 0.76 * 3)
    gy = np.floor((fb - 0.2) / 0.7 * 5)
    inside = (gx >= 0) & (gx < 3) & (gy >= 0) & (gy < 5)
    cell = np.stack([col, row, np.zeros_like(col)], 1)
    word = lattice_hash(cell, table) > 0.18  # spaces between words
    line = lattice_hash(np.stack([np.zeros_like(row), row, np.full_like(row, 7.0)], 1), table) > 0.2
    bit = lattice_hash(np.stack([col, row, 1 + np.clip(gx, 0, 2) + 3 * np.clip(gy, 0, 4)], 1), table) > 0.45
    ink = in_label & inside & word & line & bit
    paper_dark = lattice_hash(block + [0, 0, 1], table) < 0.3
    paper = np.where(paper_dark[:, None], m.colors[0], m.colors[-1])
    ink_colour = np.where(paper_dark[:, None], m.colors[-1], m.colors[0])
    strength = m.text
    if footprint is not None:  # glyph strokes (h / 5) under ~1 px blur into the label's grey
        fade = np.clip((h / 5) / np.maximum(footprint, 1e-9) - 0.5, 0.0, 1.0)
        mix = 0.35  # ink share of a label area seen from afar
        colour = np.where(ink[:, None], ink_colour, paper) * fade[:, None] + (
            paper * (1 - mix) + ink_colour * mix) * (1 - fade[:, None])
    else:
        colour = np.where(ink[:, None], ink_colour, paper)
    return in_label * strength, colour


def shade_albedo(material: Material, points: np.ndarray, table: np.ndarray,
                 footprint: np.ndarray | None = None) -> np.ndarray:
    """Albedo [N,3] in [0,1] of ``material`` at surface points [N,3] seen with pixel ``footprint`` [N]."""
    m = material
    rgb = _base_pattern(m, points, table, footprint).astype(np.float64)
    if m.text > 0:
        alpha, colour = _text(m, points, table, footprint)
        rgb = rgb * (1 - alpha[:, None]) + colour * alpha[:, None]
    if m.speckle > 0:
        alpha, colour = _speckle(m, points, table, footprint)
        rgb = rgb * (1 - alpha[:, None]) + colour * alpha[:, None]
    if m.detail > 0:
        octaves = int(np.ceil(np.log2(max(1.0 / m.detail_scale, 2.0)))) + 1  # down to 1-unit periods
        grain = fbm_signed(points, table, m.detail_scale, octaves, 0.85, footprint, m.seed_offset + 101.0)
        rgb = rgb * np.clip(1.0 + m.detail * grain, 0.2, 2.0)[:, None]
    return np.clip(rgb, 0.0, 1.0)


def sky_color(directions: np.ndarray, palette: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Background colour [N,3] of rays that hit nothing (a function of direction only, i.e. at infinity)."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    up = np.clip(d[:, 2] * 0.5 + 0.5, 0, 1)[:, None]
    clouds = fbm(d * 4.0 + 11.0, table, 4)[:, None]
    rgb = palette[0][None] * (1 - up) + palette[1][None] * up
    return np.clip(rgb * (0.75 + 0.5 * clouds), 0, 1)

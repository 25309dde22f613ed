"""Solid procedural textures: colour as a function of the 3D surface point, so every view of a
surface sees the same pattern (multi-view consistent by construction).

Shape key: N points. All functions are vectorised numpy on points [N,3] in scene units.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_TABLE_BITS = 16
KINDS = ("noise", "stripes", "checker", "cells", "marble", "flat", "dots")


def _hash3(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, table: np.ndarray) -> np.ndarray:
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)
    return table[h & ((1 << _TABLE_BITS) - 1)]


def value_noise(points: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Smooth lattice value noise in [0,1] at points [N,3] (one lattice cell = one unit) -> [N]."""
    base = np.floor(points)
    frac = points - base
    idx = base.astype(np.int64)
    s = frac * frac * (3.0 - 2.0 * frac)
    out = np.zeros(len(points), dtype=np.float64)
    for dx in (0, 1):
        wx = s[:, 0] if dx else 1.0 - s[:, 0]
        for dy in (0, 1):
            wy = s[:, 1] if dy else 1.0 - s[:, 1]
            for dz in (0, 1):
                wz = s[:, 2] if dz else 1.0 - s[:, 2]
                out += wx * wy * wz * _hash3(idx[:, 0] + dx, idx[:, 1] + dy, idx[:, 2] + dz, table)
    return out


def fbm(points: np.ndarray, table: np.ndarray, octaves: int = 4, lacunarity: float = 2.03,
        gain: float = 0.5) -> np.ndarray:
    """Fractal sum of value noise in [0,1] at points [N,3] -> [N]; octave 0 has unit lattice."""
    total = np.zeros(len(points))
    amp, norm, p = 1.0, 0.0, points
    for k in range(octaves):
        total += amp * value_noise(p + 17.31 * k, table)
        norm += amp
        amp *= gain
        p = p * lacunarity
    return total / norm


@dataclass
class Material:
    """Appearance of one surface: a pattern kind, its colours and scale, and shading constants."""

    kind: str
    colors: np.ndarray  # [3,3] RGB in [0,1]: two pattern colours and a detail colour
    scale: float  # pattern frequency, cycles per scene unit
    octaves: int = 4
    direction: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    detail: float = 0.3  # strength of the fine multi-scale noise overlay
    specular: float = 0.0
    shininess: float = 20.0
    seed_offset: float = 0.0


def random_material(rng: np.random.Generator, kind: str | None = None, low_texture: bool = False,
                    vivid: bool = False) -> Material:
    """Sample a material; ``low_texture`` gives a nearly uniform surface (hard for matching),
    ``vivid`` a high-contrast blob/noise pattern (easy for SIFT: used for the demo photos)."""
    if kind is None:
        if low_texture:
            kind = "flat"
        elif vivid:
            kind = str(rng.choice(["cells", "noise", "marble", "dots"], p=[0.5, 0.15, 0.2, 0.15]))
        else:
            kind = str(rng.choice(KINDS[:-2] + ("dots",), p=[.3, .14, .1, .16, .14, .16]))
    colors = rng.uniform(0.05, 0.95, size=(3, 3))
    if vivid:
        colors[0] = rng.uniform(0.02, 0.3, 3)
        colors[1] = rng.uniform(0.6, 1.0, 3)
    elif rng.random() < 0.3:  # muted, similar colours: low contrast texture
        colors[1] = np.clip(colors[0] + rng.normal(0, 0.12, 3), 0, 1)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return Material(
        kind=kind, colors=colors,
        scale=float(np.exp(rng.uniform(np.log(1 / 40), np.log(1 / 12)) if vivid
                           else rng.uniform(np.log(1 / 80), np.log(1 / 6)))),
        octaves=int(rng.integers(4, 6)) if vivid else int(rng.integers(2, 6)), direction=direction,
        detail=float(rng.uniform(0.02, 0.08) if kind == "flat" else rng.uniform(0.1, 0.2 if vivid else 0.5)),
        specular=float(rng.uniform(0, 0.25) if rng.random() < 0.5 else 0.0),
        shininess=float(rng.uniform(10, 60)), seed_offset=float(rng.uniform(0, 1000)),
    )


def shade_albedo(material: Material, points: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Albedo [N,3] in [0,1] of ``material`` at surface points [N,3]."""
    p = points * material.scale + material.seed_offset
    c0, c1, c2 = material.colors
    kind = material.kind
    if kind == "noise":
        t = fbm(p, table, material.octaves)
        t = np.clip((t - 0.5) * 2.2 + 0.5, 0, 1)
    elif kind == "stripes":
        warp = fbm(p * 0.5, table, 2)
        t = 0.5 + 0.5 * np.sin(2 * np.pi * (p @ material.direction) + 3.0 * warp)
    elif kind == "checker":
        t = (np.floor(p).astype(np.int64).sum(axis=1) % 2).astype(np.float64)
    elif kind == "cells":
        t = (fbm(p, table, material.octaves) > 0.5).astype(np.float64)
    elif kind == "marble":
        t = 0.5 + 0.5 * np.sin(6.0 * (p @ material.direction) + 8.0 * fbm(p * 0.7, table, material.octaves))
    elif kind == "dots":
        q = p - np.floor(p) - 0.5
        t = (np.linalg.norm(q, axis=1) < 0.3).astype(np.float64)
    else:  # flat
        t = np.zeros(len(points))
    rgb = c0[None] * (1 - t[:, None]) + c1[None] * t[:, None]
    if material.detail > 0:
        d = fbm(points * material.scale * 6.1 + 3.7, table, 3)
        rgb = rgb * (1 - material.detail) + material.detail * (d[:, None] * c2[None] * 2.0)
    return np.clip(rgb, 0.0, 1.0)


def sky_color(directions: np.ndarray, palette: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Background colour [N,3] of rays that hit nothing (a function of direction only, i.e. at infinity)."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    up = np.clip(d[:, 2] * 0.5 + 0.5, 0, 1)[:, None]
    clouds = fbm(d * 4.0 + 11.0, table, 4)[:, None]
    rgb = palette[0][None] * (1 - up) + palette[1][None] * up
    return np.clip(rgb * (0.75 + 0.5 * clouds), 0, 1)

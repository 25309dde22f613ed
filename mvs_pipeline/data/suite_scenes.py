"""Held-out benchmark scenes: rendered captures of named kinds with exact geometry, each a pure function
of ``(kind, seed)``, for ``bench/suite.py``.

Kinds (``KINDS``):

* ``object``: one to three objects on a small finite ground, nothing beyond it (the sky), an orbit;
* ``block``: box buildings and spheres on a street grid seen from above (rows of an aerial hemisphere);
* ``room``: a closed room with furniture, a walk along one wall looking across;
* ``facades``: a row of facades along a walk (the training walk layout);
* ``thin``: poles, planks and a fence on a ground, an orbit;
* ``weak``: objects and ground of flat or low-contrast materials, an orbit;
* ``repetitive``: periodic materials (tiles, checkers, stripes, dots) on boxes and ground, a hemisphere;
* ``exposure``: an object scene whose photos are exposed each for itself, with strong vignetting;
* ``jpeg``: a block scene written at JPEG quality 30-50.

Each scene is written like ``mvs-recon synth`` writes one (``synthetic.write_scene``: images/, cams/,
depths/ with exact z-depth, masks/, pair.txt, scene.json) plus ``gt_mesh.ply``, the whole true surface
as one triangle mesh, and ``gt_parts.json``, the triangle range of each part (``ground``, ``object``,
``thin``, ``building``, ``wall``), so that a point's distance to the truth is exact and can be told by
part. ``split(seed)`` is the half of the suite a seed belongs to: even seeds tune, odd seeds check.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..geometry.lookat import look_at
from ..io.atomic import write_text_atomic
from .camera_sim import sample_capture
from .render import Light, Scene
from .synthetic import (
    SynthConfig,
    _grid_mesh,
    _random_object,
    _rot_z,
    _smooth_field,
    _thin_object,
    build_scene,
    photograph,
    sample_cameras,
    write_scene,
)
from .textures import make_noise_table, random_material

KINDS = ("object", "block", "room", "facades", "thin", "weak", "repetitive", "exposure", "jpeg")
PERIODIC = ("tiles", "checker", "stripes", "dots")


@dataclass(frozen=True)
class SuiteRender:
    """Render settings shared by every scene of the suite."""

    views: int = 20
    """Photos per scene."""
    height: int = 360
    """Photo height in pixels."""
    width: int = 480
    """Photo width in pixels."""
    supersample: int = 2
    """Anti-aliasing rays per pixel side."""


def scene_name(kind: str, seed: int) -> str:
    return f"{kind}-{seed}"


def split(seed: int) -> str:
    """The half of the suite a seed belongs to: 'tune' (even) or 'check' (odd)."""
    return "tune" if seed % 2 == 0 else "check"


def _rng(kind: str, seed: int, stream: int = 0) -> np.random.Generator:
    if kind not in KINDS:
        raise ValueError(f"unknown suite kind {kind!r}; choose from {', '.join(KINDS)}")
    return np.random.default_rng(np.random.SeedSequence([zlib.crc32(kind.encode()), int(seed), stream]))


class _Builder:
    """A Scene with a label per mesh (its part)."""

    def __init__(self, rng: np.random.Generator):
        self.scene = Scene(noise_table=make_noise_table(rng))
        self.parts: list[str] = []

    def add(self, mesh, material, part: str, smooth: bool = False) -> None:
        self.scene.add(mesh, material, smooth=smooth)
        self.parts.append(part)


def _lights(rng: np.random.Generator, scene: Scene) -> None:
    for k in range(int(rng.integers(1, 3))):
        elev, az = rng.uniform(0.4, 1.3), rng.uniform(0, 2 * np.pi)
        direction = np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
        strength = rng.uniform(0.55, 0.85) if k == 0 else rng.uniform(0.15, 0.3)
        scene.lights.append(Light(direction=direction, intensity=strength * np.ones(3), shadows=k == 0))
    scene.ambient = float(rng.uniform(0.2, 0.35))
    scene.sky = np.clip(rng.uniform(0.3, 0.9, size=(2, 3)), 0, 1)


def _intrinsics(rng: np.random.Generator, views: int, r: SuiteRender, fov_deg: tuple[float, float]) -> np.ndarray:
    f = 0.5 * r.width / np.tan(np.deg2rad(rng.uniform(*fov_deg)) / 2)
    K = np.array([[f, 0, (r.width - 1) / 2], [0, f, (r.height - 1) / 2], [0, 0, 1.0]])
    return np.repeat(K[None], views, axis=0)


def _on_ground(mesh, x: float, y: float, lift: float = 0.0):
    lowest = float(np.asarray(mesh.vertices)[:, 2].min())
    return mesh.translate([x, y, -lowest + lift])


def _material(rng: np.random.Generator, kind: str | None = None, low: bool = False):
    if low:
        m = random_material(rng, kind="flat" if rng.random() < 0.5 else None)
        # low contrast: the palette pulled towards its mean
        m.colors = m.colors.mean(0, keepdims=True) + 0.12 * (m.colors - m.colors.mean(0, keepdims=True))
        m.detail = min(m.detail, 0.04)
        m.speckle = m.text = 0.0
        return m
    return random_material(rng, kind=kind, vivid=rng.random() < 0.3, flat_share=0.0)


def _orbit(rng, r: SuiteRender, radius: float, elevation: tuple[float, float] = (25, 45), step=(6, 9)):
    """Intrinsics and cam_from_world of an arc about the origin, neighbours ``step`` degrees apart."""
    elev = np.deg2rad(rng.uniform(*elevation))
    d = np.deg2rad(rng.uniform(*step)) / np.cos(elev)
    az = rng.uniform(0, 2 * np.pi) + d * np.arange(r.views) + rng.normal(0, 0.05 * d, r.views)
    centre = np.array([0.0, 0.0, rng.uniform(10, 40)])
    poses = [look_at(centre + radius * rng.uniform(0.97, 1.03)
                     * np.array([np.cos(elev) * np.cos(a), np.cos(elev) * np.sin(a), np.sin(elev)]),
                     centre + rng.normal(0, 10, 3), roll=rng.normal(0, 0.02)) for a in az]
    return _intrinsics(rng, r.views, r, (35, 50)), np.stack(poses)


def _objects(b: _Builder, rng, n: int, size: tuple[float, float], spread: float, low: bool = False,
             periodic: bool = False) -> None:
    placed = 0
    while placed < n:
        mesh, smooth, kind = _random_object(rng, rng.uniform(*size))
        if kind == "heightfield":  # a loose sheet, not an object standing on the ground
            continue
        placed += 1
        x, y = rng.uniform(-spread, spread, 2)
        mat = _material(rng, kind=str(rng.choice(PERIODIC)) if periodic else None, low=low and rng.random() < 0.8)
        b.add(_on_ground(mesh, x, y), mat, "object", smooth=smooth)


def _ground(b: _Builder, rng, half: float, low: bool = False, periodic: bool = False, bumpy: bool = False) -> None:
    heights = _smooth_field(rng, 40) * rng.uniform(3, 12) if bumpy else np.zeros((2, 2))
    mat = _material(rng, kind=str(rng.choice(PERIODIC)) if periodic else None, low=low)
    b.add(_grid_mesh(heights, 2 * half, 2 * half), mat, "ground", smooth=True)


def _build(kind: str, rng: np.random.Generator, r: SuiteRender):
    """(builder, K [V,3,3], cam_from_world [V,4,4]) of one scene of ``kind``."""
    import open3d as o3d

    G = o3d.geometry.TriangleMesh
    b = _Builder(rng)
    if kind in ("object", "exposure", "weak", "thin"):
        radius = rng.uniform(400, 700)
        Ks, poses = _orbit(rng, r, radius)
        low = kind == "weak"
        # a finite ground that ends inside the frames: beyond it the sky, no surface
        _ground(b, rng, radius * rng.uniform(0.3, 0.45), low=low, bumpy=rng.random() < 0.4)
        if kind == "thin":
            _objects(b, rng, 1, (0.15 * radius, 0.25 * radius), 0.1 * radius)
            for _ in range(int(rng.integers(4, 8))):
                mesh = _thin_object(rng, rng.uniform(0.2, 0.45) * radius)
                x, y = rng.uniform(-0.25, 0.25, 2) * radius
                b.add(_on_ground(mesh, x, y), _material(rng), "thin")
            # a fence: a row of posts and a rail
            post_h, n_posts = rng.uniform(0.1, 0.2) * radius, int(rng.integers(6, 11))
            ang = rng.uniform(0, np.pi)
            for k in np.linspace(-0.25, 0.25, n_posts) * radius:
                post = G.create_box(3.0, 3.0, post_h).translate([k, -0.2 * radius, 0])
                b.add(post.rotate(_rot_z(ang), center=np.zeros(3)), _material(rng), "thin")
            rail = G.create_box(0.5 * radius, 2.5, 4.0).translate([-0.25 * radius, -0.2 * radius, 0.8 * post_h])
            b.add(rail.rotate(_rot_z(ang), center=np.zeros(3)), _material(rng), "thin")
        else:
            _objects(b, rng, int(rng.integers(1, 4)), (0.15 * radius, 0.3 * radius), 0.12 * radius, low=low)
    elif kind in ("block", "jpeg", "repetitive"):
        radius = rng.uniform(600, 900)
        periodic = kind == "repetitive"
        half = radius * rng.uniform(0.35, 0.45)
        _ground(b, rng, half, periodic=periodic)
        # a grid of blocks separated by streets; each block one box building, some spheres
        n = 3
        cell = 2 * 0.8 * half / n
        street = cell * rng.uniform(0.25, 0.4)
        for i in range(n):
            for j in range(n):
                x, y = -0.8 * half + (i + 0.5) * cell, -0.8 * half + (j + 0.5) * cell
                if rng.random() < 0.2:
                    s = rng.uniform(0.2, 0.35) * cell
                    b.add(_on_ground(G.create_sphere(s, resolution=32), 0, 0).translate([x, y, 0]),
                          _material(rng, kind=str(rng.choice(PERIODIC)) if periodic else None), "object",
                          smooth=True)
                    continue
                e = np.array([cell - street, cell - street, 0.0]) * rng.uniform(0.7, 1.0, 3)
                e[2] = rng.uniform(0.15, 0.6) * cell * 2
                box = G.create_box(*e).translate([x - e[0] / 2, y - e[1] / 2, 0])
                b.add(box, _material(rng, kind=str(rng.choice(PERIODIC)) if periodic else None), "building")
        if periodic:
            Ks, poses = _orbit(rng, r, radius, elevation=(35, 55))
        else:
            # two rows of an aerial arc
            rows = [r.views // 2, r.views - r.views // 2]
            sub = replace(r, views=rows[0])
            K0, P0 = _orbit(rng, sub, radius, elevation=(40, 45), step=(6, 8))
            _, P1 = _orbit(rng, replace(r, views=rows[1]), radius, elevation=(50, 55), step=(7, 9))
            # the second row starts where the first did (same side of the block)
            az0 = np.arctan2(*(-P0[0][:3, :3].T @ P0[0][:3, 3])[[1, 0]])
            az1 = np.arctan2(*(-P1[0][:3, :3].T @ P1[0][:3, 3])[[1, 0]])
            Rz = np.eye(4)
            Rz[:3, :3] = _rot_z(az1 - az0)
            # one camera for the whole capture: SfM shares the intrinsics of photos of one size
            Ks, poses = np.concatenate([K0, K0[:1].repeat(rows[1], 0)]), np.concatenate([P0, P1 @ Rz])
    elif kind == "room":
        w, d, h = rng.uniform(1400, 2000), rng.uniform(1000, 1400), rng.uniform(500, 700)
        room = G.create_box(w, d, h).translate([-w / 2, -d / 2, -1.0])
        b.add(room, _material(rng), "wall")
        floor = _grid_mesh(np.zeros((2, 2)), w - 2, d - 2)
        b.add(floor, _material(rng), "ground")
        for _ in range(int(rng.integers(4, 8))):  # furniture along the far wall and the sides
            e = np.array([rng.uniform(100, 300), rng.uniform(80, 250), rng.uniform(80, 350)])
            x = rng.uniform(-w / 2 + e[0], w / 2 - e[0])
            y = rng.uniform(0.0, d / 2 - e[1] / 2 - 5)
            b.add(G.create_box(*e).translate([x - e[0] / 2, y - e[1] / 2, 0]), _material(rng), "object")
        _objects(b, rng, 2, (100, 200), 0.25 * d)
        # the walk: along the near wall, looking across the room
        step = 0.7 * d * np.tan(np.deg2rad(rng.uniform(3, 5)))
        eyes = np.array([[(i - (r.views - 1) / 2) * step, -d / 2 + rng.uniform(80, 150), rng.uniform(150, 300)]
                         for i in range(r.views)])
        poses = np.stack([look_at(e + rng.normal(0, 3, 3), e + np.array([rng.normal(0, 30), d, -rng.uniform(60, 160)]),
                                  roll=rng.normal(0, 0.02)) for e in eyes])
        Ks = _intrinsics(rng, r.views, r, (55, 65))
    elif kind == "facades":
        Ks, poses = sample_cameras(rng, "walk", r.views, r.height, r.width)
        Ks = Ks[:1].repeat(r.views, 0)  # one camera, as SfM assumes for photos of one size
        centres = np.stack([-p[:3, :3].T @ p[:3, 3] for p in poses])
        scene, _ = build_scene(rng, "walk", 1.0, centres)
        b.scene = scene
        b.parts = ["ground"] + ["object"] * (len(scene.meshes) - 1)
        return b, Ks, poses
    _lights(rng, b.scene)
    if kind == "room":  # a closed box: sunlight with shadows would leave only the ambient term inside
        for light in b.scene.lights:
            light.shadows = False
    return b, Ks, poses


def _capture(kind: str, rng: np.random.Generator):
    look = sample_capture(rng, 1.0, 95)
    if kind == "exposure":
        look = replace(look, adaptation=1.0, exposure_jitter=0.3, vignetting=float(rng.uniform(0.45, 0.6)))
    elif kind == "jpeg":
        look = replace(look, jpeg_quality=int(rng.integers(36, 51)))
    else:
        look = replace(look, jpeg_quality=int(rng.integers(88, 96)))
    return look


def render_suite_scene(kind: str, seed: int, render: SuiteRender = SuiteRender()) -> dict:
    """Render the scene ``(kind, seed)`` in memory: what ``synthetic.write_scene`` takes (images, depths,
    K, cam_from_world, pairs, ranges, jpeg_quality, info) plus ``mesh`` (the true surface, one
    open3d TriangleMesh) and ``parts`` ({part: [[first, end), ...] triangle ranges})."""
    rng = _rng(kind, seed)
    b, Ks, poses = _build(kind, rng, render)
    photo_rng = _rng(kind, seed, 1)
    look = _capture(kind, photo_rng)
    shot = photograph(b.scene, Ks, poses, look, photo_rng, rng, render.height, render.width, render.supersample, 10)
    depths, qualities = shot["depths"], shot["jpeg_quality"]
    mesh, parts = _merge(b)
    info = {"kind": kind, "seed": int(seed), "split": split(seed), "views": render.views,
            "height": render.height, "width": render.width, "parts": sorted(parts),
            "valid_fraction": [float((d > 0).mean()) for d in depths], "jpeg_quality": qualities,
            "capture": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(look).items()}}
    return {"images": shot["images"], "depths": depths, "K": Ks, "cam_from_world": poses, "pairs": shot["pairs"],
            "ranges": [(lo, hi) for lo, hi, _ in shot["ranges"]], "jpeg_quality": qualities, "info": info,
            "mesh": mesh, "parts": parts}


def _merge(b: _Builder):
    import open3d as o3d

    verts, tris, parts, n_v, n_t = [], [], {}, 0, 0
    for mesh, part in zip(b.scene.meshes, b.parts, strict=True):
        v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        verts.append(v)
        tris.append(t + n_v)
        parts.setdefault(part, []).append([n_t, n_t + len(t)])
        n_v, n_t = n_v + len(v), n_t + len(t)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.concatenate(verts)),
                                     o3d.utility.Vector3iVector(np.concatenate(tris)))
    return mesh, parts


def write_suite_scene(scene_dir: Path, data: dict, render: SuiteRender = SuiteRender()) -> None:
    """Write a rendered suite scene: the MVSNet layout with GT depth, ``gt_mesh.ply``, ``gt_parts.json``;
    ``scene.json`` (written last) marks it complete."""
    import open3d as o3d

    scene_dir = Path(scene_dir)
    scene_dir.mkdir(parents=True, exist_ok=True)
    o3d.io.write_triangle_mesh(str(scene_dir / "gt_mesh.ply"), data["mesh"])
    write_text_atomic(scene_dir / "gt_parts.json", json.dumps(data["parts"]))
    cfg = SynthConfig(height=render.height, width=render.width, views=render.views,
                      supersample=render.supersample, num_sources=10)
    write_scene(scene_dir, data, cfg)


def part_of_triangles(parts: dict[str, list[list[int]]], triangle_ids: np.ndarray) -> np.ndarray:
    """The part name [N] of each triangle id [N] of ``gt_mesh.ply`` (``gt_parts.json`` ranges)."""
    out = np.full(len(triangle_ids), "", dtype=object)
    for name, ranges in parts.items():
        for lo, hi in ranges:
            out[(triangle_ids >= lo) & (triangle_ids < hi)] = name
    return out

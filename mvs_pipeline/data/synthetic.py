"""Procedural multi-view training scenes with exact ground truth, written in the MVSNet layout.

Each scene (deterministic from ``(seed, index)``) is a random arrangement of boxes, spheres,
deformed blobs, height fields, thin poles/planks and rings on a ground plane, with occluders and an
open, walled or enclosed background; every surface has a solid procedural material. Cameras follow
an object orbit, a hemisphere or a forward-facing walk. Per scene folder::

    images/00000000.jpg   cams/00000000_cam.txt   depths/00000000.npy (float32 z, 0 = invalid)
    masks/00000000.png    pair.txt (10 sources scored by overlap and angle)   scene.json (written last)

Units are millimetre-like (objects 50-400 across, cameras 250-1200 away), as in DTU, so the
"1 and 3 depth units" thresholds of e1/e3 mean what they mean there.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..geometry.lookat import look_at
from ..io.atomic import atomic_path, save_npy_atomic, write_text_atomic
from ..io.mvsnet import MVSNetCam, write_cam_txt, write_pair_txt
from ..log import logger, progress
from .render import Light, Renderer, Scene, render_view
from .textures import Material, random_material

LAYOUTS = ("orbit", "hemisphere", "walk")
DEPTH_NUM = 192


@dataclass
class SynthConfig:
    """Options of ``mvs-recon synth``."""

    height: int = 256
    """Image height in pixels."""
    width: int = 320
    """Image width in pixels."""
    views: int = 16
    """Views per scene."""
    supersample: int = 2
    """Anti-aliasing: supersample x supersample colour rays per pixel."""
    image_format: str = "jpg"
    """'jpg' or 'png'."""
    jpeg_quality: int = 95
    """JPEG quality when image_format is jpg."""
    num_sources: int = 10
    """Source views listed per reference in pair.txt."""
    layout: str = "any"
    """Camera layout: 'orbit', 'hemisphere', 'walk' or 'any' (random per scene)."""
    richness: float = 1.0
    """Scales the share of strongly textured materials (1 = training mix; >1 = fewer flat surfaces)."""
    orbit_span: float = 0.0
    """Orbit arc in degrees (0 = random 120-360)."""
    orbit_elevation: float = 0.0
    """Orbit elevation in degrees (0 = random 12-45)."""


# --------------------------------------------------------------------------- geometry


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _grid_mesh(heights: np.ndarray, size_x: float, size_y: float):
    import open3d as o3d

    ny, nx = heights.shape
    xs = np.linspace(-size_x / 2, size_x / 2, nx)
    ys = np.linspace(-size_y / 2, size_y / 2, ny)
    X, Y = np.meshgrid(xs, ys)
    verts = np.stack([X, Y, heights], axis=-1).reshape(-1, 3)
    i = np.arange((ny - 1) * (nx - 1))
    r, c = i // (nx - 1), i % (nx - 1)
    a = r * nx + c
    tris = np.concatenate([np.stack([a, a + 1, a + nx], 1), np.stack([a + 1, a + nx + 1, a + nx], 1)])
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(tris))


def _smooth_field(rng: np.random.Generator, n: int, octaves: int = 3) -> np.ndarray:
    field = np.zeros((n, n))
    for k in range(octaves):
        m = 2 + 2 ** (k + 1)
        coarse = rng.normal(size=(m, m)) / (k + 1)
        field += cv2.resize(coarse, (n, n), interpolation=cv2.INTER_CUBIC)
    return field / max(np.abs(field).max(), 1e-9)


def _random_object(rng: np.random.Generator, size: float):
    """(mesh, smooth_normals, kind) of one object roughly ``size`` across, centred at the origin."""
    import open3d as o3d

    G = o3d.geometry.TriangleMesh
    kind = str(rng.choice(["box", "sphere", "blob", "cylinder", "torus", "cone", "heightfield", "blob"]))
    if kind == "box":
        e = size * rng.uniform(0.3, 1.0, 3)
        mesh = G.create_box(*e).translate(-e / 2)
        smooth = False
    elif kind == "sphere":
        mesh, smooth = G.create_sphere(size / 2, resolution=40), True
    elif kind == "cylinder":
        mesh, smooth = G.create_cylinder(size * rng.uniform(0.15, 0.45), size, resolution=48), False
    elif kind == "cone":
        mesh, smooth = G.create_cone(size * rng.uniform(0.2, 0.5), size, resolution=48), False
        mesh.translate([0, 0, -size / 2])
    elif kind == "torus":
        mesh = G.create_torus(size * 0.35, size * rng.uniform(0.06, 0.15), radial_resolution=48,
                              tubular_resolution=24)
        smooth = True
    elif kind == "heightfield":
        n = 48
        mesh = _grid_mesh(_smooth_field(rng, n) * size * rng.uniform(0.1, 0.35), size * 1.6, size * 1.6)
        smooth = True
    else:  # blob: sphere displaced along its normals by smooth noise
        mesh = G.create_sphere(size / 2, resolution=48)
        v = np.asarray(mesh.vertices)
        d = v / np.linalg.norm(v, axis=1, keepdims=True)
        disp = np.zeros(len(v))
        for _ in range(int(rng.integers(3, 7))):
            c = rng.normal(size=3)
            c /= np.linalg.norm(c)
            disp += rng.uniform(-0.25, 0.35) * np.exp(-((d @ c - 1) ** 2) / rng.uniform(0.05, 0.6))
        mesh.vertices = o3d.utility.Vector3dVector(v * (1 + disp)[:, None])
        smooth = True
    mesh.rotate(_rotation(rng) if kind in ("box", "blob", "torus") else _rot_z(rng.uniform(0, 6.3)),
                center=np.zeros(3))
    return mesh, smooth, kind


def _thin_object(rng: np.random.Generator, size: float):
    import open3d as o3d

    G = o3d.geometry.TriangleMesh
    if rng.random() < 0.5:
        mesh = G.create_cylinder(rng.uniform(1.5, 6.0), size * rng.uniform(0.8, 2.0), resolution=16)
    else:
        e = np.array([rng.uniform(2, 8), size * rng.uniform(0.6, 1.6), rng.uniform(8, 30)])
        mesh = G.create_box(*e).translate(-e / 2)
    mesh.rotate(_rotation(rng), center=np.zeros(3))
    return mesh


def _lowest_z(mesh) -> float:
    return float(np.asarray(mesh.vertices)[:, 2].min())


def _material(rng: np.random.Generator, richness: float) -> Material:
    vivid = richness > 1 and rng.random() < 1 - 1 / richness
    return random_material(rng, low_texture=rng.random() < 0.12 / max(richness, 1e-3), vivid=vivid)


def build_scene(rng: np.random.Generator, layout: str, richness: float = 1.0) -> tuple[Scene, dict]:
    """A random scene for ``layout`` and a description of what is in it."""
    import open3d as o3d

    G = o3d.geometry.TriangleMesh
    scene = Scene(noise_table=rng.random(1 << 16))
    info: dict = {"layout": layout, "objects": []}
    walk = layout == "walk"
    # ground
    half = rng.uniform(700, 1600)
    if rng.random() < 0.35:
        ground = _grid_mesh(_smooth_field(rng, 40) * rng.uniform(5, 40), 2 * half, 2 * half)
    else:
        ground = _grid_mesh(np.zeros((2, 2)), 2 * half, 2 * half)
    scene.add(ground, _material(rng, richness), smooth=True)
    # objects in the working volume (around the origin; in front of the walk cameras for 'walk')
    n_obj = int(rng.integers(3, 9))
    spread = rng.uniform(120, 260) if not walk else rng.uniform(300, 700)
    for _ in range(n_obj):
        size = rng.uniform(50, 220) if not walk else rng.uniform(80, 350)
        mesh, smooth, kind = _random_object(rng, size)
        x, y = rng.uniform(-spread, spread, 2)
        if walk:
            y = rng.uniform(150, 1200)
        lift = 0.0 if rng.random() < 0.8 else rng.uniform(20, 150)
        mesh.translate([x, y, -_lowest_z(mesh) + lift - rng.uniform(0, 0.1) * size])
        scene.add(mesh, _material(rng, richness), smooth=smooth)
        info["objects"].append(kind)
    for _ in range(int(rng.integers(0, 4))):
        mesh = _thin_object(rng, rng.uniform(80, 250))
        x, y = rng.uniform(-spread, spread, 2) if not walk else (rng.uniform(-600, 600), rng.uniform(150, 900))
        mesh.translate([x, y, -_lowest_z(mesh)])
        scene.add(mesh, _material(rng, richness))
        info["objects"].append("thin")
    # background: open sky, a few backdrop walls, or a closed room
    bg = str(rng.choice(["open", "walls", "room"], p=[0.35, 0.45, 0.2]))
    info["background"] = bg
    if bg == "walls" or walk:
        for _ in range(int(rng.integers(1, 4))):
            ang = rng.uniform(0, 2 * np.pi) if not walk else np.pi / 2 + rng.uniform(-0.4, 0.4)
            dist = rng.uniform(0.6, 0.95) * half if not walk else rng.uniform(1300, 1600)
            e = np.array([rng.uniform(600, 2000), 20.0, rng.uniform(300, 900)])
            wall = G.create_box(*e).translate([-e[0] / 2, -e[1] / 2, 0])
            wall.rotate(_rot_z(ang - np.pi / 2), center=np.zeros(3))
            wall.translate([dist * np.cos(ang), dist * np.sin(ang), 0])
            scene.add(wall, _material(rng, richness))
    elif bg == "room":
        e = np.array([2 * half, 2 * half, rng.uniform(600, 1200)])
        room = G.create_box(*e).translate([-half, -half, -1.0])
        scene.add(room, _material(rng, richness))
    # lights: a key light with shadows plus fill lights
    for k in range(int(rng.integers(1, 4))):
        elev = rng.uniform(0.3, 1.3)
        az = rng.uniform(0, 2 * np.pi)
        direction = np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
        strength = rng.uniform(0.5, 0.9) if k == 0 else rng.uniform(0.1, 0.35)
        tint = np.clip(1 + rng.normal(0, 0.08, 3), 0.7, 1.2)
        scene.lights.append(Light(direction=direction, intensity=strength * tint, shadows=k == 0))
    scene.ambient = float(rng.uniform(0.15, 0.4))
    scene.sky = np.clip(rng.uniform(0.2, 0.95, size=(2, 3)), 0, 1)
    return scene, info


# --------------------------------------------------------------------------- cameras


def sample_cameras(rng: np.random.Generator, layout: str, views: int, height: int, width: int,
                   orbit_span: float = 0.0, orbit_elevation: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics [V,3,3] and cam_from_world [V,4,4] for a capture ``layout``."""
    fov_x = np.deg2rad(rng.uniform(40, 65))
    f = 0.5 * width / np.tan(fov_x / 2)
    Ks, poses = [], []
    if layout == "walk":
        start = np.array([rng.uniform(-200, 200), rng.uniform(-700, -300), rng.uniform(60, 250)])
        step = rng.uniform(15, 50)
        heading = np.array([1.0, rng.uniform(-0.3, 0.3), 0.0])
        heading /= np.linalg.norm(heading)
        forward = rng.uniform(0, 0.6)  # part of the motion along the view direction
        for i in range(views):
            eye = start + i * step * (heading * (1 - forward) + np.array([0, forward, 0])) + rng.normal(0, 3, 3)
            target = eye + np.array([rng.normal(0, 60), 1000.0, rng.uniform(-250, 0)])
            poses.append(look_at(eye, target, roll=rng.normal(0, 0.02)))
    else:
        radius = rng.uniform(450, 900)
        centre = np.array([rng.normal(0, 20), rng.normal(0, 20), rng.uniform(30, 90)])
        if layout == "orbit":
            elev0 = np.deg2rad(rng.uniform(12, 45))
            if orbit_elevation > 0:
                elev0 = np.deg2rad(orbit_elevation)
            span = np.deg2rad(rng.uniform(120, 360))
            if orbit_span > 0:
                span = np.deg2rad(orbit_span)
            az0 = rng.uniform(0, 2 * np.pi)
            n = views if span < np.deg2rad(359) else views + 1
            az = az0 + np.linspace(0, span, n)[:views] + rng.normal(0, 0.02, views)
            elev = elev0 + rng.normal(0, 0.04, views)
        else:  # hemisphere: scattered over a spherical cap, ordered by azimuth
            az = np.sort(rng.uniform(0, 2 * np.pi, views))
            elev = np.deg2rad(rng.uniform(12, 70, views))
        for a, e in zip(az, elev, strict=True):
            r = radius * rng.uniform(0.9, 1.1)
            eye = centre + r * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            poses.append(look_at(eye, centre + rng.normal(0, 25, 3), roll=rng.normal(0, 0.03)))
    for _ in range(views):
        fx = f * rng.uniform(0.97, 1.03)
        Ks.append(np.array([[fx, 0, (width - 1) / 2 + rng.normal(0, 2)],
                            [0, fx * rng.uniform(0.995, 1.005), (height - 1) / 2 + rng.normal(0, 2)],
                            [0, 0, 1]]))
    return np.stack(Ks), np.stack(poses)


# --------------------------------------------------------------------------- view pairs


def score_pairs(Ks: np.ndarray, poses: np.ndarray, depths: np.ndarray, num_sources: int = 10,
                samples: int = 1500, seed: int = 0) -> dict[int, list[tuple[int, float]]]:
    """MVSNet-style view scores from GT: sum over sampled reference pixels that are visible in the
    source (reprojected depth agrees within 1 %) of the angle prior exp(-(a - 5deg)^2 / 2 s^2)
    (s = 1deg below 5deg, 10deg above)."""
    rng = np.random.default_rng(seed)
    V, H, W = depths.shape
    centres = np.stack([-p[:3, :3].T @ p[:3, 3] for p in poses])
    pairs: dict[int, list[tuple[int, float]]] = {}
    for i in range(V):
        vv, uu = np.nonzero(depths[i] > 0)
        if len(vv) == 0:
            pairs[i] = []
            continue
        pick = rng.choice(len(vv), size=min(samples, len(vv)), replace=False)
        u, v = uu[pick].astype(np.float64), vv[pick].astype(np.float64)
        z = depths[i][vv[pick], uu[pick]].astype(np.float64)
        cam = (np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(Ks[i]).T) * z[:, None]
        R, t = poses[i][:3, :3], poses[i][:3, 3]
        world = (cam - t) @ R  # R^T (x - t)
        scores = []
        for j in range(V):
            if j == i:
                continue
            pc = world @ poses[j][:3, :3].T + poses[j][:3, 3]
            zj = pc[:, 2]
            uvj = pc @ Ks[j].T
            with np.errstate(divide="ignore", invalid="ignore"):
                uj = np.rint(uvj[:, 0] / zj).astype(np.int64, copy=False)
                vj = np.rint(uvj[:, 1] / zj).astype(np.int64, copy=False)
            inside = (zj > 0) & (uj >= 0) & (uj < W) & (vj >= 0) & (vj < H)
            vis = np.zeros(len(z), dtype=bool)
            dj = depths[j][vj[inside], uj[inside]]
            vis[inside] = (dj > 0) & (np.abs(dj - zj[inside]) < 0.01 * zj[inside])
            if not vis.any():
                continue
            a = centres[i] - world[vis]
            b = centres[j] - world[vis]
            cosang = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
            ang = np.rad2deg(np.arccos(np.clip(cosang, -1, 1)))
            sigma = np.where(ang <= 5.0, 1.0, 10.0)
            score = float(np.exp(-((ang - 5.0) ** 2) / (2 * sigma ** 2)).sum())
            if score > 0:
                scores.append((j, score))
        scores.sort(key=lambda s: -s[1])
        pairs[i] = scores[:num_sources]
    return pairs


# --------------------------------------------------------------------------- writing


def scene_seed(seed: int, index: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), int(index)])


def render_scene(index: int, seed: int, cfg: SynthConfig) -> dict:
    """Render scene ``index`` of the set ``seed`` in memory: images, depths, K, poses, pairs, info."""
    rng = np.random.default_rng(scene_seed(seed, index))
    layout = cfg.layout if cfg.layout != "any" else str(rng.choice(LAYOUTS, p=[0.45, 0.35, 0.2]))
    scene, info = build_scene(rng, layout, cfg.richness)
    Ks, poses = sample_cameras(rng, layout, cfg.views, cfg.height, cfg.width, cfg.orbit_span,
                                 cfg.orbit_elevation)
    renderer = Renderer(scene)
    images, depths = [], []
    for K, pose in zip(Ks, poses, strict=True):
        r = render_view(renderer, K, pose, cfg.height, cfg.width, cfg.supersample)
        images.append(r.image)
        depths.append(r.depth)
    depths_arr = np.stack(depths)
    pairs = score_pairs(Ks, poses, depths_arr, cfg.num_sources, seed=int(rng.integers(1 << 31)))
    info.update(seed=int(seed), index=int(index), views=cfg.views, height=cfg.height, width=cfg.width,
                valid_fraction=[float((d > 0).mean()) for d in depths])
    return {"images": images, "depths": depths_arr, "K": Ks, "cam_from_world": poses, "pairs": pairs,
            "info": info}


def write_scene(scene_dir: Path, data: dict, cfg: SynthConfig) -> None:
    """Write one rendered scene in the MVSNet layout; ``scene.json`` last marks it complete."""
    for sub in ("images", "cams", "depths", "masks"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    ext = ".jpg" if cfg.image_format == "jpg" else ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality] if ext == ".jpg" else []
    for i, (image, depth) in enumerate(zip(data["images"], data["depths"], strict=True)):
        name = f"{i:08d}"
        with atomic_path(scene_dir / "images" / f"{name}{ext}", suffix=ext) as tmp:
            cv2.imwrite(str(tmp), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params)
        with atomic_path(scene_dir / "masks" / f"{name}.png", suffix=".png") as tmp:
            cv2.imwrite(str(tmp), ((depth > 0) * 255).astype(np.uint8))
        save_npy_atomic(scene_dir / "depths" / f"{name}.npy", depth.astype(np.float32))
        valid = depth[depth > 0]
        if len(valid):
            dmin, dmax = float(valid.min()) * 0.99, float(valid.max()) * 1.01
        else:
            dmin, dmax = 100.0, 1000.0
        write_cam_txt(scene_dir / "cams" / f"{name}_cam.txt",
                      MVSNetCam(data["K"][i], data["cam_from_world"][i], dmin, (dmax - dmin) / (DEPTH_NUM - 1),
                                DEPTH_NUM, dmax))
    write_pair_txt(scene_dir / "pair.txt", data["pairs"])
    write_text_atomic(scene_dir / "scene.json", json.dumps({**data["info"], "config": asdict(cfg)}, indent=1))


def scene_dir_name(index: int) -> str:
    return f"scene_{index:05d}"


def generate(outdir: Path, scenes: int, seed: int, cfg: SynthConfig, start: int = 0) -> dict:
    """Render scenes ``start .. start+scenes-1`` of set ``seed`` into ``outdir`` (skips finished ones)."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    done = rendered = 0
    for index in progress(range(start, start + scenes), desc="synth", total=scenes, unit="scene"):
        scene_dir = outdir / scene_dir_name(index)
        if (scene_dir / "scene.json").exists():
            done += 1
            continue
        write_scene(scene_dir, render_scene(index, seed, cfg), cfg)
        rendered += 1
    wall = time.perf_counter() - t0
    views_per_min = rendered * cfg.views / wall * 60 if rendered and wall > 0 else 0.0
    logger.info("synth: %d scenes rendered, %d already present, %.1f s (%.0f views/min) in %s",
                rendered, done, wall, views_per_min, outdir)
    return {"rendered": rendered, "skipped": done, "wall_s": wall, "views_per_min": views_per_min}

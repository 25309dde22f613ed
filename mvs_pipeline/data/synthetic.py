"""Procedural multi-view training scenes with exact ground truth, written in the MVSNet layout.

Each scene (deterministic from ``(seed, index)``) is a random arrangement of boxes, spheres,
deformed blobs, height fields, thin poles/planks and rings on a ground plane, with occluders and an
open, walled or enclosed background; every surface has a solid procedural material with photo-like
statistics (textures.py). Cameras are rigs like real captures: an object orbit (neighbours 5-9
degrees apart), a DTU-like hemisphere of rows (6-13 degrees), or a forward-facing walk with 2.5-6
degrees per frame, so that the best sources are 5-15 degrees from the reference. Photos go through
a simple camera model (photometric.py: auto-exposure, white balance, vignetting, blur, sensor
noise, per-view JPEG quality). Per scene folder::

    images/00000000.jpg   cams/00000000_cam.txt   depths/00000000.npy (float32 z, 0 = invalid)
    masks/00000000.png    pair.txt (10 sources scored by overlap and angle)   scene.json (written last)

The depth range in each cam file is what the views stage would compute from sparse points: the
1st-99th percentile of the depths of sampled reference pixels seen by at least one other view,
widened by 10 % of the span (views.depth_range), not the GT min/max.

Units are millimetre-like (objects 35-240 across, cameras 350-800 from the object, walks 700-1300
from the scene), as in DTU, so the "1 and 3 depth units" thresholds of e1/e3 mean what they mean
there.
"""

from __future__ import annotations

import copy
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
from ..runtime.process import single_thread_blas
from ..stages.views import ViewsConfig, depth_range
from .camera_sim import auto_exposures, develop, median_luminance, sample_capture, sample_view
from .render import Light, Renderer, Scene, render_view
from .textures import Material, make_noise_table, random_material

LAYOUTS = ("orbit", "hemisphere", "walk")
DEPTH_NUM = 192


@dataclass
class SynthConfig:
    """Options of ``mvs-recon synth``."""

    height: int = 256
    """Image height in pixels."""
    width: int = 320
    """Image width in pixels."""
    views: int = 24
    """Views per scene."""
    supersample: int = 2
    """Anti-aliasing: supersample x supersample colour rays per pixel."""
    image_format: str = "jpg"
    """'jpg' or 'png'."""
    jpeg_quality: int = 95
    """Highest JPEG quality when image_format is jpg (each capture and view draws a lower one when
    ``photometric`` > 0)."""
    num_sources: int = 10
    """Source views listed per reference in pair.txt."""
    layout: str = "any"
    """Camera layout: 'orbit', 'hemisphere', 'walk' or 'any' (random per scene)."""
    richness: float = 1.0
    """Scales the share of strongly textured materials (1 = training mix; >1 = fewer flat surfaces)."""
    orbit_span: float = 0.0
    """Orbit arc in degrees (0 = neighbours a random 5-9 degrees apart, capped at a full circle)."""
    orbit_elevation: float = 0.0
    """Orbit elevation in degrees (0 = random 25-55)."""
    photometric: float = 1.0
    """Strength of the camera effects (exposure and white-balance changes, vignetting, blur, noise,
    lower JPEG quality); 0 = an ideal camera with auto-exposure only."""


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
    return random_material(rng, vivid=vivid, flat_share=0.05 / max(richness, 1e-3))


def build_scene(rng: np.random.Generator, layout: str, richness: float = 1.0,
                centres: np.ndarray | None = None) -> tuple[Scene, dict]:
    """A random scene for ``layout`` and a description of what is in it. ``centres`` [V,3] are the
    camera centres of the rig (:func:`sample_cameras`): walks put their objects along the path,
    orbits size their ground and walls to the orbit radius."""
    import open3d as o3d

    G = o3d.geometry.TriangleMesh
    scene = Scene(noise_table=make_noise_table(rng))
    info: dict = {"layout": layout, "objects": []}
    walk = layout == "walk"
    if centres is None:
        centres = np.array([[600.0, 0, 300], [-600.0, 0, 300]]) if not walk else np.array([[0.0, -1000, 150]])
    if walk:
        dist = float(-centres[:, 1].mean())  # the path runs along x at y = -dist, looking along +y
        x_lo, x_hi = float(centres[:, 0].min()) - 250, float(centres[:, 0].max()) + 250
        ground_centre = np.array([(x_lo + x_hi) / 2, 0.0, 0.0])
        half = max((x_hi - x_lo) / 2 + 600, 1.8 * dist)
        bg = "walls"
        clearance = 150.0
    else:
        radius = float(np.median(np.linalg.norm(centres, axis=1)))
        reach = float(np.linalg.norm(centres[:, :2], axis=1).max())
        ground_centre = np.zeros(3)
        bg = str(rng.choice(["open", "walls", "room"], p=[0.45, 0.4, 0.15]))
        wall_dist = reach * rng.uniform(1.05, 1.3) + 30  # behind the cameras, never between them and the objects
        # open: a table-like ground that ends under the cameras (DTU-like near background)
        half = wall_dist + 50 if bg != "open" else radius * rng.uniform(0.5, 1.0)
        clearance = 0.08 * radius
    info["background"] = bg
    if rng.random() < 0.35:
        ground = _grid_mesh(_smooth_field(rng, 40) * rng.uniform(5, 40), 2 * half, 2 * half)
    else:
        ground = _grid_mesh(np.zeros((2, 2)), 2 * half, 2 * half)
    scene.add(ground.translate(ground_centre), _material(rng, richness), smooth=True)

    def place(mesh, lo: float, hi: float, lift: float = 0.0) -> bool:
        """Put ``mesh`` on the ground at a random spot clear of every camera; False if none found."""
        for _ in range(6):
            if walk:
                x, y = rng.uniform(x_lo, x_hi), rng.uniform(lo, hi) * dist
            else:
                x, y = rng.uniform(-spread, spread, 2)
            moved = copy.deepcopy(mesh).translate([x, y, -_lowest_z(mesh) + lift])
            box = moved.get_axis_aligned_bounding_box()
            inside = np.all((centres > np.asarray(box.min_bound) - clearance)
                            & (centres < np.asarray(box.max_bound) + clearance), axis=1)
            if not inside.any():
                mesh.translate([x, y, -_lowest_z(mesh) + lift])
                return True
        return False

    # objects in the working volume (around the origin; in front of the path for 'walk'), sized to the rig
    n_obj = int(rng.integers(3, 9)) if not walk else int(rng.integers(5, 13))
    spread = rng.uniform(0.08, 0.22) * radius if not walk else 0.0
    for _ in range(n_obj):
        size = rng.uniform(0.1, 0.3) * radius if not walk else rng.uniform(80, 350)
        mesh, smooth, kind = _random_object(rng, size)
        lift = 0.0 if rng.random() < 0.8 else rng.uniform(0.1, 0.6) * size
        if place(mesh, -0.45, 0.05, lift - rng.uniform(0, 0.1) * size):
            scene.add(mesh, _material(rng, richness), smooth=smooth)
            info["objects"].append(kind)
    for _ in range(int(rng.integers(0, 4))):
        mesh = _thin_object(rng, rng.uniform(0.15, 0.45) * radius if not walk else rng.uniform(80, 250))
        if place(mesh, -0.4, 0.05):
            scene.add(mesh, _material(rng, richness))
            info["objects"].append("thin")
    # background: open sky, a few backdrop walls, or a closed room (walks: a row of facades)
    if walk:
        x = x_lo - 400
        while x < x_hi + 400:
            e = np.array([rng.uniform(500, 1500), 20.0, rng.uniform(400, 1000)])
            wall = G.create_box(*e).translate([0.0, -e[1] / 2, 0])
            wall.rotate(_rot_z(rng.normal(0, 0.15)), center=np.zeros(3))
            wall.translate([x, rng.uniform(0.05, 0.35) * dist, 0])
            scene.add(wall, _material(rng, richness))
            x += e[0] * rng.uniform(0.8, 1.0)
    elif bg == "walls":
        for _ in range(int(rng.integers(1, 4))):
            ang = rng.uniform(0, 2 * np.pi)
            e = np.array([rng.uniform(1.0, 3.0) * radius, 20.0, rng.uniform(0.5, 1.5) * radius])
            wall = G.create_box(*e).translate([-e[0] / 2, -e[1] / 2, 0])
            wall.rotate(_rot_z(ang - np.pi / 2), center=np.zeros(3))
            wall.translate([wall_dist * np.cos(ang), wall_dist * np.sin(ang), 0])
            scene.add(wall, _material(rng, richness))
    elif bg == "room":
        top = max(float(centres[:, 2].max()) + rng.uniform(150, 400), 600.0)
        e = np.array([2 * wall_dist, 2 * wall_dist, top])
        room = G.create_box(*e).translate([-wall_dist, -wall_dist, -1.0])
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


def _orbit_angles(rng: np.random.Generator, views: int, span_deg: float, elevation_deg: float):
    """Azimuths and elevations [V] (radians) of one ring: neighbours 5-9 degrees apart as seen from
    the centre (the azimuth step is that over cos(elevation)), or ``span_deg`` of azimuth spread
    evenly; capped at a full circle."""
    elev0 = np.deg2rad(elevation_deg if elevation_deg > 0 else rng.uniform(25, 55))
    step = np.deg2rad(rng.uniform(5, 9)) / np.cos(elev0)
    if span_deg > 0:
        span = np.deg2rad(span_deg)
        step = span / views if span_deg >= 359 else span / max(views - 1, 1)
    step = min(step, 2 * np.pi / views)
    az = rng.uniform(0, 2 * np.pi) + step * np.arange(views) + rng.normal(0, 0.1 * step, views)
    return az, elev0 + rng.normal(0, 0.02, views)


def _hemisphere_angles(rng: np.random.Generator, views: int):
    """Azimuths and elevations [V] (radians) of a DTU-like rig: 2-4 rows of cameras, rows 7-13
    degrees apart, neighbours in a row 6-12 degrees apart on the sphere, in snake order."""
    rows = int(rng.integers(2, 5)) if views >= 8 else 1
    per_row = int(np.ceil(views / rows))
    row_step = np.deg2rad(rng.uniform(7, 13))
    elev0 = np.deg2rad(rng.uniform(20, 40))
    along = np.deg2rad(rng.uniform(6, 12))
    az_c = rng.uniform(0, 2 * np.pi)
    az, elev = [], []
    for r in range(rows):
        e = min(elev0 + r * row_step, np.deg2rad(80))
        step = min(along / np.cos(e), 2 * np.pi / per_row)
        k = np.arange(per_row) - (per_row - 1) / 2
        row = az_c + (k if r % 2 == 0 else k[::-1]) * step
        az.extend(row + rng.normal(0, 0.1 * step, per_row))
        elev.extend(e + rng.normal(0, 0.1 * row_step, per_row))
    return np.array(az[:views]), np.array(elev[:views])


def sample_cameras(rng: np.random.Generator, layout: str, views: int, height: int, width: int,
                   orbit_span: float = 0.0, orbit_elevation: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics [V,3,3] and cam_from_world [V,4,4] for a capture ``layout``: 'orbit' (one ring),
    'hemisphere' (rows of rings) or 'walk' (a sideways/forward path looking along +y at the
    scene 700-1300 units ahead, 2.5-6 degrees per frame, so that the best sources are a few frames
    apart)."""
    fov_x = np.deg2rad(rng.uniform(30, 60))
    f = 0.5 * width / np.tan(fov_x / 2)
    Ks, poses = [], []
    if layout == "walk":
        dist = rng.uniform(700, 1300)
        step = dist * np.tan(np.deg2rad(rng.uniform(2.5, 6)))
        forward = rng.uniform(0, 0.25)  # share of the motion along the view direction
        heading = np.array([np.sqrt(1 - forward ** 2), forward, 0.0])
        eye0 = np.array([-(views - 1) / 2 * step * heading[0], -dist - (views - 1) / 2 * step * forward,
                         rng.uniform(80, 250)])
        pitch = rng.uniform(-80, 60)
        for i in range(views):
            eye = eye0 + i * step * heading + rng.normal(0, 0.05 * step, 3)
            target = eye + np.array([rng.normal(0, 40), 1000.0, pitch + rng.normal(0, 20)])
            poses.append(look_at(eye, target, roll=rng.normal(0, 0.02)))
    else:
        if layout == "orbit":
            az, elev = _orbit_angles(rng, views, orbit_span, orbit_elevation)
        else:
            az, elev = _hemisphere_angles(rng, views)
        radius = rng.uniform(350, 800)
        centre = np.array([rng.normal(0, 20), rng.normal(0, 20), rng.uniform(30, 90)])
        for a, e in zip(az, elev, strict=True):
            r = radius * rng.uniform(0.95, 1.05)
            eye = centre + r * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            poses.append(look_at(eye, centre + rng.normal(0, 25, 3), roll=rng.normal(0, 0.03)))
    for _ in range(views):
        fx = f * rng.uniform(0.97, 1.03)
        Ks.append(np.array([[fx, 0, (width - 1) / 2 + rng.normal(0, 2)],
                            [0, fx * rng.uniform(0.995, 1.005), (height - 1) / 2 + rng.normal(0, 2)],
                            [0, 0, 1]]))
    return np.stack(Ks), np.stack(poses)


# --------------------------------------------------------------------------- view pairs and ranges


def covisibility(Ks: np.ndarray, poses: np.ndarray, depths: np.ndarray, samples: int = 1500,
                 seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Per reference, ``samples`` random pixels with GT depth and where the other views see them:
    ``z`` [S] reference depth, ``visible`` [V,S] (the reprojected depth agrees within 1 % with that
    view's GT; False for the reference itself), ``angle`` [V,S] triangulation angle in degrees
    between the reference and each view. K [V,3,3], poses cam_from_world [V,4,4], depths [V,H,W]."""
    rng = np.random.default_rng(seed)
    V, H, W = depths.shape
    centres = np.stack([-p[:3, :3].T @ p[:3, 3] for p in poses])
    out = []
    for i in range(V):
        vv, uu = np.nonzero(depths[i] > 0)
        if len(vv) == 0:
            out.append({"z": np.zeros(0), "visible": np.zeros((V, 0), bool), "angle": np.zeros((V, 0))})
            continue
        pick = rng.choice(len(vv), size=min(samples, len(vv)), replace=False)
        u, v = uu[pick].astype(np.float64), vv[pick].astype(np.float64)
        z = depths[i][vv[pick], uu[pick]].astype(np.float64)
        cam = (np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(Ks[i]).T) * z[:, None]
        R, t = poses[i][:3, :3], poses[i][:3, 3]
        world = (cam - t) @ R  # R^T (x - t)
        visible = np.zeros((V, len(z)), dtype=bool)
        angle = np.zeros((V, len(z)))
        a = centres[i] - world
        a /= np.linalg.norm(a, axis=1, keepdims=True)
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
            dj = depths[j][vj[inside], uj[inside]]
            visible[j, inside] = (dj > 0) & (np.abs(dj - zj[inside]) < 0.01 * zj[inside])
            b = centres[j] - world
            b /= np.linalg.norm(b, axis=1, keepdims=True)
            angle[j] = np.rad2deg(np.arccos(np.clip(np.sum(a * b, 1), -1, 1)))
        out.append({"z": z, "visible": visible, "angle": angle})
    return out


def pairs_from_covisibility(covis: list[dict[str, np.ndarray]], num_sources: int = 10,
                            theta0: float = 5.0, sigma1: float = 1.0, sigma2: float = 10.0
                            ) -> dict[int, list[tuple[int, float]]]:
    """MVSNet-style view scores: per reference, the sum over its covisible samples of the angle prior
    exp(-(a - theta0)^2 / 2 s^2) (s = sigma1 below theta0, sigma2 above), best ``num_sources`` first."""
    pairs: dict[int, list[tuple[int, float]]] = {}
    for i, c in enumerate(covis):
        sigma = np.where(c["angle"] <= theta0, sigma1, sigma2)
        g = np.exp(-((c["angle"] - theta0) ** 2) / (2 * sigma ** 2)) * c["visible"]
        scores = [(j, float(s)) for j, s in enumerate(g.sum(axis=1)) if j != i and s > 0]
        scores.sort(key=lambda s: -s[1])
        pairs[i] = scores[:num_sources]
    return pairs


def score_pairs(Ks: np.ndarray, poses: np.ndarray, depths: np.ndarray, num_sources: int = 10,
                samples: int = 1500, seed: int = 0) -> dict[int, list[tuple[int, float]]]:
    """MVSNet-style view scores from GT (:func:`covisibility`, then :func:`pairs_from_covisibility`)."""
    return pairs_from_covisibility(covisibility(Ks, poses, depths, samples, seed), num_sources)


def sparse_depth_range(cov: dict[str, np.ndarray], depth: np.ndarray, cfg: ViewsConfig | None = None
                       ) -> tuple[float, float, str]:
    """(depth_min, depth_max, source) of one view as the views stage would compute it from sparse
    points: :func:`mvs_pipeline.stages.views.depth_range` of the depths of the samples that at least one
    other view sees (``source`` 'sparse'); too few of them: the GT min/max +-1 % ('gt')."""
    cfg = cfg or ViewsConfig()
    points = cov["z"][cov["visible"].any(axis=0)] if cov["visible"].size else np.zeros(0)
    dmin, dmax, problem = depth_range(points, cfg)
    if problem is None:
        return dmin, dmax, "sparse"
    valid = depth[depth > 0]
    if len(valid):
        return float(valid.min()) * 0.99, float(valid.max()) * 1.01, "gt"
    return 100.0, 1000.0, "gt"


# --------------------------------------------------------------------------- writing


def scene_seed(seed: int, index: int, stream: int = 0) -> np.random.SeedSequence:
    """Seed of scene ``index`` of set ``seed``; ``stream`` 1 is the camera-response stream, so that
    photometric settings never shift the geometry."""
    return np.random.SeedSequence([int(seed), int(index)] + ([int(stream)] if stream else []))


def photograph(scene: Scene, Ks: np.ndarray, poses: np.ndarray, look, photo_rng: np.random.Generator,
               rng: np.random.Generator, height: int, width: int, supersample: int, num_sources: int) -> dict:
    """Render the views K [V,3,3], cam_from_world [V,4,4] of ``scene`` and develop them with the capture's
    camera ``look`` (``photo_rng`` draws the per-view settings, ``rng`` the covisibility samples):
    ``images`` (uint8 [H,W,3] each), ``depths`` [V,H,W], ``jpeg_quality`` [V], ``pairs`` (MVSNet scores
    from GT covisibility) and ``ranges`` [(depth_min, depth_max, source)] as the views stage would find."""
    renderer = Renderer(scene)
    linears, depths = [], []
    for K, pose in zip(Ks, poses, strict=True):
        r = render_view(renderer, K, pose, height, width, supersample)
        linears.append(r.linear)
        depths.append(r.depth)
    exposures = auto_exposures([median_luminance(x) for x in linears], look)
    images, qualities = [], []
    for K, linear, exposure in zip(Ks, linears, exposures, strict=True):
        view = sample_view(photo_rng, look)
        images.append(develop(linear, K, look, view, photo_rng, exposure=float(exposure)))
        qualities.append(view.jpeg_quality)
    depths_arr = np.stack(depths)
    covis = covisibility(Ks, poses, depths_arr, seed=int(rng.integers(1 << 31)))
    pairs = pairs_from_covisibility(covis, num_sources)
    ranges = [sparse_depth_range(c, d) for c, d in zip(covis, depths_arr, strict=True)]
    return {"images": images, "depths": depths_arr, "jpeg_quality": qualities, "pairs": pairs, "ranges": ranges}


def render_scene(index: int, seed: int, cfg: SynthConfig) -> dict:
    """Render scene ``index`` of the set ``seed`` in memory: images, depths, K, poses, pairs, ranges, info."""
    rng = np.random.default_rng(scene_seed(seed, index))
    layout = cfg.layout if cfg.layout != "any" else str(rng.choice(LAYOUTS, p=[0.45, 0.35, 0.2]))
    Ks, poses = sample_cameras(rng, layout, cfg.views, cfg.height, cfg.width, cfg.orbit_span,
                               cfg.orbit_elevation)
    centres = np.stack([-p[:3, :3].T @ p[:3, 3] for p in poses])
    scene, info = build_scene(rng, layout, cfg.richness, centres)
    photo_rng = np.random.default_rng(scene_seed(seed, index, 1))
    look = sample_capture(photo_rng, cfg.photometric, cfg.jpeg_quality)
    shot = photograph(scene, Ks, poses, look, photo_rng, rng, cfg.height, cfg.width, cfg.supersample,
                      cfg.num_sources)
    images, depths_arr, qualities, pairs, ranges = (shot[k] for k in ("images", "depths", "jpeg_quality",
                                                                         "pairs", "ranges"))
    depths = list(depths_arr)
    info.update(seed=int(seed), index=int(index), views=cfg.views, height=cfg.height, width=cfg.width,
                valid_fraction=[float((d > 0).mean()) for d in depths],
                range_source=[src for _, _, src in ranges], jpeg_quality=qualities)
    return {"images": images, "depths": depths_arr, "K": Ks, "cam_from_world": poses, "pairs": pairs,
            "ranges": [(lo, hi) for lo, hi, _ in ranges], "jpeg_quality": qualities, "info": info}


def write_scene(scene_dir: Path, data: dict, cfg: SynthConfig) -> None:
    """Write one rendered scene in the MVSNet layout; ``scene.json`` last marks it complete."""
    for sub in ("images", "cams", "depths", "masks"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    ext = ".jpg" if cfg.image_format == "jpg" else ".png"
    for i, (image, depth) in enumerate(zip(data["images"], data["depths"], strict=True)):
        name = f"{i:08d}"
        quality = data.get("jpeg_quality", [cfg.jpeg_quality] * len(data["images"]))[i]
        params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext == ".jpg" else []
        with atomic_path(scene_dir / "images" / f"{name}{ext}", suffix=ext) as tmp:
            cv2.imwrite(str(tmp), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params)
        with atomic_path(scene_dir / "masks" / f"{name}.png", suffix=".png") as tmp:
            cv2.imwrite(str(tmp), ((depth > 0) * 255).astype(np.uint8))
        save_npy_atomic(scene_dir / "depths" / f"{name}.npy", depth.astype(np.float32))
        dmin, dmax = data["ranges"][i]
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
    single_thread_blas()  # one process per core; BLAS threads only fight over the cores here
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

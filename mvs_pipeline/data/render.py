"""CPU ray-cast rendering of textured triangle scenes with Open3D (headless): exact z-depth,
validity masks, Lambert + Blinn-Phong (view-dependent highlights) shading with shadows,
supersampled colour with texture detail faded below the pixel footprint.

Shape key: N rays/points, H height, W width. Cameras are OpenCV pinholes (x right, y down,
z forward); pixel (u, v) is centred at integer coordinates, u = fx x / z + cx.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .textures import Material, shade_albedo, sky_color

MISS = np.iinfo(np.uint32).max


@dataclass
class Light:
    """Directional light: unit ``direction`` pointing towards the light, RGB ``intensity``."""

    direction: np.ndarray
    intensity: np.ndarray
    shadows: bool = True


@dataclass
class Scene:
    """Meshes with one material each, lights, and a background palette."""

    meshes: list = field(default_factory=list)  # open3d.geometry.TriangleMesh (legacy)
    materials: list[Material] = field(default_factory=list)
    smooth: list[bool] = field(default_factory=list)
    lights: list[Light] = field(default_factory=list)
    ambient: float = 0.3
    sky: np.ndarray = field(default_factory=lambda: np.array([[0.7, 0.75, 0.8], [0.35, 0.5, 0.8]]))
    noise_table: np.ndarray | None = None

    def add(self, mesh, material: Material, smooth: bool = False) -> None:
        self.meshes.append(mesh)
        self.materials.append(material)
        self.smooth.append(smooth)


class Renderer:
    """Builds the ray-casting structure once per scene and renders any camera."""

    def __init__(self, scene: Scene, nthreads: int = 1):
        import open3d as o3d

        self.o3d = o3d
        self.scene = scene
        self.nthreads = nthreads
        self.rc = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
        self.vertex_normals: list[np.ndarray | None] = []
        self.triangles: list[np.ndarray] = []
        for mesh, smooth in zip(scene.meshes, scene.smooth, strict=True):
            mesh.compute_vertex_normals()
            self.rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
            self.triangles.append(np.asarray(mesh.triangles))
            self.vertex_normals.append(np.asarray(mesh.vertex_normals) if smooth else None)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        """Cast rays (origins, directions [N,3]); ``t`` is in units of the direction's length."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        ans = self.rc.cast_rays(self.o3d.core.Tensor(rays), nthreads=self.nthreads)
        return {k: v.numpy() for k, v in ans.items()}

    def _normals(self, hit: dict[str, np.ndarray], sel: np.ndarray) -> np.ndarray:
        gid = hit["geometry_ids"][sel]
        normals = hit["primitive_normals"][sel].astype(np.float64)
        for g, vn in enumerate(self.vertex_normals):
            if vn is None:
                continue
            m = gid == g
            if not m.any():
                continue
            tri = self.triangles[g][hit["primitive_ids"][sel][m]]
            uv = hit["primitive_uvs"][sel][m].astype(np.float64)
            w0 = 1.0 - uv[:, 0] - uv[:, 1]
            n = w0[:, None] * vn[tri[:, 0]] + uv[:, :1] * vn[tri[:, 1]] + uv[:, 1:] * vn[tri[:, 2]]
            normals[m] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return normals

    def shade(self, origins: np.ndarray, directions: np.ndarray, pixel_angle: float | None = None) -> np.ndarray:
        """Linear RGB [N,3] seen along rays [N,3]. ``pixel_angle`` (radians per pixel, 1 / f) lets the
        textures fade detail finer than a pixel (the footprint grows with distance and obliquity)."""
        sc = self.scene
        hit = self.cast(origins, directions)
        t = hit["t_hit"].astype(np.float64)
        valid = np.isfinite(t)
        rgb = np.empty((len(t), 3))
        rgb[~valid] = sky_color(directions[~valid], sc.sky, sc.noise_table)
        if not valid.any():
            return rgb
        idx = np.nonzero(valid)[0]
        points = origins[idx] + t[idx, None] * directions[idx]
        normals = self._normals(hit, idx)
        view = -directions[idx] / np.linalg.norm(directions[idx], axis=1, keepdims=True)
        flip = np.sum(normals * view, axis=1) < 0
        normals[flip] *= -1
        gid = hit["geometry_ids"][idx]
        footprint = None
        if pixel_angle is not None:
            cos = np.abs(np.sum(normals * view, axis=1))
            footprint = t[idx] * np.linalg.norm(directions[idx], axis=1) * pixel_angle / np.maximum(cos, 0.25)
        albedo = np.empty((len(idx), 3))
        spec_k = np.zeros(len(idx))
        shin = np.ones(len(idx))
        for g, mat in enumerate(sc.materials):
            m = gid == g
            if m.any():
                albedo[m] = shade_albedo(mat, points[m], sc.noise_table,
                                         None if footprint is None else footprint[m])
                spec_k[m] = mat.specular
                shin[m] = mat.shininess
        light = np.full((len(idx), 3), sc.ambient)
        spec = np.zeros((len(idx), 3))
        for lt in sc.lights:
            ndl = normals @ lt.direction
            lit = ndl > 0
            if lt.shadows and lit.any():
                li = np.nonzero(lit)[0]
                sh = self.cast(points[li] + normals[li] * 1e-2 * (1 + t[idx][li, None] * 1e-3),
                               np.broadcast_to(lt.direction, (len(li), 3)).copy())
                lit[li[np.isfinite(sh["t_hit"])]] = False
            ndl = np.where(lit, ndl, 0.0)
            light += ndl[:, None] * lt.intensity[None]
            half = lt.direction[None] + view
            half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
            s = np.clip(np.sum(normals * half, axis=1), 0, 1) ** shin * spec_k * lit
            spec += s[:, None] * lt.intensity[None]
        rgb[idx] = albedo * light + spec
        return rgb


@dataclass
class Rendering:
    """One rendered view: ``image`` uint8 [H,W,3] sRGB, ``depth`` float32 [H,W] z-depth (0 = no
    surface) and ``linear`` float32 [H,W,3] scene-referred RGB (before any camera response)."""

    image: np.ndarray
    depth: np.ndarray
    linear: np.ndarray | None = None


def pixel_rays(K: np.ndarray, cam_from_world: np.ndarray, height: int, width: int,
               offsets: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World-frame rays through pixels: origins and directions [H*W*S,3] with camera-frame z = 1,
    so the hit parameter t is the z-depth. ``offsets`` [S,2] are sub-pixel (du, dv), default (0, 0)."""
    if offsets is None:
        offsets = np.zeros((1, 2))
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    uv = np.stack([u, v], axis=-1)[:, :, None, :] + offsets[None, None]  # [H,W,S,2]
    pix = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1).reshape(-1, 3)
    dirs_cam = pix @ np.linalg.inv(K).T
    R = cam_from_world[:3, :3]
    centre = -R.T @ cam_from_world[:3, 3]
    dirs = dirs_cam @ R  # R^T d for each row
    return np.broadcast_to(centre, dirs.shape).copy(), dirs


def render_view(renderer: Renderer, K: np.ndarray, cam_from_world: np.ndarray, height: int, width: int,
                supersample: int = 2) -> Rendering:
    """Exact z-depth at pixel centres plus a supersample x supersample anti-aliased sRGB image."""
    origins, dirs = pixel_rays(K, cam_from_world, height, width)
    t = renderer.cast(origins, dirs)["t_hit"]
    depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(height, width)
    s = max(1, int(supersample))
    grid = (np.arange(s) + 0.5) / s - 0.5
    offsets = np.stack(np.meshgrid(grid, grid, indexing="xy"), axis=-1).reshape(-1, 2)
    origins, dirs = pixel_rays(K, cam_from_world, height, width, offsets)
    pixel_angle = 2.0 / (abs(K[0, 0]) + abs(K[1, 1]))
    linear = renderer.shade(origins, dirs, pixel_angle).reshape(height, width, s * s, 3).mean(axis=2)
    srgb = np.clip(linear, 0, 1) ** (1 / 2.2)
    return Rendering(image=(srgb * 255 + 0.5).astype(np.uint8), depth=depth, linear=linear.astype(np.float32))

"""Rendered test scenes with exact depth: Open3D raycasting of a few meshes from cameras on a ring.

``render_scene("table")`` is a ground plate with a sphere, a box and a torus (open scene);
``render_scene("object")`` is one closed torus-knot-like object seen from two rings (for meshing).
``write_workspace`` turns a scene into a workspace (COLMAP model, images, views, depth + confidence)
so the fuse/mesh/export stages can run on it as if earlier stages had produced it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import torch

from mvs_pipeline.geometry.lookat import look_at
from mvs_pipeline.io.depthmap import save_map
from mvs_pipeline.io.views import ViewInfo, write_views
from mvs_pipeline.workspace import Workspace

# Tests share two cores with other jobs: one torch thread avoids OpenMP oversubscription stalls.
torch.set_num_threads(1)


@dataclass
class RenderedScene:
    names: list[str]
    K: dict[str, np.ndarray]
    cam_from_world: dict[str, np.ndarray]
    width: int
    height: int
    images: dict[str, np.ndarray]   # uint8 [H,W,3] RGB
    depths: dict[str, np.ndarray]   # float32 [H,W] z-depth, 0 = background
    meshes: list[o3d.geometry.TriangleMesh] = field(default_factory=list)

    @property
    def mesh(self) -> o3d.geometry.TriangleMesh:
        out = o3d.geometry.TriangleMesh()
        for m in self.meshes:
            out += m
        return out

    @property
    def scene_size(self) -> float:
        """Diagonal of the bounding box of all meshes."""
        bb = self.mesh.get_axis_aligned_bounding_box()
        return float(np.linalg.norm(bb.get_max_bound() - bb.get_min_bound()))

    def visible_surface_points(self, n: int = 200_000, min_views: int = 2, seed: int = 0) -> np.ndarray:
        """Uniform samples of the mesh surface seen (unoccluded, in frame) by >= ``min_views`` cameras."""
        pcd = self.mesh.sample_points_uniformly(number_of_points=n, seed=seed) if _has_seed() else \
            self.mesh.sample_points_uniformly(number_of_points=n)
        pts = np.asarray(pcd.points)
        seen = np.zeros(len(pts), np.int32)
        tol = 0.002 * self.scene_size
        for name in self.names:
            T, K, D = self.cam_from_world[name], self.K[name], self.depths[name]
            pc = pts @ T[:3, :3].T + T[:3, 3]
            z = pc[:, 2]
            uv = pc @ K.T
            u = np.round(uv[:, 0] / np.maximum(z, 1e-9)).astype(int)
            v = np.round(uv[:, 1] / np.maximum(z, 1e-9)).astype(int)
            ok = (z > 0) & (u >= 0) & (v >= 0) & (u < self.width) & (v < self.height)
            d = np.zeros(len(pts))
            d[ok] = D[v[ok], u[ok]]
            seen += ok & (d > 0) & (np.abs(d - z) < tol + 0.01 * z)
        return pts[seen >= min_views]


def _has_seed() -> bool:
    import inspect

    try:
        return "seed" in inspect.signature(o3d.geometry.TriangleMesh.sample_points_uniformly).parameters
    except (TypeError, ValueError):
        return False


def _table_meshes() -> list[o3d.geometry.TriangleMesh]:
    plate = o3d.geometry.TriangleMesh.create_box(2.0, 2.0, 0.05)
    plate.translate((-1.0, -1.0, -0.05))
    sphere = o3d.geometry.TriangleMesh.create_sphere(0.3, 48)
    sphere.translate((0.45, -0.1, 0.3))
    box = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 0.5)
    box.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0, 0, 0.5)), center=(0.2, 0.2, 0.25))
    box.translate((-0.7, 0.0, 0.0))
    torus = o3d.geometry.TriangleMesh.create_torus(0.25, 0.08, 48, 24)
    torus.translate((-0.1, -0.55, 0.08))
    return [plate, sphere, box, torus]


def _object_meshes() -> list[o3d.geometry.TriangleMesh]:
    torus = o3d.geometry.TriangleMesh.create_torus(0.5, 0.2, 64, 32)
    torus.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0.6, 0.0, 0.0)), center=(0, 0, 0))
    return [torus]


def render_scene(kind: str = "table", num_cams: int = 12, width: int = 320, height: int = 240,
                 radius: float = 3.0) -> RenderedScene:
    meshes = _table_meshes() if kind == "table" else _object_meshes()
    for m in meshes:
        m.compute_vertex_normals()
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    base = np.array([[0.9, 0.8, 0.7], [0.9, 0.3, 0.2], [0.2, 0.5, 0.9], [0.3, 0.8, 0.3]])
    f = 0.95 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    if kind == "table":
        rings = [(np.deg2rad(35.0), num_cams)]
        target = np.array([0.0, 0.0, 0.1])
    else:
        rings = [(np.deg2rad(35.0), num_cams - num_cams // 2), (np.deg2rad(-35.0), num_cams // 2)]
        target = np.zeros(3)
    names, Ks, poses, images, depths = [], {}, {}, {}, {}
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    for ring, (elev, count) in enumerate(rings):
        for i in range(count):
            az = 2 * np.pi * (i + 0.5 * ring) / count
            c = target + radius * np.array([np.cos(az) * np.cos(elev), np.sin(az) * np.cos(elev), np.sin(elev)])
            T = look_at(c, target)
            dirs = pix @ np.linalg.inv(K).T @ T[:3, :3]  # world rays with camera z-component 1
            rays = np.concatenate([np.broadcast_to(c, dirs.shape), dirs], 1).astype(np.float32)
            ans = scene.cast_rays(o3d.core.Tensor(rays))
            t = ans["t_hit"].numpy().reshape(height, width)
            gid = ans["geometry_ids"].numpy().reshape(height, width).astype(np.int64)
            nrm = ans["primitive_normals"].numpy().reshape(height, width, 3)
            hit = np.isfinite(t)
            depth = np.where(hit, t, 0).astype(np.float32)
            world = c + dirs.reshape(height, width, 3) * depth[..., None]
            tex = 0.65 + 0.35 * np.sin(9.0 * world[..., 0]) * np.sin(9.0 * world[..., 1] + 3 * world[..., 2])
            shade = 0.55 + 0.45 * np.abs(nrm @ np.array([0.3, 0.4, 0.86]))
            col = base[np.clip(gid, 0, len(base) - 1) % len(base)] * (tex * shade)[..., None]
            col[~hit] = (0.05, 0.05, 0.08)
            name = f"img_{len(names):03d}.png"
            names.append(name)
            Ks[name], poses[name] = K.copy(), T
            images[name] = np.clip(col * 255, 0, 255).astype(np.uint8)
            depths[name] = depth
    return RenderedScene(names, Ks, poses, width, height, images, depths, meshes)


def rank_sources(scene: RenderedScene, max_sources: int = 10) -> dict[str, list[str]]:
    """Sources per image ranked by angle between optical axes (closest first), excluding > 100 degrees."""
    axes = {n: scene.cam_from_world[n][2, :3] for n in scene.names}
    out = {}
    for ref in scene.names:
        others = [(float(np.dot(axes[ref], axes[s])), s) for s in scene.names if s != ref]
        others = [o for o in others if o[0] > np.cos(np.deg2rad(100))]
        out[ref] = [s for _, s in sorted(others, reverse=True)[:max_sources]]
    return out


def write_sparse(scene: RenderedScene, sparse_dir: Path, num_points: int = 400) -> None:
    """COLMAP model of the scene's cameras plus ``num_points`` sparse points with their observations
    (COLMAP's fusion picks overlapping images from shared sparse points)."""
    import pycolmap

    pts = scene.visible_surface_points(n=20 * num_points, min_views=2)
    pts = pts[np.random.default_rng(1).permutation(len(pts))[:num_points]]
    obs: dict[str, list[tuple[int, np.ndarray]]] = {n: [] for n in scene.names}
    for name in scene.names:
        T, K, D = scene.cam_from_world[name], scene.K[name], scene.depths[name]
        pc = pts @ T[:3, :3].T + T[:3, 3]
        uv = pc @ K.T
        uv = uv[:, :2] / np.maximum(uv[:, 2:], 1e-9)
        ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = (pc[:, 2] > 0) & (ui >= 0) & (vi >= 0) & (ui < scene.width) & (vi < scene.height)
        d = np.zeros(len(pts))
        d[ok] = D[vi[ok], ui[ok]]
        ok &= np.abs(d - pc[:, 2]) < 0.01 * pc[:, 2]
        obs[name] = [(int(j), uv[j]) for j in np.nonzero(ok)[0]]
    rec = pycolmap.Reconstruction()
    for i, name in enumerate(scene.names, start=1):
        K = scene.K[name]
        cam = pycolmap.Camera(model="PINHOLE", width=scene.width, height=scene.height,
                              params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=i)
        rec.add_camera_with_trivial_rig(cam)
        kps = np.array([xy for _, xy in obs[name]], np.float64).reshape(-1, 2)
        image = pycolmap.Image(name=name, keypoints=kps, camera_id=i, image_id=i)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(scene.cam_from_world[name][:3]))
    tracks: dict[int, list] = {}
    for i, name in enumerate(scene.names, start=1):
        for k, (j, _) in enumerate(obs[name]):
            tracks.setdefault(j, []).append(pycolmap.TrackElement(i, k))
    for j, elements in tracks.items():
        if len(elements) >= 2:
            rec.add_point3D(pts[j], pycolmap.Track(elements), np.array([128, 128, 128], np.uint8))
    sparse_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(sparse_dir))


def write_workspace(scene: RenderedScene, root: Path, depths: dict[str, np.ndarray] | None = None,
                    confs: dict[str, np.ndarray] | None = None, max_sources: int = 10,
                    depth_scale: float = 1.0, with_depth: bool = True) -> Workspace:
    """Write a workspace as the sfm/views/depth stages would leave it.

    ``depth_scale`` < 1 stores the depth maps at a lower resolution than the images (as the depth
    stage does at its working resolution).
    """
    ws = Workspace(root)
    write_sparse(scene, ws.sparse_dir)
    ws.images_dir.mkdir(parents=True, exist_ok=True)
    for name in scene.names:
        cv2.imwrite(str(ws.images_dir / name), cv2.cvtColor(scene.images[name], cv2.COLOR_RGB2BGR))
    views = {}
    for ref, srcs in rank_sources(scene, max_sources).items():
        d = scene.depths[ref][scene.depths[ref] > 0]
        views[ref] = ViewInfo(sources=srcs, scores=[1.0] * len(srcs), depth_min=float(d.min()) * 0.8,
                              depth_max=float(d.max()) * 1.2, range_source="sparse", num_points=100)
    ws.views_dir.mkdir(parents=True, exist_ok=True)
    write_views(ws.pairs_json_path, views)
    if with_depth:
        depths = depths or scene.depths
        for name in scene.names:
            d = depths[name]
            c = confs[name] if confs is not None else (d > 0).astype(np.float32)
            if depth_scale != 1.0:
                size = (round(scene.width * depth_scale), round(scene.height * depth_scale))
                d = cv2.resize(d, size, interpolation=cv2.INTER_NEAREST)
                c = cv2.resize(c, size, interpolation=cv2.INTER_NEAREST)
            save_map(ws.depth_path(name), d)
            save_map(ws.conf_path(name), c)
        ws.write_summary("depth", {"images": len(scene.names)})
    return ws

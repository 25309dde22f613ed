"""Headless preview renders of point clouds and meshes: no GPU, no display.

Point clouds are splatted with a numpy z-buffer; meshes are ray cast with Open3D's CPU
``RaycastingScene`` (falling back to splatting the vertices when Open3D is unavailable). Both use
the same virtual pinhole cameras, so the cloud and mesh previews of a viewpoint line up.

Shape key: N points, F faces, H height, W width.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.intrinsics import PinholeCamera
from ..geometry.lookat import look_at
from ..log import logger

BACKGROUND = np.array([246, 247, 249], dtype=np.uint8)


@dataclass
class SceneFrame:
    """Where the scene is and which way is up, for placing virtual cameras and plot axes.

    ``front`` points from ``center`` towards the side the photos were taken from; ``right``
    completes the right-handed frame (right, front, up).
    """

    center: np.ndarray  # [3]
    radius: float
    up: np.ndarray  # [3] unit
    front: np.ndarray  # [3] unit, orthogonal to up

    @property
    def right(self) -> np.ndarray:
        return np.cross(self.front, self.up)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v


def scene_frame(points: np.ndarray | None, cam_centers: np.ndarray | None = None,
                cam_rotations: np.ndarray | None = None) -> SceneFrame:
    """Estimate centre, radius, up and front from points [N,3] and/or cameras.

    cam_centers [C,3] world camera centres; cam_rotations [C,3,3] rotations of cam_from_world.
    Up comes from the cameras (see :func:`_camera_up`); without them it is the cloud's axis of
    least spread.
    """
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    cams = np.zeros((0, 3)) if cam_centers is None else np.asarray(cam_centers, np.float64).reshape(-1, 3)
    if len(pts) == 0 and len(cams) == 0:
        return SceneFrame(np.zeros(3), 1.0, np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0]))
    center = np.median(pts, axis=0) if len(pts) else cams.mean(0)
    if len(pts) >= 2:
        radius = float(np.percentile(np.linalg.norm(pts - center, axis=1), 95)) * 1.1
    else:
        radius = float(np.linalg.norm(cams - center, axis=1).max()) * 0.5 if len(cams) else 1.0
    radius = radius if radius > 1e-9 else 1.0

    up = None
    if cam_rotations is not None and len(cam_rotations) and len(cam_rotations) == len(cams):
        up = _camera_up(np.asarray(cam_rotations, np.float64), cams, center)
    if up is None:
        spread = pts if len(pts) >= 3 else np.vstack([pts, cams])
        if len(spread) >= 3:
            _, vecs = np.linalg.eigh(np.cov((spread - spread.mean(0)).T))
            up = vecs[:, 0]
        else:
            up = np.array([0.0, 0.0, 1.0])

    front = None
    if len(cams):
        cand = cams.mean(0) - center
        cand = cand - up * (cand @ up)
        if np.linalg.norm(cand) < 0.2 * radius:  # cameras all around: face the first one
            cand = cams[0] - center
            cand = cand - up * (cand @ up)
        if np.linalg.norm(cand) > 1e-9:
            front = _unit(cand)
    if front is None:
        helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        front = _unit(np.cross(up, helper))
    return SceneFrame(center, radius, up, front)


def _camera_up(rotations: np.ndarray, centers: np.ndarray, target: np.ndarray) -> np.ndarray | None:
    """World up [3] from cameras (rotations [C,3,3] of cam_from_world, centres [C,3]) around
    target [3], or None when the cameras give no clear answer.

    1. Upright photos have horizontal image x axes (rows 0 of R): up is the direction most
       orthogonal to all of them, when they span a plane.
    2. Otherwise (e.g. every photo rotated by 90 degrees, as in Middlebury's rings) cameras on a
       ring or cap around the object: up is the normal of the plane of their centres, unless they
       look along it (a forward-facing grid).
    3. Otherwise the mean image-up axis (minus rows 1 of R).
    The sign follows the mean image-up axis, or puts the cameras above the target when that is
    ambiguous.
    """
    mean_up = -rotations[:, 1, :].mean(0)
    above = centers.mean(0) - target

    def signed(v: np.ndarray) -> np.ndarray:
        ref = mean_up if abs(v @ mean_up) > 0.2 else above
        return v if v @ ref >= 0 else -v

    xs = rotations[:, 0, :]
    vals, vecs = np.linalg.eigh(xs.T @ xs / len(xs))
    if vals[1] > 0.05 and vals[0] < 0.25 * vals[1]:
        return signed(vecs[:, 0])
    if len(centers) >= 3:
        spread = centers - centers.mean(0)
        w, v = np.linalg.eigh(spread.T @ spread / len(centers))
        normal = v[:, 0]
        looks_along = np.abs(rotations[:, 2, :] @ normal).mean()
        if w[1] > 0.05 * w[2] and w[0] < 0.2 * w[1] and looks_along < 0.7:
            return signed(normal)
    return _unit(mean_up) if np.linalg.norm(mean_up) > 0.3 else None


def preview_cameras(frame: SceneFrame, points: np.ndarray | None = None, width: int = 480,
                    height: int = 360, fov_deg: float = 40.0) -> list[PinholeCamera]:
    """Three viewpoints: front (where the photos were taken), side (90 deg about up), top.

    With points [N,3], each camera is re-aimed and moved so that 98% of them fill the frame;
    otherwise the frame's bounding sphere is fitted.
    """
    f = 0.5 * min(width, height) / np.tan(np.deg2rad(fov_deg) / 2)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    elev = np.deg2rad(20.0)
    front = np.cos(elev) * frame.front + np.sin(elev) * frame.up
    side = np.cos(elev) * frame.right + np.sin(elev) * frame.up
    views = [("front", front, frame.up), ("side", side, frame.up), ("top", frame.up, -frame.front)]
    pts = None if points is None else np.asarray(points, np.float64).reshape(-1, 3)
    if pts is not None:
        pts = pts[np.isfinite(pts).all(1)]
        if len(pts) > 50_000:
            pts = pts[np.random.default_rng(0).choice(len(pts), 50_000, replace=False)]
    cams = []
    for name, d, u in views:
        T = look_at(frame.center + d * frame.radius / np.sin(np.deg2rad(fov_deg) / 2), frame.center, u)
        if pts is not None and len(pts) >= 10:
            T = _fit_view(T, pts, frame.center, 0.9 * (width / 2) / f, 0.9 * (height / 2) / f)
        cams.append(PinholeCamera(name, K, T, width, height))
    return cams


def _fit_view(T: np.ndarray, pts: np.ndarray, center: np.ndarray, tan_x: float, tan_y: float) -> np.ndarray:
    """Keep the viewing direction of cam_from_world T [4,4]; centre it on the 1-99% box of pts [N,3]
    and pull it back just far enough that 98% of them are inside the half-angle tangents."""
    R = T[:3, :3]
    p = (pts - center) @ R.T  # x right, y down, z away from the camera
    lo, hi = np.percentile(p, 1, axis=0), np.percentile(p, 99, axis=0)
    mid = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
    p = p - mid
    need = np.maximum(np.abs(p[:, 0]) / tan_x, np.abs(p[:, 1]) / tan_y) - p[:, 2]
    dist = max(float(np.percentile(need, 98)), float(np.percentile(-p[:, 2], 99)) * 1.2, 1e-6)
    target = center + mid @ R
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = -R @ (target - R[2] * dist)
    return out


def splat_points(cam: PinholeCamera, xyz: np.ndarray, colors: np.ndarray | None = None,
                 normals: np.ndarray | None = None, radius_px: int | None = None,
                 max_points: int = 1_000_000) -> np.ndarray:
    """Z-buffered splat render of points xyz [N,3] (colors [N,3] uint8, normals [N,3]) -> [H,W,3] uint8.

    Each point covers a (2r+1)^2 square; the nearest point wins every pixel. Normals, when given,
    add headlight shading so that the shape reads even where colours are flat.
    """
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    n = len(xyz)
    img = np.empty((cam.height, cam.width, 3), np.uint8)
    img[:] = BACKGROUND
    if n == 0:
        return img
    keep = np.arange(n)
    if n > max_points:
        keep = np.sort(np.random.default_rng(0).choice(n, max_points, replace=False))
    xyz = xyz[keep]
    col = (np.full((len(xyz), 3), 150.0) if colors is None
           else np.asarray(colors, np.float64).reshape(-1, 3)[keep])
    R, t = cam.cam_from_world[:3, :3], cam.cam_from_world[:3, 3]
    pc = xyz @ R.T + t
    front = pc[:, 2] > 1e-6
    pc, col = pc[front], col[front]
    if normals is not None:
        nrm = np.asarray(normals, np.float64).reshape(-1, 3)[keep][front] @ R.T
        view = -pc / np.linalg.norm(pc, axis=1, keepdims=True)
        shade = 0.45 + 0.55 * np.abs(np.sum(nrm * view, axis=1) / (np.linalg.norm(nrm, axis=1) + 1e-12))
        col = col * shade[:, None]
    u = np.rint(cam.K[0, 0] * pc[:, 0] / pc[:, 2] + cam.K[0, 2]).astype(np.int64)
    v = np.rint(cam.K[1, 1] * pc[:, 1] / pc[:, 2] + cam.K[1, 2]).astype(np.int64)
    if radius_px is None:
        radius_px = int(np.clip(round(np.sqrt(0.5 * cam.width * cam.height / max(len(pc), 1)) / 2 + 0.25), 0, 3))
    r = radius_px
    offsets = [(dx, dy) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]
    us = np.concatenate([u + dx for dx, _ in offsets])
    vs = np.concatenate([v + dy for _, dy in offsets])
    zs = np.tile(pc[:, 2], len(offsets))
    ids = np.tile(np.arange(len(pc)), len(offsets))
    inside = (us >= 0) & (us < cam.width) & (vs >= 0) & (vs < cam.height)
    pix = vs[inside] * cam.width + us[inside]
    zs, ids = zs[inside], ids[inside]
    # one sort on pixel index + depth scaled into [0, 0.5): by pixel, nearest first
    zn = (zs - zs.min()) / (np.ptp(zs) * 2 + 1e-12) if len(zs) else zs
    order = np.argsort(pix + zn, kind="stable")
    pix_sorted = pix[order]
    first = np.ones(len(order), bool)
    first[1:] = pix_sorted[1:] != pix_sorted[:-1]
    winners = order[first]
    img.reshape(-1, 3)[pix[winners]] = np.clip(col[ids[winners]], 0, 255).astype(np.uint8)
    return img


def camera_rays(cam: PinholeCamera) -> np.ndarray:
    """World-space rays [H,W,6] (origin, unit direction) through every pixel centre of cam."""
    v, u = np.meshgrid(np.arange(cam.height, dtype=np.float64), np.arange(cam.width, dtype=np.float64),
                       indexing="ij")
    d_cam = np.stack([(u - cam.K[0, 2]) / cam.K[0, 0], (v - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(u)], -1)
    R, t = cam.cam_from_world[:3, :3], cam.cam_from_world[:3, 3]
    d_world = d_cam @ R  # R^T d for row vectors
    d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
    origin = np.broadcast_to(-R.T @ t, d_world.shape)
    return np.concatenate([origin, d_world], -1)


class MeshRenderer:
    """Ray-cast renders of one triangle mesh (vertices [N,3], faces [F,3] int, vertex_colors [N,3]
    uint8) with Open3D's CPU RaycastingScene; the scene (and its BVH) is built once for all views.

    With corner_uvs [F,3,2] (OBJ convention: v = 0 at the bottom row) and texture [S,T,3] uint8 the
    colour comes from the texture (bilinear), with lighter shading: the photos already hold light.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray | None = None,
                 corner_uvs: np.ndarray | None = None, texture: np.ndarray | None = None) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.vertices = np.ascontiguousarray(vertices, np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(faces, np.int64).reshape(-1, 3)
        ok = vertex_colors is not None and len(vertex_colors) == len(self.vertices)
        self.colors = np.asarray(vertex_colors, np.float64).reshape(-1, 3) if ok else None
        textured = texture is not None and corner_uvs is not None and np.shape(corner_uvs) == (len(self.faces), 3, 2)
        self.corner_uvs = np.asarray(corner_uvs, np.float64) if textured else None
        self.texture = np.asarray(texture, np.float64)[..., :3] if textured else None
        self.normals = vertex_normals(self.vertices, self.faces)
        self.scene = o3d.t.geometry.RaycastingScene()
        if len(self.faces):
            self.scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                     o3d.core.Tensor(self.faces.astype(np.uint32)))

    def render(self, cam: PinholeCamera) -> np.ndarray:
        """[H,W,3] uint8 with smooth headlight shading."""
        img = np.empty((cam.height, cam.width, 3), np.uint8)
        img[:] = BACKGROUND
        if len(self.faces) == 0:
            return img
        rays = camera_rays(cam).astype(np.float32)
        hit = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        ok = np.isfinite(hit["t_hit"].numpy())
        if not ok.any():
            return img
        prim = hit["primitive_ids"].numpy()[ok].astype(np.int64)
        uv = hit["primitive_uvs"].numpy()[ok].astype(np.float64)
        bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], -1)  # weights of the face's 3 vertices
        tri = self.faces[prim]
        nrm = np.einsum("nk,nkc->nc", bary, self.normals[tri])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
        cos = np.abs(np.sum(nrm * rays[ok][:, 3:], axis=1))
        shade = 0.3 + 0.7 * cos
        if self.texture is not None:
            uvs = np.einsum("nk,nkc->nc", bary, self.corner_uvs[prim])
            col = sample_texture(self.texture, uvs)
            shade = 0.75 + 0.25 * cos
        elif self.colors is not None:
            col = np.einsum("nk,nkc->nc", bary, self.colors[tri])
        else:
            col = np.full((len(prim), 3), 190.0)
        img[ok] = np.clip(col * shade[:, None], 0, 255).astype(np.uint8)
        return img


def sample_texture(texture: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Bilinear colours [N,3] of texture [S,T,3] at uvs [N,2] in [0,1] (v = 0 at the bottom row), repeating."""
    h, w = texture.shape[:2]
    x = np.mod(uvs[:, 0], 1.0) * w - 0.5
    y = (1.0 - np.mod(uvs[:, 1], 1.0)) * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    xa, xb = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
    ya, yb = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    top = texture[ya, xa] * (1 - fx) + texture[ya, xb] * fx
    bottom = texture[yb, xa] * (1 - fx) + texture[yb, xb] * fx
    return top * (1 - fy) + bottom * fy


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals [N,3] of vertices [N,3], faces [F,3]."""
    if len(faces) == 0:
        return np.zeros_like(vertices)
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    idx = faces.reshape(-1)
    out = np.stack([np.bincount(idx, np.repeat(fn[:, c], 3), minlength=len(vertices)) for c in range(3)], 1)
    return out / (np.linalg.norm(out, axis=1, keepdims=True) + 1e-12)


def mesh_renderer(vertices: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray | None = None,
                  corner_uvs: np.ndarray | None = None, texture: np.ndarray | None = None):
    """A function cam -> [H,W,3] uint8: Open3D ray casting (textured when corner_uvs [F,3,2] and
    texture [S,T,3] are given), or vertex splats when Open3D cannot load."""
    try:
        return MeshRenderer(vertices, faces, vertex_colors, corner_uvs, texture).render
    except (ImportError, OSError) as exc:  # open3d missing, or a system library it needs (libusb)
        logger.warning("open3d unavailable (%s); mesh preview shows splatted vertices", exc)
        return lambda cam: splat_points(cam, vertices, vertex_colors)


def coverage(img: np.ndarray) -> float:
    """Fraction of pixels of a render [H,W,3] that differ from the background."""
    return float(np.any(img != BACKGROUND, axis=-1).mean())

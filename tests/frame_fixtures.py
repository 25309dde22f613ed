"""Synthetic scenes for the sfm/views/inputs tests: a ring of pinhole cameras around a point cloud,
written as a COLMAP model, an MVSNet folder, or a photo folder (random-texture images)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvs_pipeline.geometry.intrinsics import PinholeCamera
from mvs_pipeline.geometry.lookat import look_at as shared_look_at
from mvs_pipeline.io.mvsnet import MVSNetCam, write_cam_txt, write_pair_txt
from mvs_pipeline.stages.sfm.inputs import write_pinhole_model

WIDTH, HEIGHT, FOCAL = 160, 120, 150.0


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world of a camera at ``center`` looking at ``target``, world +y down in the image."""
    return shared_look_at(center, target, up=np.array([0.0, 1.0, 0.0]))


def ring_cameras(n: int = 8, radius: float = 4.0, step_deg: float = 20.0, prefix: str = "img",
                 ext: str = "png") -> list[PinholeCamera]:
    """``n`` cameras on an arc (``step_deg`` apart) of a circle in the xz plane, all looking at the origin."""
    K = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1.0]])
    cams = []
    for i in range(n):
        a = np.radians(i * step_deg)
        C = np.array([radius * np.sin(a), -0.5, -radius * np.cos(a)])
        cams.append(PinholeCamera(f"{prefix}{i:03d}.{ext}", K.copy(), look_at(C, np.zeros(3)), WIDTH, HEIGHT))
    return cams


def project(cam: PinholeCamera, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coords [P,2] and visibility mask [P] of world points X [P,3]."""
    x = X @ cam.cam_from_world[:3, :3].T + cam.cam_from_world[:3, 3]
    z = x[:, 2]
    uv = (x @ cam.K.T)[:, :2] / np.maximum(z, 1e-9)[:, None]
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    return uv, ok


def write_model(model_dir: Path, cams: list[PinholeCamera], points: np.ndarray,
                observed_by: dict[str, np.ndarray] | None = None) -> None:
    """COLMAP model of ``cams`` and ``points`` [P,3]; each point observed by every camera that sees it
    (or by the cameras whose mask in ``observed_by`` is True)."""
    tracks = []
    keep = []
    for p, X in enumerate(points):
        track = []
        for cam in cams:
            uv, ok = project(cam, X[None])
            if observed_by is not None and cam.name in observed_by:
                ok = ok & observed_by[cam.name][p]
            if ok[0]:
                track.append((cam.name, uv[0]))
        if len(track) >= 2:
            tracks.append(track)
            keep.append(p)
    write_pinhole_model(model_dir, cams, points[keep], tracks)


def blob_points(n: int = 300, seed: int = 0, scale: float = 0.6) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-scale, scale, size=(n, 3))


def write_images(folder: Path, names: list[str], width: int = WIDTH, height: int = HEIGHT, seed: int = 0) -> None:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for name in names:
        cv2.imwrite(str(folder / name), rng.integers(0, 255, size=(height, width, 3), dtype=np.uint8))


def write_mvsnet_folder(root: Path, cams: list[PinholeCamera], depth_range=(2.0, 6.0), with_pair: bool = True) -> None:
    """MVSNet layout: images/0000000k.png, cams/0000000k_cam.txt, pair.txt (neighbours on the ring)."""
    names = [f"{i:08d}.png" for i in range(len(cams))]
    write_images(root / "images", names)
    for i, cam in enumerate(cams):
        write_cam_txt(root / "cams" / f"{i:08d}_cam.txt",
                      MVSNetCam(cam.K, cam.cam_from_world, depth_range[0], (depth_range[1] - depth_range[0]) / 191,
                                192, depth_range[1]))
    if with_pair:
        n = len(cams)
        write_pair_txt(root / "pair.txt",
                       {i: [(j, 10.0 - abs(i - j)) for j in sorted(range(n), key=lambda j: abs(i - j)) if j != i][:4]
                        for i in range(n)})


def render_orbit(folder: Path, n: int = 12, step_deg: float = 15.0, width: int = 320, height: int = 240,
                 focal: float = 300.0, seed: int = 0) -> tuple[list[PinholeCamera], dict[str, np.ndarray]]:
    """Render a textured box, sphere and ground slab (open3d raycasting) from ``n`` cameras on an arc.

    The texture is random grey per 6 cm voxel, so SIFT finds stable corners. Writes ``folder/rNN.png``;
    returns the cameras and the z-depth map [H,W] of each image (inf where nothing was hit).
    """
    import cv2
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    box = o3d.geometry.TriangleMesh.create_box(1, 1, 1).translate((-0.5, -0.5, -0.5))
    ball = o3d.geometry.TriangleMesh.create_sphere(0.35).translate((0.0, -0.7, 0.2))
    ground = o3d.geometry.TriangleMesh.create_box(6, 0.05, 6).translate((-3, 0.5, -3))
    for mesh in (box, ball, ground):
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    lut = np.random.default_rng(seed).integers(30, 230, size=(64, 64, 64)).astype(np.uint8)
    K = np.array([[focal, 0, width / 2 - 0.5], [0, focal, height / 2 - 0.5], [0, 0, 1.0]])
    folder.mkdir(parents=True, exist_ok=True)
    cams, depths = [], {}
    for i in range(n):
        a = np.radians(i * step_deg)
        T = look_at(np.array([3 * np.sin(a), -1.2, -3 * np.cos(a)]), np.zeros(3))
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(T),
                                                                  width, height)
        t_hit = scene.cast_rays(rays)["t_hit"].numpy()
        r = rays.numpy()
        hit = np.isfinite(t_hit)
        X = r[..., :3] + r[..., 3:] * np.where(hit, t_hit, 0)[..., None]
        image = np.full((height, width), 255, np.uint8)
        cell = np.floor(X[hit] / 0.06).astype(int) % 64
        image[hit] = lut[cell[:, 0], cell[:, 1], cell[:, 2]]
        name = f"r{i:02d}.png"
        cv2.imwrite(str(folder / name), image)
        z = X @ T[2, :3] + T[2, 3]
        depths[name] = np.where(hit, z, np.inf)
        cams.append(PinholeCamera(name, K.copy(), T, width, height))
    return cams, depths


def write_video(path: Path, images: list[np.ndarray], fps: float = 10.0, fourcc: str = "mp4v") -> Path:
    """Write BGR frames [H,W,3] uint8 as a video through OpenCV's FFmpeg writer."""
    import cv2

    h, w = images[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert writer.isOpened(), f"OpenCV cannot write {fourcc} video {path}"
    for image in images:
        writer.write(image)
    writer.release()
    return path


def motion_blur(image: np.ndarray, length: int = 15) -> np.ndarray:
    """A horizontal motion blur over ``length`` px (what a shaken hand-held frame looks like)."""
    import cv2

    kernel = np.zeros((length, length), np.float32)
    kernel[length // 2, :] = 1.0 / length
    return cv2.filter2D(image, -1, kernel)


def set_mp4_rotation(path: Path, degrees: int) -> None:
    """Give an MP4 the rotation metadata a phone writes: the display matrix of its video track header
    ('tkhd'), 90 = shown rotated a quarter turn clockwise."""
    import struct

    data = bytearray(path.read_bytes())
    at = data.find(b"tkhd")
    assert at > 0, "no track header in the MP4"
    version = data[at + 4]
    matrix = at + 4 + 4 + (20 if version == 0 else 32) + 16
    one = 1 << 16
    a, b = {0: (one, 0), 90: (0, one), 180: (-one, 0), 270: (0, -one)}[degrees]
    data[matrix:matrix + 36] = struct.pack(">9i", a, b, 0, -b, a, 0, 0, 0, 1 << 30)
    path.write_bytes(bytes(data))

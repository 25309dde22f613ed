"""Figures of a finished run's textured mesh and report viewer, as committed under docs/.

    python scripts/texture_figures.py OUT [--photo NAME] [--prefix docs/toy_orbit]

writes PREFIX_textured.png (the photo | the textured mesh rendered from that photo's camera | the
textured mesh from a new viewpoint; CPU ray casting, no GPU) and, when Chromium is installed,
PREFIX_viewer.png (the report's 3D viewer in headless Chromium with software WebGL); both PNGs are
quantised to 256 colours.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import cv2
import numpy as np

from mvs_pipeline.geometry.intrinsics import PinholeCamera
from mvs_pipeline.geometry.lookat import look_at
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.report import build_report
from mvs_pipeline.report.data import load_textured_mesh
from mvs_pipeline.report.render import MeshRenderer, scene_frame
from mvs_pipeline.workspace import Workspace


def textured_figure(ws: Workspace, photo: str | None, height: int = 420) -> np.ndarray:
    t = load_textured_mesh(ws.textured_glb_path)
    if t is None:
        raise SystemExit(f"no textured mesh at {ws.textured_glb_path}; run the mesh stage with mesh.texture: true")
    cams = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    name = photo or sorted(cams)[0]
    cam = cams[name]
    img = cv2.imread(str(ws.images_dir / name))[..., ::-1]
    scale = height / cam.height
    K = cam.K.copy()
    K[:2] *= scale
    w = round(cam.width * scale)
    renderer = MeshRenderer(t.vertices, t.faces, None, t.uvs[t.faces], t.texture)
    same = renderer.render(PinholeCamera(name, K, cam.cam_from_world, w, height))
    # a new viewpoint: 60 degrees around the scene's up axis from the photo, a little higher
    centers = np.stack([c.center for c in cams.values()])
    rots = np.stack([c.cam_from_world[:3, :3] for c in cams.values()])
    frame = scene_frame(t.vertices, centers, rots)
    d = cam.center - frame.center
    a = np.deg2rad(60)
    u = frame.up
    d = d * np.cos(a) + np.cross(u, d) * np.sin(a) + u * (u @ d) * (1 - np.cos(a))
    d = d + 0.25 * np.linalg.norm(d) * u
    novel = renderer.render(PinholeCamera("novel", K, look_at(frame.center + d, frame.center, u), w, height))
    photo_img = cv2.resize(np.ascontiguousarray(img), (w, height), interpolation=cv2.INTER_AREA)
    gap = np.full((height, 8, 3), 255, np.uint8)
    return np.concatenate([photo_img, gap, same, gap, novel], 1)


def viewer_screenshot(ws: Workspace, out: Path) -> bool:
    chromium = next((shutil.which(n) for n in ("chromium", "chromium-browser") if shutil.which(n)), None)
    if chromium is None:
        print("chromium not installed: no viewer screenshot")
        return False
    page = build_report(ws)
    with tempfile.TemporaryDirectory() as tmp:
        base = [chromium, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--hide-scrollbars", f"--user-data-dir={tmp}/profile"]
        dom = subprocess.run([*base, "--dump-dom", page.resolve().as_uri() + "#viewer-check"], capture_output=True,
                             text=True, timeout=120).stdout
        rect = re.search(r'data-viewer-rect="(\d+),(\d+),(\d+),(\d+)"', dom)
        if rect is None:
            print("the viewer did not report its position: no screenshot")
            return False
        x, y, w, h = (int(v) for v in rect.groups())
        shot = Path(tmp) / "shot.png"
        subprocess.run([*base, f"--screenshot={shot}", f"--window-size=1280,{y + h + 80}", page.resolve().as_uri()],
                       capture_output=True, timeout=120)
        img = cv2.imread(str(shot))
    _save(out, img[max(0, y - 60):y + h + 64, :, ::-1])
    return True


def _save(path: Path, rgb: np.ndarray) -> None:
    """PNG quantised to 256 colours (docs figures stay a few hundred KB)."""
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(rgb)).quantize(256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="finished workspace (mesh stage run with texture on)")
    ap.add_argument("--photo", help="registered photo whose camera the render uses (default: the first)")
    ap.add_argument("--prefix", default="docs/texture", help="output path prefix")
    args = ap.parse_args()
    ws = Workspace(args.out)
    fig = textured_figure(ws, args.photo)
    path = Path(f"{args.prefix}_textured.png")
    _save(path, fig)
    print(f"wrote {path}")
    if viewer_screenshot(ws, Path(f"{args.prefix}_viewer.png")):
        print(f"wrote {args.prefix}_viewer.png")


if __name__ == "__main__":
    main()

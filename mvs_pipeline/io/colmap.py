"""Reading COLMAP models (via pycolmap) into plain numpy cameras keyed by image name."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.intrinsics import PinholeCamera


@dataclass
class SparseModel:
    """Cameras keyed by image name plus the sparse points and which images observe them."""

    cameras: dict[str, PinholeCamera]
    points: np.ndarray  # [P,3] world xyz
    colors: np.ndarray  # [P,3] uint8
    errors: np.ndarray  # [P] reprojection error in px
    observers: list[list[str]] = field(default_factory=list)  # per point, names of observing images


def load_reconstruction(model_dir: Path | str):
    """pycolmap.Reconstruction from a folder with cameras/images/points3D (.bin or .txt)."""
    import pycolmap

    model_dir = Path(model_dir)
    has_bin = all((model_dir / f"{n}.bin").is_file() for n in ("cameras", "images", "points3D"))
    has_txt = all((model_dir / f"{n}.txt").is_file() for n in ("cameras", "images", "points3D"))
    if not (has_bin or has_txt):
        raise InputError(f"no COLMAP model in {model_dir} (expected cameras, images, points3D .bin or .txt)")
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # noqa: BLE001 - pycolmap raises generic errors for corrupt files
        raise InputError(f"cannot read COLMAP model in {model_dir}: {exc}") from None


def camera_matrix(camera) -> np.ndarray:
    """K [3,3] of a pycolmap camera whose model is PINHOLE or SIMPLE_PINHOLE."""
    if camera.model_name not in ("PINHOLE", "SIMPLE_PINHOLE"):
        raise InputError(
            f"camera {camera.camera_id} has model {camera.model_name}; depth stages need undistorted "
            "PINHOLE cameras (run the sfm stage, or undistort the model with COLMAP first)"
        )
    return np.asarray(camera.calibration_matrix(), dtype=np.float64)


def read_sparse_model(model_dir: Path | str, with_points: bool = True) -> SparseModel:
    """Read a PINHOLE COLMAP model into a :class:`SparseModel` keyed by image name."""
    rec = load_reconstruction(model_dir)
    cameras: dict[str, PinholeCamera] = {}
    id_to_name: dict[int, str] = {}
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        cam = rec.camera(image.camera_id)
        T = np.eye(4)
        T[:3, :] = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
        cameras[image.name] = PinholeCamera(image.name, camera_matrix(cam), T, int(cam.width), int(cam.height))
        id_to_name[image_id] = image.name
    if not with_points or rec.num_points3D() == 0:
        empty = np.zeros((0, 3))
        return SparseModel(cameras, empty, np.zeros((0, 3), np.uint8), np.zeros(0), [])
    pts, cols, errs, obs = [], [], [], []
    for _, p in rec.points3D.items():
        pts.append(np.asarray(p.xyz))
        cols.append(np.asarray(p.color))
        errs.append(float(p.error))
        obs.append(sorted({id_to_name[el.image_id] for el in p.track.elements if el.image_id in id_to_name}))
    return SparseModel(cameras, np.asarray(pts, np.float64), np.asarray(cols, np.uint8),
                       np.asarray(errs, np.float64), obs)

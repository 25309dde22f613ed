"""A Middlebury multi-view set (``*_par.txt`` cameras, e.g. dinoSparseRing) as an MVSNet folder that
`mvs-recon` reads as known cameras, with each view's depth range from the object's bounding box.

    python scripts/middlebury_to_mvsnet.py ../shared/datasets/middlebury_dinoSparseRing DEST \\
        --bbox -0.061897 -0.018874 -0.057845 0.010897 0.068227 0.015495

writes DEST/images/00000000.png ..., DEST/cams/00000000_cam.txt (world-to-camera extrinsic, K, and
"depth_min depth_interval 192 depth_max": the box corners' depths, widened by ``--margin``) and
DEST/pair.txt (for each view the others whose optical axes are within 60 degrees, scored by a
Gaussian of the angle around 10 degrees, best first). The bounding box is in the set's README.
Used for the dino's pseudo-labels (docs/training.md, phase 9), whose SfM registers 3 of 16 photos.
"""

from __future__ import annotations

import argparse
import itertools
import shutil
from pathlib import Path

import numpy as np

from mvs_pipeline.io.middlebury import read_middlebury_par
from mvs_pipeline.io.mvsnet import MVSNetCam, write_cam_txt, write_pair_txt


def depth_range(R: np.ndarray, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, margin: float) -> tuple[float, float]:
    """(min, max) camera depth of the 8 corners of the box [lo, hi], widened by ``margin`` (relative)."""
    corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    z = (corners @ R.T + t)[:, 2]
    return float(z.min() * (1 - margin)), float(z.max() * (1 + margin))


def view_pairs(axes: list[np.ndarray], max_angle: float = 60.0, best: float = 10.0, count: int = 10
               ) -> dict[int, list[tuple[int, float]]]:
    """Ranked sources per view from the angles between optical axes (unit vectors)."""
    pairs = {}
    for i, a in enumerate(axes):
        scored = []
        for j, b in enumerate(axes):
            angle = float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))
            if j != i and angle < max_angle:
                scored.append((j, float(np.exp(-((angle - best) ** 2) / (2 * best ** 2)))))
        pairs[i] = sorted(scored, key=lambda s: -s[1])[:count]
    return pairs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("dest", type=Path)
    ap.add_argument("--bbox", type=float, nargs=6, required=True, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"))
    ap.add_argument("--margin", type=float, default=0.05)
    args = ap.parse_args()
    par = sorted(args.src.glob("*_par.txt"))
    if len(par) != 1:
        raise SystemExit(f"middlebury_to_mvsnet: expected one *_par.txt in {args.src}, found {len(par)}")
    if args.dest.exists() and any(args.dest.iterdir()):
        raise SystemExit(f"middlebury_to_mvsnet: {args.dest} is not empty")
    lo, hi = np.array(args.bbox[:3]), np.array(args.bbox[3:])
    (args.dest / "images").mkdir(parents=True, exist_ok=True)
    (args.dest / "cams").mkdir(exist_ok=True)
    axes = []
    for i, (name, K, R, t) in enumerate(read_middlebury_par(par[0])):
        dmin, dmax = depth_range(R, t, lo, hi, args.margin)
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = R, t
        shutil.copyfile(args.src / name, args.dest / "images" / f"{i:08d}{Path(name).suffix}")
        write_cam_txt(args.dest / "cams" / f"{i:08d}_cam.txt",
                      MVSNetCam(K=K, cam_from_world=E, depth_min=dmin, depth_interval=(dmax - dmin) / 191,
                                depth_num=192, depth_max=dmax))
        axes.append(R[2])
    write_pair_txt(args.dest / "pair.txt", view_pairs(axes))
    print(f"{len(axes)} views -> {args.dest}")


if __name__ == "__main__":
    main()

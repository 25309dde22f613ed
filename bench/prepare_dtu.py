"""Turn the IDR/NeuS-layout DTU scan (../shared/datasets/dtu_scan24) into an MVSNet folder that the
pipeline reads with its known cameras (no SfM): images/, cams/ (DTU's depth range 425-935 mm),
masks/ (the object masks) and pair.txt (the nearest views by optical axis).

    python bench/prepare_dtu.py ../shared/datasets/dtu_scan24 /tmp/dtu24 [--views 0-48]

The benchmarks then run on it like on any photo set, e.g. ``python bench/bench_adapt.py /tmp/dtu24``;
bench_adapt restricts consistency and fusion to masks/ when the folder has one.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from mvs_pipeline.data.stats import axis_neighbours
from mvs_pipeline.io.idr import read_idr_cameras
from mvs_pipeline.io.mvsnet import MVSNetCam, write_cam_txt, write_pair_txt

DTU_DEPTH_MIN, DTU_DEPTH_MAX = 425.0, 935.0  # mm, the range MVSNet-style DTU evaluations use
PAIRS = 10


def parse_views(spec: str, n: int) -> list[int]:
    """'0-48' or '1,5,9' or '0-48:2' (every 2nd) -> sorted ids < n."""
    out: set[int] = set()
    for part in spec.split(","):
        rng, _, step = part.partition(":")
        lo, _, hi = rng.partition("-")
        ids = range(int(lo), int(hi or lo) + 1, int(step or 1))
        out.update(i for i in ids if 0 <= i < n)
    if not out:
        raise SystemExit(f"--views {spec!r} selects none of the {n} views")
    return sorted(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scan", type=Path, help="IDR layout: images/, mask/, cameras_sphere.npz")
    ap.add_argument("out", type=Path)
    ap.add_argument("--views", default="0-48", help="view ids, e.g. 0-48, 0-48:2, 1,5,9")
    args = ap.parse_args()
    if not (args.scan / "cameras_sphere.npz").is_file():
        raise SystemExit(f"{args.scan} has no cameras_sphere.npz (not an IDR/NeuS-layout scan)")
    Ks, poses = read_idr_cameras(args.scan / "cameras_sphere.npz")
    images = sorted((args.scan / "images").iterdir())
    if len(images) != len(Ks):
        raise SystemExit(f"{len(images)} images but {len(Ks)} cameras in {args.scan}")
    ids = parse_views(args.views, len(Ks))
    if args.out.exists():
        raise SystemExit(f"{args.out} exists; remove it first")
    for sub in ("images", "cams", "masks"):
        (args.out / sub).mkdir(parents=True)
    interval = (DTU_DEPTH_MAX - DTU_DEPTH_MIN) / 191
    for i in ids:
        stem = f"{i:08d}"
        shutil.copyfile(images[i], args.out / "images" / f"{stem}{images[i].suffix}")
        mask = args.scan / "mask" / f"{i:03d}.png"
        if mask.is_file():
            shutil.copyfile(mask, args.out / "masks" / f"{stem}.png")
        write_cam_txt(args.out / "cams" / f"{stem}_cam.txt",
                      MVSNetCam(K=Ks[i], cam_from_world=poses[i], depth_min=DTU_DEPTH_MIN,
                                depth_interval=interval, depth_num=192, depth_max=DTU_DEPTH_MAX))
    chosen = poses[ids]
    pairs = {i: [(ids[b], cos) for b, cos in axis_neighbours(chosen, a, PAIRS)] for a, i in enumerate(ids)}
    write_pair_txt(args.out / "pair.txt", pairs)
    print(f"wrote {len(ids)} views of {args.scan.name} to {args.out} (depth {DTU_DEPTH_MIN:g}-{DTU_DEPTH_MAX:g})")


if __name__ == "__main__":
    main()

"""How much a synthetic training set looks like real captures (issue #10), measured, not guessed.

For photo folders: the median 7x7 local standard deviation of grey in [0,1] at 320 px width, over
the object (DTU-style ``mask/`` folder beside ``images/``) or, without masks, over pixels brighter
than ``--min-grey`` (Middlebury's black backgrounds); the all-pixel median is printed too. With
``cameras_sphere.npz`` (DTU), the angles to the 4 nearest cameras by optical axis.

For a synthetic set (an MVSNet-layout folder with ``depths/``, or ``--render N`` fresh scenes
in a temporary folder, timed): the same texture measure over surface pixels (GT depth > 0), the
median triangulation angle between each reference and its rank-1..4 ``pair.txt`` sources, the
median depth_max / depth_min of the cam files and the share of GT pixels inside that range.

    python bench/synth_stats.py --photos ../shared/datasets/dtu_scan24 \\
        --photos ../shared/datasets/middlebury_templeSparseRing --render 6 --views 24 --seed 0
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mvs_pipeline.data.stats import axis_neighbour_angles, source_angles, texture_level  # noqa: E402
from mvs_pipeline.io.idr import read_idr_cameras  # noqa: E402
from mvs_pipeline.io.mvsnet import read_cam_txt, read_pair_txt  # noqa: E402

IMAGE_EXT = (".png", ".jpg", ".jpeg")


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXT)


def photo_stats(root: Path, min_grey: float) -> dict:
    if not root.is_dir():
        raise SystemExit(f"photo folder {root} not found")
    image_dir = root / "images" if (root / "images").is_dir() else root
    mask_dir = root / "mask" if (root / "mask").is_dir() else None
    images = _images(image_dir)
    masks = _images(mask_dir) if mask_dir else []
    if not images:
        raise SystemExit(f"no images in {image_dir}")
    fg, every = [], []
    for k, path in enumerate(images):
        img = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        if masks:
            mask = cv2.imread(str(masks[k]), cv2.IMREAD_GRAYSCALE) > 127
        else:
            mask = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) > 255 * min_grey
        fg.append(texture_level(img, mask))
        every.append(texture_level(img))
    out = {"name": root.name, "images": len(images), "foreground": "mask/" if masks else f"grey > {min_grey:g}",
           "texture": float(np.nanmedian(fg)), "texture_all": float(np.median(every))}
    cams = root / "cameras_sphere.npz"
    if cams.exists():
        out["axis_angles"] = np.median(axis_neighbour_angles(read_idr_cameras(cams)[1]), axis=0).tolist()
    return out


def synth_stats(root: Path, ranks: int = 4) -> dict:
    if not root.is_dir():
        raise SystemExit(f"synthetic set {root} not found")
    scenes = sorted(p for p in root.iterdir() if (p / "pair.txt").exists() and (p / "depths").is_dir())
    if not scenes:
        raise SystemExit(f"no MVSNet scenes with depths/ under {root}")
    textures, angles, ratios, inside, flat = [], [], [], [], []
    for scene in scenes:
        ids = sorted(int(p.stem) for p in (scene / "depths").glob("*.npy"))
        cams = [read_cam_txt(scene / "cams" / f"{i:08d}_cam.txt") for i in ids]
        depths = np.stack([np.load(scene / "depths" / f"{i:08d}.npy") for i in ids])
        image_paths = {int(p.stem): p for p in _images(scene / "images")}
        for i, cam, depth in zip(ids, cams, depths, strict=True):
            img = cv2.cvtColor(cv2.imread(str(image_paths[i])), cv2.COLOR_BGR2RGB)
            textures.append(texture_level(img, depth > 0))
            flat.append(textures[-1] < 0.01)
            dmin, dmax = cam.depth_range()
            ratios.append(dmax / dmin)
            valid = depth[depth > 0]
            inside.append(float(((valid >= dmin) & (valid <= dmax)).mean()) if len(valid) else np.nan)
        pairs = read_pair_txt(scene / "pair.txt")
        index = {v: k for k, v in enumerate(ids)}
        pairs = {index[r]: [(index[s], sc) for s, sc in src if s in index] for r, src in pairs.items() if r in index}
        K = np.stack([c.K for c in cams])
        T = np.stack([c.cam_from_world for c in cams])
        angles.append(source_angles(K, T, depths, pairs, ranks))
    a = np.concatenate(angles)
    return {"scenes": len(scenes), "views": len(textures), "texture": float(np.nanmedian(textures)),
            "texture_p10_p90": np.nanpercentile(textures, [10, 90]).tolist(),
            "flat_views": float(np.mean(flat)), "angles": np.nanmedian(a, axis=0).tolist(),
            "range_ratio": float(np.median(ratios)), "range_ratio_p10_p90": np.percentile(ratios, [10, 90]).tolist(),
            "gt_in_range": float(np.nanmean(inside))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--photos", type=Path, action="append", default=[], help="photo folder (repeatable)")
    ap.add_argument("--min-grey", type=float, default=0.1, help="foreground of unmasked photos: grey above this")
    ap.add_argument("--synth", type=Path, action="append", default=[], help="MVSNet-layout set (repeatable)")
    ap.add_argument("--render", type=int, default=0, help="render this many fresh scenes and measure them")
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", default="256x320")
    ap.add_argument("--layout", default="any")
    ap.add_argument("--keep", type=Path, default=None, help="render into this folder instead of a temporary one")
    args = ap.parse_args()

    for root in args.photos:
        s = photo_stats(root, args.min_grey)
        line = (f"photos {s['name']:32s} {s['images']:3d} images  texture {s['texture']:.4f} "
                f"(over {s['foreground']}; all pixels {s['texture_all']:.4f})")
        if "axis_angles" in s:
            line += "  axis angle to nearest 1-4: " + " ".join(f"{x:.1f}" for x in s["axis_angles"])
        print(line)
    sets = list(args.synth)
    tmp = None
    if args.render:
        from mvs_pipeline.data.synthetic import SynthConfig, generate

        h, w = (int(x) for x in args.size.split("x"))
        out = args.keep
        if out is None:
            tmp = tempfile.TemporaryDirectory()
            out = Path(tmp.name)
        t0, c0 = time.perf_counter(), time.process_time()
        cfg = SynthConfig(height=h, width=w, views=args.views, layout=args.layout)
        gen = generate(out, args.render, args.seed, cfg)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        n = gen["rendered"] * args.views
        print(f"rendered {gen['rendered']} scenes x {args.views} views at {args.size} in {wall:.1f} s wall, "
              f"{cpu:.1f} s CPU: {60 * n / wall:.1f} views/min (1 process), {cpu / max(n, 1):.2f} CPU-s/view "
              f"({60 * n / max(cpu, 1e-9):.0f} views/min per free core)")
        sets.append(out)
    for root in sets:
        s = synth_stats(root)
        print(f"synth  {root.name:32s} {s['scenes']} scenes, {s['views']} views  texture {s['texture']:.4f} "
              f"(p10-p90 {s['texture_p10_p90'][0]:.4f}-{s['texture_p10_p90'][1]:.4f}, views < 0.01: "
              f"{100 * s['flat_views']:.0f} %)")
        print("       source angle rank 1-4 (median, deg): " + " ".join(f"{x:.1f}" for x in s["angles"]))
        print(f"       depth max/min median {s['range_ratio']:.2f} (p10-p90 {s['range_ratio_p10_p90'][0]:.2f}-"
              f"{s['range_ratio_p10_p90'][1]:.2f}); GT pixels inside the range {100 * s['gt_in_range']:.1f} % (mean)")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()

"""The same rendered photos in the formats people hand us (issue 38): PNG at render size, HEIC, and JPEG
upsampled to 2 MP and to 24 MP; one default ``mvs-recon PHOTOS OUT`` run on each, its cloud scored
against the truth, its wall time and peak memory measured.

One tuning-half suite scene (``mvs_pipeline/data/suite_scenes.py``; default ``object-0``, 30 photos,
480x360) is rendered once into data/bench_formats/ (git-ignored; the MVSNet folder with its true depth,
cameras and ``gt_mesh.ply``), and its rendered pixels (before the simulated camera's JPEG) are written as

* ``png``: PNG at render size (480x360);
* ``heic``: HEIC through pillow-heif at quality ``HEIC_QUALITY``, without EXIF (the PNGs carry none, so
  there is no focal length to copy: every run estimates its intrinsics the same way);
* ``jpeg2mp``: Lanczos-upsampled to 1633x1225 (2.0 MP), JPEG quality 95;
* ``jpeg24mp``: Lanczos-upsampled to 5657x4243 (24.0 MP), JPEG quality 95.

No cameras are given: SfM estimates its own intrinsics on every run (an upsampled photo's K is the
rendered K scaled by the same factor, which is what it should find). The default config stages photos at
``sfm.max_image_size`` 1600 px, so ``png``/``heic`` run at 480x360 and both JPEGs at 1600x1200: 2 MP and
24 MP differ only in what decoding and staging cost (the cost of resolution, not of the pipeline), while
PNG against 2 MP also changes the working resolution.

Each run is its own process (``python -m mvs_pipeline``, this checkout), under ``/usr/bin/time -v``
(its "Maximum resident set size": the largest RSS any process of the tree reached) while a thread sums
the RSS of the whole process tree every 0.1 s (psutil; its peak is the second figure). Per-stage times
come from each stage's ``summary.json`` (sfm's steps: staging, features, matching, mapping,
undistortion). The cloud (``fused/fused.ply``) is brought into the truth's frame as the suite does
(bench_dense.gt_similarity: a similarity on the run's cameras against the rendered ones) and scored by
suite.score (F, precision, recall at tau = 1 % of the true points' box diagonal).

Printed and merged into ``bench/results/formats_<scene>.json`` (``--json``): per format F / precision
/ recall, |F - F(png)| (target <= ``F_TARGET``), |F(24 MP) - F(2 MP)|, wall time and peak RSS with
their ratios 24 MP / 2 MP.

    flock /tmp/heavy.lock python bench/bench_formats.py --formats png          # one format a lock hold
    flock /tmp/heavy.lock python bench/bench_formats.py --formats jpeg24mp
    python bench/bench_formats.py --table                                       # the figures so far
    flock /tmp/heavy.lock python bench/bench_formats.py --photos 6 --json /tmp/formats_smoke.json  # smoke

``--streaming`` measures instead what the photos' size costs in the two steps that touch every photo at its
own size or at the working size, each in a fresh process (after the imports its peak, /proc VmHWM, is
reset through /proc/self/clear_refs: base = VmRSS then, peak = VmHWM at the end; ``ru_maxrss`` would keep
the RSS of the bench process that forked it): staging (``find_photos`` + ``stage_photos`` to 1600 px) of
3 and of 12 JPEGs of 48 MP (8000x6000, the renders upsampled as above), of 3 HEICs of 48 MP and of the 30
JPEGs of 24 MP; and undistortion
(``undistort_images``) of 10 and of 40 photos of 1600x1200 with one camera each (a mixed folder), this
checkout against ``--before-code`` (default /work/main: the code before streaming the tables). A
streaming step's peak does not grow with the number of photos.

    flock /tmp/heavy.lock python bench/bench_formats.py --streaming [--before-code /work/main]

``--photos N`` runs on the first N photos only (runs under data/bench_formats/runs/<scene>-N).
``--set KEY=VALUE`` passes a config override to every run (the JSON records it). Times are only
meaningful on a quiet machine: run each under ``flock /tmp/heavy.lock``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # this checkout's package, not an installed one

import numpy as np  # noqa: E402
from bench_add import cloud_score, stage_times  # noqa: E402
from suite import Truth  # noqa: E402

from mvs_pipeline.data.suite_scenes import SuiteRender, render_suite_scene, split, write_suite_scene  # noqa: E402

ROOT = REPO / "data" / "bench_formats"
RESULTS = REPO / "bench" / "results"
FORMATS = {"png": None, "heic": None, "jpeg2mp": (1633, 1225), "jpeg24mp": (5657, 4243)}
"""Format -> the (width, height) it is upsampled to (None: render size)."""
HEIC_QUALITY = 95
JPEG_QUALITY = 95
F_TARGET = 0.005


def ensure_scene(kind: str, seed: int, views: int) -> tuple[Path, np.ndarray]:
    """The scene's MVSNet folder (rendered once) and its rendered pixels, RGB uint8 [V,H,W,3]."""
    scene = ROOT / f"{kind}-{seed}-{views}"
    pixels = scene / "render.npz"
    if not (scene / "scene.json").is_file() or not pixels.is_file():
        render = SuiteRender(views=views)
        t = time.perf_counter()
        data = render_suite_scene(kind, seed, render)
        write_suite_scene(scene, data, render)
        tmp = scene / "render.tmp.npz"
        np.savez(tmp, images=np.stack(data["images"]))
        tmp.replace(pixels)
        print(f"rendered {scene.name}: {views} views {render.width}x{render.height} in "
              f"{time.perf_counter() - t:.0f} s", flush=True)
    return scene, np.load(pixels)["images"]


def write_format(images: np.ndarray, fmt: str, folder: Path) -> Path:
    """The photos [V,H,W,3] written as ``fmt`` into ``folder`` (once; a ``.done`` file marks it complete)."""
    from PIL import Image

    if (folder / ".done").is_file():
        return folder
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    size = FORMATS[fmt]
    t = time.perf_counter()
    for i, rgb in enumerate(images):
        im = Image.fromarray(rgb)
        if size is not None:
            im = im.resize(size, Image.Resampling.LANCZOS)
        if fmt == "png":
            im.save(folder / f"{i:08d}.png")
        elif fmt == "heic":
            from pillow_heif import register_heif_opener

            register_heif_opener()
            im.save(folder / f"{i:08d}.heic", quality=HEIC_QUALITY)
        else:
            im.save(folder / f"{i:08d}.jpg", quality=JPEG_QUALITY)
    (folder / ".done").write_text("")
    print(f"wrote {len(images)} photos as {fmt} in {time.perf_counter() - t:.0f} s -> {folder}", flush=True)
    return folder


def folder_facts(folder: Path) -> dict:
    from PIL import Image

    from mvs_pipeline.io.photos import register_heif

    register_heif()
    files = sorted(p for p in folder.iterdir() if not p.name.startswith("."))
    with Image.open(files[0]) as im:
        w, h = im.size
    return {"photos": len(files), "size": [w, h], "megapixels": round(w * h / 1e6, 2),
            "bytes_total": sum(p.stat().st_size for p in files)}


class TreeRss:
    """Peak of the summed RSS of a process and all its descendants, polled every ``interval`` s."""

    def __init__(self, pid: int, interval: float = 0.1):
        import psutil

        self.peak = 0
        self._root = psutil.Process(pid)
        self._stop = threading.Event()
        self._interval = interval
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        import psutil

        while not self._stop.is_set():
            try:
                procs = [self._root, *self._root.children(recursive=True)]
            except psutil.Error:
                return
            total = 0
            for p in procs:
                try:
                    total += p.memory_info().rss
                except psutil.Error:
                    pass
            self.peak = max(self.peak, total)
            self._stop.wait(self._interval)

    def stop(self) -> int:
        self._stop.set()
        self._thread.join()
        return self.peak


def run_recon(photos: Path, out: Path, sets: list[str]) -> dict:
    """One default ``mvs-recon PHOTOS OUT`` in a fresh process: wall seconds, peak RSS (time -v's and the
    polled tree sum), the stage times."""
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rusage = out.parent / f"{out.name}.time"
    log = out.parent / f"{out.name}.log"
    cmd = ["/usr/bin/time", "-v", "-o", str(rusage), sys.executable, "-m", "mvs_pipeline", str(photos), str(out),
           *(x for s in sets for x in ("--set", s))]
    t = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT)
        tree = TreeRss(proc.pid)
        rc = proc.wait()
    wall = time.perf_counter() - t
    tree_peak = tree.stop()
    if rc != 0:
        sys.exit(f"bench_formats: `mvs-recon {photos} {out}` failed (exit {rc}); see {log}:\n"
                 + "\n".join(log.read_text(errors="replace").splitlines()[-20:]))
    maxrss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", rusage.read_text()).group(1))
    sfm = json.loads((out / "sfm" / "summary.json").read_text())
    return {"wall_s": round(wall, 1), "peak_rss_mb": round(maxrss_kb / 1024, 1),
            "peak_tree_rss_polled_mb": round(tree_peak / 2**20, 1), "stages_s": stage_times(out),
            "sfm_steps_s": sfm.get("steps_s", {}), "registered": sfm.get("num_registered"),
            "staged_size": _staged_size(out)}


def _staged_size(out: Path) -> list[int] | None:
    from PIL import Image

    images = sorted((out / "images").iterdir()) if (out / "images").is_dir() else []
    if not images:
        return None
    with Image.open(images[0]) as im:
        return list(im.size)


def compare(runs: dict) -> dict:
    """|F - F(png)| per format, |F(24 MP) - F(2 MP)|, and the 24 MP / 2 MP ratios of time and memory."""
    out: dict = {"f_target": F_TARGET}
    if "png" in runs:
        f0 = runs["png"]["score"]["fscore"]
        out["f_diff_vs_png"] = {k: round(abs(r["score"]["fscore"] - f0), 4) for k, r in runs.items() if k != "png"}
        out["f_within_target_vs_png"] = {k: v <= F_TARGET for k, v in out["f_diff_vs_png"].items()}
    if "jpeg2mp" in runs and "jpeg24mp" in runs:
        lo, hi = runs["jpeg2mp"], runs["jpeg24mp"]
        out["f_diff_24mp_vs_2mp"] = round(abs(hi["score"]["fscore"] - lo["score"]["fscore"]), 4)
        out["24mp_over_2mp"] = {
            "wall": round(hi["wall_s"] / lo["wall_s"], 3),
            "peak_rss": round(hi["peak_rss_mb"] / lo["peak_rss_mb"], 3),
            "peak_tree_rss_polled": round(hi["peak_tree_rss_polled_mb"] / lo["peak_tree_rss_polled_mb"], 3),
            "staging": round(hi["sfm_steps_s"].get("staging", 0) / max(lo["sfm_steps_s"].get("staging", 0), 1e-9), 3),
        }
    return out


def print_table(data: dict) -> None:
    print(f"{data['scene']} ({data['split']} half), {data['photos']} photos, config default "
          f"{' '.join(data['sets'])}")
    print(f"{'format':9s} {'size':>10s} {'MB':>7s} | {'F':>6s} {'P':>6s} {'R':>6s} {'|dF|':>6s} | {'wall s':>7s} "
          f"{'peak MB':>8s} {'tree MB':>8s} {'stage s':>7s} {'sfm s':>6s} {'depth s':>7s} {'fuse s':>6s} "
          f"{'mesh s':>6s} {'reg':>4s}")
    cmp_ = data.get("comparison", {})
    for fmt, r in data["runs"].items():
        st, sc = r["stages_s"], r["score"]
        dfv = cmp_.get("f_diff_vs_png", {}).get(fmt)
        print(f"{fmt:9s} {'x'.join(map(str, r['input']['size'])):>10s} {r['input']['bytes_total'] / 1e6:7.1f} | "
              f"{sc['fscore']:6.4f} {sc['precision']:6.4f} {sc['recall']:6.4f} "
              f"{'-' if dfv is None else f'{dfv:.4f}':>6s} | {r['wall_s']:7.1f} {r['peak_rss_mb']:8.0f} "
              f"{r['peak_tree_rss_polled_mb']:8.0f} {r['sfm_steps_s'].get('staging', float('nan')):7.1f} "
              f"{st.get('sfm', 0):6.1f} {st.get('depth', 0):7.1f} {st.get('fuse', 0):6.1f} {st.get('mesh', 0):6.1f} "
              f"{r['registered']:>4}")
    if "24mp_over_2mp" in cmp_:
        print(f"24 MP / 2 MP: wall {cmp_['24mp_over_2mp']['wall']}, peak RSS {cmp_['24mp_over_2mp']['peak_rss']} "
              f"(polled tree {cmp_['24mp_over_2mp']['peak_tree_rss_polled']}), staging "
              f"{cmp_['24mp_over_2mp']['staging']}; |F(24 MP) - F(2 MP)| {cmp_['f_diff_24mp_vs_2mp']}")
    if "f_diff_vs_png" in cmp_:
        print(f"|F - F(png)| (target <= {F_TARGET}): {cmp_['f_diff_vs_png']}")
    for step, rows in data.get("streaming", {}).items():
        for label, r in rows.items():
            print(f"{step} {label}: {r['photos']} photos, peak {r['peak_mb']:.0f} MiB = {r['base_mb']:.0f} after the "
                  f"imports + {r['added_mb']:.0f}, {r['seconds']} s ({r['code']})")


STREAM_WORKER = r"""
import json, sys, time
from pathlib import Path

step, src, out = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
import cv2, pycolmap, PIL.Image, mvs_pipeline
from mvs_pipeline.io.photos import register_heif
from mvs_pipeline.stages.sfm.inputs import find_photos, stage_photos
from mvs_pipeline.stages.sfm.undistort import undistort_images

register_heif()


def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) / 1024


with open("/proc/self/clear_refs", "w") as fh:
    fh.write("5")  # the peak (VmHWM) starts again from the RSS now, after the imports
base = status("VmRSS:")
t = time.perf_counter()
if step == "stage":
    photos = find_photos(src)
    count = len(stage_photos(photos, out, 1600))
else:
    count = undistort_images(src / "model", src / "photos", out, 1600)
print(json.dumps({"code": str(Path(mvs_pipeline.__file__).parent.parent), "photos": count,
                  "base_mb": round(base, 1), "peak_mb": round(status("VmHWM:"), 1),
                  "added_mb": round(status("VmHWM:") - base, 1),
                  "seconds": round(time.perf_counter() - t, 2)}))
"""


def stream_worker(step: str, src: Path, out: Path, code: Path) -> dict:
    """One staging or undistortion in a fresh process importing the package from ``code``."""
    if out.exists():
        shutil.rmtree(out)
    env = {**os.environ, "PYTHONPATH": str(code)}
    res = subprocess.run([sys.executable, "-c", STREAM_WORKER, step, str(src), str(out)], capture_output=True,
                         text=True, env=env, cwd=code)
    if res.returncode != 0:
        sys.exit(f"bench_formats: the {step} worker failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def mixed_cameras_folder(folder: Path, count: int, size: tuple[int, int] = (1600, 1200)) -> Path:
    """``count`` photos of ``size`` (textured noise, JPEG) and a COLMAP model with one camera per photo (each
    its own focal length, as photos of many phones), on a ring looking at the origin (written once)."""
    import cv2

    from mvs_pipeline.geometry.intrinsics import PinholeCamera
    from mvs_pipeline.geometry.lookat import look_at
    from mvs_pipeline.stages.sfm.inputs import write_pinhole_model

    if (folder / ".done").is_file():
        return folder
    if folder.exists():
        shutil.rmtree(folder)
    (folder / "photos").mkdir(parents=True)
    w, h = size
    rng = np.random.default_rng(0)
    cams = []
    for i in range(count):
        a = 2 * np.pi * i / count
        K = np.array([[1300.0 + 5 * i, 0, w / 2], [0, 1300.0 + 5 * i, h / 2], [0, 0, 1]])
        cams.append(PinholeCamera(f"{i:04d}.jpg", K, look_at(np.array([4 * np.sin(a), 4 * np.cos(a), 1.0]),
                                                             np.zeros(3)), w, h))
        noise = rng.integers(0, 255, size=(h // 8, w // 8, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / "photos" / cams[-1].name), cv2.resize(noise, size, interpolation=cv2.INTER_CUBIC))
    write_pinhole_model(folder / "model", cams)
    (folder / ".done").write_text("")
    return folder


def streaming(images: np.ndarray, tag: str, before: Path) -> dict:
    """The staging and undistortion figures of ``--streaming`` (see the module's docstring)."""
    work = ROOT / "streaming"
    big = work / "photos48mp"
    if not (big / ".done").is_file():
        from PIL import Image

        if big.exists():
            shutil.rmtree(big)
        big.mkdir(parents=True)
        for i, rgb in enumerate(images[:12]):
            Image.fromarray(rgb).resize((8000, 6000), Image.Resampling.LANCZOS).save(big / f"{i:08d}.jpg",
                                                                                      quality=JPEG_QUALITY)
        (big / ".done").write_text("")
    few = work / "photos48mp_3"
    if not few.is_dir():
        few.mkdir(parents=True)
        for p in sorted(big.glob("*.jpg"))[:3]:
            os.link(p, few / p.name)
    heic = work / "heic48mp_3"
    if not (heic / ".done").is_file():
        from PIL import Image
        from pillow_heif import register_heif_opener

        register_heif_opener()
        heic.mkdir(parents=True, exist_ok=True)
        for i, rgb in enumerate(images[:3]):
            Image.fromarray(rgb).resize((8000, 6000), Image.Resampling.LANCZOS).save(heic / f"{i:08d}.heic",
                                                                                      quality=HEIC_QUALITY)
        (heic / ".done").write_text("")
    out: dict = {"staging": {}, "undistortion": {}}
    for label, folder in (("48mp_x3", few), ("48mp_x12", big), ("heic48mp_x3", heic),
                          ("24mp_x30", ROOT / "photos" / tag / "jpeg24mp")):
        if folder.is_dir():
            out["staging"][label] = stream_worker("stage", folder, work / "staged", REPO)
            print(f"staging {label}: {out['staging'][label]}", flush=True)
    for count in (10, 40):
        src = mixed_cameras_folder(work / f"mixed_{count}", count)
        for who, code in (("before", before), ("after", REPO)):
            row = stream_worker("undistort", src, work / "undistorted", code)
            out["undistortion"][f"{who}_x{count}"] = row
            print(f"undistortion of {count} photos, one camera each, {who} ({code}): {row}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", default="object")
    ap.add_argument("--seed", type=int, default=0, help="an even seed: the tuning half")
    ap.add_argument("--views", type=int, default=30, help="photos rendered")
    ap.add_argument("--photos", type=int, default=0, help="run on the first N photos only (0: all)")
    ap.add_argument("--formats", default=",".join(FORMATS))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override, every run")
    ap.add_argument("--json", type=Path, default=None, help="default bench/results/formats_<kind>-<seed>.json")
    ap.add_argument("--table", action="store_true", help="print the JSON's figures, run nothing")
    ap.add_argument("--streaming", action="store_true", help="staging and undistortion peak memory (see above)")
    ap.add_argument("--before-code", type=Path, default=REPO.parent / "main", help="code to compare --streaming with")
    args = ap.parse_args()
    scene_name = f"{args.kind}-{args.seed}"
    path = args.json or RESULTS / f"formats_{scene_name}.json"
    if args.table:
        if not path.is_file():
            sys.exit(f"bench_formats: no results in {path}")
        print_table(json.loads(path.read_text()))
        return
    formats = [f for f in args.formats.split(",") if f]
    if bad := [f for f in formats if f not in FORMATS]:
        sys.exit(f"bench_formats: unknown format(s) {bad}; choose from {', '.join(FORMATS)}")
    scene, images = ensure_scene(args.kind, args.seed, args.views)
    count = args.photos or len(images)
    images = images[:count]
    tag = f"{scene.name}" if count == args.views else f"{scene.name}-first{count}"
    data = json.loads(path.read_text()) if path.is_file() else {}
    if data.get("tag") not in (None, tag) or data.get("sets", args.set) != args.set:
        sys.exit(f"bench_formats: {path} holds runs of {data.get('tag')} with --set {data.get('sets')}; "
                 "give another --json")
    data.update(scene=scene_name, split=split(args.seed), tag=tag, photos=count, sets=args.set,
                heic_quality=HEIC_QUALITY, jpeg_quality=JPEG_QUALITY, heic_exif="none (the PNGs carry none)",
                rss="MiB. peak_rss_mb: /usr/bin/time -v maximum resident set size (largest process of the tree); "
                    "peak_tree_rss_polled_mb: summed RSS of the process tree, polled every 0.1 s (psutil)")
    data.setdefault("runs", {})
    if args.streaming:
        data["streaming"] = streaming(images, tag, args.before_code.resolve())
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=1) + "\n")
        tmp.replace(path)
        return
    truth = Truth(scene)
    for fmt in formats:
        photos = write_format(images, fmt, ROOT / "photos" / tag / fmt)
        out = ROOT / "runs" / tag / fmt
        row = {"input": folder_facts(photos), **run_recon(photos, out, args.set)}
        row["score"] = cloud_score(out, scene, truth)
        print(f"{fmt}: {json.dumps(row)}", flush=True)
        data["runs"][fmt] = row
        data["runs"] = {k: data["runs"][k] for k in FORMATS if k in data["runs"]}
        data["comparison"] = compare(data["runs"])
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=1) + "\n")
        tmp.replace(path)
    print_table(data)


if __name__ == "__main__":
    main()

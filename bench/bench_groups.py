"""SfM on a folder whose photos form two groups that cannot be joined (issue 38): two renders of
different scenes mixed in one folder, against the larger group alone, in one run.

Two suite scenes (``mvs_pipeline/data/suite_scenes.py``; default ``object-0``, 24 photos, and ``object-2``,
16 photos: different objects, materials and grounds, nothing in common) are written as JPEG (quality 95)
under names that do not tell the groups apart by order (``IMG_0000.jpg`` .. for the larger,
``DSC_0000.jpg`` .. for the other, as two phones would). ``mvs-recon sfm`` runs with the default config
on the larger group alone, on the other group alone, then on the mixed folder. Measured:

* the wall time of each run (and its steps), and the **ratio** mixed / larger group alone (target <= 2);
  mixed / (both groups alone, summed) says what mixing costs beyond doing each group (the other
  group's photos cost what they cost: a smaller group of richer photos can take longer than the larger);
* **keeps it**: the mixed run's kept model is the larger group (its photos registered there, no photo
  of the other group in it);
* **names the others**: every photo of the other group is in the summary's ``left_out_reasons`` with a
  reason, and named in OUT/mvs_pipeline.log.
* what each round of matching did (``matching``: pairs, how many guided, seconds) in each run, and the
  mixed run's guided-matching decision per group of similar photos (``guided_decisions``, from its log).

    python bench/bench_groups.py                          # object-0 x24 + object-2 x16; JSON into bench/results
    python bench/bench_groups.py --a object 0 24 --b block 1 20 --keep /tmp/groups_ws

The renders are cached under data/bench_groups (git-ignored). Times are only meaningful on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from mvs_pipeline.pipeline import load_pipeline_config, open_workspace, run_stage  # noqa: E402

TARGET_RATIO = 2.0


def render(kind: str, seed: int, views: int, cache: Path) -> tuple[np.ndarray, float]:
    """The suite scene's photos (RGB uint8 [V,H,W,3]) and the seconds their render took, rendered once
    into ``cache``."""
    path = cache / f"{kind}-{seed}-v{views}.npz"
    if path.is_file():
        data = np.load(path)
        return data["images"], float(data["render_s"])
    from mvs_pipeline.data.suite_scenes import SuiteRender, render_suite_scene

    t0 = time.perf_counter()
    images = np.stack(render_suite_scene(kind, seed, SuiteRender(views=views))["images"])
    render_s = time.perf_counter() - t0
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, images=images, render_s=np.array(render_s))
    tmp.replace(path)
    return images, render_s


def write_photos(folder: Path, images: np.ndarray, prefix: str) -> list[str]:
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i, image in enumerate(images):
        name = f"{prefix}_{i:04d}.jpg"
        Image.fromarray(image).save(folder / name, quality=95)
        names.append(name)
    return names


def run_sfm(photos: Path, out: Path) -> dict:
    cfgs = load_pipeline_config()
    t0 = time.perf_counter()
    with open_workspace(out) as ws:
        summary = run_stage("sfm", ws, cfgs["sfm"], True, photos=photos)
    wall = time.perf_counter() - t0
    return {"wall_s": round(wall, 2), "summary": summary, "log": ws.log_path.read_text(encoding="utf-8")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", nargs=3, default=["object", "0", "24"], metavar=("KIND", "SEED", "VIEWS"),
                    help="The larger group's suite scene.")
    ap.add_argument("--b", nargs=3, default=["object", "2", "16"], metavar=("KIND", "SEED", "VIEWS"),
                    help="The other group's suite scene.")
    ap.add_argument("--keep", type=Path, default=None, help="Folder to keep the photos and workspaces in.")
    ap.add_argument("--json", type=Path, default=None, help="Default: bench/results/groups_<a>_<b>.json")
    args = ap.parse_args()
    (ka, sa, va), (kb, sb, vb) = args.a, args.b
    cache = REPO / "data" / "bench_groups"
    img_a, render_a = render(ka, int(sa), int(va), cache)
    img_b, render_b = render(kb, int(sb), int(vb), cache)
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_groups_"))
    names_a = write_photos(root / "alone", img_a, "IMG")
    write_photos(root / "other_alone", img_b, "DSC")
    write_photos(root / "mixed", img_a, "IMG")
    names_b = write_photos(root / "mixed", img_b, "DSC")

    alone = run_sfm(root / "alone", root / "out_alone")
    other = run_sfm(root / "other_alone", root / "out_other_alone")
    mixed = run_sfm(root / "mixed", root / "out_mixed")
    s_alone, s_mixed = alone["summary"], mixed["summary"]
    kept = set(s_mixed["registered"])
    reasons = s_mixed.get("left_out_reasons") or {}
    log_lines = [line for line in mixed["log"].splitlines() if "WARNING" in line or "warning" in line.lower()]
    in_log = [n for n in names_b if n in mixed["log"]]
    ratio = mixed["wall_s"] / alone["wall_s"]
    s_other = other["summary"]
    result = {
        "a": f"{ka}-{sa}", "a_views": len(names_a), "b": f"{kb}-{sb}", "b_views": len(names_b),
        "size": list(img_a.shape[1:3]), "render_s": [round(render_a, 1), round(render_b, 1)],
        "alone": {"wall_s": alone["wall_s"], "registered": s_alone["num_registered"],
                  "images": s_alone["num_images"], "steps_s": s_alone.get("steps_s"),
                  "pairing": (s_alone.get("pairing") or {}).get("method"),
                  "pairs": (s_alone.get("pairing") or {}).get("pairs"), "matching": s_alone.get("matching_steps")},
        "other_alone": {"wall_s": other["wall_s"], "registered": s_other["num_registered"],
                        "images": s_other["num_images"], "steps_s": s_other.get("steps_s"),
                        "pairs": (s_other.get("pairing") or {}).get("pairs"),
                        "matching": s_other.get("matching_steps")},
        "mixed": {"wall_s": mixed["wall_s"], "registered": s_mixed["num_registered"],
                  "images": s_mixed["num_images"], "steps_s": s_mixed.get("steps_s"),
                  "pairing": (s_mixed.get("pairing") or {}).get("method"),
                  "pairs": (s_mixed.get("pairing") or {}).get("pairs"), "models": s_mixed.get("models"),
                  "matching": s_mixed.get("matching_steps"),
                  "guided_decisions": [line.split("] ", 1)[-1] for line in mixed["log"].splitlines()
                                       if "sfm: guided matching" in line],
                  "mapping_stopped": s_mixed.get("mapping_stopped"), "rejoin": s_mixed.get("rejoin"),
                  "kept_from_a": len(kept & set(names_a)), "kept_from_b": len(kept & set(names_b)),
                  "b_with_reason": sum(1 for n in names_b if reasons.get(n, {}).get("reason")),
                  "b_named_in_log": len(in_log), "reason_examples": {n: reasons[n]["reason"]
                                                                    for n in sorted(reasons)[:3]},
                  "warnings": log_lines[-20:]},
        "ratio": round(ratio, 3), "target_ratio": TARGET_RATIO,
        "ratio_to_both_alone": round(mixed["wall_s"] / (alone["wall_s"] + other["wall_s"]), 3),
    }
    result["pass"] = {
        "ratio": ratio <= TARGET_RATIO,
        "keeps_larger": result["mixed"]["kept_from_b"] == 0
        and result["mixed"]["kept_from_a"] >= s_alone["num_registered"],
        "names_others": result["mixed"]["b_with_reason"] == len(names_b) and len(in_log) == len(names_b),
    }
    dest = args.json or REPO / "bench" / "results" / f"groups_{ka}-{sa}_{kb}-{sb}.json"
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    print(f"alone {alone['wall_s']:.1f} s ({s_alone['num_registered']}/{s_alone['num_images']}), mixed "
          f"{mixed['wall_s']:.1f} s ({s_mixed['num_registered']}/{s_mixed['num_images']}): ratio {ratio:.2f} "
          f"(target <= {TARGET_RATIO:g}); the other group alone {other['wall_s']:.1f} s, mixed / both alone "
          f"{result['ratio_to_both_alone']:.2f}; pass {result['pass']}")
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()

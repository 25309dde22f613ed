"""Pair selection of the sfm stage (stages/sfm/pairing.py): counts, expansion, sequence detection, options,
and retrieval SfM end to end on a rendered street with shuffled names."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from mvs_pipeline.config import from_dict
from mvs_pipeline.errors import ConfigError
from mvs_pipeline.stages.sfm import mapping
from mvs_pipeline.stages.sfm import pairing as sfm_pairing
from mvs_pipeline.stages.sfm import stage as sfm
from mvs_pipeline.stages.sfm.pairing import (
    choose_pairing,
    exhaustive_pairs,
    expansion_pairs,
    follows_sequence,
    retrieval_pairs,
    sequence_order,
    sequential_pairs,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "bench"))


def ring_neighbours(names: list[str], k: int) -> dict[str, list[str]]:
    """What a perfect retrieval returns for photos on a ring: the k nearest along the ring, nearest first."""
    n = len(names)
    out = {}
    for i, name in enumerate(names):
        offsets = sorted((d for d in range(-n // 2, n // 2 + 1) if d), key=lambda d: (abs(d), d))[:k]
        out[name] = [names[(i + d) % n] for d in offsets]
    return out


def test_exhaustive_and_sequential_counts():
    names = [f"im{i:02d}.jpg" for i in range(12)]
    pairs = exhaustive_pairs(reversed(names))
    assert len(pairs) == 66 and len(set(pairs)) == 66 and all(a < b for a, b in pairs)
    seq = sequential_pairs(names, 2, quadratic=False)
    assert len(seq) == 11 + 10
    assert sfm_pairing.image_pairs(names, "sequential", 3) == sequential_pairs(sorted(names), 3)


def test_retrieval_pairs_grow_linearly():
    counts = {}
    for n in (50, 100, 200, 400):
        names = [f"p{i:04d}.jpg" for i in range(n)]
        pairs = retrieval_pairs(ring_neighbours(names, 8), 8)
        assert all(a < b for a, b in pairs) and len(set(pairs)) == len(pairs)
        counts[n] = len(pairs)
    assert counts == {n: 4 * n for n in counts}  # symmetric neighbours: k n / 2 pairs
    names = [f"p{i:04d}.jpg" for i in range(30)]
    assert len(retrieval_pairs(ring_neighbours(names, 8), 3)) == 60  # first 3 of 8: ring distances 1 and 2


def test_expansion_adds_neighbours_of_neighbours():
    verified = {("a", "b"): 200, ("b", "c"): 100, ("c", "d"): 300, ("a", "x"): 10, ("x", "y"): 500}
    tried = set(verified)
    added = expansion_pairs(verified, per_image=4, tried=tried)
    # a-c through b, b-d through c; the weak a-x link (10 < 30 inliers) leads nowhere
    assert added == [("a", "c"), ("b", "d")]
    assert expansion_pairs(verified, per_image=4, tried=tried | {("a", "c")}) == [("b", "d")]
    # per image the strongest two-hop links first: from c, e (via d, min 300/250) before a (via b, 100)
    verified2 = {**verified, ("d", "e"): 250}
    assert ("c", "e") in expansion_pairs(verified2, per_image=1, tried=set(verified2))
    assert expansion_pairs({}, 3, set()) == []


def test_groups_and_the_pairs_that_bridge_them():
    """A walk past two buildings: every photo's retrieved neighbours show its own building, so the
    verified pairs form two groups; a deeper retrieval reaches across and bridge_pairs picks those."""
    names = [f"w{i:02d}" for i in range(20)]
    near = {n: [m for m in names if m != n and (m < "w10") == (n < "w10")][:5] for n in names}
    verified = {p: 120 for p in retrieval_pairs(near, 5)}
    verified[("w00", "w19")] = 12  # a weak link does not join groups
    found = sfm_pairing.groups(names, verified)
    assert found == [names[:10], names[10:]]
    deep = {n: sorted((m for m in names if m != n), key=lambda m: (abs(int(m[1:]) - int(n[1:])), m)) for n in names}
    bridge = sfm_pairing.bridge_pairs(found, deep, 2, set(verified))
    # only images of the second group ask, each for its two best images of the first group
    assert all(a < "w10" <= b for a, b in bridge) and len(bridge) <= 2 * 10
    assert ("w09", "w10") in bridge and ("w08", "w10") in bridge
    joined = sfm_pairing.groups(names, {**verified, ("w09", "w10"): 80})
    assert joined == [names]
    assert sfm_pairing.groups(["a"], {}) == [["a"]] and sfm_pairing.bridge_pairs([["a"]], {}, 3, set()) == []


def test_doctests_of_the_pairing_module():
    import doctest

    assert doctest.testmod(sfm_pairing).failed == 0


def test_sequence_order_and_support():
    names = [f"frame_{i}.png" for i in range(20)]
    order = sequence_order(list(reversed(names)))
    assert order == names  # numeric, not lexical: frame_9 before frame_10
    assert sequence_order(["a.jpg", "b.jpg", "c.jpg", "d.jpg"]) is None
    assert sequence_order(["x1.jpg", "y2.jpg", "z3.jpg", "w4.jpg"]) is None  # no shared prefix
    mixed = [f"IMG_{i:04d}.JPG" for i in range(19)] + ["cover.jpg"]
    assert sequence_order(mixed)[-1] == "cover.jpg"

    ring = ring_neighbours(names, 6)
    follows, support = follows_sequence(order, ring)
    assert follows and support > 0.9
    rng = np.random.default_rng(0)
    shuffled = [f"IMG_{v:05d}.jpg" for v in rng.choice(100000, 60, replace=False)]
    captured = list(rng.permutation(shuffled))  # capture order unrelated to the names
    follows, support = follows_sequence(sequence_order(shuffled), ring_neighbours(captured, 6))
    assert not follows and support < 0.3


def test_choose_pairing():
    assert choose_pairing(20, "auto", "photos", 30).method == "exhaustive"
    choice = choose_pairing(31, "auto", "photos", 30)
    assert choice.method == "retrieval" and "31 images > sfm.exhaustive_max_images (30)" in choice.reason
    assert choose_pairing(500, "auto", "sequential", 30).method == "sequential"  # video
    assert choose_pairing(10, "retrieval", "photos", 30).method == "retrieval"


def test_vocabulary_size():
    assert sfm_pairing.vocabulary_size(100_000, 4096) == 2500
    assert sfm_pairing.vocabulary_size(10_000_000, 4096) == 4096
    assert sfm_pairing.vocabulary_size(100, 4096) == 16


def test_read_retrieval_skips_a_cut_line(tmp_path):
    log = tmp_path / "retrieval.jsonl"
    log.write_text('{"query": "a", "neighbours": ["b", "c"]}\n{"query": "b", "neigh')
    assert sfm_pairing.read_retrieval(log) == {"a": ["b", "c"]}


def test_pairing_options_are_validated():
    for bad in ({"matcher": "vocab"}, {"retrieval_neighbors": 0}, {"retrieval_expansion": -1},
                {"retrieval_max_features": 0}, {"mapper": "hybrid"}, {"retrieval_words": 4}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            from_dict(sfm.SfmConfig, bad)
    cfg = from_dict(sfm.SfmConfig, {"matcher": "retrieval", "mapper": "global", "retrieval_max_features": -1})
    assert cfg.matcher == "retrieval" and cfg.mapper == "global"


def test_mapper_options():
    import pycolmap

    opts = mapping.mapper_options(from_dict(sfm.SfmConfig, {"mapper": "global", "num_threads": 1, "seed": 3,
                                                        "mapping": {"mapper.ba_num_iterations": 2}}))
    assert isinstance(opts, pycolmap.GlobalPipelineOptions)
    assert opts.mapper.ba_num_iterations == 2 and opts.num_threads == 1 and opts.random_seed == 3
    assert not opts.mapper.global_positioning.use_gpu
    assert isinstance(mapping.mapper_options(sfm.SfmConfig()), pycolmap.IncrementalPipelineOptions)
    with pytest.raises(ConfigError, match="unknown pycolmap option 'mapper.init_min_tri_angle'"):
        # an incremental-only option under the global mapper
        mapping.mapper_options(from_dict(sfm.SfmConfig, {"mapper": "global",
                                                     "mapping": {"mapper.init_min_tri_angle": 8}}))


def test_global_adjustments_are_pruned_from_prune_min_images_photos():
    def pruned(num_images: int, **over) -> bool:
        opts = mapping.mapper_options(from_dict(sfm.SfmConfig, over), num_images)
        return opts.mapper.ba_global_ignore_redundant_points3D

    assert not pruned(99) and pruned(100) and pruned(300)  # auto, from 100 photos
    assert pruned(10, prune_global_ba="always") and not pruned(300, prune_global_ba="never")
    assert not pruned(10, prune_min_images=20) and pruned(20, prune_min_images=20)
    # a pycolmap option given by name wins over the derived one
    assert not pruned(300, mapping={"mapper.ba_global_ignore_redundant_points3D": False})
    with pytest.raises(ConfigError, match="prune_global_ba"):
        from_dict(sfm.SfmConfig, {"prune_global_ba": "sometimes"})
    with pytest.raises(ConfigError, match="prune_min_images"):
        from_dict(sfm.SfmConfig, {"prune_min_images": 1})


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """24 photos of a rendered street walk under shuffled names, and their true centres."""
    from bench_sfm_scale import render_street

    folder = tmp_path_factory.mktemp("street") / "photos"
    return folder, render_street(folder, 24, height=240, width=320)


def test_retrieval_sfm_on_shuffled_street(street, tmp_path, monkeypatch):
    """Retrieval forced on a low threshold: every photo registers, far fewer pairs than exhaustive; a
    rerun of the retrieval with its log cut queries only the missing images."""
    import pycolmap
    from bench_sfm_scale import centre_error_pct

    from mvs_pipeline.pipeline import run_stage
    from mvs_pipeline.workspace import Workspace

    photos, truth = street
    ws = Workspace(tmp_path / "out")
    cfg = from_dict(sfm.SfmConfig, {"max_num_features": 2000, "exhaustive_max_images": 10, "num_threads": 1,
                                    "retrieval_neighbors": 5, "retrieval_expansion": 2})
    summary = run_stage("sfm", ws, cfg, photos=photos)
    assert summary["num_registered"] == 24, summary["left_out"]
    pairing = summary["pairing"]
    assert pairing["method"] == "retrieval" and pairing["sequential"] == 0  # names are shuffled
    assert pairing["pairs"] <= 24 * (5 + 2) < 24 * 23 // 2
    rms, _ = centre_error_pct(ws.sparse_dir, truth)
    assert rms < 1.0

    names = sorted(truth)
    log_lines = ws.retrieval_path.read_text().splitlines()
    assert len(log_lines) == 24
    full = sfm_pairing.read_retrieval(ws.retrieval_path)
    ws.retrieval_path.write_text("\n".join(log_lines[:10]) + "\n" + log_lines[10][:15])
    asked: list[list[int]] = []
    real = pycolmap.VocabTreePairGenerator

    def recording(options, db, query_ids):
        asked.append(list(query_ids))
        return real(options, db, query_ids)

    monkeypatch.setattr(pycolmap, "VocabTreePairGenerator", recording)
    again = sfm_pairing.retrieve(ws.database_path, names, ws.vocab_tree_path, ws.retrieval_path, 5,
                                 cfg.retrieval_max_features, 1)
    assert len(asked) == 1 and len(asked[0]) == 14
    assert again == full
    asked.clear()
    assert sfm_pairing.retrieve(ws.database_path, names, ws.vocab_tree_path, ws.retrieval_path, 5, 4096, 1) == full
    assert asked == []  # everything known: nothing indexed or queried
    # deeper queries of a few images only (as the bridge step asks): answers over all images, own log
    monkeypatch.setattr(pycolmap, "VocabTreePairGenerator", real)
    deep = sfm_pairing.retrieve(ws.database_path, names, ws.vocab_tree_path, tmp_path / "deep.jsonl", 20, 4096, 1,
                                queries=names[:3])
    assert list(deep) == names[:3] and all(len(v) == 20 and q not in v for q, v in deep.items())
    assert all(set(full[q][:2]) <= set(v) for q, v in deep.items())  # the best ones stay in the deeper list
    assert len((tmp_path / "deep.jsonl").read_text().splitlines()) == 3


def _matched_pairs(database: Path) -> int:
    """Rows in the database's two_view_geometries (0 while it is locked or not created yet)."""
    import sqlite3

    try:
        with sqlite3.connect(f"file:{database}?mode=ro", uri=True, timeout=0.1) as db:
            return db.execute("SELECT COUNT(*) FROM two_view_geometries").fetchone()[0]
    except sqlite3.Error:
        return 0


def test_sigkill_during_matching_then_resume(street, tmp_path):
    """A real kill (SIGKILL) of `mvs-recon sfm` once its first chunk of retrieval pairs is matched: the
    rerun keeps the retrieval log and the matched pairs, matches only the others and registers every photo."""
    import re
    import signal
    import subprocess
    import time

    from mvs_pipeline.workspace import Workspace

    photos, _ = street
    out = tmp_path / "out"
    config = tmp_path / "sfm.yaml"
    config.write_text("sfm:\n  max_num_features: 2000\n  exhaustive_max_images: 10\n  num_threads: 1\n"
                      "  retrieval_neighbors: 8\n  retrieval_expansion: 2\n")  # > 64 pairs: two chunks
    cmd = [sys.executable, "-m", "mvs_pipeline", "sfm", str(photos), str(out), "--config", str(config)]
    repo = Path(__file__).resolve().parents[3]
    ws = Workspace(out)
    proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None and _matched_pairs(ws.database_path) == 0:
            time.sleep(0.05)
        assert proc.poll() is None, "sfm finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    matched = _matched_pairs(ws.database_path)
    assert matched > 0 and not ws.is_done("sfm")
    queried = ws.retrieval_path.read_text().splitlines()
    assert len(queried) == 24  # retrieval ran to its end before matching began
    rerun = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    done = re.search(r"sfm: (\d+) of (\d+) pairs already matched", rerun.stderr)
    assert done, rerun.stderr[-3000:]
    before, total = int(done[1]), int(done[2])
    assert before == matched < total
    assert re.search(rf"sfm: {total - before} retrieval pairs to match", rerun.stderr)
    assert "building a" not in rerun.stderr  # the vocabulary of the killed run is reused
    assert ws.retrieval_path.read_text().splitlines() == queried  # no image queried again
    assert ws.read_summary("sfm")["num_registered"] == 24


def test_end_pairs_link_the_least_linked_photos_of_a_walk_split_in_two():
    sp = sfm_pairing
    # two chains a0-...-a5 and b0-...-b5 (each photo linked to the next two), a5 and b0 beside the break
    def chain(prefix: str) -> dict:
        return {sp.ordered(f"{prefix}{i}", f"{prefix}{j}"): 80 for i in range(6) for j in (i + 1, i + 2) if j < 6}

    verified = {**chain("a"), **chain("b"), ("a2", "b3"): 12}  # below min_inliers: not a link
    found = sp.groups([f"{p}{i}" for p in "ab" for i in range(6)], verified)
    assert len(found) == 2
    pairs = sp.end_pairs(found, verified, 2, tried=set())
    # each chain's two ends have 2 links (the others 3-4): every end with every end of the other chain
    assert pairs == sorted(sp.ordered(x, y) for x in ("a0", "a5") for y in ("b0", "b5"))
    assert ("a5", "b0") not in sp.end_pairs(found, verified, 2, tried={("a5", "b0")})
    assert sp.end_pairs(found + [["c"], ["d", "e"]], verified, 2, set()) == pairs  # groups of < 3 left out

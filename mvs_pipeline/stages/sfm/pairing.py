"""Which image pairs the sfm stage matches: exhaustive, sequential, or retrieval.

- exhaustive: every pair, n(n-1)/2; cheapest for a few dozen photos.
- sequential: in name order each image with the next ``overlap`` ones plus those 2, 4, 8, ... ahead
  (COLMAP's quadratic overlap); for video frames and other ordered captures.
- retrieval: each image with its ``num_neighbors`` most similar images by a visual-word index, so the
  pair count grows linearly with the photo count and name order does not matter. The vocabulary is
  built from the photos' own SIFT descriptors (nothing downloads): a sample of every image's
  descriptors is clustered by pycolmap's :class:`pycolmap.VisualIndex` into ``OUT/sfm/vocab_tree.bin``,
  and pycolmap's vocab-tree pair generator indexes and queries the database with it. After these pairs
  are matched and verified, :func:`expansion_pairs` adds neighbours of verified neighbours (pairs the
  retrieval missed inside a well-connected part), and when the names look numbered in capture order and
  the retrieval agrees with that order (:func:`sequence_support`), the next few images in name order.
  When the verified pairs still fall into separate groups (:func:`groups`), the images outside the
  largest group are queried again, deeper, and matched with their best images in other groups
  (:func:`bridge_pairs`), a few rounds while that joins groups.

Resume: the vocabulary file is written once (temp + rename); each query image's neighbours are appended
to ``OUT/sfm/retrieval.jsonl`` (the deeper queries to ``retrieval_deep.jsonl``) as soon as they are
known, so a killed run queries only the rest. Pairs are keyed by image name throughout.

:func:`pair_and_match` is the whole pairing: which pairs, in which rounds, for every method. Matching
and verification are not done here: it is handed them as two callables (:mod:`.matching` gives
them), and matching skips pairs already in the database.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import time
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...io.atomic import write_text_atomic
from ...log import logger, progress
from ...workspace import Workspace
from .colmap import colmap_log
from .config import SfmConfig

Pair = tuple[str, str]
MatchPairs = Callable[[list[Pair], str], None]
"""match(pairs, what): match and verify ``pairs`` (``what`` names them in the log)."""
VerifiedPairs = Callable[[set[Pair]], dict[Pair, int]]
"""verified(pairs) -> {pair: inlier count}, 0 where verification rejected the pair."""

_NUMBERED = re.compile(r"^(.*?)(\d+)(\D*)$")


@dataclass
class PairingChoice:
    """The pairing that runs and why (logged, and recorded in the stage summary)."""

    method: str
    reason: str


def choose_pairing(num_images: int, matcher: str, auto_matcher: str, exhaustive_max_images: int) -> PairingChoice:
    """``matcher`` as configured; ``auto``: ``auto_matcher`` when that is sequential (video), else
    exhaustive up to ``exhaustive_max_images`` images and retrieval above."""
    if matcher != "auto":
        return PairingChoice(matcher, "sfm.matcher: " + matcher)
    if auto_matcher == "sequential":
        return PairingChoice("sequential", "video frames are matched in time order")
    if num_images <= exhaustive_max_images:
        return PairingChoice("exhaustive", f"{num_images} images <= sfm.exhaustive_max_images "
                             f"({exhaustive_max_images}): every pair is cheaper than retrieval")
    return PairingChoice("retrieval", f"{num_images} images > sfm.exhaustive_max_images ({exhaustive_max_images})")


def ordered(a: str, b: str) -> Pair:
    return (a, b) if a < b else (b, a)


def exhaustive_pairs(names: Iterable[str]) -> list[Pair]:
    """Every pair of ``names``, each once (name-sorted within and across pairs)."""
    names = sorted(names)
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]


def sequential_pairs(names: list[str], overlap: int, quadratic: bool = True) -> list[Pair]:
    """In the order of ``names``, each image with the next ``overlap`` ones, plus (``quadratic``) those
    2, 4, 8, ... ahead up to 2**(overlap-1)."""
    pairs = set()
    for i in range(len(names)):
        ahead = set(range(i + 1, i + 1 + overlap))
        if quadratic:
            ahead |= {i + 2 ** k for k in range(overlap)}
        pairs |= {ordered(names[i], names[j]) for j in ahead if j < len(names)}
    return sorted(pairs)


def image_pairs(names: list[str], matcher: str, overlap: int) -> list[Pair]:
    """Pairs of the name-only pairings: every pair (exhaustive), or sequential in name order."""
    if matcher == "exhaustive":
        return exhaustive_pairs(names)
    return sequential_pairs(sorted(names), overlap)


def sequence_order(names: Iterable[str]) -> list[str] | None:
    """``names`` in capture order when they look numbered (``IMG_0012.jpg``, ``frame_7.png``: one
    prefix and suffix around a number, in at least 90 % of them), else None. Sorted by the number, so
    ``f9`` comes before ``f10``."""
    names = list(names)
    if len(names) < 3:
        return None
    keyed = []
    for name in names:
        m = _NUMBERED.match(name)
        if m:
            keyed.append(((m.group(1), m.group(3)), int(m.group(2)), name))
    if not keyed:
        return None
    stems = {}
    for stem, _, _ in keyed:
        stems[stem] = stems.get(stem, 0) + 1
    stem, count = max(stems.items(), key=lambda kv: kv[1])
    if count < 0.9 * len(names):
        return None
    inside = sorted((num, name) for s, num, name in keyed if s == stem)
    rest = sorted(set(names) - {name for _, name in inside})
    return [name for _, name in inside] + rest


def sequence_support(order: list[str], neighbours: dict[str, list[str]], window: int = 2) -> float:
    """Share of the images whose best retrieved neighbour is at most ``window`` places away in
    ``order``: near 1 for a capture named in order, about 2 window / n for shuffled names."""
    rank = {n: i for i, n in enumerate(order)}
    hits = [abs(rank[found[0]] - rank[n]) <= window
            for n, found in neighbours.items() if n in rank and found and found[0] in rank]
    return sum(hits) / len(hits) if hits else 0.0


def follows_sequence(order: list[str], neighbours: dict[str, list[str]], window: int = 2) -> tuple[bool, float]:
    """(whether the retrieval agrees with the name order, :func:`sequence_support`): support of at least
    half the images and of three times what shuffled names would give."""
    support = sequence_support(order, neighbours, window)
    chance = min(1.0, 2 * window / max(1, len(order) - 1))
    return support >= max(0.5, 3 * chance), support


def retrieval_pairs(neighbours: dict[str, list[str]], num_neighbors: int) -> list[Pair]:
    """Each image with its first ``num_neighbors`` retrieved images, symmetric (a pair found from
    either side is matched once)."""
    pairs = {ordered(a, b) for a, found in neighbours.items() for b in found[:num_neighbors] if a != b}
    return sorted(pairs)


def expansion_pairs(verified: dict[Pair, int], per_image: int, tried: set[Pair], min_inliers: int = 30) -> list[Pair]:
    """Neighbours of neighbours in the verification graph (``verified``: inlier count by name pair):
    for each image, up to ``per_image`` untried images reached through one verified neighbour, best
    first by the weaker of the two links. Links with fewer than ``min_inliers`` inliers are ignored."""
    graph: dict[str, dict[str, int]] = {}
    for (a, b), inliers in verified.items():
        if inliers >= min_inliers:
            graph.setdefault(a, {})[b] = inliers
            graph.setdefault(b, {})[a] = inliers
    out: set[Pair] = set()
    for a in sorted(graph):
        reach: dict[str, int] = {}
        for b, ab in graph[a].items():
            for c, bc in graph[b].items():
                if c == a or c in graph[a] or ordered(a, c) in tried:
                    continue
                reach[c] = max(reach.get(c, 0), min(ab, bc))
        best = sorted(reach.items(), key=lambda kv: (-kv[1], kv[0]))[:per_image]
        out |= {ordered(a, c) for c, _ in best}
    return sorted(out - tried)


def groups(names: Iterable[str], verified: dict[Pair, int], min_inliers: int = 30) -> list[list[str]]:
    """Connected groups of images in the verification graph (``verified``: inlier count by name pair;
    links with fewer than ``min_inliers`` ignored), largest first, each sorted; an image without any
    link is a group of its own. Images in different groups cannot end up in one model.

    >>> groups("abcde", {("a", "b"): 90, ("b", "c"): 40, ("d", "e"): 10})
    [['a', 'b', 'c'], ['d'], ['e']]
    """
    parent = {n: n for n in names}

    def root(n: str) -> str:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for (a, b), inliers in verified.items():
        if inliers >= min_inliers and a in parent and b in parent:
            ra, rb = root(a), root(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    found: dict[str, list[str]] = {}
    for n in sorted(parent):
        found.setdefault(root(n), []).append(n)
    return sorted(found.values(), key=lambda g: (-len(g), g[0]))


def bridge_pairs(found: list[list[str]], neighbours: dict[str, list[str]], per_image: int,
                 tried: set[Pair]) -> list[Pair]:
    """Pairs that may join the groups (:func:`groups`, largest first): for each image outside the
    largest group, its first ``per_image`` untried retrieved images (``neighbours``, best first, from
    a deeper retrieval) that lie in another group.

    A walk past two different buildings is one case: every photo's most similar photos show the same
    building, so the retrieval never pairs across the corner, but a deeper list reaches the photos on
    the other side.

    >>> bridge_pairs([["a", "b"], ["c"]], {"c": ["a", "b"], "a": ["c"]}, 1, set())
    [('a', 'c')]
    """
    group_of = {n: i for i, g in enumerate(found) for n in g}
    out: set[Pair] = set()
    for g in found[1:]:
        for a in g:
            picked = [b for b in neighbours.get(a, []) if b in group_of and group_of[b] != group_of[a]
                      and ordered(a, b) not in tried]
            out |= {ordered(a, b) for b in picked[:per_image]}
    return sorted(out)


def end_pairs(found: list[list[str]], verified: dict[Pair, int], per_group: int, tried: set[Pair],
              min_inliers: int = 30, max_groups: int = 8) -> list[Pair]:
    """Pairs between the least-linked images of the groups (:func:`groups`, largest first; groups of
    at least 3 images, the ``max_groups`` largest): the ``per_group`` images of each with the fewest
    links of ``min_inliers`` or more in ``verified``, paired with those of every other group, untried.

    A walk split in two where its view changes is the case: each photo's retrieved neighbours show its
    own side, but the photos at the ends of a chain have about half the links of those in its middle,
    so the two photos beside the break are among the least linked of their groups.

    >>> end_pairs([["a", "b", "c"], ["x", "y", "z"]],
    ...           {("a", "b"): 90, ("b", "c"): 90, ("x", "y"): 90, ("y", "z"): 90}, 1, set())
    [('a', 'x')]
    """
    degree: dict[str, int] = {}
    for (a, b), inliers in verified.items():
        if inliers >= min_inliers:
            degree[a] = degree.get(a, 0) + 1
            degree[b] = degree.get(b, 0) + 1
    ends = [sorted(g, key=lambda n: (degree.get(n, 0), n))[:per_group] for g in found if len(g) >= 3][:max_groups]
    out = {ordered(a, b) for i, first in enumerate(ends) for second in ends[i + 1:] for a in first for b in second}
    return sorted(out - tried)


# --- retrieval with pycolmap -----------------------------------------------------------------------

def vocabulary_size(total_descriptors: int, num_words: int) -> int:
    """Visual words for a training sample: ``num_words`` at most, and at least 40 descriptors per word
    (fewer leaves clusters that the k-means cannot fit)."""
    return int(max(16, min(num_words, total_descriptors // 40)))


def build_vocabulary(database: Path, names: list[str], path: Path, num_words: int, max_descriptors: int,
                     seed: int, num_threads: int, log: Callable[[], AbstractContextManager] = nullcontext) -> dict:
    """Cluster a random sample (at most ``max_descriptors``, spread evenly over ``names``) of the
    images' SIFT descriptors into a visual-word index written to ``path``; reused when it exists.
    ``log``: context in which pycolmap runs (its output to the stage's log file)."""
    import pycolmap

    meta_path = path.with_suffix(".json")
    if path.is_file() and meta_path.is_file():
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        logger.info("sfm: reusing the vocabulary in %s (%d words from %d descriptors)", path, meta["words"],
                    meta["descriptors"])
        return meta
    rng = np.random.default_rng(seed)
    per_image = max(1, math.ceil(max_descriptors / max(1, len(names))))
    db = pycolmap.Database.open(str(database))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        parts = []
        for name in progress(sorted(names), desc="sfm: vocabulary sample", total=len(names)):
            desc = db.read_descriptors(ids[name]).data
            if len(desc) > per_image:
                desc = desc[np.sort(rng.choice(len(desc), per_image, replace=False))]
            parts.append(desc)
    finally:
        db.close()
    sample = np.ascontiguousarray(np.concatenate(parts), dtype=np.float32)
    words = vocabulary_size(len(sample), num_words)
    logger.info("sfm: building a %d-word vocabulary from %d SIFT descriptors of %d images", words, len(sample),
                len(names))
    options = pycolmap.VisualIndex.BuildOptions()
    options.num_visual_words = words
    options.num_threads = num_threads
    # one k-means run of a few iterations: the words only need to split the descriptors of these photos,
    # and the Hamming embedding refines each word (COLMAP's defaults, 3 x 100, take minutes on a core)
    options.num_iterations = 10
    options.num_rounds = 1
    index = pycolmap.VisualIndex.create(128, 64)  # SIFT, 64-bit Hamming embedding
    with log():
        index.build(options, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, sample))
    tmp = path.with_name(path.name + ".tmp")
    index.write(tmp)
    os.replace(tmp, path)
    meta = {"words": words, "descriptors": int(len(sample)), "images": len(names)}
    write_text_atomic(meta_path, json.dumps(meta))
    return meta


def read_retrieval(path: Path) -> dict[str, list[str]]:
    """Neighbours by query image from a retrieval log (complete lines only: a kill may cut the last)."""
    found: dict[str, list[str]] = {}
    if not path.is_file():
        return found
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        found[row["query"]] = row["neighbours"]
    return found


def retrieve(database: Path, names: list[str], vocabulary: Path, log_path: Path, num_neighbors: int,
             max_features: int, num_threads: int,
             log: Callable[[], AbstractContextManager] = nullcontext,
             queries: list[str] | None = None) -> dict[str, list[str]]:
    """The ``num_neighbors`` most similar of ``names`` (best first) for each of ``queries`` (default:
    every name), by name. Queries already in ``log_path`` are not redone; new ones are appended there
    one by one."""
    import pycolmap

    queries = names if queries is None else queries
    found = read_retrieval(log_path)
    if log_path.is_file() and not log_path.read_bytes().endswith(b"\n"):
        # a kill cut the last line: drop it so that new lines do not run on from it
        write_text_atomic(log_path, "".join(json.dumps({"query": q, "neighbours": v}) + "\n"
                                            for q, v in found.items()))
    todo = [n for n in queries if n not in found]
    if len(todo) < len(queries):
        logger.info("sfm: retrieval of %d image(s) done before, %d to go", len(queries) - len(todo), len(todo))
    if not todo:
        return {n: found[n] for n in queries}
    options = pycolmap.VocabTreePairingOptions()
    options.vocab_tree_path = vocabulary
    options.num_images = num_neighbors + 1  # the query itself comes back first
    options.max_num_features = max_features
    options.num_threads = num_threads
    db = pycolmap.Database.open(str(database))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        by_id = {i: n for n, i in ids.items() if n in set(names)}
        with log():  # indexes every image of the database
            generator = pycolmap.VocabTreePairGenerator(options, db, [ids[n] for n in todo])
        with open(log_path, "a", encoding="utf-8") as out:
            for _ in progress(range(len(todo)), desc="sfm: retrieval", total=len(todo)):
                if generator.has_finished():
                    break
                with log():
                    block = generator.next()
                answers: dict[str, list[str]] = {}
                for a, b in block:
                    if a in by_id and b in by_id and a != b:
                        answers.setdefault(by_id[a], []).append(by_id[b])
                    elif a in by_id:
                        answers.setdefault(by_id[a], [])
                for query, neighbours in answers.items():
                    out.write(json.dumps({"query": query, "neighbours": neighbours}) + "\n")
                    found[query] = neighbours
                out.flush()
    finally:
        db.close()
    missing = [n for n in queries if n not in found]
    if missing:
        logger.warning("sfm: retrieval returned nothing for %d image(s): %s", len(missing), ", ".join(missing[:5]))
    return {n: found.get(n, []) for n in queries}


def pair_and_match(ws: Workspace, cfg: SfmConfig, names: list[str], choice: PairingChoice, match: MatchPairs,
                   verified: VerifiedPairs) -> dict:
    """Choose the pairs of ``choice.method`` and have ``match`` match them (for retrieval, in rounds that
    read back what ``verified`` says verification kept); the counts for the summary.

    match(pairs, what) matches and verifies ``pairs`` (``what`` names them in the log), skipping pairs
    matched before; verified(pairs) gives each pair's inlier count (0: rejected or not matched). Names
    with spaces and retrieval are the caller's (pycolmap's own vocab-tree matching, see
    :func:`~mvs_pipeline.stages.sfm.matching.match_vocabtree`)."""
    record: dict[str, Any] = {"method": choice.method, "reason": choice.reason}
    if choice.method != "retrieval":
        pairs = image_pairs(names, choice.method, cfg.sequential_overlap)
        match(pairs, choice.method)
        return {**record, "pairs": len(pairs)}
    threads = cfg.num_threads
    t0 = time.perf_counter()
    log = functools.partial(colmap_log, ws.colmap_log_path)
    vocab = build_vocabulary(ws.database_path, names, ws.vocab_tree_path, cfg.retrieval_words,
                             train_descriptors(cfg, len(names)), cfg.seed, threads, log)
    neighbours = retrieve(ws.database_path, names, ws.vocab_tree_path, ws.retrieval_path,
                          cfg.retrieval_neighbors, cfg.retrieval_max_features, threads, log)
    retrieval_s = time.perf_counter() - t0
    retrieved = set(retrieval_pairs(neighbours, cfg.retrieval_neighbors))
    pairs = set(retrieved)
    order = sequence_order(names)
    follows, support = follows_sequence(order, neighbours) if order else (False, 0.0)
    sequence: set = set()
    if follows and cfg.retrieval_sequence_overlap > 0:
        sequence = set(sequential_pairs(order, cfg.retrieval_sequence_overlap, quadratic=False)) - pairs
        pairs |= sequence
    logger.info("sfm: retrieval: %d pairs from %d neighbours per image (vocabulary of %d words); names %s%s",
                len(retrieved), cfg.retrieval_neighbors, vocab["words"],
                "not numbered" if not order else f"numbered, the best match of {100 * support:.0f}% of images is "
                f"within 2 in name order ({'a sequence' if follows else 'not a sequence'})",
                f" -> {len(sequence)} sequential pairs added" if sequence else "")
    match(sorted(pairs), "retrieval")
    expansion: list = []
    if cfg.retrieval_expansion > 0:
        verified_pairs = verified(pairs)
        expansion = expansion_pairs(verified_pairs, cfg.retrieval_expansion, pairs)
        logger.info("sfm: retrieval: %d of %d pairs verified; %d neighbour-of-neighbour pairs to add",
                    sum(1 for v in verified_pairs.values() if v > 0), len(pairs), len(expansion))
        match(expansion, "expansion")
    tried = pairs | set(expansion)
    bridged, found = bridge_groups(ws, cfg, names, tried, log, match, verified)
    total = len(tried) + bridged
    logger.info("sfm: retrieval matched %d pairs (%.1f per image; exhaustive would be %d)", total,
                2 * total / max(1, len(names)), len(names) * (len(names) - 1) // 2)
    return {**record, "pairs": total, "retrieved": len(retrieved), "sequential": len(sequence),
            "expansion": len(expansion), "bridge": bridged, "groups": [len(g) for g in found],
            "vocabulary_words": vocab["words"], "sequence_support": round(support, 3),
            "retrieval_s": round(retrieval_s, 1)}


BRIDGE_ROUNDS = 3
"""Rounds of :func:`bridge_groups` at most (each one queries and matches only while groups join)."""


def bridge_groups(ws: Workspace, cfg: SfmConfig, names: list[str], tried: set[Pair], log, match: MatchPairs,
                  verified: VerifiedPairs) -> tuple[int, list[list[str]]]:
    """Join the groups of the verified pairs (:func:`groups`) by deeper retrieval and matching of
    :func:`bridge_pairs`; returns the pairs added and the groups at the end."""
    tried = set(tried)
    verified_pairs = verified(tried)
    found = groups(names, verified_pairs)
    added = 0
    for _ in range(BRIDGE_ROUNDS if cfg.retrieval_bridge > 0 else 0):
        if len(found) == 1:
            break
        outside = sorted(n for g in found[1:] for n in g)
        deep = retrieve(ws.database_path, names, ws.vocab_tree_path, ws.retrieval_deep_path,
                        min(len(names) - 1, 4 * cfg.retrieval_neighbors), cfg.retrieval_max_features,
                        cfg.num_threads, log, queries=outside)
        retrieved = bridge_pairs(found, deep, cfg.retrieval_bridge, tried)
        ends = set(end_pairs(found, verified_pairs, 2 * cfg.retrieval_bridge, tried))
        bridge = sorted(set(retrieved) | ends)
        logger.info("sfm: retrieval: the verified pairs form %d groups (%s images); %d pairs to join them "
                    "(%d from deeper retrieval, %d more between the least-linked photos of each group)",
                    len(found), ", ".join(str(len(g)) for g in found[:6]) + (", ..." if len(found) > 6 else ""),
                    len(bridge), len(retrieved), len(ends - set(retrieved)))
        if not bridge:
            break
        match(bridge, "bridge")
        tried |= set(bridge)
        added += len(bridge)
        before = len(found)
        verified_pairs = verified(tried)
        found = groups(names, verified_pairs)
        if len(found) >= before:
            break
    if len(found) > 1:
        logger.warning("sfm: retrieval: %d images are not linked to the largest group (%d of %d images) by "
                       "verified pairs; they can only be registered in a separate model", len(names) - len(found[0]),
                       len(found[0]), len(names))
    elif added:
        logger.info("sfm: retrieval: the bridge pairs joined every image into one group")
    return added, found


def bridge_models(ws: Workspace, cfg: SfmConfig, names: list[str], models: list[list[str]], tried: set[Pair],
                  match: MatchPairs, verified: VerifiedPairs, min_inliers: int = 30) -> dict:
    """After mapping left photos outside the kept model (``models``: the photos of each model, the kept
    one first): one deeper round of pairs between the models (and the photos in none), as
    :func:`bridge_groups` makes them between groups of verified pairs, matched now. Returns the pairs
    matched and ``links``: how many of them now link the kept model to a photo outside it with at least
    ``min_inliers`` inliers where they did not before (worth mapping again)."""
    in_model = {n for photos in models for n in photos}
    found = [list(m) for m in models] + [[n] for n in sorted(names) if n not in in_model]
    log = functools.partial(colmap_log, ws.colmap_log_path)
    outside = sorted(n for g in found[1:] for n in g)
    deep = retrieve(ws.database_path, names, ws.vocab_tree_path, ws.retrieval_deep_path,
                    min(len(names) - 1, 4 * cfg.retrieval_neighbors), cfg.retrieval_max_features,
                    cfg.num_threads, log, queries=outside)
    before_all = verified(set(tried))
    pairs = sorted(set(bridge_pairs(found, deep, cfg.retrieval_bridge, tried))
                   | set(end_pairs(found, before_all, 2 * cfg.retrieval_bridge, tried)))
    logger.info("sfm: mapping left %d photos outside the kept model; %d deeper pairs to join them", len(outside),
                len(pairs))
    if not pairs:
        return {"pairs": 0, "links": 0}
    kept = set(models[0])
    across = [(a, b) for a, b in pairs if (a in kept) != (b in kept)]
    before = verified(set(across))
    match(pairs, "bridge")
    after = verified(set(across))
    links = sum(1 for pair in across if after[pair] >= min_inliers > before[pair])
    return {"pairs": len(pairs), "links": links}


def train_descriptors(cfg: SfmConfig, num_images: int) -> int:
    """SIFT descriptors sampled to build the vocabulary of ``num_images`` photos."""
    return min(cfg.retrieval_train_descriptors, cfg.retrieval_train_per_image * num_images)


def has_spaces(names: list[str]) -> bool:
    return any(any(c.isspace() for c in n) for n in names)

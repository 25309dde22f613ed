"""Matching and geometric verification of image pairs with pycolmap, with progress and resume per
block of pairs; the inlier counts verification left in the database, and what each round of
matching took and decided (log and ``OUT/sfm/matching.json``)."""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable
from pathlib import Path

from ...io.atomic import write_text_atomic
from ...log import logger
from ...workspace import Workspace
from . import guided, verify
from .colmap import colmap_log, set_options, watch_progress
from .config import SfmConfig
from .pairing import build_vocabulary, has_spaces, ordered, read_retrieval, train_descriptors


def verified_inliers(ws: Workspace, pairs: set[tuple[str, str]]) -> dict[tuple[str, str], int]:
    """Inlier count of each of ``pairs`` in the database (0 when verification rejected it)."""
    found = matched_pairs(ws.database_path)
    return {pair: found.get(pair, 0) for pair in pairs}


def matched_pairs(database: Path) -> dict[tuple[str, str], int]:
    """Every pair matched in the database (name-ordered) with its verified inlier count (0: rejected).
    Opened with pycolmap's own SQLite, never while pycolmap writes it."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, counts = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    out = {}
    for pair_id, count in zip(pair_ids, counts, strict=True):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        out[ordered(names[a], names[b])] = int(count)
    return out


def feature_counts(ws: Workspace, names: list[str]) -> dict[str, int]:
    """Keypoints of each of ``names`` in the database."""
    import pycolmap

    db = pycolmap.Database.open(str(ws.database_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        return {n: int(db.num_keypoints_for_image(ids[n])) for n in names}
    finally:
        db.close()


def matching_options(cfg: SfmConfig, guided_on: bool):
    """FeatureMatchingOptions of this run, guided matching on or off."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = cfg.num_threads
    matching.use_gpu = False
    matching.guided_matching = guided_on
    set_options(matching, cfg.matching, "sfm.matching")
    return matching


GROUP_MIN_INLIERS = 30
"""Verified inliers from which a pair links its two photos into one group for the guided decision (as
:func:`~mvs_pipeline.stages.sfm.pairing.groups` links them)."""


def guided_decision(ws: Workspace, cfg: SfmConfig, names: list[str], pairs: list[tuple[str, str]]
                    ) -> tuple[guided.GuidedSplit, str]:
    """Which of ``pairs`` are matched guided (``sfm.guided_matching``; ``auto``: per group of similar
    photos among ``names``, :mod:`.guided`), and the links the groups came from (for the log)."""
    counts = feature_counts(ws, names)
    if cfg.guided_matching != "auto":
        on = cfg.guided_matching == "always"
        mean = sum(counts.values()) / max(1, len(counts))
        split = guided.GuidedSplit(list(pairs) if on else [], [] if on else list(pairs),
                                   [guided.GroupDecision(sorted(names), mean, on)])
        return split, f"sfm.guided_matching: {cfg.guided_matching}"
    mutual = guided.mutual_neighbours(read_retrieval(ws.retrieval_path), cfg.retrieval_neighbors)
    linked = [pair for pair, inliers in matched_pairs(ws.database_path).items() if inliers >= GROUP_MIN_INLIERS]
    groups = guided.feature_groups(names, [*mutual, *linked])
    how = (f"groups of similar photos: {len(mutual)} mutual retrieval neighbours, {len(linked)} verified pairs"
           if mutual or linked else "one group: no retrieval neighbours or verified pairs yet")
    return guided.split_guided(pairs, counts, groups, cfg.guided_max_features), how


def folder_guided(ws: Workspace, cfg: SfmConfig, names: list[str]) -> bool:
    """Whether guided matching is on for pairs pycolmap chooses itself (names with spaces): ``auto`` by
    the mean feature count of all of ``names`` (one group)."""
    if cfg.guided_matching != "auto":
        return cfg.guided_matching == "always"
    counts = feature_counts(ws, names)
    return sum(counts.values()) / max(1, len(counts)) <= cfg.guided_max_features


def _log_decision(split: guided.GuidedSplit, how: str, cfg: SfmConfig) -> None:
    if cfg.guided_matching != "auto":
        logger.info("sfm: guided matching %s (%s)", "on" if split.guided else "off", how)
        return
    shown = split.groups[:6]
    logger.info("sfm: guided matching by %s; %d group(s): %s%s", how, len(split.groups), "; ".join(
        f"{len(g.images)} photos, {g.mean_features:.0f} features per image "
        f"{'<=' if g.mean_features <= cfg.guided_max_features else '>'} {cfg.guided_max_features}: "
        f"{'on' if g.guided else 'off'}" for g in shown), "; ..." if len(split.groups) > len(shown) else "")


def match(ws: Workspace, cfg: SfmConfig, names: list[str], pairs: list[tuple[str, str]], what: str) -> None:
    """Match and verify ``pairs`` (progress bar; pairs matched before an interruption are skipped, so a
    killed run redoes at most one block of MATCH_BLOCK pairs), guided or not by :func:`guided_decision`
    (one pycolmap call for the guided pairs, one for the others); logs what it took, how many pairs
    were guided and how many verification rejected, and adds that to ``OUT/sfm/matching.json`` under
    ``what``."""
    import pycolmap

    verification = verify.verification_options(cfg)
    t0 = time.perf_counter()
    db = pycolmap.Database.open(str(ws.database_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        todo = [(a, b) for a, b in pairs if not db.exists_two_view_geometry(ids[a], ids[b])]
    finally:
        db.close()
    if has_spaces([n for pair in todo for n in pair]):
        # COLMAP's pair-list file separates names by whitespace, so such names cannot go in it: let
        # pycolmap pair the images itself (by id, same pairs; no per-chunk progress or resume), all
        # pairs decided by the folder's mean (one group)
        on = folder_guided(ws, cfg, names)
        matching = matching_options(cfg, on)
        logger.info("sfm: image names with spaces: matching with pycolmap's own %s pairing, guided matching %s "
                    "(the folder's mean feature count)", what, "on" if on else "off")
        with colmap_log(ws.colmap_log_path):
            if what == "exhaustive":
                pycolmap.match_exhaustive(ws.database_path, matching_options=matching,
                                          verification_options=verification, device=pycolmap.Device.cpu)
            else:
                seq = pycolmap.SequentialPairingOptions()
                seq.overlap = cfg.sequential_overlap
                pycolmap.match_sequential(ws.database_path, matching_options=matching, pairing_options=seq,
                                          verification_options=verification, device=pycolmap.Device.cpu)
        return
    if len(todo) < len(pairs):
        logger.info("sfm: %d of %d pairs already matched", len(pairs) - len(todo), len(pairs))
    if not todo:
        return
    split, how = guided_decision(ws, cfg, names, todo)
    _log_decision(split, how, cfg)
    logger.info("sfm: %d %s pairs to match: %d guided, %d not", len(todo), what, len(split.guided),
                len(split.unguided))
    list_path = ws.sfm_dir / "pairs.tmp.txt"
    done = {"pairs": 0, "blocks": _blocks_started(ws.colmap_log_path)}
    with colmap_log(ws.colmap_log_path), watch_progress(
            lambda: done["pairs"] + max(0, done["blocks"]() - 1) * MATCH_BLOCK, len(todo), f"sfm: matching ({what})"):
        for on, part in ((True, split.guided), (False, split.unguided)):
            if not part:
                continue
            write_text_atomic(list_path, "".join(f"{a} {b}\n" for a, b in part))
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = list_path
            # one call per decision, committed to the database every MATCH_BLOCK pairs (a kill keeps the
            # finished blocks): separate calls per block reload each image's features per call, 16 %
            # slower on DTU's 354 pairs
            pairing.block_size = MATCH_BLOCK
            done["blocks"] = _blocks_started(ws.colmap_log_path)
            pycolmap.match_image_pairs(ws.database_path, matching_options=matching_options(cfg, on),
                                       pairing_options=pairing, verification_options=verification,
                                       device=pycolmap.Device.cpu)
            done["pairs"] += len(part)
    list_path.unlink(missing_ok=True)
    elapsed = time.perf_counter() - t0
    floor = int(verification.min_num_inliers)
    found = verify.outcome(ws.database_path, todo, floor)
    logger.info("sfm: %s: %d pairs matched and verified in %.1f s (%.0f ms a pair, %d guided): %d verified, %d "
                "rejected by verification (RANSAC of at most %d trials), %d with fewer than %d matches", what,
                found.pairs, elapsed, 1000 * elapsed / max(1, found.pairs), len(split.guided), found.verified,
                found.failed, verification.ransac.max_num_trials, found.below_floor, floor)
    _add_record(ws, what, {**found.record(), "time_s": elapsed, "guided": bool(split.guided),
                           "guided_pairs": len(split.guided)})


MATCH_BLOCK = 64
"""Pairs pycolmap matches and commits to the database at a time."""


def _blocks_started(log_path: Path) -> Callable[[], int]:
    """A counter of the blocks pycolmap's pair matcher has started since now, read from its log
    (``Processing block [k/n]``). The progress comes from the log, not the database: a second SQLite
    library in this process (Python's) must not open the database pycolmap is writing, since the two
    do not see each other's locks."""
    state = {"offset": log_path.stat().st_size if log_path.is_file() else 0, "blocks": 0, "rest": b""}

    def count() -> int:
        try:
            with open(log_path, "rb") as f:
                f.seek(state["offset"])
                data = state["rest"] + f.read()
        except OSError:
            return state["blocks"]
        state["offset"] += len(data) - len(state["rest"])
        lines = data.split(b"\n")
        state["rest"] = lines.pop()  # an unfinished last line is read again next time
        state["blocks"] += sum(1 for line in lines if b"Processing block [" in line)
        return state["blocks"]

    return count


def match_vocabtree(ws: Workspace, cfg: SfmConfig, names: list[str]) -> None:
    """Retrieval for names the pair-list file cannot hold (spaces): pycolmap's own vocab-tree matching
    with the vocabulary built from these photos (no expansion, no per-chunk resume)."""
    import pycolmap

    vocab = ws.vocab_tree_path
    build_vocabulary(ws.database_path, names, vocab, cfg.retrieval_words,
                     train_descriptors(cfg, len(names)), cfg.seed, cfg.num_threads,
                     functools.partial(colmap_log, ws.colmap_log_path))
    matching = matching_options(cfg, folder_guided(ws, cfg, names))
    verification = verify.verification_options(cfg)
    pairing = pycolmap.VocabTreePairingOptions()
    pairing.vocab_tree_path = vocab
    pairing.num_images = cfg.retrieval_neighbors + 1
    pairing.max_num_features = cfg.retrieval_max_features
    pairing.num_threads = cfg.num_threads
    logger.info("sfm: image names with spaces: matching with pycolmap's own vocab-tree pairing")
    with colmap_log(ws.colmap_log_path):
        pycolmap.match_vocabtree(ws.database_path, matching_options=matching, pairing_options=pairing,
                                 verification_options=verification, device=pycolmap.Device.cpu)


def _add_record(ws: Workspace, what: str, row: dict) -> None:
    """Add a matching call's counts and time to ``OUT/sfm/matching.json`` (summed by ``what``: a resumed
    round adds what the rerun did)."""
    record = matching_record(ws)
    old = record.get(what, {})
    record[what] = {k: (v if isinstance(v, bool) else round(old.get(k, 0) + v, 2)) for k, v in row.items()}
    write_text_atomic(ws.matching_stats_path, json.dumps(record, indent=1))


def matching_record(ws: Workspace) -> dict:
    """``OUT/sfm/matching.json``: per round of matching (exhaustive, retrieval, expansion, bridge, ...) its
    pairs, how many verification kept and rejected, and the seconds it took."""
    try:
        return json.loads(ws.matching_stats_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}

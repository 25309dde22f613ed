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
from . import verify
from .colmap import colmap_log, set_options, watch_progress
from .config import SfmConfig
from .pairing import build_vocabulary, has_spaces, ordered, train_descriptors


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


def matching_options(ws: Workspace, cfg: SfmConfig, names: list[str]):
    """FeatureMatchingOptions of this run and whether guided matching is on."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = cfg.num_threads
    matching.use_gpu = False
    db = pycolmap.Database.open(str(ws.database_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        mean_features = sum(db.num_keypoints_for_image(ids[n]) for n in names) / max(1, len(names))
    finally:
        db.close()
    guided = cfg.guided_matching == "always" or (
        cfg.guided_matching == "auto" and mean_features <= cfg.guided_max_features)
    matching.guided_matching = guided
    set_options(matching, cfg.matching, "sfm.matching")
    return matching, mean_features, guided


def match(ws: Workspace, cfg: SfmConfig, names: list[str], pairs: list[tuple[str, str]], what: str) -> None:
    """Match and verify ``pairs`` (progress bar; pairs matched before an interruption are skipped, so a
    killed run redoes at most one block of MATCH_BLOCK pairs); logs what it took and how many pairs
    verification rejected, and adds that to ``OUT/sfm/matching.json`` under ``what``."""
    import pycolmap

    matching, mean_features, guided = matching_options(ws, cfg, names)
    verification = verify.verification_options(cfg)
    t0 = time.perf_counter()
    db = pycolmap.Database.open(str(ws.database_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        todo = [(a, b) for a, b in pairs if not db.exists_two_view_geometry(ids[a], ids[b])]
    finally:
        db.close()
    logger.info("sfm: %d %s pairs to match, %.0f features per image, guided matching %s", len(todo), what,
                mean_features, "on" if guided else "off")
    if len(todo) < len(pairs):
        logger.info("sfm: %d of %d pairs already matched", len(pairs) - len(todo), len(pairs))
    if has_spaces([n for pair in todo for n in pair]):
        # COLMAP's pair-list file separates names by whitespace, so such names cannot go in it: let
        # pycolmap pair the images itself (by id, same pairs; no per-chunk progress or resume)
        logger.info("sfm: image names with spaces: matching with pycolmap's own %s pairing", what)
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
    if not todo:
        return
    list_path = ws.sfm_dir / "pairs.tmp.txt"
    write_text_atomic(list_path, "".join(f"{a} {b}\n" for a, b in todo))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = list_path
    # one call, committed to the database every MATCH_BLOCK pairs (a kill keeps the finished blocks):
    # separate calls per block reload each image's features per call, 16 % slower on DTU's 354 pairs
    pairing.block_size = MATCH_BLOCK
    blocks = _blocks_started(ws.colmap_log_path)
    with colmap_log(ws.colmap_log_path), watch_progress(
            lambda: max(0, blocks() - 1) * MATCH_BLOCK, len(todo), f"sfm: matching ({what})"):
        pycolmap.match_image_pairs(ws.database_path, matching_options=matching, pairing_options=pairing,
                                   verification_options=verification, device=pycolmap.Device.cpu)
    list_path.unlink(missing_ok=True)
    elapsed = time.perf_counter() - t0
    floor = int(verification.min_num_inliers)
    found = verify.outcome(ws.database_path, todo, floor)
    logger.info("sfm: %s: %d pairs matched and verified in %.1f s (%.0f ms a pair%s): %d verified, %d rejected by "
                "verification (RANSAC of at most %d trials), %d with fewer than %d matches", what, found.pairs,
                elapsed, 1000 * elapsed / max(1, found.pairs), ", guided" if guided else "", found.verified,
                found.failed, verification.ransac.max_num_trials, found.below_floor, floor)
    _add_record(ws, what, {**found.record(), "time_s": elapsed, "guided": guided})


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
    matching, _, _ = matching_options(ws, cfg, names)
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

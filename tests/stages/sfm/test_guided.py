"""Guided matching decided per group of similar photos (mvs_pipeline.stages.sfm.guided)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from mvs_pipeline.stages.sfm.guided import feature_groups, mutual_neighbours, split_guided
from mvs_pipeline.stages.sfm.pairing import retrieval_pairs

LIMIT = 3000


def ring(prefix: str, n: int, k: int, late: list[str] = ()) -> dict[str, list[str]]:
    """Retrieval neighbours of an orbit of ``n`` photos: each photo's ``k`` nearest on the ring, best
    first, with the photos of ``late`` (another scene) put at the last ranks, as retrieval does."""
    names = [f"{prefix}_{i:04d}.jpg" for i in range(n)]
    out = {}
    for i, name in enumerate(names):
        near = sorted((j for j in range(n) if j != i), key=lambda j: (min(abs(i - j), n - abs(i - j)), j))
        found = [names[j] for j in near[:k]]
        if late:
            found = found[:k - len(late)] + list(late)
        out[name] = found
    return out


def decide(neighbours: dict[str, list[str]], counts: dict[str, int], k: int = 12):
    pairs = retrieval_pairs(neighbours, k)
    groups = feature_groups(counts, mutual_neighbours(neighbours, k))
    return pairs, split_guided(pairs, counts, groups, LIMIT)


def folder_rule(counts: dict[str, int]) -> bool:
    """Main's rule before groups: the folder's mean feature count."""
    return sum(counts.values()) / len(counts) <= LIMIT


@pytest.mark.parametrize("mean", [3657, 2500])
def test_single_scene_decides_as_the_folder_mean(mean):
    # DTU-49 like: counts vary around the threshold along the orbit (1,836 to 5,574 on DTU, mean 3,657)
    neighbours = ring("rect", 49, 12)
    counts = {n: int(mean + 1800 * math.sin(2 * math.pi * i / 49)) for i, n in enumerate(sorted(neighbours))}
    pairs, split = decide(neighbours, counts)
    assert len(split.groups) == 1 and len(split.groups[0].images) == 49
    expected = folder_rule(counts)
    assert split.groups[0].guided is expected
    assert (split.guided, split.unguided) == ((pairs, []) if expected else ([], pairs))
    # the rule is not trivially one-sided here: a pair's own mean falls on both sides of the threshold
    own = {(counts[a] + counts[b]) / 2 <= LIMIT for a, b in pairs}
    assert own == {True, False}


def test_two_scenes_of_different_counts_decide_apart():
    # two renders mixed in one folder: 24 weakly textured photos (~1,550 features) and 16 richly textured
    # (~3,470); retrieval puts a few photos of the other scene at the last ranks, never mutually
    a, b = ring("IMG", 24, 12), ring("DSC", 16, 12)
    a["IMG_0003.jpg"] = a["IMG_0003.jpg"][:11] + ["DSC_0005.jpg"]
    b["DSC_0007.jpg"] = b["DSC_0007.jpg"][:10] + ["IMG_0010.jpg", "IMG_0011.jpg"]
    neighbours = {**a, **b}
    counts = {n: (1550 + 7 * i if n.startswith("IMG") else 3470 - 9 * i) for i, n in enumerate(sorted(neighbours))}
    assert folder_rule(counts)  # one mean for the folder turns every pair guided
    pairs, split = decide(neighbours, counts)
    assert [len(g.images) for g in split.groups] == [24, 16]
    assert [g.guided for g in split.groups] == [True, False]
    inside_a = [p for p in pairs if p[0].startswith("IMG") and p[1].startswith("IMG")]
    inside_b = [p for p in pairs if p[0].startswith("DSC") and p[1].startswith("DSC")]
    assert set(inside_a) <= set(split.guided) and set(inside_b) <= set(split.unguided)
    # pairs across the scenes: by the mean of both groups (the folder's here): guided
    across = [p for p in pairs if p not in inside_a and p not in inside_b]
    assert len(across) == 3 and set(across) <= set(split.guided)
    assert sorted(split.guided + split.unguided) == sorted(pairs)


@pytest.mark.parametrize("scene, odd", [(3600, 2200), (1600, 4600)])
def test_an_image_across_the_threshold_follows_its_scene(scene, odd):
    neighbours = ring("P", 30, 12)
    names = sorted(neighbours)
    counts = {n: scene + (i % 3) * 20 for i, n in enumerate(names)}
    counts[names[7]] = odd
    pairs, split = decide(neighbours, counts)
    with_odd = [p for p in pairs if names[7] in p]
    # by its own mean, a pair with the odd image would decide against its scene
    assert any(((counts[a] + counts[b]) / 2 <= LIMIT) != (scene <= LIMIT) for a, b in with_odd)
    assert with_odd and (scene <= LIMIT) == set(with_odd).issubset(split.guided)
    assert set(with_odd).isdisjoint(split.unguided if scene <= LIMIT else split.guided)


def test_unlinked_photos_join_the_largest_group():
    assert feature_groups(["c", "a", "b"], []) == [["a", "b", "c"]]
    assert feature_groups("abcdexy", [("a", "b"), ("b", "c"), ("x", "y"), ("a", "zz")]) == [
        ["a", "b", "c", "d", "e"], ["x", "y"]]
    assert feature_groups([], [("a", "b")]) == []


def test_mutual_neighbours_need_both_sides():
    neighbours = {"a": ["b", "c", "d"], "b": ["c", "a"], "c": ["b"], "d": ["a"]}
    assert mutual_neighbours(neighbours, 3) == [("a", "b"), ("a", "d"), ("b", "c")]
    assert mutual_neighbours(neighbours, 1) == [("b", "c")]  # a's first is b, b's first is c
    with pytest.raises(ValueError, match="k must be"):
        mutual_neighbours(neighbours, 0)


def test_split_needs_every_image_in_a_group():
    with pytest.raises(ValueError, match="in no group: z"):
        split_guided([("a", "z")], {"a": 1, "z": 1}, [["a"]], LIMIT)
    split = split_guided([], {"a": 1000, "b": 5000}, [["a", "b"]], LIMIT)
    assert split.guided == split.unguided == [] and split.groups[0].mean_features == 3000 and split.groups[0].guided


def test_doctests():
    import doctest

    from mvs_pipeline.stages.sfm import guided

    assert doctest.testmod(guided).failed == 0


def test_two_scenes_are_matched_in_a_guided_and_an_unguided_call(tmp_path, monkeypatch):
    """Two renders mixed (nothing alike: a voxel-textured box and ball, a smooth-textured table scene),
    matched by retrieval, with feature counts set apart (12 photos of 1,000, 6 of 5,000): each round's
    pairs go to pycolmap in one guided call (the weakly textured group, and the pairs across) and one
    unguided (the other group's); matching.json counts the guided pairs."""
    import cv2
    import pycolmap
    from frame_fixtures import render_orbit
    from scenes import render_scene

    from mvs_pipeline.config import from_dict
    from mvs_pipeline.pipeline import run_stage
    from mvs_pipeline.stages.sfm import matching
    from mvs_pipeline.stages.sfm import stage as sfm
    from mvs_pipeline.workspace import Workspace

    photos = tmp_path / "photos"
    render_orbit(photos, n=12)
    table = render_scene("table", num_cams=6)
    for name in table.names:
        cv2.imwrite(str(photos / f"b_{name}"), cv2.cvtColor(table.images[name], cv2.COLOR_RGB2BGR))
    real_counts = matching.feature_counts
    monkeypatch.setattr(matching, "feature_counts", lambda ws, names: {
        n: 5000 if n.startswith("b_") else 1000 for n in real_counts(ws, names)})
    calls: list[tuple[bool, list[tuple[str, str]]]] = []
    real_match = pycolmap.match_image_pairs

    def record(*args, matching_options, pairing_options, **kwargs):
        lines = Path(pairing_options.match_list_path).read_text().splitlines()
        calls.append((matching_options.guided_matching, [tuple(line.split()) for line in lines]))
        return real_match(*args, matching_options=matching_options, pairing_options=pairing_options, **kwargs)

    monkeypatch.setattr(pycolmap, "match_image_pairs", record)
    ws = Workspace(tmp_path / "out")
    cfg = from_dict(sfm.SfmConfig, {"max_num_features": 2000, "matcher": "retrieval", "retrieval_neighbors": 5,
                                    "mapping_retry_attempts": 0})
    summary = run_stage("sfm", ws, cfg, photos=photos)
    assert calls[0][0] is True and calls[1][0] is False  # the retrieval round: guided call, then unguided
    both = {n for pair in calls[1][1] for n in pair}
    assert all(n.startswith("b_") for n in both) and len(both) == 6
    inside_a = [p for p in calls[0][1] if not p[0].startswith("b_") and not p[1].startswith("b_")]
    assert inside_a and all(not p[0].startswith("b_") or not p[1].startswith("b_") for p in calls[0][1])
    for on, pairs in calls:  # every round: the 5,000-feature group unguided, all else guided
        assert all((on is False) == (a.startswith("b_") and b.startswith("b_")) for a, b in pairs)
    record_ = json.loads(ws.matching_stats_path.read_text())
    assert record_["retrieval"]["guided_pairs"] == len(calls[0][1])
    assert record_["retrieval"]["pairs"] == len(calls[0][1]) + len(calls[1][1])
    assert summary["registered"] == sorted(n for n in summary["registered"] if not n.startswith("b_"))

"""Which image pairs are matched guided by their epipolar geometry (``sfm.guided_matching: auto``),
decided per group of similar images.

Guided matching pays on weakly textured photos (few features) and costs several times more per pair
on richly textured ones, so ``auto`` turns it on where the photos have at most
``sfm.guided_max_features`` features on average. The average is taken over a *group* of similar
photos, not over the folder or the pair:

- over the folder, a folder mixing two scenes decides both by one mean: the richly textured scene's
  pairs are matched guided because the other scene's photos have few features (measured: 145 ms
  against 33 ms a pair, 4x the SfM time of that scene alone);
- over the pair, a single scene whose photos vary around the threshold (DTU: 1,836 to 5,574 features,
  mean 3,657) has pairs that flip one by one: a pair's own mean turns 79 of DTU-49's 346 retrieval
  pairs guided, and with that rule its camera centres got worse (0.342 / 0.862 % of the ring radius,
  RMS / max, against 0.316 / 0.608 %) and SfM slower.

The groups (:func:`feature_groups`) are the connected parts of the graph of *strong links*: mutual
retrieval neighbours (each of the two photos among the other's retrieved neighbours,
:func:`mutual_neighbours`) and pairs verification has already linked. A single scene is one group (all
of DTU-49 at 4 or more neighbours, 12 by default), so it decides exactly as the folder-wide mean did;
two scenes that share nothing are two groups (no mutual neighbour across two mixed renders, where a
retrieved neighbour across them comes at rank 8 or later of 12). Photos with no strong link (none when
the pairing is exhaustive or sequential, which retrieves nothing) join the largest group, so without
links the decision is the folder-wide one. A pair across two groups is decided by the mean over both.

Names: image names throughout, a pair name-ordered ``(a, b)`` with ``a < b``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from .pairing import groups

Pair = tuple[str, str]


def mutual_neighbours(neighbours: dict[str, list[str]], k: int) -> list[Pair]:
    """Pairs of images each among the other's first ``k`` retrieved neighbours (``neighbours``: best
    first, by query image), name-ordered and sorted.

    >>> mutual_neighbours({"a": ["b", "c"], "b": ["a", "c"], "c": ["x", "b"]}, 2)
    [('a', 'b'), ('b', 'c')]
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    top = {q: set(found[:k]) for q, found in neighbours.items()}
    return sorted({(min(a, b), max(a, b)) for a, found in top.items() for b in found
                   if a != b and a in top.get(b, ())})


def feature_groups(names: Iterable[str], links: Iterable[Pair]) -> list[list[str]]:
    """Groups of similar images: the connected parts of the graph of ``links`` over ``names`` (links
    to other names are ignored), largest first, each sorted; the images without any link are added to
    the largest group (all of ``names`` are one group when nothing is linked).

    >>> feature_groups("abcdefg", [("a", "b"), ("b", "c"), ("d", "e")])
    [['a', 'b', 'c', 'f', 'g'], ['d', 'e']]
    >>> feature_groups("abc", [])
    [['a', 'b', 'c']]
    """
    # the connected parts of pairing.groups, each link counting as one verified inlier
    found = groups(sorted(set(names)), dict.fromkeys(links, 1), min_inliers=1)
    out = [g for g in found if len(g) > 1]
    alone = sorted(n for g in found if len(g) == 1 for n in g)
    if not out:
        return [alone] if alone else []
    out[0] = sorted(out[0] + alone)
    return out


@dataclass
class GroupDecision:
    """One group's decision: its images, their mean feature count and whether its pairs are guided."""

    images: list[str]
    mean_features: float
    guided: bool


@dataclass
class GuidedSplit:
    """Pairs split by the decision (each list in the order given), and the decision of every group."""

    guided: list[Pair]
    unguided: list[Pair]
    groups: list[GroupDecision]


def split_guided(pairs: list[Pair], counts: dict[str, int], groups: list[list[str]],
                 max_features: float) -> GuidedSplit:
    """Decide guided matching per group: a pair inside a group is guided iff the group's images have at
    most ``max_features`` features on average (``counts``: keypoints by image name); a pair across two
    groups iff the images of both groups together do. ``groups`` (:func:`feature_groups`) must hold
    every image of ``pairs``; ``counts`` every image of ``groups``.

    >>> s = split_guided([("a", "b"), ("c", "d"), ("a", "c")], {"a": 1000, "b": 1200, "c": 5000,
    ...                  "d": 5200}, [["a", "b"], ["c", "d"]], 3000)
    >>> s.guided, s.unguided, [g.guided for g in s.groups]
    ([('a', 'b')], [('c', 'd'), ('a', 'c')], [True, False])
    """
    group_of = {n: i for i, g in enumerate(groups) for n in g}
    missing = sorted({n for pair in pairs for n in pair if n not in group_of})
    if missing:
        raise ValueError(f"images of pairs in no group: {', '.join(missing[:5])}")
    sums = [(float(sum(counts[n] for n in g)), len(g)) for g in groups]
    decisions = [GroupDecision(list(g), s / max(1, n), s / max(1, n) <= max_features)
                 for g, (s, n) in zip(groups, sums, strict=True)]
    guided: list[Pair] = []
    unguided: list[Pair] = []
    for a, b in pairs:
        i, j = group_of[a], group_of[b]
        if i == j:
            on = decisions[i].guided
        else:
            on = (sums[i][0] + sums[j][0]) / (sums[i][1] + sums[j][1]) <= max_features
        (guided if on else unguided).append((a, b))
    return GuidedSplit(guided, unguided, decisions)

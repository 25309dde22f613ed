"""Photometric refinement of a depth map by local search and neighbour propagation.

Any depth map (the network's, the plane sweep's) is improved with the plane sweep's aggregated NCC as
the only measure: a local search around each pixel's depth (:func:`~.search.refine_depth`), then
``rounds`` of PatchMatch-style propagation (Bleyer et al. 2011; Schoenberger et al. 2016: a pixel
tries the depths its neighbours found and keeps the better one) each followed by a narrower local
search. The local search alone cannot leave its window, so a pixel whose start is several percent off
stays wrong; propagation carries a good depth across a surface in a few rounds, as far as its
neighbours reach (4 and 12 pixels per round here, in the eight axis and diagonal directions).

Shape key: V views (reference first), N candidates, H, W.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import torch
import torch.nn.functional as F

from ..config import Bounds, check_bounds
from .bounds import REFINEMENT_BOUNDS
from .ncc import NCCConfig, ncc_bytes_per_pixel, ncc_scores
from .search import refine_depth
from .sweep import coarse_plane_sweep

SPREAD = 4
"""Propagation distance in pixels: each round offers a pixel the depths found SPREAD and 3 * SPREAD
pixels away in the four axis and the four diagonal directions."""

DIRECTIONS = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (-1, -1), (1, -1), (-1, 1))
"""(dy, dx) unit steps of propagation. The diagonals (16 candidates a round, not 8) lifted DTU scan24's
consistency after two rounds from 89.7 to 91.0 % (with the v5 weights shipped when this was measured)
and 90.1 to 91.1 % (plane sweep, no weights), more than a third round along the axes did (90.6, 90.4 %)
for the same time (docs/dense.md)."""


def propagation_offsets(spread: int = SPREAD) -> list[tuple[int, int]]:
    """The (dy, dx) a propagation round takes depths from: ``spread`` and 3 x ``spread`` pixels away in
    each of the eight :data:`DIRECTIONS`.

    >>> len(propagation_offsets(4)), propagation_offsets(4)[4], propagation_offsets(4)[-1]
    (16, (4, 4), (-12, 12))
    """
    return [(dy * s, dx * s) for s in (spread, 3 * spread) for dy, dx in DIRECTIONS]


SWEEP_FACTOR = 2
"""Size reduction of the coarse plane sweep that gives :class:`Refinement` its second start (``sweep``):
a plane there costs a quarter of a full-size one. On DTU scan24 (64 planes, measured with the v5 weights
of the time) factor 2 gave 91.9 % consistency, factor 4 91.6 %, no second start 91.0 %; with the shipped
v10 weights no second start still loses 2.6 points on DTU-30 (docs/dense.md)."""

SWEEP_MIN_NCC = 0.6
"""The second start replaces the first only where its NCC is also at least this: where the first
start's NCC is low because the truth is hard to match (occluded in a source, a highlight), the coarse
sweep finds a wrong depth that matches better. Held-out synthetic `>3%` (measured with the v5 weights of
the time): no second start 6.9 %, ungated 9.9 %, gate 0.5 7.0 %, 0.6 6.4 %; DTU scan24 91.9 % ungated,
92.0 % at 0.5 and 0.6 (docs/dense.md; not measured again since)."""


def round_steps(steps: int) -> int:
    """Hypotheses of the local search after each propagation round (half of the first search's)."""
    return max(3, (steps + 1) // 2)


def shifted_depths(depth: torch.Tensor, offsets: list[tuple[int, int]]) -> torch.Tensor:
    """Candidates [N,H,W]: depth [H,W] moved by each (dy, dx) of ``offsets``, so that candidate n at
    pixel (y, x) is the depth at (y - dy, x - dx), borders repeated (never wrapped around).

    >>> d = torch.arange(3.0)[None].expand(2, 3)
    >>> shifted_depths(d, [(0, 1)])[0].tolist()
    [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]
    """
    H, W = depth.shape
    p = max(max(abs(dy), abs(dx)) for dy, dx in offsets)
    padded = F.pad(depth[None, None], [p, p, p, p], mode="replicate")[0, 0]
    return torch.stack([padded[p - dy:p - dy + H, p - dx:p - dx + W] for dy, dx in offsets])


def propagate_depth(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, depth: torch.Tensor,
                    score: torch.Tensor, spread: int = SPREAD, cfg: NCCConfig | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """One propagation round: (depth [H,W], score [H,W]) where each pixel keeps its depth or takes the
    neighbour depth (``spread`` and 3 x ``spread`` pixels away, eight directions) with the higher NCC.

    images [V,3,H,W], K [V,3,3], cam_from_world [V,4,4], depth [H,W] (0 = invalid, kept), score [H,W]
    its NCC (as :func:`~.search.refine_depth` returns it).
    """
    if spread < 1:
        raise ValueError(f"propagation spread must be >= 1 pixel, got {spread}")
    cands = shifted_depths(depth, propagation_offsets(spread))
    cands = torch.where(cands > 0, cands, depth[None])  # an invalid neighbour offers nothing new
    cands = torch.where(depth[None] > 0, cands, torch.zeros_like(cands))  # an invalid pixel is not scored
    scores = ncc_scores(images.float(), K.float(), cam_from_world.float(), cands, cfg or NCCConfig())
    best, idx = scores.to(depth.device).max(0)
    take = (best > score) & (depth > 0)
    return (torch.where(take, cands.gather(0, idx[None])[0], depth),
            torch.where(take, best, score))


def photometric_refine(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, depth: torch.Tensor,
                       rel_range: float, steps: int, rounds: int, cfg: NCCConfig | None = None,
                       second: torch.Tensor | None = None, second_min_score: float = -1.0
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Refined (depth [H,W], NCC [H,W]): a local search of ``steps`` hypotheses within +-``rel_range``
    (inverse depth), then ``rounds`` x (propagation, local search within +-rel_range / 2 with
    :func:`round_steps` hypotheses). Arguments as :func:`~.search.refine_depth`; 0 = invalid, kept.

    ``second`` [H,W] (> 0), a second start: the first local search also runs around it, and each valid
    pixel of ``depth`` takes its result where it has the higher NCC and at least ``second_min_score``.
    """
    if rounds < 0:
        raise ValueError(f"refinement rounds must be >= 0, got {rounds}")
    valid = depth > 0
    depth, score = refine_depth(images, K, cam_from_world, depth, rel_range, steps, cfg)
    if second is not None:
        other, other_score = refine_depth(images, K, cam_from_world, second.to(depth), rel_range, steps, cfg)
        take = valid & (other_score > score) & (other_score >= second_min_score)
        depth, score = torch.where(take, other, depth), torch.where(take, other_score, score)
    for _ in range(rounds):
        depth, score = propagate_depth(images, K, cam_from_world, depth, score, cfg=cfg)
        depth, score = refine_depth(images, K, cam_from_world, depth, rel_range / 2, round_steps(steps), cfg)
    return depth, score


def refine_hypotheses(steps: int, rounds: int, sweep: int = 0) -> int:
    """NCC evaluations per pixel of :func:`photometric_refine` (its cost, against a plane sweep's planes),
    with a second start from a :data:`SWEEP_FACTOR` coarse plane sweep of ``sweep`` planes (0 = none):
    its planes at 1 / SWEEP_FACTOR^2 the cost and a second first search."""
    second = -(-sweep // SWEEP_FACTOR ** 2) + steps if sweep else 0
    return steps + second + rounds * (len(propagation_offsets()) + round_steps(steps))


@dataclass(frozen=True)
class Refinement:
    """The refinement as a depth method runs it, from the depth stage's config (``refine``,
    ``refine_steps``, ``refine_rounds`` and, for MVSTER, ``refine_sweep``: ``DepthConfig.refinement``)
    through the predictor to the NCC kernel, scoring with ``ncc``; false when off (``rel_range`` 0).
    Its ranges are :data:`~.bounds.REFINEMENT_BOUNDS`, the config's too.

    ``sweep`` > 0: a plane sweep of that many planes at 1 / :data:`SWEEP_FACTOR` of the size gives a second
    start (:func:`photometric_refine`'s ``second``), so a large region that the first depth got wrong
    (beyond what propagation carries a good depth across) is found again; calls then need the depth range.

    >>> bool(Refinement()), Refinement(0.03).hypotheses, Refinement(0.03).info["refine_rounds"]
    (False, 59, 2)
    >>> Refinement(0.03, sweep=64).hypotheses, Refinement(0.03, sweep=64).info["refine_sweep"]
    (88, 64)
    """

    rel_range: float = 0.0
    """Half-width of the first local search, relative, in inverse depth (0 = off)."""
    steps: int = 13
    """Hypotheses of the first local search."""
    rounds: int = 2
    """Rounds of neighbour propagation, each followed by a narrower search."""
    sweep: int = 0
    """Planes of the coarse plane sweep that gives a second start (0 = none)."""
    ncc: NCCConfig = field(default_factory=NCCConfig)
    """How every hypothesis is scored (the coarse sweep's too)."""

    BOUNDS: ClassVar[dict[str, Bounds]] = REFINEMENT_BOUNDS

    def __post_init__(self) -> None:
        check_bounds(self)

    def __bool__(self) -> bool:
        return self.rel_range > 0

    @property
    def hypotheses(self) -> int:
        """NCC evaluations per pixel (0 when off)."""
        return refine_hypotheses(self.steps, self.rounds, self.sweep) if self else 0

    def bytes_per_pixel(self, num_views: int) -> int:
        """Peak bytes per pixel of its largest NCC call (:func:`~.ncc.ncc_bytes_per_pixel`): the
        first local search, a propagation round's candidates or the coarse sweep (per full-size pixel),
        whichever needs the most."""
        largest = max(self.steps, len(propagation_offsets()))
        peak = ncc_bytes_per_pixel(num_views, largest, min(self.ncc.chunk, largest))
        if self.sweep:
            coarse = ncc_bytes_per_pixel(num_views, self.sweep, min(self.ncc.chunk, self.sweep))
            peak = max(peak, -(-coarse // SWEEP_FACTOR ** 2))
        return peak

    @property
    def info(self) -> dict[str, float | int]:
        """The settings as a depth method records them in its ``info`` (steps, rounds and a sweep only
        when on)."""
        on = {"refine_steps": int(self.steps), "refine_rounds": int(self.rounds)} if self else {}
        if self and self.sweep:
            on["refine_sweep"] = int(self.sweep)
        return {"refine": float(self.rel_range), **on}

    def __call__(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, depth: torch.Tensor,
                 depth_range: tuple[float, float] | None = None, region: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`photometric_refine` with these settings (call only when on); ``depth_range`` (min, max)
        is needed when ``sweep`` > 0. ``region`` [H,W] bool: only there (depth 0 and score -1 elsewhere);
        the pixels outside it and its NCC window's reach are skipped, not scored."""
        worked = None
        if region is not None:
            worked = grow_region(region, self.ncc.window // 2)
            depth = torch.where(worked, depth, torch.zeros_like(depth))
        second = None
        if self.sweep:
            if depth_range is None:
                raise ValueError("a refinement with a coarse sweep needs the depth range")
            second = coarse_plane_sweep(images, K, cam_from_world, float(depth_range[0]), float(depth_range[1]),
                                        self.sweep, SWEEP_FACTOR, self.ncc, region=worked)
            if worked is not None:  # its local search too only where the region's windows reach
                second = torch.where(worked, second, torch.zeros_like(second))
        depth, score = photometric_refine(images, K, cam_from_world, depth, self.rel_range, self.steps, self.rounds,
                                          self.ncc, second, SWEEP_MIN_NCC)
        if region is not None:
            depth = torch.where(region, depth, torch.zeros_like(depth))
            score = torch.where(region, score, torch.full_like(score, -1.0))
        return depth, score


def grow_region(region: torch.Tensor, radius: int) -> torch.Tensor:
    """region [H,W] bool grown by ``radius`` pixels (a square): the pixels whose NCC windows the region's
    windows reach.

    >>> r = torch.zeros(5, 5, dtype=torch.bool); r[2, 2] = True
    >>> int(grow_region(r, 1).sum())
    9
    """
    if radius <= 0:
        return region
    k = 2 * radius + 1
    return F.max_pool2d(region[None, None].float(), k, stride=1, padding=radius)[0, 0] > 0

"""The valid ranges of the photometric refinement's settings, in one place: :class:`~.refinement.Refinement`
checks them, and the depth stage's config gives them to its ``refine*`` keys (this module needs no torch,
so the config reads it cheaply)."""

from __future__ import annotations

from ..config import Bounds

REFINEMENT_BOUNDS: dict[str, Bounds] = {
    "rel_range": Bounds(0, 0.5), "steps": Bounds(3, 256), "rounds": Bounds(0, 16), "sweep": Bounds(0, 1024),
}
"""Field of :class:`~.refinement.Refinement` -> its range (config keys ``refine``, ``refine_steps``,
``refine_rounds``, ``refine_sweep``)."""

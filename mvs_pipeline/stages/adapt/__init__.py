"""The adapt stage (``depth.adapt: on``): MVSTER fine-tuned on the photos themselves (:mod:`.stage`) from
pseudo-labels, the depth kept where >= 3 views agree (:mod:`.pseudo_labels`, also used by training)."""

from .stage import STAGE, AdaptConfig, run

__all__ = ["STAGE", "AdaptConfig", "run"]

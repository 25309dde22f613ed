"""MVSTER depth network: model, loss, checkpoints (its depth-method adapter is
:mod:`mvs_pipeline.stages.depth.mvster`)."""

from .checkpoint import DEFAULT_WEIGHTS, load_checkpoint, save_checkpoint
from .loss import mvster_loss, sinkhorn_wasserstein
from .mvster import MVSTER

__all__ = ["DEFAULT_WEIGHTS", "MVSTER", "load_checkpoint", "mvster_loss",
           "save_checkpoint", "sinkhorn_wasserstein"]

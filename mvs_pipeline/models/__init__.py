"""MVSTER depth network: model, loss, checkpoints and the predictor used by the depth stage."""

from .checkpoint import DEFAULT_WEIGHTS, load_checkpoint, save_checkpoint
from .loss import mvster_loss, sinkhorn_wasserstein
from .mvster import MVSTER
from .predictor import DepthPrediction, DepthPredictor

__all__ = ["DEFAULT_WEIGHTS", "MVSTER", "DepthPrediction", "DepthPredictor", "load_checkpoint", "mvster_loss",
           "save_checkpoint", "sinkhorn_wasserstein"]

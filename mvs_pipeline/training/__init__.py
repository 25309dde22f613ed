"""Training MVSTER: configuration, learning-rate schedule and the resumable training loop."""

from .config import TrainConfig, load_train_config
from .loop import Trainer, export_weights

__all__ = ["TrainConfig", "Trainer", "export_weights", "load_train_config"]

"""Learning-rate schedule: linear warm-up from lr/3, then halvings at fractions of the step budget
(the official 10-epoch schedule halves after epochs 6, 8 and 9, i.e. at 0.6, 0.8, 0.9)."""

from __future__ import annotations

from .config import OptimConfig


def learning_rate(step: int, total_steps: int, cfg: OptimConfig) -> float:
    """Learning rate of optimiser step ``step`` (0-based) out of ``total_steps``.

    >>> from mvs_pipeline.training.config import OptimConfig
    >>> c = OptimConfig(lr=1e-3, warmup_steps=10)
    >>> [round(learning_rate(s, 100, c) * 1e4, 3) for s in (0, 10, 59, 60, 80, 95)]
    [3.333, 10.0, 10.0, 5.0, 2.5, 1.25]
    """
    lr = cfg.lr
    for m in cfg.milestones:
        if step >= int(round(m * total_steps)):
            lr *= cfg.gamma
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        lr *= 1.0 / 3.0 + (2.0 / 3.0) * step / cfg.warmup_steps
    return lr

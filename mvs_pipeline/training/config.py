"""Training configuration: YAML sections ``data``, ``val``, ``model``, ``optim``, ``train``.

``train_synthetic`` and ``train_dtu`` (``mvs_pipeline/presets/``) are the presets; ``data`` and
``val`` are :class:`~mvs_pipeline.data.datasets.DataConfig` (``val`` starts from ``data`` and
overrides what it names).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import check_sections, from_dict, load_config_file, to_dict
from ..data.augment import AugmentConfig
from ..data.datasets import DataConfig

SECTIONS = ["data", "val", "model", "optim", "train"]


@dataclass
class ModelConfig:
    """Network built for training (see MVSTER's constructor)."""

    ndepths: list[int] = field(default_factory=lambda: [8, 8, 4, 4])
    """Hypotheses per stage."""
    depth_interval_ratios: list[float] = field(default_factory=lambda: [0.5, 0.5, 0.5, 1.0])
    """Next-stage range half-width in units of this stage's inverse-depth step."""
    group_channels: list[int] = field(default_factory=lambda: [8, 8, 4, 4])
    """Correlation groups per stage."""
    attn_temp: float = 2.0
    """Epipolar-transformer temperature."""
    mono_weight: float = 0.0
    """Weight of the monocular L1 term (paper 3e-4; the official code effectively 0). > 0 builds the
    mono decoder (training only)."""
    guided_ranges: float = 0.0
    """Share of training samples whose stage 2-4 ranges are moved onto the GT depth (same width, the GT
    at a random position inside), as if the previous stage had been right (0 = the official behaviour).
    Lets the later stages learn while stage 1 is still poor; inference never uses it."""
    train_stages: int = 4
    """Cascade stages run in training (1-4). Fewer is a curriculum: stage 1 (and 2) learn at a fraction
    of the step cost (no full-resolution work); validation always runs all four."""
    init: str = ""
    """Start from these weights (ours or official); empty = random initialisation."""


@dataclass
class OptimConfig:
    """Adam with linear warm-up and step halvings (official: lr 1e-3, halve at epochs 6, 8, 9 of 10)."""

    lr: float = 1e-3
    """Peak learning rate."""
    warmup_steps: int = 100
    """Linear warm-up from lr / 3 over this many steps (official: 500 iterations)."""
    milestones: list[float] = field(default_factory=lambda: [0.6, 0.8, 0.9])
    """Halve the learning rate at these fractions of train.steps."""
    gamma: float = 0.5
    """Factor applied at each milestone."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    grad_clip: float = 0.0
    """Clip the gradient norm to this (0 = off)."""


@dataclass
class TrainLoopConfig:
    """Steps, batch, logging, checkpoints and validation."""

    steps: int = 2000
    """Optimiser steps; the schedule is scaled to this budget."""
    batch_size: int = 1
    """Samples per step."""
    seed: int = 0
    """Seed of the data order, the augmentation and the initialisation."""
    out_dir: str = "runs/synth"
    """Run folder: state.pt (resumable), model.pt (weights), log.csv, val.csv, summary.json."""
    time_limit_s: float = 0.0
    """Stop (with a checkpoint) after this many seconds of training (0 = no limit)."""
    checkpoint_every: int = 200
    """Save the resumable state every N steps (and at the end, Ctrl-C or SIGTERM)."""
    log_every: int = 10
    """Append a row to log.csv every N steps."""
    val_every: int = 500
    """Validate every N steps (and at the end); 0 = only at the end."""
    val_samples: int = 16
    """Validation samples (spread evenly over the validation set)."""
    device: str = "auto"
    """auto (CUDA when available), cpu or cuda."""
    threads: int = 2
    """torch CPU threads."""


@dataclass
class TrainConfig:
    data: DataConfig = field(default_factory=DataConfig)
    val: DataConfig | None = None
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainLoopConfig = field(default_factory=TrainLoopConfig)


def _data_config(section: dict[str, Any] | None, where: str, base: DataConfig | None = None) -> DataConfig:
    section = dict(section or {})
    augment = section.pop("augment", None)
    merged = {**(to_dict(base) if base else {}), **section}
    merged.pop("augment", None)
    cfg = from_dict(DataConfig, merged, where)
    base_aug = to_dict(base.augment) if base else {}
    cfg.augment = from_dict(AugmentConfig, {**base_aug, **(augment or {})}, f"{where}.augment")
    return cfg


def load_train_config(path_or_preset: str | Path) -> TrainConfig:
    """Read a training YAML (with ``base:`` inheritance) into a checked :class:`TrainConfig`."""
    raw = load_config_file(path_or_preset)
    check_sections(raw, SECTIONS, str(path_or_preset))
    data = _data_config(raw.get("data"), "data")
    val = _data_config(raw.get("val"), "val", base=data) if raw.get("val") is not None else None
    return TrainConfig(data=data, val=val, model=from_dict(ModelConfig, raw.get("model"), "model"),
                       optim=from_dict(OptimConfig, raw.get("optim"), "optim"),
                       train=from_dict(TrainLoopConfig, raw.get("train"), "train"))


def train_config_dict(cfg: TrainConfig) -> dict[str, Any]:
    return {"data": to_dict(cfg.data), "val": to_dict(cfg.val) if cfg.val else None, "model": to_dict(cfg.model),
            "optim": to_dict(cfg.optim), "train": to_dict(cfg.train)}

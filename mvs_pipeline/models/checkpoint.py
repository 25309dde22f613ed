"""Load MVSTER checkpoints (official layout or ours) and save ours atomically.

Official (train_mvs4.py): ``{"epoch": int, "model": state_dict, "optimizer": ...}``; the released DTU
file has no ``mono_depth_decoder.*`` keys. Ours: ``{"model": state_dict, "model_config": dict,
"meta": dict, "optimizer"?: ..., "step"?: int}``.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch

from ..errors import InputError
from ..io.atomic import write_bytes_atomic
from ..io.checkpoint import DEFAULT_WEIGHTS
from .mvster import MVSTER

__all__ = ["DEFAULT_WEIGHTS", "load_checkpoint", "save_checkpoint"]

_CONFIG_KEYS = ("ndepths", "depth_interval_ratios", "group_channels", "attn_temp", "mono")


def _strip_prefix(state_dict: dict) -> dict:
    if state_dict and all(k.startswith("module.") for k in state_dict):
        return {k[len("module."):]: v for k, v in state_dict.items()}
    return state_dict


def load_checkpoint(path: Path | str, map_location: str | torch.device = "cpu", **overrides: Any
                    ) -> tuple[MVSTER, dict]:
    """Build an MVSTER from a checkpoint file -> (model in eval mode, info).

    ``overrides`` replace constructor arguments (e.g. ``ndepths``) that do not change parameters.
    info: ``format`` ("official" or "mvs_pipeline"), ``model_config``, ``meta``, ``epoch``/``step``, ``path``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"checkpoint not found: {path}; pass an existing .pt file with --weights")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise InputError(f"cannot read checkpoint {path}: {type(exc).__name__}: {exc}".splitlines()[0]) from exc
    if not isinstance(ckpt, dict) or "model" not in ckpt or not isinstance(ckpt["model"], dict):
        raise InputError(f"{path} is not an MVSTER checkpoint (expected a dict with a 'model' state dict)")
    state = _strip_prefix(ckpt["model"])
    has_mono = any(k.startswith("mono_depth_decoder.") for k in state)
    if "model_config" in ckpt:
        fmt = "mvs_pipeline"
        config = {k: v for k, v in dict(ckpt["model_config"]).items() if k in _CONFIG_KEYS}
    else:
        fmt = "official"
        config = {}
    config["mono"] = has_mono
    config.update(overrides)
    model = MVSTER(**config)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise InputError(f"{path} does not match the MVSTER architecture ({first}); "
                         "is it an MVSTER checkpoint?") from exc
    model.eval()
    info = {"format": fmt, "model_config": model.config, "meta": dict(ckpt.get("meta", {})),
            "epoch": ckpt.get("epoch"), "step": ckpt.get("step"), "path": str(path)}
    return model, info


def save_checkpoint(path: Path | str, model: MVSTER, model_config: dict | None = None, meta: dict | None = None,
                    optimizer: torch.optim.Optimizer | None = None, step: int | None = None) -> None:
    """Write our checkpoint layout atomically (temp file + rename)."""
    payload: dict[str, Any] = {
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "model_config": dict(model_config if model_config is not None else model.config),
        "meta": dict(meta or {}),
    }
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    if step is not None:
        payload["step"] = int(step)
    buf = io.BytesIO()
    torch.save(payload, buf)
    write_bytes_atomic(path, buf.getvalue())

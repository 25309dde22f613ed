"""The training loop: Adam + warm-up/halving schedule on the paper's loss, CSV/JSON logs, atomic
resumable checkpoints (also on Ctrl-C / SIGTERM), periodic validation on held-out scenes.

Exact resume: the data order and every random choice of a sample are pure functions of
(seed, step) (see :mod:`mvs_pipeline.data.datasets`), so the checkpoint only has to hold the
model, the optimiser, the step, the torch RNG states and the running log state.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..data.datasets import MVSDataset, collate, find_scenes
from ..errors import ConfigError, InputError
from ..evaluation.depth import DepthMetrics
from ..io.atomic import write_bytes_atomic, write_text_atomic
from ..log import logger
from ..models import MVSTER, load_checkpoint, mvster_loss, save_checkpoint
from ..runtime.process import reuse_freed_memory
from .config import TrainConfig, train_config_dict
from .schedule import learning_rate

LOG_FIELDS = ["step", "samples", "epoch", "wall_s", "lr", "loss", "stage1", "stage2", "stage3", "stage4",
              "abs_rel_pct", "epe", "step_s"]
VAL_FIELDS = ["step", "samples", "wall_s", "epe", "e1", "e3", "rel1", "rel3",
              "stage1_epe", "stage2_epe", "stage3_epe", "stage4_epe"]


def build_model(cfg: TrainConfig) -> MVSTER:
    m = cfg.model
    if not 1 <= m.train_stages <= 4:
        raise ConfigError(f"model.train_stages must be 1..4, got {m.train_stages}")
    if m.train_stages < 4 and m.mono_weight > 0:
        raise ConfigError("the mono decoder needs all four stages: set model.mono_weight 0 or train_stages 4")
    model = MVSTER(ndepths=tuple(m.ndepths), depth_interval_ratios=tuple(m.depth_interval_ratios),
                   group_channels=tuple(m.group_channels), attn_temp=m.attn_temp, mono=m.mono_weight > 0)
    if m.init:
        init, _ = load_checkpoint(m.init)
        missing, unexpected = model.load_state_dict(init.state_dict(), strict=False)
        if unexpected or [k for k in missing if not k.startswith("mono_depth_decoder.")]:
            raise InputError(f"init weights {m.init} do not fit the configured model "
                             f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
        logger.info("train: initialised from %s", m.init)
    return model


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def machine_info(device: torch.device) -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "python": sys.version.split()[0], "device": str(device)}
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


@dataclass
class RunPaths:
    root: Path

    @property
    def state(self) -> Path:
        return self.root / "state.pt"

    @property
    def weights(self) -> Path:
        return self.root / "model.pt"

    @property
    def log_csv(self) -> Path:
        return self.root / "log.csv"

    @property
    def val_csv(self) -> Path:
        return self.root / "val.csv"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    @property
    def config(self) -> Path:
        return self.root / "config.json"


class _Stop(Exception):
    pass


class Trainer:
    """``Trainer(cfg).run(resume=...)`` trains and returns the run summary."""

    def __init__(self, cfg: TrainConfig, device: torch.device):
        self.cfg = cfg
        self.device = device
        self.paths = RunPaths(Path(cfg.train.out_dir))
        torch.set_num_threads(max(1, cfg.train.threads))
        reuse_freed_memory()
        torch.manual_seed(cfg.train.seed)
        self.train_set = MVSDataset(find_scenes(cfg.data), cfg.data, train=True, seed=cfg.train.seed)
        self.val_set = MVSDataset(find_scenes(cfg.val), cfg.val, train=False) if cfg.val else None
        self.model = build_model(cfg).to(device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.optim.lr, betas=(0.9, 0.999),
                                          weight_decay=cfg.optim.weight_decay)
        self.step = 0
        self.wall_s = 0.0
        self.ema: dict[str, float] = {}
        self.val_history: list[dict] = []
        self._perm_cache: dict[int, np.ndarray] = {}
        self._commit = git_commit()  # the code this session runs (HEAD may move while it trains)

    # ------------------------------------------------------------------ data order
    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perm_cache:
            self._perm_cache = {epoch: np.random.default_rng([self.cfg.train.seed, 7919, epoch]).permutation(
                len(self.train_set))}
        return self._perm_cache[epoch]

    def batch_at(self, step: int) -> tuple[dict, int]:
        """The training batch of optimiser step ``step`` and its epoch."""
        B = self.cfg.train.batch_size
        samples, epoch = [], 0
        for b in range(B):
            epoch, pos = divmod(step * B + b, len(self.train_set))
            samples.append(self.train_set.get(int(self._perm(epoch)[pos]), epoch))
        return collate(samples), epoch

    def _to_device(self, batch: dict) -> dict:
        return {k: v.to(self.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}

    # ------------------------------------------------------------------ one step
    def train_step(self, batch: dict) -> dict[str, float]:
        cfg = self.cfg
        self.model.train()
        b = self._to_device(batch)
        lr = learning_rate(self.step, cfg.train.steps, cfg.optim)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        guide = None
        if cfg.model.guided_ranges > 0:
            pick = torch.rand(b["depth"].shape[0]) < cfg.model.guided_ranges  # torch RNG: resumes exactly
            guide = torch.where(b["mask"] & pick.to(self.device)[:, None, None], b["depth"],
                                torch.zeros_like(b["depth"]))
        out = self.model(b["images"], b["K"], b["cam_from_world"], b["depth_min"], b["depth_max"],
                         range_guide=guide, num_stages=cfg.model.train_stages)
        loss, terms = mvster_loss(out, b["depth"], b["mask"], mono_weight=cfg.model.mono_weight)
        if not torch.isfinite(loss):
            raise InputError(f"non-finite loss at step {self.step}; lower optim.lr or check the data")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.optim.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.optim.grad_clip)
        self.optimizer.step()
        with torch.no_grad():
            m = b["mask"]
            err = (out["depth"].detach() - b["depth"]).abs()[m]
            gt = b["depth"][m]
            abs_rel = float((err / gt).mean() * 100) if len(gt) else 0.0
            epe = float(err.mean()) if len(gt) else 0.0
        return {"lr": lr, "loss": float(loss.detach()), "abs_rel_pct": abs_rel, "epe": epe,
                **{f"stage{i}": terms.get(f"stage{i}", 0.0) for i in range(1, 5)}}

    # ------------------------------------------------------------------ validation
    @torch.no_grad()
    def validate(self, dataset: MVSDataset | None = None, count: int | None = None,
                 model: torch.nn.Module | None = None) -> dict[str, dict[str, float]]:
        dataset = dataset or self.val_set
        model = model or self.model
        if dataset is None:
            return {}
        count = min(count or self.cfg.train.val_samples, len(dataset))
        idx = np.unique(np.linspace(0, len(dataset) - 1, count).round().astype(int))
        was_training = model.training
        model.eval()
        metrics = DepthMetrics()
        for i in idx:
            b = self._to_device(collate([dataset.get(int(i))]))
            out = model(b["images"], b["K"], b["cam_from_world"], b["depth_min"], b["depth_max"])
            metrics.add_output(out, b["depth"], b["mask"])
        model.train(was_training)
        return metrics.result()

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        state = {
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "model_config": self.model.config,
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "wall_s": self.wall_s,
            "ema": dict(self.ema),
            "val_history": list(self.val_history),
            "torch_rng": torch.get_rng_state(),
            "config": train_config_dict(self.cfg),
            "data_fingerprint": self.data_fingerprint(),
        }
        if self.device.type == "cuda":
            state["cuda_rng"] = torch.cuda.get_rng_state(self.device)
        return state

    def save_state(self) -> None:
        buf = io.BytesIO()
        torch.save(self.state_dict(), buf)
        write_bytes_atomic(self.paths.state, buf.getvalue())
        save_checkpoint(self.paths.weights, self.model, meta=self.meta())

    def data_fingerprint(self) -> dict:
        """What the data order depends on: the sample count and the scenes."""
        return {"samples": len(self.train_set), "scenes": [sc.name for sc in self.train_set.scenes]}

    def load_state(self) -> None:
        try:
            state = torch.load(self.paths.state, map_location="cpu", weights_only=False)
        except (OSError, RuntimeError, EOFError) as exc:
            raise InputError(f"cannot resume from {self.paths.state}: {exc}") from None
        saved = state.get("config", {})
        now = train_config_dict(self.cfg)
        changed = [k for k in ("data", "model", "optim") if saved.get(k) != now[k]]
        for key in ("batch_size", "seed"):
            if saved.get("train", {}).get(key) != getattr(self.cfg.train, key):
                changed.append(f"train.{key}")
        old_steps = saved.get("train", {}).get("steps")
        if old_steps != self.cfg.train.steps:
            # a new step budget rescales the schedule; allowed only while every step done so far had
            # the same learning rate under both budgets (then the resumed run is exact)
            done = int(state["step"])
            same = all(learning_rate(i, old_steps, self.cfg.optim) == learning_rate(i, self.cfg.train.steps,
                                                                                   self.cfg.optim)
                       for i in range(done))
            if not same or done > self.cfg.train.steps:
                changed.append("train.steps (the schedule already diverged)")
            else:
                logger.info("train: step budget %d -> %d (schedule identical for the %d steps done)",
                            old_steps, self.cfg.train.steps, done)
        if state.get("data_fingerprint", self.data_fingerprint()) != self.data_fingerprint():
            changed.append(f"the training data ({state['data_fingerprint']['samples']} samples then, "
                           f"{len(self.train_set)} now)")
        if changed:
            raise ConfigError(f"cannot resume {self.paths.root}: the config changed in {', '.join(changed)}; "
                              "use the original config or a new train.out_dir")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        self.wall_s = float(state["wall_s"])
        self.ema = dict(state["ema"])
        self.val_history = list(state["val_history"])
        torch.set_rng_state(state["torch_rng"])
        if "cuda_rng" in state and self.device.type == "cuda":
            torch.cuda.set_rng_state(state["cuda_rng"], self.device)
        _truncate_csv(self.paths.log_csv, self.step)
        _truncate_csv(self.paths.val_csv, self.step)
        logger.info("train: resumed %s at step %d (%.0f s trained)", self.paths.root, self.step, self.wall_s)

    def meta(self) -> dict:
        return {"steps": self.step, "samples_seen": self.step * self.cfg.train.batch_size,
                "wall_s": round(self.wall_s, 1), "machine": machine_info(self.device), "git_commit": self._commit,
                "config": train_config_dict(self.cfg),
                "validation": self.val_history[-1] if self.val_history else None}

    # ------------------------------------------------------------------ main loop
    def run(self, resume: bool = False, stop_at: int | None = None) -> dict:
        """Train to train.steps (or to ``stop_at``, e.g. to test resuming) and return the summary."""
        from tqdm import tqdm

        cfg = self.cfg.train
        self.paths.root.mkdir(parents=True, exist_ok=True)
        if resume:
            if not self.paths.state.exists():
                raise InputError(f"nothing to resume: {self.paths.state} does not exist (drop --resume)")
            self.load_state()
        elif self.paths.state.exists():
            raise InputError(f"{self.paths.state} exists; pass --resume to continue it or choose another "
                             "train.out_dir")
        write_text_atomic(self.paths.config, json.dumps(train_config_dict(self.cfg), indent=1))
        logger.info("train: %d training samples, %d validation, %d steps x batch %d on %s",
                    len(self.train_set), len(self.val_set) if self.val_set else 0, cfg.steps, cfg.batch_size,
                    self.device)
        old_handler = signal.signal(signal.SIGTERM, _raise_interrupt)
        bar = tqdm(total=cfg.steps, initial=self.step, desc="train", unit="step", file=sys.stderr,
                   dynamic_ncols=True, disable=None)
        session_t0 = time.perf_counter()
        wall_at_start = self.wall_s
        try:
            while self.step < (cfg.steps if stop_at is None else min(stop_at, cfg.steps)):
                if cfg.time_limit_s > 0 and self.wall_s >= cfg.time_limit_s:
                    logger.info("train: time limit %.0f s reached at step %d", cfg.time_limit_s, self.step)
                    break
                t0 = time.perf_counter()
                batch, epoch = self.batch_at(self.step)
                row = self.train_step(batch)
                self.step += 1
                dt = time.perf_counter() - t0
                self.wall_s = wall_at_start + (time.perf_counter() - session_t0)
                for k in ("loss", "abs_rel_pct"):
                    self.ema[k] = row[k] if k not in self.ema else 0.95 * self.ema[k] + 0.05 * row[k]
                bar.update(1)
                bar.set_postfix(loss=f"{self.ema['loss']:.3f}", err=f"{self.ema['abs_rel_pct']:.1f}%",
                                lr=f"{row['lr']:.1e}")
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    _append_csv(self.paths.log_csv, LOG_FIELDS, {
                        **row, "step": self.step, "samples": self.step * cfg.batch_size, "epoch": epoch,
                        "wall_s": round(self.wall_s, 2), "step_s": round(dt, 3)})
                if cfg.val_every and self.step % cfg.val_every == 0 and self.step < cfg.steps:
                    self._validate_and_log()
                if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
                    self.save_state()
        except KeyboardInterrupt:
            bar.close()
            logger.info("train: interrupted at step %d; saving a checkpoint", self.step)
            self.save_state()
            raise
        finally:
            signal.signal(signal.SIGTERM, old_handler)
            bar.close()
        if not self.val_history or self.val_history[-1]["step"] != self.step:
            self._validate_and_log()
        self.save_state()
        summary = {**self.meta(), "run_dir": str(self.paths.root)}
        write_text_atomic(self.paths.summary, json.dumps(summary, indent=1))
        logger.info("train: done, %d steps (%d samples) in %.0f s; weights %s", self.step,
                    summary["samples_seen"], self.wall_s, self.paths.weights)
        return summary

    def _validate_and_log(self) -> None:
        if self.val_set is None:
            return
        t0 = time.perf_counter()
        res = self.validate()
        f = res["final"]
        row = {"step": self.step, "samples": self.step * self.cfg.train.batch_size, "wall_s": round(self.wall_s, 1),
               **{k: round(f[k], 4) for k in ("epe", "e1", "e3", "rel1", "rel3")},
               **{f"stage{i}_epe": round(res.get(f"stage{i}", {}).get("epe", math.nan), 4) for i in range(1, 5)}}
        self.val_history.append(row)
        _append_csv(self.paths.val_csv, VAL_FIELDS, row)
        logger.info("val @%d: EPE %.2f  e1 %.1f%%  e3 %.1f%%  >1%% %.1f%%  >3%% %.1f%%  (%.0f s)", self.step,
                    f["epe"], f["e1"], f["e3"], f["rel1"], f["rel3"], time.perf_counter() - t0)


def _raise_interrupt(signum, frame):  # noqa: ARG001 - signal handler signature
    raise KeyboardInterrupt


def _append_csv(path: Path, fields: list[str], row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow({k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()})


def _truncate_csv(path: Path, step: int) -> None:
    """Drop log rows written after the checkpoint we resume from (they will be written again)."""
    if not path.exists():
        return
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
        fields = rows[0].keys() if rows else None
    if fields is None:
        return
    keep = [r for r in rows if int(r["step"]) <= step]
    out = io.StringIO()
    w = csv.DictWriter(out, fieldnames=list(fields))
    w.writeheader()
    w.writerows(keep)
    write_text_atomic(path, out.getvalue())


def export_weights(run_dir: Path, out_path: Path) -> dict:
    """Ship a run: float32 weights without optimiser state at ``out_path``, its JSON beside it
    (config, steps, samples, wall time, machine, validation, git commit) and the training log CSV."""
    import shutil

    paths = RunPaths(Path(run_dir))
    model, info = load_checkpoint(paths.weights)
    meta = dict(info["meta"])
    model = model.float()
    save_checkpoint(out_path, model, meta=meta)
    out_path = Path(out_path)
    write_text_atomic(out_path.with_suffix(".json"), json.dumps(meta, indent=1))
    for src, suffix in ((paths.log_csv, "_log.csv"), (paths.val_csv, "_val.csv")):
        if src.exists():
            shutil.copyfile(src, out_path.with_name(out_path.stem + suffix))
    return meta

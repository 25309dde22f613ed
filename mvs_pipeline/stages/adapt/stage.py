"""Stage ``adapt`` (with ``depth.adapt: on``): MVSTER fine-tunes itself on the user's own photos, and
a self-check decides which depth method the depth stage then uses.

1. **Teacher**: the NCC plane sweep (no training needed) with the depth stage's photometric refinement
   (``depth.refine``) on every image at ``resolution`` (``OUT/adapt/teacher/``).
2. **Labels**: teacher depth kept where >= ``min_views`` other views agree (1 px / 1 %), written as a
   training scene (``OUT/adapt/labels/scene``, :mod:`mvs_pipeline.stages.adapt.pseudo_labels`). ``holdout`` images
   are withheld (sources only, no labels) for step 4.
3. **Student**: MVSTER from the depth stage's weights, BatchNorm statistics re-estimated on the scene
   (AdaBN), then fine-tuned on the labels (masked loss) for ``steps`` steps or until the time
   ``budget_s`` is spent (``OUT/adapt/train/``: resumable state, log.csv); the result is
   ``OUT/adapt/weights.pt``.
4. **Self-check**: teacher, unadapted and adapted MVSTER each compute depth for the withheld images
   and their best sources as the depth stage would run them (at ``depth.max_image_size``, the plane
   sweep with ``depth.planes``, all with the photometric refinement ``depth.refine``); each
   is scored by multi-view consistency (share of pixels that >= 2 sources agree with at 1 px / 1 %).
   The winner is what the depth stage runs, so adapting never makes the result worse than the best of
   the three; the summary and the report say which won
   and by how much.

Every part resumes: finished teacher and check maps are kept, the label scene is reused once complete,
training continues from its last checkpoint.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ...config import Bounds, check_bounds
from ...errors import InputError, StageError
from ...io.colmap import read_sparse_model
from ...io.depthmap import load_map, save_map
from ...io.views import ViewInfo, read_views
from ...log import logger, progress
from ...runtime.lru import LRUCache
from ...workspace import Workspace, stem
from ..base import Stage

CANDIDATES = ("teacher", "unadapted", "adapted")
NETWORK_PLANES = 13
"""Time of MVSTER's network in plane-sweep hypotheses at the same size and views (DTU, 640x480, 4 views:
~1.2 s against ~9 s for 96 planes): the self-check's time model."""


@dataclass
class AdaptConfig:
    budget_s: float = 600.0
    """Wall-time budget of the whole stage in seconds (10 minutes suits ~30 photos on 2 CPU cores);
    fine-tuning stops early to keep it."""
    steps: int = 400
    """Most fine-tuning steps (the budget usually ends it first on a CPU)."""
    resolution: int = 448
    """Longest image side for the teacher and the training crops (the self-check runs at the depth
    stage's ``max_image_size``)."""
    lr: float = 1e-4
    """Peak learning rate of the fine-tuning (warm-up then halvings, as in training)."""
    seed: int = 0
    """Seed of the data order and augmentation: same photos + seed -> same adapted weights."""
    teacher_planes: int = 64
    """Inverse-depth planes of the teacher plane sweep."""
    min_views: int = 3
    """Sources that must agree with a teacher pixel for it to become a label."""
    holdout: int = 3
    """Images withheld from the labels for the self-check (at least 1)."""
    train_views: int = 3
    """Views per fine-tuning sample, reference included."""
    adabn_samples: int = 16
    """Samples used to re-estimate BatchNorm statistics before fine-tuning (0 = skip AdaBN)."""
    num_threads: int = 0
    """torch CPU threads (0 = leave torch's setting)."""

    BOUNDS: ClassVar[dict[str, Bounds]] = {
        "budget_s": Bounds(0, lo_open=True), "steps": Bounds(0, 1_000_000), "resolution": Bounds(128, 8192),
        "lr": Bounds(0, 1, lo_open=True), "seed": Bounds(0), "teacher_planes": Bounds(8, 1024),
        "min_views": Bounds(1, 64), "holdout": Bounds(1, 1000), "train_views": Bounds(2, 16),
        "adabn_samples": Bounds(0, 100_000), "num_threads": Bounds(0, 1024),
    }

    def __post_init__(self) -> None:
        check_bounds(self)


VOLATILE = ("num_threads",)


# --- depth for a set of images into a folder ----------------------------------------------------------

def _maps_path(folder: Path, name: str, kind: str) -> Path:
    return folder / f"{stem(name)}.{kind}.npy"


def compute_maps(ws: Workspace, method, names: list[str], views: dict[str, ViewInfo], cameras: dict,
                 folder: Path, num_views: int, desc: str) -> None:
    """Depth + confidence of ``names`` with ``method`` into ``folder`` (finished maps are kept)."""
    from ..depth.compute import load_image, predict_image

    folder.mkdir(parents=True, exist_ok=True)
    todo = [n for n in names if not _maps_path(folder, n, "depth").is_file()]
    cache = LRUCache(lambda n: load_image(ws, cameras[n], method), 12)
    notes: list[str] = []
    for name in progress(todo, desc=desc):
        maps = predict_image(method, name, views, cameras, cache, num_views, notes)
        if maps is not None:
            save_map(_maps_path(folder, name, "conf"), maps[1])
            save_map(_maps_path(folder, name, "depth"), maps[0])


def _loader(folder: Path):
    def load(name: str):
        d, c = _maps_path(folder, name, "depth"), _maps_path(folder, name, "conf")
        return (load_map(d), load_map(c)) if d.is_file() and c.is_file() else None
    return load


def consistency(names: list[str], views: dict[str, ViewInfo], cameras: dict, folder: Path,
                min_sources: int = 2) -> dict[str, float]:
    """Per reference: the share of its pixels that >= ``min_sources`` sources agree with (1 px / 1 %)."""
    from .pseudo_labels import LabelConfig, label_maps

    load = _loader(folder)
    return {name: float(mask.mean())
            for name, _, mask in label_maps(names, views, cameras, load, LabelConfig(min_views=min_sources))}


# --- the stage --------------------------------------------------------------------------------------

def _holdout(names: list[str], views: dict[str, ViewInfo], count: int) -> list[str]:
    """Withheld images spread evenly over the name order, each with >= 2 sources."""
    usable = [n for n in names if len(views[n].sources) >= 2]
    if len(usable) <= count:
        raise InputError(f"adaptation needs more than {count} images with two or more source views "
                         f"(found {len(usable)}); lower adapt.holdout or run without --adapt")
    idx = np.unique(np.linspace(0, len(usable) - 1, count + 2).round().astype(int)[1:-1])
    return [usable[i] for i in idx]


def _train_config(ws: Workspace, cfg: AdaptConfig, init: str, steps: int, crop: list[int], time_limit: float):
    import torch

    from ...data.augment import AugmentConfig
    from ...data.datasets import DataConfig
    from ...training.config import ModelConfig, OptimConfig, TrainConfig, TrainLoopConfig

    data = DataConfig(root=str(ws.adapt_labels_dir), num_views=cfg.train_views, crop=crop,
                      max_source_rank=4, min_valid=0.005, scale_range=[1.0, 1.0], range_margin=0.0,
                      augment=AugmentConfig())
    return TrainConfig(
        data=data, val=None, model=ModelConfig(init=init),
        optim=OptimConfig(lr=cfg.lr, warmup_steps=min(20, max(1, steps // 10))),
        train=TrainLoopConfig(steps=steps, batch_size=1, seed=cfg.seed, out_dir=str(ws.adapt_train_dir),
                              time_limit_s=time_limit, checkpoint_every=20, log_every=5, val_every=0,
                              threads=cfg.num_threads or torch.get_num_threads(), device="auto"))


def _adabn(trainer, samples: int) -> None:
    """Re-estimate BatchNorm running statistics on the scene (cumulative average, no gradients)."""
    import torch

    from ...data.datasets import collate

    bns = [m for m in trainer.model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not bns or samples <= 0:
        return
    saved = [(m.momentum, m.running_mean.clone(), m.running_var.clone()) for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    trainer.model.train()
    n = min(samples, len(trainer.train_set))
    with torch.no_grad():
        for i in range(n):
            b = trainer._to_device(collate([trainer.train_set.get(i, 0)]))
            trainer.model(b["images"], b["K"], b["cam_from_world"], b["depth_min"], b["depth_max"])
    for m, (momentum, _, _) in zip(bns, saved, strict=True):
        m.momentum = momentum
    logger.info("adapt: BatchNorm statistics re-estimated on %d scene samples (AdaBN)", n)


def _labels(ws: Workspace, cfg: AdaptConfig, names: list[str], views: dict[str, ViewInfo], cameras: dict,
            held: list[str]) -> dict[str, Any]:
    """The pseudo-label scene of the teacher maps (reused once its scene.json exists)."""
    from .pseudo_labels import LabelConfig, write_label_scene

    scene_dir = ws.adapt_labels_dir / "scene"
    if (scene_dir / "scene.json").is_file():
        return json.loads((scene_dir / "scene.json").read_text(encoding="utf-8"))
    labelled = [n for n in names if _maps_path(ws.adapt_teacher_dir, n, "depth").is_file()]
    labels = write_label_scene(scene_dir, ws.images_dir, labelled, views, cameras, _loader(ws.adapt_teacher_dir),
                               LabelConfig(min_views=cfg.min_views),
                               info={"source": str(ws.root), "method": "planesweep"}, withhold=held)
    if labels["mean_coverage"] < 0.005:
        raise StageError(f"the teacher's depth agrees across views on only {100 * labels['mean_coverage']:.2f}% "
                         "of the pixels: too little to adapt on; run without --adapt")
    return labels


def _finetune(ws: Workspace, cfg: AdaptConfig, init: str, crop: list[int], seconds: float, device: str
              ) -> tuple[dict[str, Any], Path]:
    """AdaBN, then fine-tuning on the labels for at most ``seconds`` (resumes a cut-short run);
    returns the training summary and its log CSV. The result is exported to ws.adapt_weights_path."""
    from ...training import Trainer, export_weights
    from ..depth.method import resolve_device

    trainer = Trainer(_train_config(ws, cfg, init, cfg.steps, crop, max(0.0, seconds)), resolve_device(device))
    resume = trainer.paths.state.is_file()
    if not resume:
        _adabn(trainer, cfg.adabn_samples)
    summary = trainer.run(resume=resume) if seconds > 0 or resume else trainer.meta()
    if not trainer.paths.weights.is_file():
        trainer.save_state()
    export_weights(ws.adapt_train_dir, ws.adapt_weights_path)
    return summary, trainer.paths.log_csv


def _check_names(held: list[str], views: dict[str, ViewInfo], cameras: dict) -> list[str]:
    """The withheld images and their two best sources: the maps the self-check computes."""
    return sorted({*held, *(s for h in held for s in views[h].sources[:2] if s in cameras)})


def _check_reserve(teacher_s: float, teacher_images: int, check_images: int, cfg: AdaptConfig, depth_cfg,
                   size: tuple[int, int]) -> float:
    """Seconds the self-check will take, scaled from the teacher's measured time per image and pixel
    and hypothesis: the plane sweep at the depth stage's size with its planes, and the two networks
    (NETWORK_PLANES each), all with their refinement's hypotheses."""
    from ..depth.method import working_size

    refine = depth_cfg.refinement("planesweep").hypotheses
    check_px = np.prod(working_size(*size, depth_cfg.max_image_size))
    teacher_px = np.prod(working_size(*size, cfg.resolution))
    per_hyp_px = teacher_s / max(teacher_images, 1) / teacher_px / (cfg.teacher_planes + refine)
    hypotheses = depth_cfg.planes + refine + 2 * (NETWORK_PLANES + depth_cfg.refinement("mvster").hypotheses)
    return float(check_images * check_px * per_hyp_px * hypotheses)


def _self_check(ws: Workspace, candidates: dict[str, Any], held: list[str], check_names: list[str],
                views: dict[str, ViewInfo], cameras: dict, num_views: int) -> dict[str, dict[str, float]]:
    """Consistency of each candidate's depth on the withheld images (maps of ``check_names``, the
    withheld images and their two best sources, in OUT/adapt/check/<candidate>/)."""
    scores = {}
    for key, method in candidates.items():
        folder = ws.adapt_check_dir / key
        compute_maps(ws, method, check_names, views, cameras, folder, num_views, f"adapt check {key}")
        scores[key] = consistency(held, views, cameras, folder)
    return scores


def run(ws: Workspace, cfg: AdaptConfig, depth_cfg=None) -> dict[str, Any]:
    """Teacher, labels, fine-tuning and self-check (see the module docstring); returns the summary."""
    import torch

    from ...models.checkpoint import DEFAULT_WEIGHTS
    from ...photometric.sweep import PlaneSweepConfig
    from ..depth.config import DepthConfig
    from ..depth.mvster import DepthPredictor
    from ..depth.planesweep import PlaneSweepPredictor

    depth_cfg = depth_cfg or DepthConfig()
    t_start = time.perf_counter()
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    views = read_views(ws.pairs_json_path)
    names = [n for n in views if n in model.cameras]
    cameras = model.cameras
    held = _holdout(names, views, cfg.holdout)
    logger.info("adapt: %d images, withheld for the self-check: %s; budget %.0f s", len(names), ", ".join(held),
                cfg.budget_s)
    times: dict[str, float] = {}

    t0 = time.perf_counter()
    teacher = PlaneSweepPredictor(PlaneSweepConfig(num_planes=cfg.teacher_planes), device=depth_cfg.device,
                                  max_image_size=cfg.resolution, refinement=depth_cfg.refinement("planesweep"))
    compute_maps(ws, teacher, names, views, cameras, ws.adapt_teacher_dir, depth_cfg.num_views, "adapt teacher")
    times["teacher_s"] = round(time.perf_counter() - t0, 1)

    t0 = time.perf_counter()
    labels = _labels(ws, cfg, names, views, cameras, held)
    times["labels_s"] = round(time.perf_counter() - t0, 1)

    t0 = time.perf_counter()
    init = depth_cfg.weights or str(DEFAULT_WEIGHTS)
    shape = load_map(_maps_path(ws.adapt_teacher_dir, labels["image_names"][0], "depth")).shape
    crop = [max(64, shape[0] // 64 * 64), max(64, shape[1] // 64 * 64)]
    # what is left of the budget, less what the self-check will take (it runs at the depth stage's size)
    first = cameras[names[0]]
    check_names = _check_names(held, views, cameras)
    # (a floor of 10 % for a resumed run, whose teacher time is not measured)
    reserve = max(0.1 * cfg.budget_s, _check_reserve(times["teacher_s"], len(names), len(check_names), cfg,
                                                     depth_cfg, (first.height, first.width)))
    seconds = cfg.budget_s - (time.perf_counter() - t_start) - reserve
    logger.info("adapt: %.0f s of the budget kept for the self-check, %.0f s left for fine-tuning", reserve,
                max(0.0, seconds))
    train, log_csv = _finetune(ws, cfg, init, crop, seconds, depth_cfg.device)
    times["finetune_s"] = round(time.perf_counter() - t0, 1)

    t0 = time.perf_counter()
    # every candidate as the depth stage would run it: its resolution, the plane sweep's planes (the
    # teacher's are fewer, for speed), the photometric refinement
    check_size = depth_cfg.max_image_size
    as_run = {"device": depth_cfg.device, "max_image_size": check_size}
    ps_run, mv_run = ({**as_run, "refinement": depth_cfg.refinement(m)} for m in ("planesweep", "mvster"))
    candidates = {"teacher": PlaneSweepPredictor(PlaneSweepConfig(num_planes=depth_cfg.planes), **ps_run),
                  "unadapted": DepthPredictor.from_weights(init, **mv_run),
                  "adapted": DepthPredictor.from_weights(ws.adapt_weights_path, **mv_run)}
    scores = _self_check(ws, candidates, held, check_names, views, cameras, depth_cfg.num_views)
    means = {k: float(np.mean(list(v.values()))) for k, v in scores.items()}
    winner = max(CANDIDATES, key=lambda k: (means[k], -CANDIDATES.index(k)))
    times["check_s"] = round(time.perf_counter() - t0, 1)
    times["total_s"] = round(time.perf_counter() - t_start, 1)
    logger.info("adapt: self-check consistency (share of withheld pixels agreeing with >= 2 sources): %s -> %s",
                ", ".join(f"{k} {100 * v:.1f}%" for k, v in means.items()), winner)
    return {
        "winner": winner,
        "method": "planesweep" if winner == "teacher" else "mvster",
        "weights": str(ws.adapt_weights_path) if winner == "adapted" else (init if winner == "unadapted" else None),
        "consistency": means, "consistency_per_image": scores, "withheld": held,
        "label_coverage": dict(zip(labels["image_names"], labels["valid_fraction"], strict=True)),
        "mean_label_coverage": labels["mean_coverage"],
        "train": {"steps": train.get("steps"), "samples": train.get("samples_seen"), "wall_s": train.get("wall_s"),
                  "init": init, "crop": crop, "log_csv": str(log_csv)},
        "times": times, "budget_s": cfg.budget_s,
    }


def prepare(ws: Workspace, cfg: AdaptConfig, depth_cfg=None) -> dict[str, Any]:
    """The weights the student starts from must load before anything is recorded."""
    from ...models.checkpoint import DEFAULT_WEIGHTS, load_checkpoint

    init = (depth_cfg.weights if depth_cfg is not None else None) or DEFAULT_WEIGHTS
    load_checkpoint(init)
    return {"depth_cfg": depth_cfg}


def record(ws: Workspace, cfg: AdaptConfig, depth_cfg=None) -> dict[str, Any]:
    from ...config import to_dict
    from ..depth.config import DepthConfig

    depth_cfg = depth_cfg or DepthConfig()
    # the depth options the self-check runs the candidates with belong to the adapt config too
    return {**to_dict(cfg), "init": depth_cfg.weights or "default", "num_views": depth_cfg.num_views,
            "check": {"max_image_size": depth_cfg.max_image_size, "planes": depth_cfg.planes,
                      **depth_cfg.refine_options("mvster")}}


def _clear(ws: Workspace) -> None:
    import shutil

    for path in (ws.adapt_teacher_dir, ws.adapt_labels_dir, ws.adapt_train_dir, ws.adapt_check_dir):
        if path.exists():
            shutil.rmtree(path)
    ws.adapt_weights_path.unlink(missing_ok=True)


STAGE = Stage("adapt", AdaptConfig, run, summary="self-check winner and consistency, label coverage, "
              "fine-tuning steps and time per part", record=record, prepare=prepare,
              outputs=lambda ws: [ws.adapt_weights_path], clear=_clear, volatile=VOLATILE)

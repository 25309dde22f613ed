"""Incremental or global mapping with pycolmap, keeping the largest model in ``OUT/sfm/model``, and the
mapper's options (the pruning of its global bundle adjustments included).

The incremental mapper is bounded (:class:`MappingLimits`): COLMAP's own loop, when photos do not all
join its first model, starts model after model from the photos outside it (up to 200 initial pairs,
then again with relaxed thresholds), each one registering what it can and being discarded, for tens of
minutes on large photos. A watch (:class:`MapperWatch`) follows the mapper through its callbacks and
its log and cancels it at the bound; the models it had are read back from its output folder. Which
photos ended in which model, and why the others are outside the kept one, is :func:`describe_models`.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ...errors import StageError
from ...io.atomic import write_text_atomic
from ...log import logger
from ...workspace import Workspace
from . import inputs
from .colmap import CallbackProgress, colmap_log, set_options
from .config import MIN_REGISTERED, SfmConfig

RETRY_SECONDS_PER_PHOTO = 2.0
"""Least time the further attempts get per photo left outside the first model (see
``SfmConfig.mapping_retry_time``)."""
BASE_SECONDS = 60.0
"""Time every mapping gets before ``SfmConfig.mapping_time_per_image`` counts."""


@dataclass(frozen=True)
class MappingLimits:
    """Bounds of one incremental mapping of ``num_images`` photos (from :meth:`from_config`)."""

    num_images: int
    total_s: float
    """The whole mapping, first model included."""
    retry_ratio: float
    """Further attempts: at most this many times the first model's time ..."""
    retry_per_photo_s: float
    """... or this many seconds per photo left outside it, when longer."""
    retry_attempts: int
    """Initial pairs tried after the first model at most; -1: one per 3 photos left out, at least 3."""

    @classmethod
    def from_config(cls, cfg: SfmConfig, num_images: int) -> MappingLimits:
        return cls(num_images, BASE_SECONDS + cfg.mapping_time_per_image * num_images, cfg.mapping_retry_time,
                   RETRY_SECONDS_PER_PHOTO if cfg.mapping_retry_time > 0 else 0.0, cfg.mapping_retry_attempts)

    def attempts_after(self, first_size: int) -> int:
        """Initial pairs the photos left outside a first model of ``first_size`` photos may try."""
        if self.retry_attempts >= 0:
            return self.retry_attempts
        return max(3, -(-(self.num_images - first_size) // MIN_REGISTERED))

    def retry_s(self, first_s: float, first_size: int) -> float:
        """Time the further attempts get after a first model of ``first_size`` photos built in ``first_s``."""
        if self.retry_ratio <= 0:
            return 0.0
        return max(self.retry_ratio * first_s, self.retry_per_photo_s * (self.num_images - first_size))

    def exceeded(self, elapsed: float, first: tuple[float, int] | None, attempts_after_first: int) -> str | None:
        """Why the mapping must stop now (None: it may go on): ``elapsed`` seconds since it started,
        ``first`` (seconds, photos) of its first kept model when one is, ``attempts_after_first`` initial
        pairs registered since.

        >>> lim = MappingLimits(30, 660.0, 1.0, 2.0, -1)
        >>> lim.exceeded(100.0, None, 0) is None, lim.exceeded(700.0, None, 0)[:10]
        (True, 'time bound')
        >>> lim.exceeded(59.0, (20.0, 10), 1) is None, lim.exceeded(61.0, (20.0, 10), 1)[:16]
        (True, 'retry time bound')
        >>> lim.exceeded(30.0, (20.0, 10), 8)[:18]
        'retry attempt boun'
        """
        if elapsed > self.total_s:
            return f"time bound of {self.total_s:.0f} s for {self.num_images} photos reached"
        if first is None:
            return None
        first_s, first_size = first
        if first_size >= self.num_images:
            return None
        budget = self.retry_s(first_s, first_size)
        if elapsed > first_s + budget:
            return (f"retry time bound reached: {budget:.0f} s of further attempts after the first model "
                    f"({first_size} photos in {first_s:.0f} s)")
        allowed = self.attempts_after(first_size)
        if attempts_after_first > allowed:
            return f"retry attempt bound reached: {allowed} initial pairs tried after the first model"
        return None

    def describe(self) -> str:
        attempts = ("one per 3 photos left out (at least 3)" if self.retry_attempts < 0
                    else str(self.retry_attempts))
        return (f"at most {self.total_s:.0f} s ({BASE_SECONDS:.0f} s + {self.total_s - BASE_SECONDS:.0f} s for "
                f"{self.num_images} photos); once a first model is kept, further attempts for the photos "
                f"outside it get {self.retry_ratio:g}x its time or {self.retry_per_photo_s:g} s per photo left "
                f"out, whichever is longer, and {attempts} initial pairs")


@dataclass
class MapperWatch:
    """Follows an incremental mapping (its callbacks and ``log_path``, pycolmap's log) and cancels
    ``token`` when :class:`MappingLimits` says so; :attr:`stopped` then says why."""

    limits: MappingLimits
    log_path: Path
    token: object
    clock: Callable[[], float] = time.monotonic
    sizes: list[int] = field(default_factory=list)
    """Photos registered in each model the mapper started (its initial pair included), in order."""
    stopped: str | None = None
    first: tuple[float, int] | None = None
    attempts_after_first: int = 0
    _start: float = 0.0
    _offset: int = 0
    _rest: bytes = b""
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self._start = self.clock()
        self._offset = self.log_path.stat().st_size if self.log_path.is_file() else 0

    def on_initial_pair(self) -> None:
        self.sizes.append(2)

    def on_next_image(self) -> None:
        if self.sizes:
            self.sizes[-1] += 1

    def poll(self) -> bool:
        """Read the log lines written since the last poll and cancel at the bound; True once cancelled.
        Called on the watch's thread and from the mapper's initial-pair callback (so an attempt the bound
        forbids is stopped as it starts, however fast it would end)."""
        with self._lock:
            return self._poll()

    def _poll(self) -> bool:
        if self.stopped:
            return True
        for line in self._new_lines():
            if b"Keeping successful reconstruction" in line and self.first is None:
                self.first = (self.clock() - self._start, self.sizes[0] if self.sizes else 0)
            elif b"Registering initial image pair" in line and self.first is not None:
                self.attempts_after_first += 1
        reason = self.limits.exceeded(self.clock() - self._start, self.first, self.attempts_after_first)
        if reason:
            self.stopped = reason
            self.token.cancel()
        return bool(reason)

    def _new_lines(self) -> list[bytes]:
        try:
            with open(self.log_path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except OSError:
            return []
        self._offset += len(data)
        lines = (self._rest + data).split(b"\n")
        self._rest = lines.pop()
        return lines

    def run_in_background(self, interval: float = 0.25) -> Callable[[], None]:
        """Poll on a thread until the returned function is called (it joins the thread)."""
        done = threading.Event()

        def loop() -> None:
            while not done.wait(interval):
                if self.poll():
                    return

        thread = threading.Thread(target=loop, name="mapper-watch", daemon=True)
        thread.start()

        def stop() -> None:
            done.set()
            thread.join()

        return stop


@dataclass
class MappingResult:
    """The kept model and what the mapper found: every model's photos (largest first, the kept one
    first) and why it stopped early, when it did."""

    rec: object
    models: list[list[str]]
    stopped: str | None = None
    limits: str | None = None


def map_images(ws: Workspace, cfg: SfmConfig, staged: Path, num_images: int, num_cameras: int = 0) -> MappingResult:
    """Incremental or global mapping of ``num_images`` photos on ``num_cameras`` cameras (0: not known);
    keeps the model with most registered images in OUT/sfm/model (the photos of every model found in
    OUT/sfm/models.json)."""
    import pycolmap

    target = ws.sfm_model_dir
    if (target / "images.bin").is_file():
        logger.info("sfm: reusing the mapped model in %s", target)
        rec = pycolmap.Reconstruction(str(target))
        record = _read_models_record(ws)
        kept = sorted(rec.image(i).name for i in rec.reg_image_ids())
        return MappingResult(rec, record.get("models") or [kept], record.get("stopped"), record.get("limits"))
    options = mapper_options(cfg, num_images)
    work = ws.sfm_dir / "models"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    if cfg.mapper == "global":
        logger.info("sfm: global mapping")
    else:
        pruned, why = prune_decision(cfg, num_images)
        logger.info("sfm: incremental mapping; global bundle adjustments with %s (%s)",
                    "the points needed to cover each image" if pruned else "every point", why)
    watch = None
    with colmap_log(ws.colmap_log_path):
        if cfg.mapper == "global":
            models = pycolmap.global_mapping(ws.database_path, staged, work, options)
        else:
            limits = MappingLimits.from_config(cfg, num_images)
            logger.info("sfm: mapping bounded: %s", limits.describe())
            watch = MapperWatch(limits, ws.colmap_log_path, pycolmap.CancellationToken())
            models = _incremental(ws, staged, work, options, num_images, watch)
    if watch is not None and watch.stopped:
        logger.warning("sfm: mapping stopped: %s; going on with the models found so far", watch.stopped)
    if not models:
        shutil.rmtree(work, ignore_errors=True)
        shared = "" if cfg.intrinsics == "shared" or num_cameras == 1 else ", or try sfm.intrinsics: shared"
        raise StageError(
            "SfM could not register any image pair (0 registered); the photos may not overlap or lack "
            f"texture: take more overlapping photos{shared}"
        )
    sizes = {k: r.num_reg_images() for k, r in models.items()}
    best = max(sizes, key=lambda k: (sizes[k], -k))
    order = [best] + sorted((k for k in models if k != best), key=lambda k: (-sizes[k], k))
    found = [sorted(models[k].image(i).name for i in models[k].reg_image_ids()) for k in order]
    if len(models) > 1:
        logger.warning("sfm: %d models (sizes %s); keeping the largest (%d images)", len(models),
                       sorted(sizes.values(), reverse=True), sizes[best])
    rec = models[best]
    result = MappingResult(rec, found, watch.stopped if watch else None,
                           watch.limits.describe() if watch else None)
    write_text_atomic(ws.models_json_path, json.dumps({"models": found, "stopped": result.stopped,
                                                    "limits": result.limits}, indent=1))
    inputs.write_model_atomic(rec, target)
    shutil.rmtree(work, ignore_errors=True)
    return result


def _incremental(ws: Workspace, staged: Path, work: Path, options, num_images: int, watch: MapperWatch) -> dict:
    """pycolmap's incremental mapping under ``watch``; when the watch cancels it, the models it wrote
    into ``work`` (one folder each: those it had kept and the one it was building)."""
    import pycolmap

    bar = CallbackProgress(num_images, "sfm: mapping (registered)")

    def initial_pair() -> None:
        watch.on_initial_pair()
        watch.poll()
        bar()
        bar()

    def next_image() -> None:
        watch.on_next_image()
        bar()

    stop = watch.run_in_background()
    try:
        return pycolmap.incremental_mapping(ws.database_path, staged, work, options,
                                            initial_image_pair_callback=initial_pair, next_image_callback=next_image,
                                            cancellation_token=watch.token)
    except InterruptedError:
        if not watch.stopped:
            raise
        return {i: pycolmap.Reconstruction(str(path)) for i, path in enumerate(sorted(
            (p for p in work.iterdir() if (p / "images.bin").is_file()), key=lambda p: int(p.name)
            if p.name.isdigit() else 0))}
    finally:
        stop()
        bar.close()


def _read_models_record(ws: Workspace) -> dict:
    path = ws.models_json_path
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}


GLOBAL_BA_GROWTH = 1.3
"""Incremental mapper: a global bundle adjustment each time the model has grown by this factor in
photos or in points (COLMAP's ``ba_global_frames_ratio`` and ``ba_global_points_ratio``, 1.1 there; the
local adjustments after each photo keep the new part consistent meanwhile). Measured on DTU's 49 photos
(fast preset, the same matches): mapping 11.8 s against 18.4 s, 49/49, camera centres RMS 0.309 %
against 0.308 % of the radius (max 0.614 % against 0.619 %); 1.5 with 2 refinements: 13.9 s."""

PRUNE_KEY = "mapper.ba_global_ignore_redundant_points3D"


def prune_decision(cfg: SfmConfig, num_images: int) -> tuple[bool, str]:
    """Whether the incremental mapper's global bundle adjustments keep only the points needed to cover
    each image, for ``num_images`` photos, and why (for the log): the pycolmap key in ``cfg.mapping``
    when given, else ``cfg.prune_global_ba`` (auto: from ``cfg.prune_min_images`` photos)."""
    if PRUNE_KEY in cfg.mapping:
        return bool(cfg.mapping[PRUNE_KEY]), f"sfm.mapping {PRUNE_KEY}"
    if cfg.prune_global_ba != "auto":
        return cfg.prune_global_ba == "always", f"sfm.prune_global_ba: {cfg.prune_global_ba}"
    pruned = num_images >= cfg.prune_min_images
    return pruned, (f"sfm.prune_global_ba: auto, {num_images} photos {'>=' if pruned else '<'} "
                    f"prune_min_images {cfg.prune_min_images}")


def mapper_options(cfg: SfmConfig, num_images: int = 0):
    """pycolmap options of ``cfg.mapper`` (CPU only) for ``num_images`` photos, with ``cfg.mapping``
    applied and checked (a key set there wins over the options this derives)."""
    import pycolmap

    if cfg.mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.mapper.num_threads = cfg.num_threads
        options.mapper.random_seed = cfg.seed
        options.mapper.global_positioning.use_gpu = False
        options.mapper.bundle_adjustment.ceres.use_gpu = False
    else:
        options = pycolmap.IncrementalPipelineOptions()
        options.mapper.ba_global_ignore_redundant_points3D = prune_decision(cfg, num_images)[0]
        options.ba_global_frames_ratio = options.ba_global_points_ratio = GLOBAL_BA_GROWTH
    options.num_threads = cfg.num_threads
    options.random_seed = cfg.seed
    options.min_model_size = MIN_REGISTERED
    set_options(options, cfg.mapping, "sfm.mapping")
    return options


def describe_models(names: list[str], models: list[list[str]], verified: dict[tuple[str, str], int],
                    min_inliers: int = 15) -> dict[str, dict]:
    """Why each of ``names`` outside the kept model (``models[0]``; ``models``: the photos of every model,
    the kept one first) is not in it: the model it is in (1-based, 0 for none), its verified matches with
    the kept model's photos (``verified``: inlier count by name pair, pairs of fewer than ``min_inliers``
    ignored: COLMAP's ``min_num_matches``), and a one-line reason.

    >>> out = describe_models(["a", "b", "c", "x", "y"], [["a", "b", "c"], ["x", "y"]],
    ...                       {("a", "b"): 90, ("x", "y"): 80, ("a", "y"): 20})
    >>> out["x"]["reason"]
    'in model 2 (2 photos), no verified match with the kept model'
    >>> out["y"]["matches"], out["y"]["best"]
    (20, [['a', 20]])
    """
    kept = set(models[0])
    model_of = {n: k for k, photos in enumerate(models) for n in photos}
    links: dict[str, dict[str, int]] = {}
    for (a, b), count in verified.items():
        if count < min_inliers:
            continue
        if a in kept and b not in kept:
            links.setdefault(b, {})[a] = count
        elif b in kept and a not in kept:
            links.setdefault(a, {})[b] = count
    out = {}
    for name in names:
        if name in kept:
            continue
        found = links.get(name, {})
        best = sorted(found.items(), key=lambda kv: (-kv[1], kv[0]))[:3]
        k = model_of.get(name)
        where = f"in model {k + 1} ({len(models[k])} photos)" if k is not None else "in no model"
        if not found:
            reason = f"{where}, no verified match with the kept model"
        else:
            reason = (f"{where}, {sum(found.values())} verified matches with {len(found)} of the kept model's "
                      f"photos (most {best[0][1]}, with {best[0][0]}): too few or too weak to register it there")
        out[name] = {"model": 0 if k is None else k + 1, "matches": sum(found.values()),
                     "linked": len(found), "best": [[n, c] for n, c in best], "reason": reason}
    return out

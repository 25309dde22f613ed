"""The depth stage on a Ray cluster (``depth.executor: ray``): one task per reference image, run by
depth workers (Ray actors) spread over the cluster's nodes.

The contract between this process (the driver) and the workers is the workspace on a filesystem that
every node sees at the same path, as for the local run: a worker builds the depth method once from the
DepthConfig (``stages.depth.config.METHODS``), reads the sparse model, the views and the images from the
workspace, and writes each image's maps there with the same atomic writes
(:func:`mvs_pipeline.stages.depth.compute.compute_image`); only image names and the small per-image summary
entries travel through Ray.

Resume is the local executor's: the driver gives out only the images without both maps, and a map is
renamed into place only when whole (confidence first). A killed driver takes its workers with it (Ray
ends the actors of a dead owner); the temporary files of writes cut short are removed by the next run.
A task that raises, or whose worker is lost, is tried again (a lost worker is replaced) up to
``ray_retries`` times; an image that still fails is reported by name once every other image is done,
so a rerun redoes only those.
"""

from __future__ import annotations

import os
import socket
import time
from collections import Counter, deque
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ... import __version__
from ...config import from_dict, to_dict
from ...errors import ConfigError, InputError, MVSError, StageError
from ...log import logger
from ...runtime.resources import available_memory_bytes
from ...workspace import Workspace
from .compute import check_memory, compute_image, load_image, remove_partial_files
from .config import METHODS, DepthConfig

INSTALL_HINT = "pip install 'mvs_pipeline[ray]'"
WAIT_S = 5.0
"""How often the driver wakes up while it waits for results (to notice workers that never start)."""
START_TIMEOUT_S = 600.0
"""How long the driver waits for a worker to start while none is working before it gives up."""
NO_RESERVATION = 2**62
"""The driver's memory limit on GPU workers: each worker checks its own GPU's free memory instead."""


def import_ray() -> Any:
    """The ``ray`` module, or a clear ConfigError naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise ConfigError(f"depth.executor ray needs Ray, which is not installed: {INSTALL_HINT} "
                          f"(or use --executor local)") from None
    return ray


def check_reachable(address: str | None, timeout: float = 5.0) -> None:
    """A clear ConfigError at once when nothing answers at a HOST:PORT address (Ray itself keeps trying
    for minutes); None, 'auto', 'local' and ray:// addresses are left to Ray."""
    if address is None or address in ("auto", "local") or "://" in address:
        return
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ConfigError(f"depth.ray_address must be HOST:PORT (the head node) or auto, got {address!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise ConfigError(f"nothing answers at the Ray address {address} ({exc.strerror or exc}); start the head "
                          f"node with `ray start --head --port {port}` or check the address") from None


def plan_workers(nodes: list[dict[str, float]], threads: int, gpus: float, memory: int) -> int:
    """How many depth workers fit on ``nodes`` (each a node's Ray resources: CPU, GPU, memory in
    bytes), a worker reserving ``threads`` CPUs, ``gpus`` GPUs (0 = none) and ``memory`` bytes (0 = none).

    >>> plan_workers([{"CPU": 8, "memory": 12e9}, {"CPU": 2, "memory": 64e9}], threads=2, gpus=0, memory=4e9)
    4
    """
    total = 0
    for res in nodes:
        fits = [res.get("CPU", 0) // threads]
        if gpus > 0:
            fits.append(res.get("GPU", 0) // gpus)
        if memory > 0:
            fits.append(res.get("memory", 0) // memory)
        total += int(min(fits))
    return total


def failure_reason(exc: BaseException) -> str:
    """One line for a failed task: the exception raised in the task (not Ray's wrapper), first line."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        exc = cause
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}".rstrip(": ")


class DepthWorker:
    """One depth worker, run as a Ray actor on some node: :meth:`setup` builds the depth method once,
    then :meth:`compute` does the images it is given, reading and writing the shared workspace."""

    def setup(self, root: str, cfg: dict[str, Any], threads: int, photo_size: tuple[int, int],
              gpu_share: float) -> dict[str, Any]:
        """Build the method from ``cfg`` (a DepthConfig as a dict) with ``threads`` torch threads and read
        the sparse model and views of the workspace at ``root``. On a GPU, refuse when the largest photo
        ``photo_size`` (H, W) would not fit in ``gpu_share`` of the GPU's free memory. Returns what the
        worker is: {"worker": "host:pid", "device", "version"}."""
        import torch

        from ...io.colmap import read_sparse_model
        from ...io.views import read_views
        from ...runtime.lru import LRUCache

        torch.set_num_threads(threads)
        self.id = f"{socket.gethostname()}:{os.getpid()}"
        ws = Workspace(Path(root))
        if not ws.pairs_json_path.is_file() or not ws.sparse_dir.is_dir():
            raise InputError(f"depth worker {self.id} does not see the workspace {root} (no "
                             f"{ws.pairs_json_path}); with executor ray the workspace must be on a filesystem "
                             f"that every node mounts at the same path")
        self.ws, self.cfg = ws, from_dict(DepthConfig, cfg, where="depth")
        self.method = METHODS[self.cfg.chosen_method].build(self.cfg)
        device = str(self.method.device)
        if device.startswith("cuda"):
            check_memory(self.method, *photo_size, self.cfg.num_views,
                         int(0.85 * min(1.0, gpu_share) * available_memory_bytes(device)))
        self.cameras = read_sparse_model(ws.sparse_dir, with_points=False).cameras
        self.views = read_views(ws.pairs_json_path)
        self.images = LRUCache(lambda n: load_image(ws, self.cameras[n], self.method), max(2, self.cfg.image_cache))
        return {"worker": self.id, "device": device, "version": __version__}

    def compute(self, name: str) -> tuple[dict[str, Any] | None, list[str], str]:
        """Maps of image ``name`` written to the workspace -> (summary entry or None, notes, worker)."""
        entry, notes = compute_image(self.ws, self.cfg, self.method, name, self.views, self.cameras, self.images)
        return entry, notes, self.id


class RayDepthExecutor:
    """The depth stage's images on a Ray cluster: :meth:`connect`, then :meth:`compute` (yields results
    as images finish), :meth:`summary`; :meth:`close` stops the workers (``compute`` does at its end)."""

    def __init__(self, ray: Any, ws: Workspace, cfg: DepthConfig, owns: bool, nodes: list[dict[str, float]],
                 use_gpu: bool) -> None:
        self.ray, self.ws, self.cfg, self.owns, self.nodes, self.use_gpu = ray, ws, cfg, owns, nodes, use_gpu
        self.actors: list[Any] = []
        self.counts: Counter[str] = Counter()
        self.devices: set[str] = set()
        self.retried: dict[str, str] = {}
        self.lost = self.started = 0
        self.address = ray.get_runtime_context().gcs_address

    @property
    def device(self) -> str:
        return "cuda" if self.use_gpu else "cpu"

    @classmethod
    def connect(cls, ws: Workspace, cfg: DepthConfig) -> RayDepthExecutor:
        """Connect to the cluster of ``cfg.ray_address`` (or use the connection this process has)."""
        ray = import_ray()
        owns = not ray.is_initialized()
        if owns:
            check_reachable(cfg.ray_address)
            try:
                ray.init(address=cfg.ray_address, logging_level="warning")
            except Exception as exc:  # noqa: BLE001 - Ray raises ConnectionError, RuntimeError, ValueError
                where = cfg.ray_address or "the default address"
                raise ConfigError(f"cannot connect to the Ray cluster at {where}: {failure_reason(exc)}; start "
                                  f"one with `ray start --head` (docs/cluster.md) or leave "
                                  f"--ray-address unset to run on this machine") from None
        elif cfg.ray_address:
            logger.info("depth: ray: this process is connected to a Ray cluster already; ray_address %s is not used",
                        cfg.ray_address)
        nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
        gpus = sum(r.get("GPU", 0) for r in nodes)
        if cfg.device == "cuda" and not gpus:
            if owns:
                ray.shutdown()
            raise ConfigError("depth.device cuda but the Ray cluster has no GPU; use --device auto or cpu")
        return cls(ray, ws, cfg, owns, nodes, use_gpu=cfg.device != "cpu" and cfg.ray_gpus > 0 and gpus > 0)

    def memory_limit(self) -> int:
        """Bytes one worker may use: the Ray memory of the cluster's largest node (CPU workers)."""
        if self.use_gpu:
            return NO_RESERVATION
        return int(max((r.get("memory", 0) for r in self.nodes), default=0))

    def _worker_config(self) -> dict[str, Any]:
        """The DepthConfig as the workers get it: paths absolute, the device decided."""
        cfg = to_dict(self.cfg)
        if cfg.get("weights") and Path(cfg["weights"]).exists():
            cfg["weights"] = str(Path(cfg["weights"]).resolve())
        if not self.use_gpu:
            cfg["device"] = "cpu"
        return cfg

    def compute(self, todo: list[str], need: int, photo_size: tuple[int, int]
                ) -> Iterator[tuple[str, dict[str, Any] | None, list[str]]]:
        """(name, summary entry or None, notes) for each image of ``todo`` as it finishes on a worker.

        need: estimated peak bytes of one task (reserved per CPU worker as Ray memory); photo_size:
        (H, W) of the largest photo (GPU workers check their memory with it). Images that still fail
        after the retries raise a StageError naming them, after the others are done."""
        ray, cfg = self.ray, self.cfg
        threads, gpus = cfg.ray_threads, (cfg.ray_gpus if self.use_gpu else 0.0)
        memory = 0 if self.use_gpu or need > self.memory_limit() else need
        fits = plan_workers(self.nodes, threads, gpus, memory)
        workers = min(cfg.ray_workers or fits, len(todo))
        if workers == 0:
            self.close()
            raise ConfigError(f"no node of the Ray cluster at {self.address} holds one depth worker ({threads} "
                              f"CPU(s), {gpus:g} GPU(s), {memory / 1e9:.1f} GB each); lower --max-image-size "
                              f"or depth.ray_threads, or add nodes")
        if cfg.ray_workers > fits:
            logger.warning("depth: ray: %d workers asked, the cluster holds %d now; the others start when "
                           "resources free up", cfg.ray_workers, fits)
        logger.info("depth: ray cluster %s (%d node(s)): %d worker(s) x %d thread(s)%s", self.address,
                    len(self.nodes), workers, threads, f", {gpus:g} GPU each" if gpus else "")
        options: dict[str, Any] = {"num_cpus": threads, "num_gpus": gpus, "max_restarts": 0}
        if memory:
            options["memory"] = memory
        actor_class = ray.remote(DepthWorker).options(**options)
        setup_args = (str(self.ws.root.resolve()), self._worker_config(), threads, photo_size, gpus or 1.0)
        starting: dict[Any, Any] = {}   # setup ref -> actor
        running: dict[Any, tuple[Any, str]] = {}  # task ref -> (actor, image)
        idle: list[Any] = []
        budget = workers * (2 + cfg.ray_retries)  # worker starts, replacements included

        def start() -> None:
            actor = actor_class.remote()
            self.actors.append(actor)
            self.started += 1
            starting[actor.setup.remote(*setup_args)] = actor

        def retry(name: str, reason: str, tries: Counter[str]) -> None:
            if tries[name] > cfg.ray_retries:
                failed[name] = reason
                return
            logger.warning("depth: %s failed (%s); trying it again (%d of %d)", name, reason, tries[name],
                           cfg.ray_retries)
            self.retried[name] = reason
            queue.appendleft(name)

        queue, tries, failed, last_reason = deque(todo), Counter(), {}, ""
        for _ in range(workers):
            start()
        waiting_since = time.monotonic()
        try:
            while queue or running:
                while idle and queue:
                    actor, name = idle.pop(), queue.popleft()
                    tries[name] += 1
                    running[actor.compute.remote(name)] = (actor, name)
                if not running and not starting:
                    raise StageError(f"every depth worker on the Ray cluster was lost (last: {last_reason}); "
                                     f"{len(queue)} image(s) not done; rerun to resume")
                ready, _ = ray.wait([*running, *starting], num_returns=1, timeout=WAIT_S)
                if not ready:
                    if running or idle:
                        waiting_since = time.monotonic()
                    elif time.monotonic() - waiting_since > START_TIMEOUT_S:
                        raise StageError(f"no depth worker started on the Ray cluster in {START_TIMEOUT_S:.0f} s "
                                         f"(each needs {threads} CPU(s), {gpus:g} GPU(s)); free resources: "
                                         f"{ray.available_resources()}")
                    continue
                ref = ready[0]
                if ref in starting:
                    actor = starting.pop(ref)
                    try:
                        info = ray.get(ref)
                    except ray.exceptions.RayActorError as exc:  # the worker died while starting
                        last_reason = failure_reason(exc)
                        self.lost += 1
                        logger.warning("depth: a depth worker was lost while starting (%s)", last_reason)
                        if self.started < budget:
                            start()
                        continue
                    except MVSError as exc:  # Ray's error is also an instance of the cause's class
                        cause = getattr(exc, "cause", exc)
                        raise type(cause)(str(cause)) from None
                    except Exception as exc:  # noqa: BLE001 - e.g. the node has another mvs_pipeline
                        raise StageError(f"a depth worker could not start: {failure_reason(exc)}; every node "
                                         f"needs the same mvs_pipeline (with its [ray] extra) installed") from None
                    if info["version"] != __version__:
                        logger.warning("depth: worker %s runs mvs_pipeline %s, this process %s", info["worker"],
                                       info["version"], __version__)
                    self.devices.add(info["device"])
                    idle.append(actor)
                    continue
                actor, name = running.pop(ref)
                try:
                    entry, notes, worker = ray.get(ref)
                except ray.exceptions.RayActorError as exc:  # the worker process or its node is gone
                    last_reason = failure_reason(exc)
                    self.lost += 1
                    logger.warning("depth: the worker computing %s was lost (%s)", name, last_reason)
                    retry(name, f"worker lost: {last_reason}", tries)
                    if self.started < budget and (queue or running):
                        start()
                    continue
                except Exception as exc:  # noqa: BLE001 - the task raised: tried again, then reported
                    retry(name, failure_reason(exc), tries)
                    idle.append(actor)
                    continue
                self.counts[worker] += 1
                idle.append(actor)
                yield name, entry, notes
        finally:
            self.close()
        remove_partial_files(self.ws)  # of tasks whose worker was lost; no worker writes any more
        logger.info("depth: ray: %d image(s) on %d worker(s): %s", sum(self.counts.values()), len(self.counts),
                    ", ".join(f"{w} {n}" for w, n in sorted(self.counts.items())))
        if failed:
            listed = "; ".join(f"{n} ({r})" for n, r in list(failed.items())[:5])
            more = f" and {len(failed) - 5} more" if len(failed) > 5 else ""
            raise StageError(f"depth: {len(failed)} image(s) failed after {cfg.ray_retries + 1} tries on the Ray "
                             f"workers: {listed}{more}; the other maps are written, rerun to retry these")

    def close(self) -> None:
        """Stop the workers (they hold cluster resources) and leave a cluster this process joined."""
        for actor in self.actors:
            try:
                self.ray.kill(actor)
            except Exception:  # noqa: BLE001 - already dead
                pass
        self.actors = []
        if self.owns and self.ray.is_initialized():
            self.ray.shutdown()
            self.owns = False

    def summary(self) -> dict[str, Any]:
        """What the cluster did, for the depth summary: images per worker, retries, lost workers."""
        return {"address": self.address, "workers": dict(sorted(self.counts.items())),
                "threads_per_task": self.cfg.ray_threads, "gpus_per_task": self.cfg.ray_gpus if self.use_gpu else 0,
                "devices": sorted(self.devices), "retried": self.retried, "workers_started": self.started,
                "workers_lost": self.lost}

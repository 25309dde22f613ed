"""The depth stage's config (:class:`DepthConfig`) and its depth methods (:data:`METHODS`): how each is
built from the config and which config keys are its own."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, Literal

from ...config import Bounds, check_bounds
from ...photometric.bounds import REFINEMENT_BOUNDS
from .method import DepthMethod

if TYPE_CHECKING:
    from ...photometric.refinement import Refinement

REFINE_KEYS = ("refine", "refine_steps", "refine_rounds")
"""DepthConfig keys of the photometric refinement (both methods)."""
METHOD_REFINE_KEYS = {"mvster": (*REFINE_KEYS, "refine_sweep"), "planesweep": REFINE_KEYS}
"""Each method's refinement keys: MVSTER's also the coarse sweep of its second start (the plane sweep
starts from a full sweep already)."""

AUTO_METHOD = "mvster"
"""What ``method: auto`` runs without explicit weights: MVSTER with its photometric refinement and second
start (docs/weights.md says how it was chosen; ``bench/eval_weights.py --methods refined,ps_refined``
measures both on held-out scenes). It was the plane sweep while the weights were worse."""


@dataclass
class DepthConfig:
    num_views: int = 5
    """Views per depth map including the reference (paper: 5); the best num_views - 1 sources are used."""
    max_image_size: int = 1152
    """Longest side of the working resolution (images are downscaled to it, never cropped or floored to a
    size multiple: MVSTER pads to multiples of 64 and crops its maps back)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Inference device: 'auto' uses a CUDA GPU when present."""
    memory_limit_gb: float = 0.0
    """Refuse sizes whose estimated peak memory exceeds this (0 = 85% of the memory available now)."""
    previews: bool = True
    """Write colour-mapped PNG previews of depth and confidence."""
    preview_size: int = 320
    """Longest side of the previews in pixels."""
    image_cache: int = 12
    """Images kept in memory (LRU) at the working size; bounds memory on large sets."""
    num_threads: int = 0
    """torch threads on CPU (0 = leave torch's setting)."""
    method: Literal["auto", "mvster", "planesweep"] = "auto"
    """'mvster' (the network), 'planesweep' (the classical NCC plane sweep, mvs_pipeline.photometric.sweep: no
    weights, about twice as slow, no learned prior) or 'auto': the one that gives the better cloud, which
    is MVSTER with the shipped weights (docs/weights.md) and always when ``weights`` names a checkpoint."""
    weights: str | None = None
    """method mvster: checkpoint (official or mvs_pipeline format); None = the weights shipped in the package."""
    refine: float = 0.03
    """Photometric refinement of either method's depth: search +-refine (relative, in inverse depth)
    around it by the plane sweep's NCC, keep the best (sub-step) depth, then ``refine_rounds`` rounds of
    neighbour propagation; the final NCC is the confidence (docs/dense.md, "Photometric refinement").
    0 = off (MVSTER: the network's own depth and stage-4 probability). On by default: on DTU scan24 five
    views it takes the shipped v10 network's consistency from 45.0 % alone to 92.2 % (with the second
    start) and the plane sweep's from 78.5 to 91.5 % (docs/dense.md)."""
    refine_steps: int = 13
    """refine > 0: hypotheses of the first local search (each later round searches +-refine / 2 with
    half as many)."""
    refine_rounds: int = 2
    """refine > 0: rounds of neighbour propagation after the first search (each pixel tries the depths
    found 4 and 12 pixels away in eight directions and keeps the better NCC, then searches around it
    again), which carry a good depth across a surface where the first search could not reach it
    (docs/dense.md)."""
    refine_sweep: int = 64
    """method mvster, refine > 0: planes of a plane sweep at half the working size whose depth is a second
    start of the first search (a pixel takes it where its NCC is higher and at least 0.6), so that a
    region the network got wrong by more than the search and the propagation reach is found again; 0 =
    off. It costs about 29 more NCC hypotheses per pixel (59 -> 88, still fewer than the plane sweep's
    96 + 59); with the shipped v10 weights, DTU-30 through the pipeline, 0 saves 8 s of 69 s but loses
    consistency 89.32 -> 86.71 % and 3 % of the points (docs/training.md, phase 12)."""
    planes: int = 96
    """method planesweep: inverse-depth planes."""
    mask_margin: float = 0.01
    """With object masks (``--masks``): depth is computed only inside each image's mask dilated by this
    share of the image diagonal (a mask's edge is rarely exact; fusion then keeps the mask itself). The
    network still sees the whole image; the refinement and the coarse sweep skip what lies outside."""
    adapt: Literal["off", "on"] = "off"
    """'on': the adapt stage first fine-tunes MVSTER on these photos, and its self-check picks the method
    (plane sweep, MVSTER or the adapted MVSTER) that this stage runs; ``method`` is then not used."""
    executor: Literal["local", "ray"] = "local"
    """Where the per-image work runs: 'local' (this process, one image after the other) or 'ray' (actors
    of a Ray cluster, docs/cluster.md; needs ``pip install mvs_pipeline[ray]`` and the
    workspace on a filesystem that every node sees at the same path). The maps are the same."""
    ray_address: str | None = None
    """executor ray: the cluster. None = the one in RAY_ADDRESS or started by ``ray start`` on this
    machine, else a new one on this machine only; 'auto' = an existing cluster only; 'HOST:PORT' = the
    head node of that cluster."""
    ray_workers: int = 0
    """executor ray: depth workers (Ray actors, each builds the depth method once); 0 = as many as the
    cluster's CPUs (GPUs when used) and memory hold."""
    ray_threads: int = 1
    """executor ray: CPU threads per task: the CPUs each worker reserves and the torch threads it uses."""
    ray_gpus: float = 1.0
    """executor ray: GPUs per task when the cluster has GPUs and ``device`` is not 'cpu' (0.5 = two
    workers share one GPU)."""
    ray_retries: int = 2
    """executor ray: times an image whose task failed (an error, or its worker lost) is tried again, on a
    new worker, before it is reported by name."""

    BOUNDS: ClassVar[dict[str, Bounds]] = {
        "num_views": Bounds(2, 64), "max_image_size": Bounds(64, 16384), "memory_limit_gb": Bounds(0),
        "preview_size": Bounds(16, 4096), "image_cache": Bounds(2), "num_threads": Bounds(0, 1024),
        "planes": Bounds(2, 1024), "mask_margin": Bounds(0, 1), "refine": REFINEMENT_BOUNDS["rel_range"],
        "refine_steps": REFINEMENT_BOUNDS["steps"], "refine_rounds": REFINEMENT_BOUNDS["rounds"],
        "refine_sweep": REFINEMENT_BOUNDS["sweep"],
        "ray_workers": Bounds(0, 100000), "ray_threads": Bounds(1, 1024),
        "ray_gpus": Bounds(0, 64), "ray_retries": Bounds(0, 100),
    }

    def __post_init__(self) -> None:
        check_bounds(self)

    def refine_options(self, method: str) -> dict[str, float | int]:
        """The refinement keys of ``method`` ('mvster' or 'planesweep') and their values, as recorded."""
        return {k: getattr(self, k) for k in METHOD_REFINE_KEYS[method]}

    def refinement(self, method: str) -> Refinement:
        """``method``'s refinement as :class:`~mvs_pipeline.photometric.refinement.Refinement`, the one object
        its predictor gets and runs."""
        from ...photometric.refinement import Refinement

        opts = self.refine_options(method)
        return Refinement(opts["refine"], opts["refine_steps"], opts["refine_rounds"], opts.get("refine_sweep", 0))

    @property
    def chosen_method(self) -> str:
        """The method that runs: ``method`` with 'auto' decided (see ``method``)."""
        if self.method != "auto":
            return self.method
        return "mvster" if self.weights else AUTO_METHOD


@dataclass(frozen=True)
class MethodSpec:
    """A depth method as the stage knows it: how to build it from the config, and which config keys
    are its own (the other methods' keys are not recorded, so changing them never refuses a rerun)."""

    build: Callable[[DepthConfig], DepthMethod]
    keys: tuple[str, ...] = ()


def _build_mvster(cfg: DepthConfig) -> DepthMethod:
    from .mvster import DepthPredictor

    return DepthPredictor.from_weights(cfg.weights, device=cfg.device, max_image_size=cfg.max_image_size,
                                       refinement=cfg.refinement("mvster"))


def _build_planesweep(cfg: DepthConfig) -> DepthMethod:
    from ...photometric.sweep import PlaneSweepConfig
    from .planesweep import PlaneSweepPredictor

    return PlaneSweepPredictor(PlaneSweepConfig(num_planes=cfg.planes), device=cfg.device,
                               max_image_size=cfg.max_image_size, refinement=cfg.refinement("planesweep"))


METHODS: dict[str, MethodSpec] = {
    "mvster": MethodSpec(_build_mvster, keys=("weights", *METHOD_REFINE_KEYS["mvster"])),
    "planesweep": MethodSpec(_build_planesweep, keys=("planes", *METHOD_REFINE_KEYS["planesweep"])),
}
_METHOD_KEYS = {k for spec in METHODS.values() for k in spec.keys}

"""The on-disk contract between stages: every path of an output folder, declared once.

Layout (documented in docs/usage.md)::

    OUT/mvs_pipeline.log                      log of every run
    OUT/sfm/input/                            photos or video frames staged for SfM: upright, working resolution
    OUT/sfm/masks/<name>.png                  (--masks) the photos' masks as staged (COLMAP's convention)
    OUT/sfm/frames.json                       (video only) frames kept for SfM and frames rejected, with reasons
    OUT/sfm/database.db, colmap.log           COLMAP database and pycolmap's log
    OUT/sfm/model/                            largest SfM model before undistortion (the mapper's frame)
    OUT/sfm/aligned/, frame.json              the model turned z up, in metres when known; the frame's record
    OUT/sfm/sparse/{cameras,images,points3D}.bin   COLMAP model of the undistorted PINHOLE images
    OUT/sfm/additions.json                    photos added later (mvs-recon add): each add's photos, what it redid
    OUT/sfm/add_pending.json                  an add in progress (removed when it finishes)
    OUT/sfm/known_views.json                  (known cameras only) depth ranges / pairs given with them
    OUT/images/                               undistorted images used downstream
    OUT/masks/<stem>.png                      (--masks) object masks of OUT/images (same size, 255 = keep)
    OUT/views/pairs.json, pair.txt            source views, scores, depth range per image
    OUT/views/object.json                     (--object) the region most cameras look at
    OUT/adapt/                                (--adapt) teacher maps, labels, fine-tuning, weights.pt
    OUT/depth/<stem>.depth.npy, <stem>.conf.npy   float32 HxW, 0 = invalid
    OUT/fused/fused.ply                       fused coloured point cloud (the one later stages use)
    OUT/fused/fused_unfiltered.ply            (--min-point-confidence > 0) every fused point; fused.ply keeps those
                                              at or above the threshold
    OUT/mesh/mesh.ply                         Poisson mesh (vertex colours)
    OUT/mesh/mesh.json                        what made mesh.ply (written after it; a resume reuses the mesh)
    OUT/mesh/textured.obj, .mtl, .png, .glb   textured mesh (UV atlas + texture baked from the photos)
    OUT/report.html, OUT/report/              run report and its images
    OUT/<stage>/config.yaml, summary.json     resolved config of a stage; what it decided (marks it done)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError, InputError
from .io.atomic import write_text_atomic

STAGES = ("sfm", "views", "adapt", "depth", "fuse", "mesh")


@dataclass(frozen=True)
class Workspace:
    """Paths of one reconstruction output folder. Creating it touches nothing on disk."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    # --- top level -------------------------------------------------------------------------
    @property
    def log_path(self) -> Path:
        return self.root / "mvs_pipeline.log"

    @property
    def images_dir(self) -> Path:
        """Undistorted (pinhole) images used by every stage after sfm."""
        return self.root / "images"

    @property
    def masks_dir(self) -> Path:
        """(--masks) object masks of the undistorted images, one per image (255 = keep)."""
        return self.root / "masks"

    def mask_path(self, name: str) -> Path:
        """The object mask of image ``name`` in OUT/images: same size, 8-bit PNG, 255 = keep."""
        return self.masks_dir / f"{stem(name)}.png"

    @property
    def has_masks(self) -> bool:
        """Whether the sfm stage staged object masks (every later stage then uses them)."""
        return self.masks_dir.is_dir()

    @property
    def report_path(self) -> Path:
        return self.root / "report.html"

    @property
    def report_dir(self) -> Path:
        return self.root / "report"

    def stage_dir(self, stage: str) -> Path:
        if stage == "fuse":
            return self.fused_dir
        return self.root / stage

    def stage_config_path(self, stage: str) -> Path:
        """The resolved config a stage ran with, beside its output."""
        return self.stage_dir(stage) / "config.yaml"

    def stage_summary_path(self, stage: str) -> Path:
        """What a finished stage decided (counts, ranges, timings); its presence marks it done."""
        return self.stage_dir(stage) / "summary.json"

    # --- sfm --------------------------------------------------------------------------------
    @property
    def sfm_dir(self) -> Path:
        return self.root / "sfm"

    @property
    def database_path(self) -> Path:
        return self.sfm_dir / "database.db"

    @property
    def colmap_log_path(self) -> Path:
        return self.sfm_dir / "colmap.log"

    @property
    def vocab_tree_path(self) -> Path:
        """(retrieval pairing only) visual words built from the photos' SIFT descriptors (pycolmap
        VisualIndex); its size and sample beside it in ``vocab_tree.json``."""
        return self.sfm_dir / "vocab_tree.bin"

    @property
    def retrieval_path(self) -> Path:
        """(retrieval pairing only) one JSON line per query image: its most similar images, best first."""
        return self.sfm_dir / "retrieval.jsonl"

    @property
    def retrieval_deep_path(self) -> Path:
        """(retrieval pairing only) as ``retrieval.jsonl``, for the deeper queries that join groups of
        photos the first pairs left apart."""
        return self.sfm_dir / "retrieval_deep.jsonl"

    @property
    def matching_stats_path(self) -> Path:
        """What each matching round (exhaustive, retrieval, expansion, bridge, ...) took per step and how
        many of its pairs verification kept or rejected."""
        return self.sfm_dir / "matching.json"

    @property
    def models_json_path(self) -> Path:
        """The photos of every model the mapper found (the kept one first), and why it stopped early
        when it did."""
        return self.sfm_dir / "models.json"

    @property
    def sfm_model_dir(self) -> Path:
        """The largest SfM model before undistortion (or the known model, filtered to the photos)."""
        return self.sfm_dir / "model"

    @property
    def sfm_aligned_dir(self) -> Path:
        """The SfM model in the output frame (z up, metres when known: ``frame.json``), before
        undistortion."""
        return self.sfm_dir / "aligned"

    @property
    def frame_json_path(self) -> Path:
        """The output frame: unit, up, the scale's source and uncertainty, the similarity from
        ``OUT/sfm/model`` (:mod:`mvs_pipeline.io.frame`)."""
        return self.sfm_dir / "frame.json"

    @property
    def sparse_dir(self) -> Path:
        """COLMAP model (cameras/images/points3D.bin) of the undistorted PINHOLE images."""
        return self.sfm_dir / "sparse"

    @property
    def sfm_input_dir(self) -> Path:
        """Photos staged for SfM: upright (EXIF orientation applied), at the working resolution."""
        return self.sfm_dir / "input"

    @property
    def sfm_masks_dir(self) -> Path:
        """(--masks) the photos' masks staged with them, for SfM's feature extraction."""
        return self.sfm_dir / "masks"

    def staged_mask_path(self, name: str) -> Path:
        """The staged mask of photo ``name``: COLMAP's convention, ``<name>.png``."""
        return self.sfm_masks_dir / f"{name}.png"

    @property
    def frames_json_path(self) -> Path:
        """(video input only) the frames chosen for SfM, and every rejected frame with its reason."""
        return self.sfm_dir / "frames.json"

    @property
    def known_views_path(self) -> Path:
        """Depth ranges / source lists that came with known cameras (MVSNet cams/, pair.txt)."""
        return self.sfm_dir / "known_views.json"

    @property
    def additions_path(self) -> Path:
        """Photos added to the finished reconstruction (``mvs-recon add``), one record per add: the
        photos, those left out and why, the depth maps redone and why, the times."""
        return self.sfm_dir / "additions.json"

    @property
    def pending_add_path(self) -> Path:
        """An ``add`` in progress: its photos, the state before it, how far it got (removed when done)."""
        return self.sfm_dir / "add_pending.json"

    # --- views ------------------------------------------------------------------------------
    @property
    def views_dir(self) -> Path:
        return self.root / "views"

    @property
    def pairs_json_path(self) -> Path:
        return self.views_dir / "pairs.json"

    @property
    def pair_txt_path(self) -> Path:
        return self.views_dir / "pair.txt"

    @property
    def object_region_path(self) -> Path:
        """(--object) the region most cameras look at: a box and the share of cameras that must frame
        a point (:mod:`mvs_pipeline.geometry.object_region`)."""
        return self.views_dir / "object.json"

    # --- adapt ------------------------------------------------------------------------------
    @property
    def adapt_dir(self) -> Path:
        return self.root / "adapt"

    @property
    def adapt_teacher_dir(self) -> Path:
        """Teacher (plane-sweep) depth and confidence maps at the adaptation resolution."""
        return self.adapt_dir / "teacher"

    @property
    def adapt_labels_dir(self) -> Path:
        """Pseudo-label training scene(s) in the MVSNet layout (``scene/``)."""
        return self.adapt_dir / "labels"

    @property
    def adapt_train_dir(self) -> Path:
        """Fine-tuning run: resumable state, weights, log.csv."""
        return self.adapt_dir / "train"

    @property
    def adapt_check_dir(self) -> Path:
        """Self-check depth maps, one folder per candidate (teacher, unadapted, adapted)."""
        return self.adapt_dir / "check"

    @property
    def adapt_weights_path(self) -> Path:
        """The adapted MVSTER weights (with their .json and training log beside them)."""
        return self.adapt_dir / "weights.pt"

    # --- depth ------------------------------------------------------------------------------
    @property
    def depth_dir(self) -> Path:
        return self.root / "depth"

    def depth_path(self, name: str) -> Path:
        return self.depth_dir / f"{stem(name)}.depth.npy"

    def conf_path(self, name: str) -> Path:
        return self.depth_dir / f"{stem(name)}.conf.npy"

    def depth_preview_path(self, name: str) -> Path:
        return self.depth_dir / f"{stem(name)}.depth.png"

    def conf_preview_path(self, name: str) -> Path:
        return self.depth_dir / f"{stem(name)}.conf.png"

    # --- fuse / mesh ------------------------------------------------------------------------
    @property
    def fused_dir(self) -> Path:
        return self.root / "fused"

    @property
    def fused_ply_path(self) -> Path:
        return self.fused_dir / "fused.ply"

    @property
    def fused_unfiltered_ply_path(self) -> Path:
        """Every fused point, kept while fused.ply holds only those at or above ``fuse.min_point_confidence``."""
        return self.fused_dir / "fused_unfiltered.ply"

    def filter_mask_path(self, name: str) -> Path:
        """Per-image final filter mask (uint8 PNG, 255 = kept) written by the fuse stage."""
        return self.fused_dir / "masks" / f"{stem(name)}.png"

    @property
    def mesh_dir(self) -> Path:
        return self.root / "mesh"

    @property
    def mesh_ply_path(self) -> Path:
        return self.mesh_dir / "mesh.ply"

    @property
    def mesh_info_path(self) -> Path:
        """Written after mesh.ply: the config and cloud it was made from, so a run killed while
        texturing resumes with the same mesh and redoes only the texture."""
        return self.mesh_dir / "mesh.json"

    @property
    def textured_obj_path(self) -> Path:
        """Textured mesh as OBJ; its material is ``textured.mtl`` and its texture ``textured.png``."""
        return self.mesh_dir / "textured.obj"

    @property
    def textured_mtl_path(self) -> Path:
        return self.mesh_dir / "textured.mtl"

    @property
    def texture_png_path(self) -> Path:
        """The texture atlas (square RGB PNG) of the textured mesh."""
        return self.mesh_dir / "textured.png"

    @property
    def textured_glb_path(self) -> Path:
        """Textured mesh as one glTF 2.0 binary file (geometry, UVs and texture inside)."""
        return self.mesh_dir / "textured.glb"

    # --- stage bookkeeping ------------------------------------------------------------------
    def is_done(self, stage: str) -> bool:
        return self.stage_summary_path(stage).is_file()

    def read_summary(self, stage: str) -> dict[str, Any] | None:
        path = self.stage_summary_path(stage)
        if not path.is_file():
            return None
        return json.loads(path.read_text(encoding="utf-8"))

    def write_summary(self, stage: str, summary: dict[str, Any]) -> None:
        write_text_atomic(self.stage_summary_path(stage), json.dumps(summary, indent=2, default=_jsonable))

    def clear_done(self, stage: str) -> None:
        self.stage_summary_path(stage).unlink(missing_ok=True)

    def read_stage_config(self, stage: str) -> dict[str, Any] | None:
        path = self.stage_config_path(stage)
        if not path.is_file():
            return None
        return yaml.safe_load(path.read_text(encoding="utf-8"))

    def check_stage_config(self, stage: str, resolved: dict[str, Any], overwrite: bool,
                           ignore_keys: tuple[str, ...] = (), defaults: dict[str, Any] | None = None) -> bool:
        """Whether ``stage`` must start from scratch with config ``resolved``: True when it has no
        recorded config or (with ``overwrite``) a different one; False when earlier partial or finished
        work may be reused. A different config without ``overwrite`` raises ConfigError naming the
        changed keys and the stages they invalidate. Keys in ``ignore_keys`` (threads, caches, previews)
        never count as a change; nor, for a workspace of an earlier version, an option that version did
        not have and that is at its default (``defaults``), or an option this version no longer has
        (:func:`config_changes`)."""
        previous = self.read_stage_config(stage)
        if previous is None:
            return True
        changes = config_changes(previous, resolved, ignore_keys, defaults)
        if not changes:
            return False
        if not overwrite:
            raise ConfigError(
                f"stage '{stage}' in {self.stage_dir(stage)} was run with a different config "
                f"(changed: {describe_changes(changes)}); that invalidates {', '.join(self.stages_from(stage))}: "
                "rerun with --overwrite to redo them"
            )
        return True

    def stages_from(self, stage: str) -> list[str]:
        """``stage`` and the stages after it that have started in this workspace (what a change of
        ``stage``'s config invalidates)."""
        later = STAGES[STAGES.index(stage) + 1:] if stage in STAGES else ()
        return [stage, *(s for s in later if self.stage_config_path(s).is_file())]

    def record_stage_config(self, stage: str, resolved: dict[str, Any]) -> None:
        """Store the config a stage runs with beside its output."""
        self.stage_dir(stage).mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.stage_config_path(stage), yaml.safe_dump(_normalise(resolved), sort_keys=True))

    def claim_stage(self, stage: str, resolved: dict[str, Any], overwrite: bool,
                    ignore_keys: tuple[str, ...] = ()) -> bool:
        """:meth:`check_stage_config` then :meth:`record_stage_config` (a fresh start is no longer
        done); returns whether to start fresh."""
        fresh = self.check_stage_config(stage, resolved, overwrite, ignore_keys)
        if fresh:
            self.clear_done(stage)
        self.record_stage_config(stage, resolved)
        return fresh

    def check_writable(self) -> None:
        """Create the root if needed and fail with one clear line when it is not writable."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / ".write_test"
            probe.write_text("ok")
            probe.unlink()
        except OSError as exc:
            raise InputError(f"output folder {self.root} is not writable: {exc.strerror or exc}") from None


def config_changes(previous: dict[str, Any], resolved: dict[str, Any], ignore_keys: tuple[str, ...] = (),
                   defaults: dict[str, Any] | None = None) -> dict[str, tuple[Any, Any]]:
    """The keys whose value differs between a recorded config and a new one: ``{key: (old, new)}``.

    A key missing from the recorded config (an option added since that workspace was made) counts only
    when its new value is not its default in ``defaults``: a new option's default reproduces what the
    earlier version did. A key the new config no longer has (an option removed) never counts.

    >>> config_changes({"a": 1}, {"a": 1, "b": 0}, defaults={"b": 0})
    {}
    >>> config_changes({"a": 1, "gone": 2}, {"a": 2, "b": 5}, defaults={"b": 0})
    {'a': (1, 2), 'b': (None, 5)}
    """
    defaults = defaults or {}
    old, new = _without(previous, ignore_keys), _without(resolved, ignore_keys)
    out: dict[str, tuple[Any, Any]] = {}
    for key in sorted(new):
        value = _normalise(new[key])
        if key not in old:
            if key in defaults and _normalise(defaults[key]) == value:
                continue
            out[key] = (None, new[key])
        elif _normalise(old[key]) != value:
            out[key] = (old[key], new[key])
    return out


def describe_changes(changes: dict[str, tuple[Any, Any]]) -> str:
    """``key old -> new`` per changed key, one clause each (values shortened).

    >>> describe_changes({"refine": (0.5, 0.0), "mask_dir": (None, "m")})
    "refine 0.5 -> 0.0, mask_dir (not set) -> 'm'"
    """
    def short(v: Any) -> str:
        text = "(not set)" if v is None else repr(v)
        return text if len(text) <= 40 else text[:37] + "..."
    return ", ".join(f"{k} {short(a)} -> {short(b)}" for k, (a, b) in changes.items())


def stem(name: str) -> str:
    """File stem used for per-image outputs: the image name without extension, '/' -> '__'."""
    return Path(name).with_suffix("").as_posix().replace("/", "__")


def _without(config: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in keys}


def _normalise(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True, default=_jsonable))


def _jsonable(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, (set, tuple)):
        return list(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")

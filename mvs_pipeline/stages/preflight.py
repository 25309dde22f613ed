"""Pre-flight: check a whole run before its first stage starts, writing nothing.

A bad option must not surface after an hour of SfM. :func:`check_run` (called by ``mvs-recon run`` and
by every stage command) raises one clear :class:`~mvs_pipeline.errors.MVSError` for the first problem:

- the config: keys, types and the range of every option were checked when it was loaded
  (:func:`mvs_pipeline.pipeline.load_pipeline_config`, :class:`mvs_pipeline.config.Bounds`);
- the output folder: writable, judged from permissions without creating or writing anything;
- the input: PHOTOS is a folder of photos, an MVSNet folder or a video OpenCV reads, with enough
  images; ``--sfm-model`` holds a COLMAP model; the stages before ``--from`` are done;
- recorded configs: a stage whose config changed is refused now (unless ``--overwrite``), not when
  its turn comes, unless an earlier stage of this run recomputes (then it is recomputed anyway);
- the weights: when MVSTER runs, the checkpoint is a torch checkpoint holding an MVSTER state dict
  (:func:`mvs_pipeline.io.checkpoint.check_checkpoint_file`, no torch import);
- ``--masks`` (``sfm.mask_dir``): a folder holding a mask of each photo's aspect for every photo
  (headers only; unless ``sfm.masks_optional``);
- free disk: the workspace this run will write (:func:`estimate_workspace`) fits in the free space.

Nothing here imports torch or pycolmap, so a refusal takes a fraction of a second.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..log import logger
from ..workspace import Workspace

# bytes per pixel of what the stages write: JPEG frames at quality 95, depth + confidence float32,
# fused points (PLY: xyz, normal, colour, confidence, views = 32 B) for about half the pixels
_JPEG_BPP = 0.6
_DEPTH_BPP = 8.0
_FUSED_BPP = 16.0
_SIFT_BYTES = 152  # keypoint (6 float32) + descriptor (128 uint8) per feature in the database
_SAMPLE = 16
_MARGIN = 1.2


@dataclass
class InputSummary:
    """What the run will read: the kind of input, how many images, the largest image (w, h) and the
    bytes per pixel of the photo files (for the staged copies)."""

    kind: str
    count: int
    size: tuple[int, int]
    bytes_per_pixel: float = _JPEG_BPP


@dataclass
class Estimate:
    """Bytes each stage of the run is expected to write, and the free space where they go."""

    per_stage: dict[str, int] = field(default_factory=dict)
    free: int = 0

    @property
    def total(self) -> int:
        return sum(self.per_stage.values())

    def describe(self) -> str:
        parts = ", ".join(f"{k} {_gb(v)}" for k, v in self.per_stage.items() if v)
        return f"{_gb(self.total)} ({parts})" if parts else _gb(self.total)


def _gb(n: float) -> str:
    return f"{n / 1e9:.2f} GB" if n >= 1e8 else f"{n / 1e6:.0f} MB"


def check_run(out: Path | str, cfgs: dict[str, Any], names: list[str], photos: Path | str | None = None,
              sfm_model: Path | str | None = None, overwrite: bool = False, earlier_done: bool = True) -> Estimate:
    """Check the run of stages ``names`` (in order) into ``out``; raise the first problem as one line.

    ``cfgs`` are the loaded stage configs (:func:`~mvs_pipeline.pipeline.load_pipeline_config`);
    ``earlier_done``: the stages before ``names[0]`` must be done (``mvs-recon run --from``; a stage
    command run on a workspace laid out by hand checks its own inputs). Returns the disk estimate.
    Writes nothing.
    """
    from . import STAGES, stage_inputs

    check_output_folder(out)
    ws = Workspace(Path(out))
    order = list(STAGES)
    adapting = getattr(cfgs.get("depth"), "adapt", "off") == "on"
    for earlier in order[:order.index(names[0])] if earlier_done else []:
        if not ws.is_done(earlier) and (earlier != "adapt" or adapting):
            missing = "" if ws.root.is_dir() else " (the folder does not exist)"
            raise InputError(f"stage '{earlier}' is not done in {ws.root}{missing}; run it first (or start "
                             "earlier)")
    source = None
    writes: list[str] = []  # stages that will compute: not done, changed, outputs gone, or after one that is
    for name in names:
        stage = STAGES[name]
        if writes:  # an earlier stage of this run computes: this one recomputes after it
            writes.append(name)
            continue
        inputs = stage_inputs(name, cfgs, photos, sfm_model)
        resolved = stage.recorded(ws, cfgs[name], **inputs)
        if name == "sfm":
            source = resolved["input"]
        if stage.refresh_changes(ws, resolved) is not None:
            writes.append(name)
            continue
        fresh = ws.check_stage_config(name, resolved, overwrite, ignore_keys=stage.volatile,
                                      defaults=stage.defaults())
        if fresh or not ws.is_done(name) or not all(p.exists() for p in stage.outputs(ws)):
            writes.append(name)
    if "depth" in names:
        check_depth_method(cfgs["depth"])
    if "sfm" in names and cfgs["sfm"].mask_dir and source is not None:
        check_masks(ws, cfgs["sfm"], source)
    summary = describe_input(ws, cfgs, source) if "sfm" in names else _workspace_images(ws)
    estimate = estimate_workspace(ws, cfgs, writes, summary)
    estimate.free = free_bytes(ws.root)
    if estimate.total * _MARGIN > estimate.free:
        raise InputError(f"not enough free disk for {ws.root}: this run writes about {estimate.describe()}, "
                         f"but only {_gb(estimate.free)} are free there; free some space, choose another output "
                         "folder, or lower --max-image-size")
    return estimate


def check_output_folder(out: Path | str) -> None:
    """Refuse an output folder that could not be created or written, without touching the disk:
    the folder itself when it exists, else its nearest existing parent, must be a writable folder."""
    out = Path(out).expanduser()
    target = out.absolute()
    while not target.exists():
        if target.parent == target:
            break
        target = target.parent
    if target.exists() and not target.is_dir():
        what = "is a file" if target == out.absolute() else f"lies under the file {target}"
        raise InputError(f"output folder {out} is not writable: it {what}, not a folder")
    if not os.access(target, os.W_OK | os.X_OK):
        where = "" if target == out.absolute() else f" (in {target}, where it would be created)"
        raise InputError(f"output folder {out} is not writable: no write permission{where}")


def free_bytes(path: Path) -> int:
    """Free bytes on the file system of ``path`` (or of its nearest existing parent)."""
    target = Path(path).absolute()
    while not target.exists() and target.parent != target:
        target = target.parent
    return int(shutil.disk_usage(target).free)


def check_depth_method(cfg: Any) -> None:
    """The weights MVSTER would load are a readable MVSTER checkpoint; --weights unused is said."""
    from ..io.checkpoint import DEFAULT_WEIGHTS, check_checkpoint_file

    if cfg.chosen_method != "mvster":
        if cfg.weights:
            logger.warning("depth: --weights %s is not used by depth method %s", cfg.weights, cfg.chosen_method)
        return
    if cfg.weights is None and not DEFAULT_WEIGHTS.is_file():
        raise InputError(f"no default MVSTER weights are shipped ({DEFAULT_WEIGHTS} is missing); pass --weights "
                         "PATH (an official or mvs_pipeline checkpoint) or use --depth-method planesweep")
    check_checkpoint_file(Path(cfg.weights).expanduser() if cfg.weights else DEFAULT_WEIGHTS)


# --- what the run will read and write -----------------------------------------------------------------

def describe_input(ws: Workspace, cfgs: dict[str, Any], source: dict) -> InputSummary:
    """Count and size the images of the sfm input (headers only; photos are not decoded here)."""
    from .sfm import inputs, video

    folder = Path(source["photos"])
    kind = source["kind"]
    sfm = cfgs["sfm"]
    if kind == "video":
        info = video.probe(folder)
        if info is None:
            raise InputError(f"cannot read video {folder}")
        analysed = info.frame_count / max(1, round(info.fps / video.ANALYSIS_FPS)) if info.frame_count else \
            sfm.max_frames
        return InputSummary(kind, int(min(sfm.max_frames, max(1, analysed))), (info.width, info.height))
    if kind == "mvsnet":
        folder, options = folder / "images", {"min_images": inputs.MIN_KNOWN_VIEWS}
    elif kind == "colmap":
        model = Path(source["sfm_model"])
        if not any((model / f"images{ext}").is_file() for ext in (".bin", ".txt")):
            raise InputError(f"--sfm-model {model} holds no COLMAP model (cameras, images, points3D .bin or .txt)")
        options = {"min_images": inputs.MIN_KNOWN_VIEWS, "recursive": True}
    else:
        options = {"recursive": sfm.recursive}
    try:
        with _quiet():  # the sfm stage warns about skipped files itself
            found = inputs.find_photos(folder, check_decode=False, exclude=(ws.root,), **options)
    except InputError:
        # too few image files: decoding the few there are names the unreadable ones in the error
        inputs.find_photos(folder, check_decode=True, exclude=(ws.root,), **options)
        raise
    if kind == "photos":
        from .sfm.frame import check_scale_distance

        check_scale_distance(sfm.scale_distance, found.names)
    return _summarise(kind, found.folder, found.names)


def check_masks(ws: Workspace, sfm: Any, source: dict) -> None:
    """Every photo of the input has a mask of its aspect in ``sfm.mask_dir`` (file headers only)."""
    from .sfm import inputs
    from .sfm.masks import check_mask_dir, match_masks

    mask_dir = check_mask_dir(sfm.mask_dir)
    if source["kind"] == "video":
        raise InputError("--masks (sfm.mask_dir) works with a folder of photos or known cameras, not a video")
    if source["kind"] == "colmap":
        return  # the model's images are known only once it is read: the sfm stage checks them
    folder = Path(source["photos"]) / ("images" if source["kind"] == "mvsnet" else "")
    with _quiet():
        found = inputs.find_photos(folder, check_decode=False, exclude=(ws.root,),
                                   recursive=sfm.recursive and source["kind"] == "photos",
                                   min_images=inputs.MIN_KNOWN_VIEWS)
        match_masks(mask_dir, folder, found.names, sfm.masks_optional)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """The package log muted (what is found here is logged again when the stage reads it)."""
    was = logger.disabled
    logger.disabled = True
    try:
        yield
    finally:
        logger.disabled = was


def _workspace_images(ws: Workspace) -> InputSummary:
    if not ws.images_dir.is_dir():
        return InputSummary("workspace", 0, (0, 0))
    from .sfm.inputs import IMAGE_EXTENSIONS

    names = sorted(p.relative_to(ws.images_dir).as_posix() for p in ws.images_dir.rglob("*")
                   if p.suffix.lower() in IMAGE_EXTENSIONS)
    return _summarise("workspace", ws.images_dir, names)


def _summarise(kind: str, folder: Path, names: list[str]) -> InputSummary:
    """Count, the largest size and the bytes per pixel of a sample of the images (headers only)."""
    from .sfm.inputs import _image_size

    step = max(1, len(names) // _SAMPLE)
    sample = names[::step][:_SAMPLE]
    sizes, bpp = [], []
    for name in sample:
        try:
            w, h = _image_size(folder / name)
        except Exception:  # noqa: BLE001 - an unreadable photo is the sfm stage's to report
            continue
        sizes.append((w, h))
        bpp.append((folder / name).stat().st_size / max(1, w * h))
    if not sizes:
        return InputSummary(kind, len(names), (0, 0))
    size = max(sizes, key=lambda s: s[0] * s[1])
    return InputSummary(kind, len(names), size, float(min(4.0, max(0.2, sum(bpp) / len(bpp)))))


def estimate_workspace(ws: Workspace, cfgs: dict[str, Any], names: list[str], source: InputSummary) -> Estimate:
    """Bytes the stages ``names`` will write for ``source`` images (upper-end estimates).

    sfm: staged copies and undistorted images at the working resolution, plus SIFT features in the
    database; depth: depth + confidence maps; fuse: points for about half the pixels; mesh: by the
    Poisson octree depth."""
    est = Estimate()
    n, (W, H) = source.count, source.size
    if n == 0 or W * H == 0:
        return est
    sfm = cfgs["sfm"]
    scale = 1.0 if sfm.max_image_size <= 0 else min(1.0, sfm.max_image_size / max(W, H))
    pixels = W * H * scale * scale
    bpp = source.bytes_per_pixel if source.kind != "video" else _JPEG_BPP
    dscale = min(1.0, cfgs["depth"].max_image_size / (max(W, H) * scale))
    depth_pixels = pixels * dscale * dscale
    for name in names:
        if name == "sfm":
            copies = 1 if source.kind in ("mvsnet",) else 2  # staged input and undistorted images
            est.per_stage["sfm"] = int(n * pixels * bpp * copies + n * sfm.max_num_features * _SIFT_BYTES)
        elif name == "depth":
            est.per_stage["depth"] = int(n * depth_pixels * _DEPTH_BPP)
        elif name == "fuse":
            est.per_stage["fuse"] = int(n * depth_pixels * _FUSED_BPP)
        elif name == "mesh":
            est.per_stage["mesh"] = int(4 ** cfgs["mesh"].depth * 100)
    return est

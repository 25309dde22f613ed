"""Multi-view training/validation samples from MVSNet-layout scenes: our synthetic sets, the
MVSNet-preprocessed DTU training set and BlendedMVS (low-res).

Shape key: V views (reference first), H, W crop size. A sample is a dict::

    images          float32 [V,3,H,W] in [0,1]
    K               float32 [V,3,3] at the crop resolution
    cam_from_world  float32 [V,4,4]
    depth           float32 [H,W] reference z-depth (0 = invalid)
    mask            bool [H,W] valid ground truth
    depth_min, depth_max  float32 scalars
    scene, ref, sources   identification (str, int, list[int])

Every random choice of a sample comes from ``numpy.random.default_rng([seed, epoch, index])``, so a
sample is a pure function of (seed, epoch, index): this is what makes ``--resume`` exact.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.intrinsics import scale_intrinsics
from ..io.mvsnet import MVSNetCam, read_cam_txt, read_pair_txt, read_pfm
from .augment import AugmentConfig, augment_image


@dataclass
class DataConfig:
    """Where the training data is and how samples are cut from it."""

    kind: str = "synthetic"
    """'synthetic' (our generator / any MVSNet layout), 'dtu' (MVSNet-preprocessed training set) or 'blendedmvs'."""
    root: str = "data/synth_train"
    """Dataset folder (relative paths are relative to the working directory)."""
    scenes: list[str] = field(default_factory=list)
    """Scene folder names to use (DTU: e.g. scan1); empty = every scene found."""
    num_views: int = 3
    """Views per sample, reference included."""
    crop: list[int] = field(default_factory=lambda: [256, 320])
    """Crop height and width (multiples of 64)."""
    resize_range: list[float] = field(default_factory=lambda: [1.0, 1.0])
    """Random image rescale before cropping (training only), e.g. [0.6, 1.0]; factors above 1 enlarge
    (bilinear), which lets a crop as large as the image still move and change scale."""
    random_sources: bool = True
    """Draw the sources at random from the listed ones (official --rt); else the best first."""
    max_source_rank: int = 5
    """Consider only the best N sources of pair.txt (inference uses the best 4; the official DTU
    recipe draws from 10, see the train_dtu preset, mvs_pipeline/presets/train_dtu.yaml)."""
    scale_range: list[float] = field(default_factory=lambda: [0.8, 1.25])
    """Random scene scale (translation, depth, range; official --rt). [1, 1] disables."""
    range_margin: float = 0.15
    """Training: extend the depth range by a random share in [0, m] at each end (inverse depth)."""
    min_valid: float = 0.1
    """Skip references whose ground truth covers less than this share of pixels."""
    dtu_lights: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4, 5, 6])
    """DTU lighting conditions used (each one is a separate sample)."""
    interval_scale: float = 1.06
    """DTU: depth_max = depth_min + 192 * interval * interval_scale (official training)."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Photometric augmentation of training samples."""


# --------------------------------------------------------------------------- scene readers


class MVSScene:
    """One scene in the MVSNet layout: ``images/``, ``cams/<id>_cam.txt``, ``pair.txt`` and
    ground-truth depth as ``depths/<id>.npy`` (ours) or ``rendered_depth_maps/<id>.pfm`` (BlendedMVS)."""

    image_dirs = ("images", "blended_images")
    depth_dirs = ("depths", "rendered_depth_maps")

    def __init__(self, root: Path):
        self.root = Path(root)
        self.name = self.root.name
        self.image_dir = next((self.root / d for d in self.image_dirs if (self.root / d).is_dir()), None)
        if self.image_dir is None:
            raise InputError(f"scene {self.root} has no images/ or blended_images/ folder")
        pair = self.root / "pair.txt"
        if not pair.exists():
            pair = self.root / "cams" / "pair.txt"
        if not pair.exists():
            raise InputError(f"scene {self.root} has no pair.txt (nor cams/pair.txt)")
        self.pairs = read_pair_txt(pair)
        self._images = {}
        for p in sorted(self.image_dir.iterdir()):
            m = re.fullmatch(r"(\d+)\.(jpg|jpeg|png)", p.name, flags=re.IGNORECASE)
            if m:
                self._images[int(m.group(1))] = p
        self._valid: dict[int, float] | None = None

    def view_ids(self) -> list[int]:
        return sorted(self._images)

    def image(self, vid: int) -> np.ndarray:
        return _read_rgb(self._images[vid])

    def cam(self, vid: int) -> MVSNetCam:
        return read_cam_txt(self.root / "cams" / f"{vid:08d}_cam.txt")

    def depth_range(self, vid: int) -> tuple[float, float]:
        return self.cam(vid).depth_range()

    def depth(self, vid: int) -> tuple[np.ndarray, np.ndarray]:
        """(depth [H,W] float32, mask [H,W] bool)."""
        for d in self.depth_dirs:
            for ext in (".npy", ".pfm"):
                p = self.root / d / f"{vid:08d}{ext}"
                if p.exists():
                    depth = np.load(p) if ext == ".npy" else read_pfm(p)
                    depth = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
                    return depth, depth > 0
        raise InputError(f"no ground-truth depth for view {vid} in {self.root}")

    def valid_fraction(self, vid: int) -> float:
        if self._valid is None:
            meta = self.root / "scene.json"
            fractions = json.loads(meta.read_text()).get("valid_fraction") if meta.exists() else None
            self._valid = dict(enumerate(fractions)) if fractions else {}
        if vid not in self._valid:
            self._valid[vid] = float(self.depth(vid)[1].mean())
        return self._valid[vid]


class DTUScan:
    """One (scan, lighting) of the MVSNet-preprocessed DTU training set::

        Cameras/train/<id:08d>_cam.txt (1/4-resolution intrinsics), Cameras/pair.txt,
        Rectified/<scan>_train/rect_<id+1:03d>_<light>_r5000.png,
        Depths/<scan>_train/depth_map_<id:04d>.pfm and depth_visual_<id:04d>.png (mask > 10)
    """

    def __init__(self, root: Path, scan: str, light: int, interval_scale: float = 1.06):
        self.root = Path(root)
        self.scan = scan
        self.light = light
        self.name = f"{scan}_l{light}"
        self.interval_scale = interval_scale
        pair = self.root / "Cameras" / "pair.txt"
        if not pair.exists():
            raise InputError(f"DTU tree {self.root} has no Cameras/pair.txt")
        self.pairs = read_pair_txt(pair)
        self.image_dir = self.root / "Rectified" / f"{scan}_train"
        self.depth_dir = self.root / "Depths" / f"{scan}_train"
        if not self.depth_dir.is_dir():
            self.depth_dir = self.root / "Depths" / scan
        self._width: int | None = None

    def view_ids(self) -> list[int]:
        return sorted(v for v in self.pairs if (self.image_dir / f"rect_{v + 1:03d}_{self.light}_r5000.png").exists())

    def image(self, vid: int) -> np.ndarray:
        return _read_rgb(self.image_dir / f"rect_{vid + 1:03d}_{self.light}_r5000.png")

    def cam(self, vid: int) -> MVSNetCam:
        cam = read_cam_txt(self.root / "Cameras" / "train" / f"{vid:08d}_cam.txt")
        if self._width is None:
            self._width = self.image(vid).shape[1]
        # MVSNet training cams are for a 1/4-resolution feature map: scale K to the image.
        scale = max(1.0, float(np.round(self._width / (2.0 * cam.K[0, 2]))))
        K = cam.K.copy()
        K[:2] *= scale
        return MVSNetCam(K, cam.cam_from_world, cam.depth_min, cam.depth_interval, cam.depth_num, cam.depth_max)

    def depth_range(self, vid: int) -> tuple[float, float]:
        cam = read_cam_txt(self.root / "Cameras" / "train" / f"{vid:08d}_cam.txt")
        return cam.depth_min, cam.depth_min + 192 * cam.depth_interval * self.interval_scale

    def depth(self, vid: int) -> tuple[np.ndarray, np.ndarray]:
        depth = read_pfm(self.depth_dir / f"depth_map_{vid:04d}.pfm")
        vis = self.depth_dir / f"depth_visual_{vid:04d}.png"
        mask = cv2.imread(str(vis), cv2.IMREAD_GRAYSCALE) > 10 if vis.exists() else depth > 0
        if mask.shape != depth.shape:
            mask = cv2.resize(mask.astype(np.uint8), depth.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        h, w = self.image(vid).shape[:2]
        if depth.shape[0] >= 2 * h and depth.shape[1] >= 2 * w:
            # raw 1200x1600 depth: halve, then centre-crop to the 512x640 rectified images
            depth = cv2.resize(depth, (depth.shape[1] // 2, depth.shape[0] // 2), interpolation=cv2.INTER_NEAREST)
            mask = cv2.resize(mask.astype(np.uint8), depth.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
            top, left = (depth.shape[0] - h) // 2, (depth.shape[1] - w) // 2
            depth, mask = depth[top:top + h, left:left + w], mask[top:top + h, left:left + w]
        elif depth.shape != (h, w):
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
            mask = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        mask = mask & (depth > 0)
        return depth.astype(np.float32), mask

    def valid_fraction(self, vid: int) -> float:
        return 1.0  # DTU masks are object-only; every view is used, as in the official training


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def find_scenes(cfg: DataConfig) -> list:
    """Scene readers for ``cfg`` (clear error when the folder does not look like the dataset)."""
    root = Path(cfg.root)
    if not root.is_dir():
        raise InputError(f"dataset folder {root} not found; for synthetic data run `mvs-recon synth {root}`")
    if cfg.kind == "dtu":
        scans = cfg.scenes or sorted(p.name[:-len("_train")] for p in (root / "Rectified").glob("scan*_train"))
        if not scans:
            raise InputError(f"no Rectified/scan*_train folders under {root} (MVSNet-preprocessed DTU expected)")
        return [DTUScan(root, s, light, cfg.interval_scale) for s in scans for light in cfg.dtu_lights]
    if cfg.kind not in ("synthetic", "blendedmvs"):
        raise InputError(f"unknown dataset kind '{cfg.kind}'; use synthetic, dtu or blendedmvs")
    names = cfg.scenes or sorted(p.name for p in root.iterdir()
                                 if p.is_dir() and ((p / "pair.txt").exists() or (p / "cams" / "pair.txt").exists()))
    if cfg.kind == "synthetic" and not cfg.scenes and any((root / n / "scene.json").exists() for n in names):
        names = [n for n in names if (root / n / "scene.json").exists()]  # skip scenes still being written
    if not names:
        raise InputError(f"no scenes with pair.txt under {root}")
    return [MVSScene(root / n) for n in names]


# --------------------------------------------------------------------------- dataset


class MVSDataset:
    """Indexable set of (scene, reference, candidate sources) samples; ``get(index, epoch)`` builds one."""

    def __init__(self, scenes: list, cfg: DataConfig, train: bool = True, seed: int = 0):
        if any(c % 64 for c in cfg.crop):
            raise InputError(f"crop {cfg.crop} must be multiples of 64 (MVSTER's 4-stage U-Net needs it)")
        if cfg.max_source_rank < 1:
            raise InputError(f"max_source_rank must be >= 1, got {cfg.max_source_rank}")
        self.scenes = scenes
        self.cfg = cfg
        self.train = train
        self.seed = seed
        self.samples: list[tuple[int, int, list[int]]] = []
        for si, scene in enumerate(scenes):
            ids = set(scene.view_ids())
            for ref, srcs in scene.pairs.items():
                srcs = [s for s, _ in srcs[: cfg.max_source_rank] if s in ids]
                if ref in ids and srcs and scene.valid_fraction(ref) >= cfg.min_valid:
                    self.samples.append((si, ref, srcs))
        if not self.samples:
            raise InputError("no usable training samples (every reference lacks sources or valid depth)")

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        return self.get(index, 0)

    def get(self, index: int, epoch: int = 0) -> dict:
        cfg = self.cfg
        rng = np.random.default_rng([self.seed, epoch, index])
        si, ref, srcs = self.samples[index]
        scene = self.scenes[si]
        n_src = cfg.num_views - 1
        if self.train and cfg.random_sources:
            pick = list(rng.permutation(len(srcs))[:n_src])
        else:
            pick = list(range(min(n_src, len(srcs))))
        sources = [srcs[k] for k in pick]
        while len(sources) < n_src:
            sources.append(sources[len(sources) % max(1, len(pick))])
        views = [ref] + sources
        images = [scene.image(v) for v in views]
        cams = [scene.cam(v) for v in views]
        depth, mask = scene.depth(ref)
        dmin, dmax = scene.depth_range(ref)
        H, W = images[0].shape[:2]
        ch, cw = cfg.crop
        scale = 1.0
        if self.train and cfg.resize_range[1] > cfg.resize_range[0]:
            scale = float(rng.uniform(*cfg.resize_range))
        scale = max(scale, ch / H, cw / W)
        Ks = [c.K.astype(np.float64).copy() for c in cams]
        if abs(scale - 1.0) > 1e-6:
            nh, nw = int(round(H * scale)), int(round(W * scale))
            interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
            images = [cv2.resize(im, (nw, nh), interpolation=interp) for im in images]
            depth = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST)
            mask = cv2.resize(mask.astype(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST) > 0
            Ks = [scale_intrinsics(K, nw / W, nh / H) for K in Ks]
            H, W = nh, nw
        if self.train:
            top, left = int(rng.integers(0, H - ch + 1)), int(rng.integers(0, W - cw + 1))
        else:
            top, left = (H - ch) // 2, (W - cw) // 2
        for K in Ks:
            K[0, 2] -= left
            K[1, 2] -= top
        imgs = []
        for im in images:
            im = np.ascontiguousarray(im[top:top + ch, left:left + cw])
            if self.train and cfg.augment.enabled:
                imgs.append(augment_image(im, cfg.augment, rng))
            else:
                imgs.append(im.astype(np.float32) / 255.0)
        depth = depth[top:top + ch, left:left + cw].copy()
        mask = mask[top:top + ch, left:left + cw] & (depth > 0)
        poses = np.stack([c.cam_from_world for c in cams]).astype(np.float64)
        if self.train:
            s = float(np.exp(rng.uniform(np.log(cfg.scale_range[0]), np.log(cfg.scale_range[1]))))
            poses[:, :3, 3] *= s
            depth = depth * s
            dmin, dmax = dmin * s, dmax * s
            if cfg.range_margin > 0:
                inv_lo, inv_hi = 1.0 / dmax, 1.0 / dmin
                span = inv_hi - inv_lo
                inv_hi += span * rng.uniform(0, cfg.range_margin)
                inv_lo = max(inv_lo - span * rng.uniform(0, cfg.range_margin), inv_lo * 0.25)
                dmin, dmax = 1.0 / inv_hi, 1.0 / inv_lo
        mask &= (depth >= dmin) & (depth <= dmax)
        return {
            "images": np.stack(imgs).transpose(0, 3, 1, 2).astype(np.float32),
            "K": np.stack(Ks).astype(np.float32),
            "cam_from_world": poses.astype(np.float32),
            "depth": depth.astype(np.float32),
            "mask": mask,
            "depth_min": np.float32(dmin),
            "depth_max": np.float32(dmax),
            "scene": scene.name, "ref": int(ref), "sources": [int(s) for s in sources],
        }


def collate(samples: list[dict]):
    """Stack samples into a batch of torch tensors (identification fields become lists)."""
    import torch

    out = {}
    for key in samples[0]:
        vals = [s[key] for s in samples]
        if isinstance(vals[0], (np.ndarray, np.floating)):
            out[key] = torch.from_numpy(np.stack(vals))
        else:
            out[key] = vals
    return out

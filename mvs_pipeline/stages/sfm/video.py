"""Video input: pick the frames of a clip that SfM should see, and write them as photos.

Any file OpenCV's FFmpeg backend reads works (mp4, mov, mkv, avi, webm, ...). Rotation metadata (phone
videos shot upright are stored sideways with a rotation tag) is applied: by OpenCV's auto-orientation,
or here when the backend cannot.

1. :func:`analyse_video` reads the clip once and measures per frame (at most ``ANALYSIS_FPS`` frames a
   second): **sharpness**, the variance of the Laplacian of the grey frame (at most ``SHARPNESS_SIZE``
   px), and **image motion** from the previous analysed frame, the median displacement of corners
   tracked with pyramidal Lucas-Kanade (forward-backward checked; phase correlation when too few
   corners track), as a fraction of the frame diagonal.
2. :func:`select_frames` (pure) rejects **blurred** frames, whose sharpness is below ``blur_ratio``
   times the median of the frames within ``blur_window`` on either side (sharpness depends on the
   content, so a frame is judged against its neighbours, not a fixed threshold), and keeps frames
   **spaced by motion**: a frame is kept once the view has moved ``frame_motion`` since the last kept
   one, the spacing widened so that at most ``max_frames`` are kept. A pause adds no frames, a fast
   pan is not undersampled.
3. :func:`extract_frames` reads the clip again and writes the kept frames, upright and downscaled to
   the working resolution, named by time stamp (``clip_00012.345s.jpg``: name order is time order,
   which sequential matching follows). Frames already written are skipped, so a killed run resumes.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import InputError
from ...io.atomic import atomic_path
from ...log import logger, progress

ANALYSIS_FPS = 15.0
"""Frames a second analysed (and so candidates); higher frame rates are subsampled."""
SHARPNESS_SIZE = 640
"""Longest side at which sharpness is measured."""
MOTION_SIZE = 320
"""Longest side at which motion is tracked."""
MOTION_NOISE_PX = 0.05
"""Median displacements below this (px at MOTION_SIZE) are tracking noise of a still camera."""
MIN_FRAMES = 3


@dataclass
class FrameStats:
    """What the analysis measured for one frame."""

    index: int
    """Frame number in the video (0-based, decoding order)."""
    time_s: float
    """Presentation time stamp in seconds."""
    sharpness: float
    """Variance of the Laplacian of the grey frame at SHARPNESS_SIZE."""
    motion: float
    """Image motion from the previous analysed frame, fraction of the frame diagonal (0 for the first)."""


@dataclass
class VideoInfo:
    """A clip as OpenCV reads it: frame size after rotation (width, height), frame rate, frame count
    (as the container says; may be approximate) and the rotation metadata in degrees."""

    path: str
    width: int
    height: int
    fps: float
    frame_count: int
    rotation: int


@dataclass
class Selection:
    """The frames chosen for SfM and why the others were not.

    kept: frame indices, in time order; rejected: {index: reason} for blurred frames; spacing: the
    motion between kept frames used (fraction of the diagonal); total_motion: summed over the clip.
    """

    kept: list[int]
    rejected: dict[int, str]
    spacing: float
    total_motion: float
    not_moved: int = 0
    """Sharp frames skipped because the view had not moved enough since the last kept one."""
    stats: dict[int, FrameStats] = field(default_factory=dict)


# --- reading -------------------------------------------------------------------------------------

_ROTATE = {90: 0, 180: 1, 270: 2}  # cv2.ROTATE_90_CLOCKWISE, ROTATE_180, ROTATE_90_COUNTERCLOCKWISE


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """OpenCV's own warnings (a file it cannot open) are ours to report in one line."""
    import cv2

    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)


def _open(path: Path):
    import cv2

    with _quiet_opencv():
        cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        if cap.isOpened():
            cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
    return cap


def probe(path: Path | str) -> VideoInfo | None:
    """What OpenCV's FFmpeg backend reads of ``path`` (first frame decoded), or None when it is not a
    video it can read. Quick: opens the container and decodes one frame."""
    import cv2

    path = Path(path)
    if not path.is_file():
        return None
    cap = _open(path)
    try:
        if not cap.isOpened():
            return None
        with _quiet_opencv():
            ok, frame = cap.read()
        if not ok or frame is None:
            return None
        rotation = int(round(cap.get(cv2.CAP_PROP_ORIENTATION_META))) % 360
        frame = _upright(frame, rotation, bool(cap.get(cv2.CAP_PROP_ORIENTATION_AUTO)))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        return VideoInfo(str(path), int(frame.shape[1]), int(frame.shape[0]), fps if fps > 0 else 30.0,
                         count, rotation)
    finally:
        cap.release()


def _upright(frame: np.ndarray, rotation: int, auto: bool) -> np.ndarray:
    """The frame as it is meant to be seen: OpenCV has rotated it when ``auto``, else we do."""
    import cv2

    if auto or rotation not in _ROTATE:
        return frame
    return cv2.rotate(frame, _ROTATE[rotation])


def frames(path: Path | str, step: int = 1, upto: int | None = None) -> Iterator[tuple[int, float, np.ndarray]]:
    """(index, time in s, upright BGR frame [H,W,3]) of every ``step``-th frame up to index ``upto``.
    Skipped frames are only grabbed, not converted."""
    import cv2

    cap = _open(Path(path))
    if not cap.isOpened():
        raise InputError(f"cannot open video {path} (OpenCV's FFmpeg backend does not read it)")
    try:
        rotation = int(round(cap.get(cv2.CAP_PROP_ORIENTATION_META))) % 360
        auto = bool(cap.get(cv2.CAP_PROP_ORIENTATION_AUTO))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or 30.0
        index = -1
        while upto is None or index < upto:
            if not cap.grab():
                break
            index += 1
            if index % step:
                continue
            msec = cap.get(cv2.CAP_PROP_POS_MSEC)
            ok, frame = cap.retrieve()
            if not ok or frame is None:
                logger.warning("video: frame %d of %s does not decode; skipped", index, Path(path).name)
                continue
            time_s = msec / 1000.0 if (msec > 0 or index == 0) else index / fps
            yield index, time_s, _upright(frame, rotation, auto)
    finally:
        cap.release()


# --- measuring -------------------------------------------------------------------------------------

def _grey(frame: np.ndarray, max_side: int) -> np.ndarray:
    import cv2

    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
    scale = max_side / max(grey.shape)
    if scale < 1:
        grey = cv2.resize(grey, (max(1, round(grey.shape[1] * scale)), max(1, round(grey.shape[0] * scale))),
                          interpolation=cv2.INTER_AREA)
    return grey


def sharpness(frame: np.ndarray) -> float:
    """Variance of the Laplacian of the grey frame [H,W] or [H,W,3] at most SHARPNESS_SIZE px: high for
    crisp detail, low for blur."""
    import cv2

    return float(cv2.Laplacian(_grey(frame, SHARPNESS_SIZE), cv2.CV_64F).var())


def image_motion(prev: np.ndarray, cur: np.ndarray) -> float:
    """Median displacement (px) between two grey frames [h,w] of the same size: corners of ``prev``
    tracked into ``cur`` (pyramidal Lucas-Kanade, forward-backward error < 1 px), or the global shift
    found by phase correlation when fewer than 12 corners track."""
    import cv2

    pts = cv2.goodFeaturesToTrack(prev, maxCorners=300, qualityLevel=0.01, minDistance=7)
    if pts is not None and len(pts) >= 12:
        params = {"winSize": (21, 21), "maxLevel": 3}
        fwd, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None, **params)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, fwd, None, **params)
        good = (st1[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm(back - pts, axis=2)[:, 0] < 1.0)
        if good.sum() >= 12:
            return float(np.median(np.linalg.norm((fwd - pts)[good, 0], axis=1)))
    window = cv2.createHanningWindow(prev.shape[::-1], cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(prev.astype(np.float32), cur.astype(np.float32), window)
    return float(math.hypot(dx, dy))


def analyse_video(path: Path | str, info: VideoInfo) -> list[FrameStats]:
    """Sharpness and motion of the frames of ``path`` (every frame up to ANALYSIS_FPS a second)."""
    step = max(1, round(info.fps / ANALYSIS_FPS))
    stats: list[FrameStats] = []
    prev = None
    total = info.frame_count or None
    bar = progress(range(total or 0), desc="sfm: analyse video", total=total, unit="frame")
    done = 0
    for index, time_s, frame in frames(path, step):
        small = _grey(frame, MOTION_SIZE)
        motion = 0.0
        if prev is not None and prev.shape == small.shape:
            px = image_motion(prev, small)
            motion = 0.0 if px < MOTION_NOISE_PX else px / math.hypot(*small.shape)
        stats.append(FrameStats(index, round(time_s, 4), sharpness(frame), motion))
        prev = small
        for _ in range(index + 1 - done):
            next(bar, None)
        done = index + 1
    for _ in bar:
        pass
    return stats


# --- choosing --------------------------------------------------------------------------------------

def blurred_frames(stats: list[FrameStats], blur_ratio: float, window: int) -> dict[int, str]:
    """{frame index: reason} of the frames whose sharpness is below ``blur_ratio`` x the median of the
    frames within ``window`` analysed frames on either side (itself excluded).

    >>> s = [FrameStats(i, i / 10, v, 0.01) for i, v in enumerate([100, 110, 20, 105, 95])]
    >>> list(blurred_frames(s, 0.5, 2))
    [2]
    """
    values = np.array([s.sharpness for s in stats], np.float64)
    out: dict[int, str] = {}
    for k, s in enumerate(stats):
        around = np.concatenate([values[max(0, k - window):k], values[k + 1:k + 1 + window]])
        if len(around) == 0:
            continue
        ref = float(np.median(around))
        if s.sharpness < blur_ratio * ref:
            out[s.index] = (f"blurred: sharpness {s.sharpness:.1f} < {blur_ratio:g} x {ref:.1f} "
                            f"(median of the {len(around)} frames around it)")
    return out


def select_frames(stats: list[FrameStats], max_frames: int, frame_motion: float, blur_ratio: float,
                  blur_window: int) -> Selection:
    """Frames for SfM: not blurred, about ``frame_motion`` of accumulated image motion (fraction of the
    diagonal) apart, the spacing widened to ``total / (max_frames - 1)`` so at most ``max_frames`` are kept.

    The targets are the multiples of the spacing along the accumulated motion, from the first frame to
    the last; each gets the sharp frame whose accumulated motion is nearest (the earlier one on a tie:
    a pause maps to its first frame). Blurred frames are never kept; the motion across them counts.

    >>> s = [FrameStats(i, i / 10, 100.0, 0.0 if i == 0 else 0.025) for i in range(11)]
    >>> select_frames(s, max_frames=10, frame_motion=0.05, blur_ratio=0.5, blur_window=3).kept
    [0, 2, 4, 6, 8, 10]
    >>> select_frames(s, max_frames=3, frame_motion=0.05, blur_ratio=0.5, blur_window=3).kept
    [0, 5, 10]
    """
    rejected = blurred_frames(stats, blur_ratio, blur_window)
    cumulative = np.cumsum([s.motion for s in stats]) if stats else np.zeros(0)
    total = float(cumulative[-1]) if len(cumulative) else 0.0
    spacing = max(frame_motion, total / (max_frames - 1))
    sharp = np.array([k for k, s in enumerate(stats) if s.index not in rejected], np.int64)
    kept: list[int] = []
    if len(sharp):
        along = cumulative[sharp]
        # a hair of slack so that float sums of equal steps reach the target they were meant to
        for target in np.arange(int(total / spacing + 1e-9) + 1) * spacing:
            j = int(np.searchsorted(along, target))
            if j == len(along) or (j > 0 and target - along[j - 1] <= along[j] - target + 1e-12):
                j -= 1
            index = stats[int(sharp[j])].index
            if not kept or kept[-1] != index:
                kept.append(index)
    not_moved = len(stats) - len(rejected) - len(kept)
    return Selection(kept, rejected, spacing, total, not_moved, {s.index: s for s in stats})


# --- writing ---------------------------------------------------------------------------------------

def frame_name(stem: str, time_s: float) -> str:
    """Image name of a frame: the video's stem (spaces -> '_') and the time stamp, zero-padded so name
    order is time order.

    >>> frame_name("my clip", 12.3456)
    'my_clip_00012.346s.jpg'
    """
    return f"{'_'.join(stem.split())}_{time_s:09.3f}s.jpg"


def extract_frames(path: Path | str, selection: dict[int, str], dest: Path, max_image_size: int) -> None:
    """Write frame ``index`` of ``path`` as ``dest/selection[index]`` for every selected frame, upright,
    longest side at most ``max_image_size`` (-1: as decoded), JPEG quality 95; existing files are kept."""
    import cv2

    todo = {i: n for i, n in selection.items() if not (dest / n).is_file()}
    if not todo:
        return
    dest.mkdir(parents=True, exist_ok=True)
    bar = progress(range(len(todo)), desc="sfm: extract frames", total=len(todo), unit="frame")
    for index, _, frame in frames(path, 1, upto=max(todo)):
        if index not in todo:
            continue
        h, w = frame.shape[:2]
        scale = min(1.0, max_image_size / max(h, w)) if max_image_size > 0 else 1.0
        if scale < 1:
            frame = cv2.resize(frame, (max(1, round(w * scale)), max(1, round(h * scale))),
                               interpolation=cv2.INTER_AREA)
        target = dest / todo.pop(index)
        with atomic_path(target, suffix=".jpg") as tmp:
            if not cv2.imwrite(str(tmp), frame, [cv2.IMWRITE_JPEG_QUALITY, 95]):
                raise InputError(f"cannot write frame {target}")
        next(bar, None)
    for _ in bar:
        pass
    if todo:
        raise InputError(f"video {path} ended before frame(s) {', '.join(map(str, sorted(todo)[:5]))}; "
                         "it changed since it was analysed: rerun with --overwrite")


def selection_record(info: VideoInfo, sel: Selection, names: dict[int, str]) -> dict[str, Any]:
    """The JSON stored as OUT/sfm/frames.json: the clip, the kept frames with their names, and every
    rejected frame with its reason."""
    return {
        "video": asdict(info),
        "spacing": round(sel.spacing, 6),
        "total_motion": round(sel.total_motion, 6),
        "analysed": len(sel.stats),
        "not_moved": sel.not_moved,
        "frames": [{"index": i, "time_s": sel.stats[i].time_s, "name": names[i],
                    "sharpness": round(sel.stats[i].sharpness, 2)} for i in sel.kept],
        "rejected": [{"index": i, "time_s": sel.stats[i].time_s, "reason": r} for i, r in sorted(sel.rejected.items())],
    }

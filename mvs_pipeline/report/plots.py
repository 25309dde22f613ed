"""Images for the report: colour-mapped maps, thumbnails, PNG/JPEG encoding and the camera plots.

matplotlib runs on the Agg backend (no display). Shape key: N points, C cameras, H height, W width.
"""

from __future__ import annotations

import io

import cv2
import numpy as np

from .render import SceneFrame

INVALID_GREY = np.array([200, 200, 200], dtype=np.uint8)


def encode_png(img: np.ndarray) -> bytes:
    """PNG bytes of an RGB [H,W,3] or grey [H,W] uint8 image."""
    arr = np.ascontiguousarray(img)
    if arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", arr)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def encode_jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    arr = np.ascontiguousarray(img)
    if arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", arr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def read_rgb(path) -> np.ndarray | None:
    """An image file as RGB uint8 [H,W,3] (8-bit or 16-bit, grey or colour); None if unreadable."""
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if arr is None:
        return None
    if arr.dtype == np.uint16:
        arr = (arr / 257).astype(np.uint8)
    elif arr.dtype != np.uint8:
        arr = np.clip(arr, 0, 255).astype(np.uint8)
    if arr.ndim == 2:
        return cv2.cvtColor(arr, cv2.COLOR_GRAY2RGB)
    if arr.shape[2] == 4:
        return cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def resize_width(img: np.ndarray, width: int, nearest: bool = False) -> np.ndarray:
    """Resize [H,W,...] to the given width keeping the aspect ratio (never upsamples more than 4x)."""
    h, w = img.shape[:2]
    if w == width or w == 0:
        return img
    height = max(1, round(h * width / w))
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if width < w else cv2.INTER_LINEAR)
    return cv2.resize(img, (width, height), interpolation=interp)


def _cmap(name: str):
    from matplotlib import colormaps

    return colormaps[name]


def colorize(values: np.ndarray, vmin: float, vmax: float, cmap: str = "turbo",
             valid: np.ndarray | None = None) -> np.ndarray:
    """Colour-map a float map [H,W] over [vmin, vmax] -> RGB uint8 [H,W,3]; invalid pixels grey."""
    values = np.asarray(values, np.float64)
    if valid is None:
        valid = np.isfinite(values)
    span = vmax - vmin if vmax > vmin else 1.0
    norm = np.clip((np.nan_to_num(values) - vmin) / span, 0, 1)
    rgb = (_cmap(cmap)(norm)[..., :3] * 255).astype(np.uint8)
    rgb[~valid] = INVALID_GREY
    return rgb


def css_gradient(cmap: str = "turbo", stops: int = 11) -> str:
    """A CSS ``linear-gradient`` that draws the colour map as a scale bar without an image."""
    cm = _cmap(cmap)
    parts = []
    for i in range(stops):
        r, g, b, _ = cm(i / (stops - 1))
        parts.append(f"rgb({int(r * 255)},{int(g * 255)},{int(b * 255)}) {100 * i / (stops - 1):.0f}%")
    return "linear-gradient(to right, " + ", ".join(parts) + ")"


def robust_range(values: np.ndarray, valid: np.ndarray, lo: float = 2.0, hi: float = 98.0) -> tuple[float, float]:
    v = np.asarray(values)[valid]
    if v.size == 0:
        return 0.0, 1.0
    a, b = np.percentile(v, [lo, hi])
    if b <= a:
        a, b = float(v.min()), float(v.max())
    return float(a), float(b if b > a else a + 1e-6)


def _figure_png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def camera_plots(frame: SceneFrame, centers: np.ndarray, view_dirs: np.ndarray,
                 points: np.ndarray, colors: np.ndarray | None, max_points: int = 30000) -> dict[str, bytes]:
    """Top-down and side PNG plots of camera centres [C,3] (arrows along view_dirs [C,3]) and
    sparse points [N,3] (colors [N,3] uint8), in the scene frame (right, front, up)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    basis = np.stack([frame.right, frame.front, frame.up])  # rows: plot axes
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    col = None if colors is None or len(colors) != len(pts) else np.asarray(colors).reshape(-1, 3) / 255.0
    if len(pts) > max_points:
        idx = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
        pts, col = pts[idx], (None if col is None else col[idx])
    p = (pts - frame.center) @ basis.T
    c = (np.asarray(centers, np.float64).reshape(-1, 3) - frame.center) @ basis.T
    d = np.asarray(view_dirs, np.float64).reshape(-1, 3) @ basis.T
    arrow = 0.12 * (np.ptp(c, axis=0).max() if len(c) > 1 else frame.radius) + 1e-9
    out = {}
    for key, (i, j), (xl, yl) in (("top", (0, 1), ("right", "front (towards cameras)")),
                                  ("side", (1, 2), ("front (towards cameras)", "up"))):
        fig, ax = plt.subplots(figsize=(5.2, 4.2))
        if len(p):
            ax.scatter(p[:, i], p[:, j], s=1.2, c=col if col is not None else "#607080", linewidths=0)
        if len(c):
            ax.scatter(c[:, i], c[:, j], s=16, c="#d62728", marker="o", zorder=3)
            ax.quiver(c[:, i], c[:, j], d[:, i] * arrow, d[:, j] * arrow, angles="xy", scale_units="xy",
                      scale=1, color="#d62728", width=0.004, zorder=3)
        box = np.vstack([np.percentile(p[:, [i, j]], [1, 99], axis=0) if len(p) > 10 else np.zeros((0, 2)),
                         c[:, [i, j]] if len(c) else np.zeros((0, 2))])
        if len(box):
            lo, hi = box.min(0), box.max(0)
            pad = 0.08 * max(float((hi - lo).max()), 1e-6)
            lo, hi = lo - pad, hi + pad
            short = 0.45 * (hi[0] - lo[0]) - (hi[1] - lo[1])
            if short > 0:  # a flat scene would give a sliver of a plot
                lo[1], hi[1] = lo[1] - short / 2, hi[1] + short / 2
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_title(f"{'top-down' if key == 'top' else 'side'}: {len(c)} cameras, {len(points):,} points",
                     fontsize=10)
        ax.grid(True, alpha=0.3)
        out[key] = _figure_png(fig)
    return out


def _nines(t: np.ndarray) -> np.ndarray:
    """A threshold's position on the curve's axis: -log10(1 - t), so 0.9, 0.99, 0.999 are evenly spaced."""
    return -np.log10(np.maximum(1 - np.asarray(t, np.float64), 1e-5))


def confidence_curve_plot(rows: list[dict]) -> bytes:
    """PNG of the share of points kept and the expected precision against the threshold on the calibrated
    point confidence, from rows of ``threshold``, ``kept``, ``expected_precision`` (fusion's summary)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    t = np.array([r["threshold"] for r in rows], np.float64)
    x = _nines(t)
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.plot(x, [100 * r["kept"] for r in rows], "o-", color="#1f77b4", ms=3, label="points kept (%)")
    ax.set_ylabel("points kept (%)", color="#1f77b4")
    ax.set_ylim(0, 102)
    ticks = [v for v in (0.0, 0.9, 0.99, 0.999, 0.9999) if v <= t.max() + 1e-12] or [0.0]
    ax.set_xticks(_nines(np.array(ticks)))
    ax.set_xticklabels([f"{v:g}" for v in ticks])
    ax.set_xlabel("--min-point-confidence (threshold on the calibrated point confidence)")
    ax.grid(True, alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(x, [100 * r["expected_precision"] for r in rows], "s-", color="#d62728", ms=3,
             label="expected precision (%)")
    ax2.set_ylabel("expected precision (%)", color="#d62728")
    ax.set_title("Completeness against precision as the threshold rises", fontsize=10)
    return _figure_png(fig)

"""Fused CPU kernels of the windowed NCC (numba): one pass over the pixels per hypothesis and source.

:func:`~.ncc.ncc_scores_torch` builds the same scores from whole-image tensor operations: about thirty
passes over a [hypotheses, H, W] volume per source (projection, sampling, four products, four box
filters, the normalisation), each one a trip through memory: 4.5 s for 16 hypotheses x 4 sources at
640x480 on two cores (docs/dense.md). Here a band of rows of one hypothesis is one job: row by row, each source is
warped into a ring of ``window`` rows, the window sums are kept as running column sums (float64) and
the sources are aggregated at once, so every value is used while it is in cache (0.3-0.7 s for the
same work). Jobs are independent (one thread writes each band), so the result does not depend on the
thread count.

Arrays are C-contiguous float32 unless said. Shape key: S sources, D hypotheses, H, W.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange

# OpenMP, else numba's own pool, TBB last: an old libtbb (installed with other packages) warns at every start
numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

INVALID = -1.0
"""Score of a hypothesis that a source does not see (a window pixel projects outside it or behind it)."""
EPS = 1e-7
"""Added to both window variances, so a uniform window scores about 0 instead of dividing by 0."""
SEEN = 0.99
"""A score is valid where more than this share of its window's pixels is seen by the source (all of them)."""


@njit(cache=True, nogil=True)
def window_stats(ref: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean [H,W], 1 / sqrt(variance + EPS) [H,W], 1 / pixel count [H,W]) of ref [H,W] over the
    (2 half + 1)^2 window, clipped to the image."""
    H, W = ref.shape
    cs = np.zeros((H + 1, W + 1))
    cq = np.zeros((H + 1, W + 1))
    for y in range(H):
        rs = 0.0
        rq = 0.0
        for x in range(W):
            v = np.float64(ref[y, x])
            rs += v
            rq += v * v
            cs[y + 1, x + 1] = cs[y, x + 1] + rs
            cq[y + 1, x + 1] = cq[y, x + 1] + rq
    mean = np.empty((H, W), np.float32)
    inv_std = np.empty((H, W), np.float32)
    inv_count = np.empty((H, W))
    for y in range(H):
        y0 = max(y - half, 0)
        y1 = min(y + half, H - 1) + 1
        for x in range(W):
            x0 = max(x - half, 0)
            x1 = min(x + half, W - 1) + 1
            n = (y1 - y0) * (x1 - x0)
            s = cs[y1, x1] - cs[y0, x1] - cs[y1, x0] + cs[y0, x0]
            q = cq[y1, x1] - cq[y0, x1] - cq[y1, x0] + cq[y0, x0]
            m = s / n
            mean[y, x] = m
            inv_std[y, x] = 1.0 / math.sqrt(max(q / n - m * m, 0.0) + EPS)
            inv_count[y, x] = 1.0 / n
    return mean, inv_std, inv_count


# No fastmath: with it the freshly compiled kernel and the one loaded from numba's cache differ in the
# last bit (measured), so a Ray worker would not reproduce the run that compiled it (8 % faster with it).
@njit(cache=True, nogil=True)
def _ncc_band(ref: np.ndarray, mu_r: np.ndarray, rs_r: np.ndarray, inv_n: np.ndarray, src: np.ndarray,
              M: np.ndarray, b: np.ndarray, hyp: np.ndarray, half: int, k: int, y_lo: int, y_hi: int,
              x_lo: int, x_hi: int, out: np.ndarray) -> None:
    """Rows y_lo..y_hi-1 of the aggregated NCC out [H,W] at the per-pixel depths hyp [H,W]: per source s
    (src [S,H,W]) the pixel (x, y) at depth d lands at the homogeneous pixel M[s] (x, y, 1) d + b[s];
    the mean of the k best sources per pixel among those that see its window (-1 where none does).
    A pixel with d <= 0 (outside the region worked on) is seen by no source and not scored (-1); only
    the columns x_lo..x_hi-1 are worked (those within ``half`` of a pixel with d > 0), the others are -1."""
    H, W = ref.shape
    S = src.shape[0]
    win = 2 * half + 1
    ring_w = np.zeros((S, win, W), np.float32)  # the warped rows in the window (0 where not seen)
    ring_in = np.zeros((S, win, W), np.float32)  # 1 where the pixel is seen by the source
    col = np.zeros((S, 4, W))  # column sums of the warped value, its square, its product with ref, seen
    pre = np.zeros((4, W + 1))  # their prefix sums along the row
    scores = np.empty((S, W), np.float32)
    best = np.empty(S, np.float32)
    umax = np.float32(W - 1)
    vmax = np.float32(H - 1)
    first = max(y_lo - half, 0)
    for y in range(first, min(y_hi + half, H + half)):
        slot = y % win
        for s in range(S):
            rw = ring_w[s, slot]
            ri = ring_in[s, slot]
            c0, c1, c2, c3 = col[s, 0], col[s, 1], col[s, 2], col[s, 3]
            if y - win >= first:  # the row leaving the window (the same products as when it entered)
                rr = ref[y - win]
                for x in range(x_lo, x_hi):
                    w = np.float64(rw[x])
                    c0[x] -= w
                    c1[x] -= w * w
                    c2[x] -= w * rr[x]
                    c3[x] -= ri[x]
            if y < H:
                m = M[s]
                yf = np.float64(y)
                r0 = m[0, 1] * yf + m[0, 2]
                r1 = m[1, 1] * yf + m[1, 2]
                r2 = m[2, 1] * yf + m[2, 2]
                b0, b1, b2 = b[s, 0], b[s, 1], b[s, 2]
                img = src[s]
                hy = hyp[y]
                for x in range(x_lo, x_hi):
                    xf = np.float64(x)
                    a0 = np.float32(m[0, 0] * xf + r0)
                    a1 = np.float32(m[1, 0] * xf + r1)
                    a2 = np.float32(m[2, 0] * xf + r2)
                    d = hy[x]
                    z = a2 * d + b2
                    w = np.float32(0.0)
                    seen = np.float32(0.0)
                    if d > 0.0 and z > 1e-6:
                        iz = np.float32(1.0) / z
                        u = (a0 * d + b0) * iz
                        v = (a1 * d + b1) * iz
                        if u >= 0.0 and u <= umax and v >= 0.0 and v <= vmax:
                            x0 = int(u)
                            y0 = int(v)
                            fx = u - x0
                            fy = v - y0
                            x1 = min(x0 + 1, W - 1)
                            y1 = min(y0 + 1, H - 1)
                            top = img[y0, x0] + fx * (img[y0, x1] - img[y0, x0])
                            bot = img[y1, x0] + fx * (img[y1, x1] - img[y1, x0])
                            w = top + fy * (bot - top)
                            seen = np.float32(1.0)
                    rw[x] = w
                    ri[x] = seen
                rr = ref[y]
                for x in range(x_lo, x_hi):
                    w = np.float64(rw[x])
                    c0[x] += w
                    c1[x] += w * w
                    c2[x] += w * rr[x]
                    c3[x] += ri[x]
            yo = y - half
            if yo < y_lo:
                continue
            for x in range(x_lo, x_hi):
                pre[0, x + 1] = pre[0, x] + c0[x]
                pre[1, x + 1] = pre[1, x] + c1[x]
                pre[2, x + 1] = pre[2, x] + c2[x]
                pre[3, x + 1] = pre[3, x] + c3[x]
            p0, p1, p2, p3 = pre[0], pre[1], pre[2], pre[3]
            mu_row, rs_row, inv_row, sc, hy_o = mu_r[yo], rs_r[yo], inv_n[yo], scores[s], hyp[yo]
            for x in range(x_lo, x_hi):
                if hy_o[x] <= 0.0:  # outside the worked region: not scored
                    sc[x] = np.float32(INVALID)
                    continue
                lo = max(x - half, x_lo)
                hi = min(x + half, x_hi - 1) + 1
                inv = inv_row[x]
                mu_s = (p0[hi] - p0[lo]) * inv
                var_s = np.float32(max((p1[hi] - p1[lo]) * inv - mu_s * mu_s, 0.0))
                cov = np.float32((p2[hi] - p2[lo]) * inv - mu_s * mu_row[x])
                ncc = cov * rs_row[x] / math.sqrt(var_s + np.float32(EPS))
                sc[x] = ncc if (p3[hi] - p3[lo]) * inv > SEEN else np.float32(INVALID)
        yo = y - half
        if yo < y_lo:
            continue
        out_row = out[yo]
        out_row[:x_lo] = INVALID
        out_row[x_hi:] = INVALID
        hy_o = hyp[yo]
        for x in range(x_lo, x_hi):  # the mean of the k best sources that see the window, summed best first
            if hy_o[x] <= 0.0:
                out_row[x] = INVALID
                continue
            for s in range(S):
                v = scores[s, x]
                i = s
                while i > 0 and best[i - 1] < v:
                    best[i] = best[i - 1]
                    i -= 1
                best[i] = v
            acc = np.float32(0.0)
            n = 0
            for i in range(k):
                if best[i] > INVALID:
                    acc += best[i]
                    n += 1
            out_row[x] = acc / np.float32(n) if n > 0 else np.float32(INVALID)


@njit(parallel=True, cache=True)
def ncc_volume(ref: np.ndarray, mu_r: np.ndarray, rs_r: np.ndarray, inv_n: np.ndarray, src: np.ndarray,
               M: np.ndarray, b: np.ndarray, hyp: np.ndarray, half: int, k: int, bands: int,
               out: np.ndarray) -> None:
    """Aggregated NCC out [D,H,W] of hypotheses hyp [D,H,W] (depths in the reference camera): the mean
    of the k best sources per pixel among those that see its window, -1 where none does.

    ref [H,W] reference gray, mu_r / rs_r / inv_n [H,W] its window statistics (:func:`window_stats`),
    src [S,H,W] source grays, M [S,3,3] (float64) / b [S,3] (float32): the reference pixel (x, y) at
    depth d lands at the homogeneous source pixel M[s] (x, y, 1) d + b[s]. Each hypothesis is cut into
    ``bands`` bands of rows, one job each.
    """
    D, H, W = hyp.shape
    step = -(-H // bands)
    for job in prange(D * bands):
        d = job // bands
        y_lo = (job % bands) * step
        y_hi = min(y_lo + step, H)
        if y_lo < y_hi:
            x_lo, x_hi = _worked_columns(hyp[d], max(y_lo - half, 0), min(y_hi + half, H), half)
            if x_lo >= x_hi:
                out[d, y_lo:y_hi] = INVALID
            else:
                _ncc_band(ref, mu_r, rs_r, inv_n, src, M, b, hyp[d], half, k, y_lo, y_hi, x_lo, x_hi, out[d])


@njit(cache=True, nogil=True)
def _worked_columns(hyp: np.ndarray, y0: int, y1: int, half: int) -> tuple[int, int]:
    """(x_lo, x_hi): the columns within ``half`` of a pixel with hyp > 0 in rows y0..y1-1 of hyp [H,W]
    (x_lo >= x_hi when there is none)."""
    W = hyp.shape[1]
    first, last = W, -1
    for y in range(y0, y1):
        row = hyp[y]
        for x in range(first):
            if row[x] > 0:
                first = x
                break
        for x in range(W - 1, last, -1):
            if row[x] > 0:
                last = x
                break
    return max(first - half, 0), min(last + half + 1, W)

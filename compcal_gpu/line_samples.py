"""The line-centre samples of :func:`compcal_gpu.detect._line_centres`, compiled (Numba).

For each crossing p and each integer column (or row) ``along`` within reach of it, the centre
of the line across that column: the darkness-weighted centroid of the ``2 half + 1`` pixels
across the line around the predicted centre ``c0`` (rounded), refined by iterated
Gaussian-weighted centroids (weights ``exp(-d^2 / (2 sw^2))`` of the distance d from the last
estimate). A window is fixed by (mode, along, c0), and the crossings along one line share most
of their windows (about 2.5 times over), so each distinct window is computed once: a table
indexed by the window's key maps it to its result (entries written by a call are reset before
it returns, so the table is reused without clearing it).

Why compiled: the same arithmetic as whole-array numpy passes (about 30 of them over (N, 11)
arrays) cost about 40 % of a 1080p detection on one core; one pass over the samples in
compiled code, with the Gaussian weights by recurrence (two exponentials a window and
iteration instead of eleven), costs a fraction of it.

Conventions: ``g`` (H, W) float32 image; column mode (the line closer to horizontal): along =
x, across = y; row mode the other way round. Positions are relative to the crossing.
"""
from __future__ import annotations

import math
import threading

import numba
import numpy as np

__all__ = ["line_samples", "power_sums"]

#: window positions this far outside the image are clamped (their windows lie wholly outside it
#: either way: a window's half-width is a few pixels)
WINDOW_MARGIN = 64
_tables = threading.local()


@numba.njit(cache=True, nogil=True)
def _kernel(g, pa, pc, slope, col, r_in, r_out, near_a, slack, smax, half, sw, passes, dark, table, span):
    h, w = g.shape
    n_pts = pa.shape[0]
    n_steps = 2 * smax + 1
    n_off = 2 * half + 1
    rel = np.empty((n_pts, n_steps))
    across = np.zeros((n_pts, n_steps))
    strength = np.zeros((n_pts, n_steps))  # the window's ink (0 where unused or not wholly inside)
    win_pos = np.empty(n_pts * n_steps)
    win_str = np.empty(n_pts * n_steps)
    keys = np.empty(n_pts * n_steps, np.int64)
    vals = np.empty(n_off)
    ink = np.empty(n_off)
    c2 = -0.5 / (sw * sw)
    q = math.exp(2.0 * c2)
    n_win = 0
    for p in range(n_pts):
        cm = col[p]
        n_across = h if cm else w
        n_along = w if cm else h
        start = round(pa[p]) - smax
        for s in range(n_steps):
            a = start + s
            r = a - pa[p]
            rel[p, s] = r
            ar = abs(r)
            if ar < r_in[p] or ar > r_out[p]:
                continue
            skip = False
            for c in range(near_a.shape[1]):
                if abs(r - near_a[p, c]) < slack[p]:  # NaN offsets never skip
                    skip = True
            if skip:
                continue
            centre = pc[p] + slope[p] * r
            c0 = int(round(centre))
            ka = min(max(a, -WINDOW_MARGIN), span - 1 - WINDOW_MARGIN) + WINDOW_MARGIN
            kc = min(max(c0, -WINDOW_MARGIN), span - 1 - WINDOW_MARGIN) + WINDOW_MARGIN
            key = ((1 if cm else 0) * span + kc) * span + ka  # along last: a point's samples are neighbours
            k = table[key]
            if k < 0:
                k = n_win
                table[key] = k
                keys[k] = key
                n_win += 1
                allin = 0 <= a < n_along and 0 <= c0 - half and c0 + half < n_across
                aa = min(max(a, 0), n_along - 1)
                for o in range(n_off):
                    cc = min(max(c0 - half + o, 0), n_across - 1)
                    vals[o] = g[cc, aa] if cm else g[aa, cc]
                base = 0.25 * (vals[0] + vals[1] + vals[n_off - 2] + vals[n_off - 1])
                st = 0.0
                mom = 0.0
                for o in range(n_off):
                    inside = 0 <= a < n_along and 0 <= c0 - half + o < n_across
                    v = (base - vals[o] if dark else vals[o] - base) if inside else 0.0
                    ink[o] = v
                    st += v
                    mom += v * (o - half)
                pos = mom / st if abs(st) > 1e-9 else 0.0
                for _ in range(passes):
                    d = -half - pos
                    wt = math.exp(c2 * d * d)  # weight of the first offset
                    ratio = math.exp(c2 * (2.0 * d + 1.0))  # weight(o + 1) / weight(o)
                    den = 0.0
                    num = 0.0
                    for o in range(n_off):
                        x = ink[o] * wt
                        den += x
                        num += x * (o - half)
                        wt *= ratio
                        ratio *= q
                    if abs(den) > 1e-9:
                        pos = num / den
                win_pos[k] = pos
                win_str[k] = st if allin else 0.0
            across[p, s] = win_pos[k] + (c0 - pc[p])
            strength[p, s] = win_str[k]
    for k in range(n_win):  # leave the table as it was found
        table[keys[k]] = -1
    return rel, across, strength


@numba.njit(cache=True, nogil=True)
def _sums(x, y, wgt, deg):
    n_rows, n = x.shape
    m = np.zeros((n_rows, 2 * deg + 1))
    atb = np.zeros((n_rows, deg + 1))
    used = np.zeros(n_rows, np.int64)
    for r in range(n_rows):
        for s in range(n):
            wk = wgt[r, s]
            if wk == 0.0:
                continue
            used[r] += wk > 0.0
            xs = x[r, s]
            wy = wk * y[r, s]
            for k in range(2 * deg + 1):
                m[r, k] += wk
                if k <= deg:
                    atb[r, k] += wy
                    wy *= xs
                wk *= xs
    return m, atb, used


def power_sums(x, y, wgt, deg):
    """Weighted power sums of rows of samples: ``m`` (P, 2 deg + 1) with ``m[p, k] = sum_s w x^k``,
    ``atb`` (P, deg + 1) with ``atb[p, k] = sum_s w y x^k``, and the count (P,) of positive weights,
    for x, y, wgt (P, S) float64 (the normal equations of a weighted polynomial fit)."""
    return _sums(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                 np.ascontiguousarray(wgt, dtype=np.float64), int(deg))


def line_samples(g, pa, pc, slope, col, r_in, r_out, near_a, slack, smax, half, sw, passes, dark):
    """Line centres at every column (row) ``round(pa) - smax .. round(pa) + smax`` of each crossing.

    Args:
        g: (H, W) float32 image.
        pa, pc: (P,) the crossings' along and across coordinates (px); slope (P,) d across / d along.
        col: (P,) bool, column mode.
        r_in, r_out: (P,) the range of |along - pa| used (px).
        near_a: (P, K) along offsets of the other crossings on the line (NaN: none); samples within
            ``slack`` (P,) of one are skipped.
        smax: steps each side; half: the window's half-width (px); sw: the Gaussian's sigma (px);
        passes: Gaussian iterations; dark: dark lines on light.

    Returns:
        (rel, across, strength), each (P, 2 smax + 1) float64: along offset from the crossing,
        the line's centre across relative to the crossing, and the window's ink (> 0 for a usable
        sample; 0 where the sample is not used or its window is not wholly inside the image).
    """
    h, w = g.shape
    span = max(h, w) + 2 * WINDOW_MARGIN + 1
    table = getattr(_tables, "a", None)
    if table is None or table.size < 2 * span * span:
        table = _tables.a = np.full(2 * span * span, -1, np.int32)
    return _kernel(np.ascontiguousarray(g, dtype=np.float32), np.ascontiguousarray(pa, dtype=np.float64),
                   np.ascontiguousarray(pc, dtype=np.float64), np.ascontiguousarray(slope, dtype=np.float64),
                   np.ascontiguousarray(col, dtype=np.bool_), np.ascontiguousarray(r_in, dtype=np.float64),
                   np.ascontiguousarray(r_out, dtype=np.float64), np.ascontiguousarray(near_a, dtype=np.float64),
                   np.ascontiguousarray(slack, dtype=np.float64), int(smax), int(half), float(sw), int(passes),
                   bool(dark), table, span)

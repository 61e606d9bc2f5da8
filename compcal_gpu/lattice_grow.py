"""The region growing and verification of :func:`compcal_gpu.lattice.label_lattice`, compiled (Numba).

Growth (see :mod:`compcal_gpu.lattice` for the rules): labelled points are taken from a heap by
their distance |i| + |j| from the seed (ties by (i, j)); each predicts its four neighbours, by
extrapolating along its row or column where the point behind it is labelled, else by its local
basis; a prediction takes the single candidate within ``tol`` of the step length; two
candidates too close together, or a candidate wanted by two labels, drop the labels involved.
Verification then drops, until none is left to drop, every label whose row and column
neighbours predict it (from both sides, or two on one side) no closer than ``limit * spacing``
(or not at all), and keeps the labels connected to the seed through edges continuous with the
edges before and after them (length ratio 0.75..1.33, direction cosine > 0.95).

The dropping is monotone (a label's predictions only disappear as others are dropped), so
dropping every failing label at once until none fails gives the same labels as any order.

Why compiled: as Python loops over dictionaries this was about 20 ms of a 1080p detection of
1,100 crossings on one core; compiled, well under 2.

Conventions: ``pts`` (N, 2) float64 candidate positions; labels (i, j) are packed into one
int64 key, ``(i + OFF) * STRIDE + (j + OFF)``.
"""
from __future__ import annotations

import heapq
import math

import numba
import numpy as np
from numba import types
from numba.typed import Dict

__all__ = ["grow"]

OFF = 1 << 20
STRIDE = 1 << 22

key_t, val_t = types.int64, types.int64


@numba.njit(cache=True, nogil=True)
def key_of(i, j):
    return (i + OFF) * STRIDE + (j + OFF)


@numba.njit(cache=True, nogil=True)
def residual_min(pts, point_of, i, j):
    """The smallest distance from label (i, j)'s point to a prediction by its row and column
    neighbours, or inf where there is none."""
    px, py = pts[point_of[key_of(i, j)], 0], pts[point_of[key_of(i, j)], 1]
    best = np.inf
    for ax in range(2):
        di, dj = (1, 0) if ax == 0 else (0, 1)
        ka, kb = key_of(i - di, j - dj), key_of(i + di, j + dj)
        if ka in point_of and kb in point_of:
            a, b = point_of[ka], point_of[kb]
            best = min(best, math.hypot(0.5 * (pts[a, 0] + pts[b, 0]) - px, 0.5 * (pts[a, 1] + pts[b, 1]) - py))
        for s in (1, -1):
            k1, k2 = key_of(i - s * di, j - s * dj), key_of(i - 2 * s * di, j - 2 * s * dj)
            if k1 in point_of and k2 in point_of:
                n1, n2 = point_of[k1], point_of[k2]
                best = min(best, math.hypot(2 * pts[n1, 0] - pts[n2, 0] - px, 2 * pts[n1, 1] - pts[n2, 1] - py))
    return best


@numba.njit(cache=True, nogil=True)
def edge_ok(pts, point_of, ai, aj, bi, bj, di, dj):
    """Is the lattice edge a -> b (direction (di, dj)) continuous with the edges before and after it?"""
    a, b = point_of[key_of(ai, aj)], point_of[key_of(bi, bj)]
    vx, vy = pts[b, 0] - pts[a, 0], pts[b, 1] - pts[a, 1]
    nv = math.hypot(vx, vy)
    for before in (True, False):
        k = key_of(ai - di, aj - dj) if before else key_of(bi + di, bj + dj)
        if k not in point_of:
            continue
        o = point_of[k]
        if before:
            ux, uy = pts[a, 0] - pts[o, 0], pts[a, 1] - pts[o, 1]
        else:
            ux, uy = pts[o, 0] - pts[b, 0], pts[o, 1] - pts[b, 1]
        nu = math.hypot(ux, uy)
        ratio = nv / max(nu, 1e-9)
        cos = (vx * ux + vy * uy) / max(nv * nu, 1e-9)
        if not (0.75 < ratio < 1.33 and cos > 0.95):
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _kernel(pts, starts, items, x0, y0, ncx, ncy, cell, seed, e1x, e1y, e2x, e2y, spacing, tol, limit):
    n = pts.shape[0]
    point_of = Dict.empty(key_t, val_t)  # label key -> point
    bad_labels = Dict.empty(key_t, val_t)
    lab_i = np.zeros(n, np.int64)  # the label of a point, where ``labelled`` says it has one
    lab_j = np.zeros(n, np.int64)
    labelled = np.zeros(n, np.bool_)
    bad_point = np.zeros(n, np.bool_)
    basis = np.empty((n, 4))  # each labelled point's local (e1, e2)
    point_of[key_of(0, 0)] = seed
    labelled[seed] = True
    basis[seed, 0], basis[seed, 1], basis[seed, 2], basis[seed, 3] = e1x, e1y, e2x, e2y
    heap = [(0.0, 0, 0)]
    while len(heap):
        _, i, j = heapq.heappop(heap)
        k = key_of(i, j)
        if k in bad_labels or k not in point_of:
            continue
        p = point_of[k]
        px, py = pts[p, 0], pts[p, 1]
        b1x, b1y, b2x, b2y = basis[p, 0], basis[p, 1], basis[p, 2], basis[p, 3]
        for st in range(4):
            di, dj = ((1, 0), (-1, 0), (0, 1), (0, -1))[st]
            li, lj = i + di, j + dj
            lk = key_of(li, lj)
            if lk in point_of or lk in bad_labels:
                continue
            sx, sy = b1x * di + b2x * dj, b1y * di + b2y * dj
            bk = key_of(i - di, j - dj)
            if bk in point_of:
                back = point_of[bk]
                qx, qy = 2 * px - pts[back, 0], 2 * py - pts[back, 1]
            else:
                qx, qy = px + sx, py + sy
            r = tol * math.hypot(sx, sy)
            reach = 2.0 * r
            # the two nearest usable candidates within 2 r, by (distance, index)
            c0, d0, c1, d1 = -1, np.inf, -1, np.inf
            gx0 = max(int((qx - reach) // cell - x0), 0)
            gx1 = min(int((qx + reach) // cell - x0), ncx - 1)
            gy0 = max(int((qy - reach) // cell - y0), 0)
            gy1 = min(int((qy + reach) // cell - y0), ncy - 1)
            for gx in range(gx0, gx1 + 1):
                for gy in range(gy0, gy1 + 1):
                    c = gx * ncy + gy
                    for t in range(starts[c], starts[c + 1]):
                        q = items[t]
                        if bad_point[q]:
                            continue
                        d = math.hypot(pts[q, 0] - qx, pts[q, 1] - qy)
                        if d > reach:
                            continue
                        if d < d0 or (d == d0 and q < c0):
                            c1, d1 = c0, d0
                            c0, d0 = q, d
                        elif d < d1 or (d == d1 and q < c1):
                            c1, d1 = q, d
            if c0 < 0 or d0 > r:
                continue
            if c1 >= 0 and d1 < 2.0 * d0 + 0.5:
                bad_labels[lk] = 1  # two candidates too close to tell apart
                continue
            if labelled[c0]:
                # wanted by two labels: trust neither
                labelled[c0] = False
                ok_ = key_of(lab_i[c0], lab_j[c0])
                if ok_ in point_of:
                    del point_of[ok_]
                bad_labels[ok_] = 1
                bad_labels[lk] = 1
                bad_point[c0] = True
                continue
            labelled[c0] = True
            lab_i[c0], lab_j[c0] = li, lj
            point_of[lk] = c0
            vx, vy = pts[c0, 0] - px, pts[c0, 1] - py
            if di:
                basis[c0, 0], basis[c0, 1], basis[c0, 2], basis[c0, 3] = vx * di, vy * di, b2x, b2y
            else:
                basis[c0, 0], basis[c0, 1], basis[c0, 2], basis[c0, 3] = b1x, b1y, vx * dj, vy * dj
            heapq.heappush(heap, (float(abs(li) + abs(lj)), li, lj))
    # verification (1): drop every label its neighbours do not predict, until none is left
    while True:
        drop = []
        for k in point_of:
            i, j = k // STRIDE - OFF, k % STRIDE - OFF
            if residual_min(pts, point_of, i, j) > limit * spacing:  # inf: no prediction
                drop.append(k)
        if not len(drop):
            break
        for k in drop:
            del point_of[k]
    # verification (2): the labels connected to the seed through continuous edges
    keep_p = np.empty(n, np.int64)
    keep_i = np.empty(n, np.int64)
    keep_j = np.empty(n, np.int64)
    m = 0
    if key_of(0, 0) not in point_of:
        return keep_p[:0], keep_i[:0], keep_j[:0]
    seen = Dict.empty(key_t, val_t)
    seen[key_of(0, 0)] = 1
    stack = [(0, 0)]
    while len(stack):
        i, j = stack.pop()
        keep_p[m], keep_i[m], keep_j[m] = point_of[key_of(i, j)], i, j
        m += 1
        for st in range(4):
            di, dj = ((1, 0), (-1, 0), (0, 1), (0, -1))[st]
            nk = key_of(i + di, j + dj)
            if nk in point_of and nk not in seen and edge_ok(pts, point_of, i, j, i + di, j + dj, di, dj):
                seen[nk] = 1
                stack.append((i + di, j + dj))
    return keep_p[:m], keep_i[:m], keep_j[:m]


def grow(pts, seed, basis, spacing, tol, limit=0.05):
    """Labels grown from ``seed`` (index into ``pts`` (N, 2), label (0, 0)) with its local
    ``basis`` (e1, e2) (two (2,) vectors), then verified. Returns (points (M,), labels (M, 2))."""
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    if len(pts) >= OFF:  # labels grow a step at a time: |i|, |j| < len(pts), which the keys must hold
        raise ValueError(f"too many candidate points for the lattice labelling: {len(pts)} (at most {OFF - 1})")
    cell = float(spacing)
    gx = np.floor(pts[:, 0] / cell).astype(np.int64)
    gy = np.floor(pts[:, 1] / cell).astype(np.int64)
    x0, y0 = int(gx.min()), int(gy.min())
    ncx, ncy = int(gx.max()) - x0 + 1, int(gy.max()) - y0 + 1
    c = (gx - x0) * ncy + (gy - y0)
    items = np.argsort(c, kind="stable").astype(np.int64)
    starts = np.searchsorted(c[items], np.arange(ncx * ncy + 1)).astype(np.int64)
    (e1x, e1y), (e2x, e2y) = basis
    keep, li, lj = _kernel(pts, starts, items, x0, y0, ncx, ncy, cell, int(seed), float(e1x), float(e1y),
                           float(e2x), float(e2y), float(spacing), float(tol), float(limit))
    return keep, np.column_stack([li, lj])

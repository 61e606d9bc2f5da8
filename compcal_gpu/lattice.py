"""Lattice labelling: integer (i, j) indices for detected grid points.

Growth starts at the point nearest the image centre, index (0, 0), with a local basis (e1 to the
right, e2 downwards) from its nearest neighbours. Each labelled point predicts its four
neighbours: by extrapolating along its row or column where the point behind it is labelled (this
follows barrel and pincushion curvature and perspective), else by the local basis. A prediction
takes the single candidate within ``tol`` of it; a candidate wanted by two labels, or a label with
two candidates close together, is dropped. Finally every labelled point whose second differences
along its row and column are inconsistent is dropped: a point is never mislabelled on purpose.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["label_lattice", "nearest_neighbour_spacing"]


class SpatialHash:
    """Uniform-grid spatial hash for radius queries."""

    def __init__(self, pts, cell):
        self.pts = pts
        self.cell = cell
        self.buckets = {}
        for k, (x, y) in enumerate(pts):
            self.buckets.setdefault((int(x // cell), int(y // cell)), []).append(k)

    def near(self, q, r):
        cx, cy = int(q[0] // self.cell), int(q[1] // self.cell)
        span = int(np.ceil(r / self.cell))
        out = []
        for gx in range(cx - span, cx + span + 1):
            for gy in range(cy - span, cy + span + 1):
                out.extend(self.buckets.get((gx, gy), ()))
        if not out:
            return np.empty(0, int), np.empty(0)
        out = np.asarray(out)
        d = np.hypot(*(self.pts[out] - q).T)
        keep = d <= r
        order = np.argsort(d[keep])
        return out[keep][order], d[keep][order]


def _norm(v) -> float:
    """Length of a 2-vector (math.hypot: numpy's per-call overhead dominates for one vector)."""
    return math.hypot(v[0], v[1])


def _nearest_other_sq_brute(pts, rows=None) -> np.ndarray:
    """Squared distance from the points ``rows`` (all if None) to their nearest other point, by
    comparing with every point (blocks of 512 rows)."""
    rows = np.arange(len(pts)) if rows is None else rows
    best = np.full(len(rows), np.inf)
    for a in range(0, len(rows), 512):
        r = rows[a:a + 512]
        dx = pts[r, None, 0] - pts[None, :, 0]
        dy = pts[r, None, 1] - pts[None, :, 1]
        d2 = dx * dx + dy * dy
        d2[np.arange(len(r)), r] = np.inf
        best[a:a + 512] = d2.min(axis=1)
    return best


def nearest_other_sq(pts) -> np.ndarray:
    """(N,) squared distance from each point (N, 2) to its nearest other one (inf for a lone
    point); exact.

    The points are binned in square cells of side ``c`` (about four points a cell); a point's
    nearest other one within ``c`` is always in its own or the 8 neighbouring cells, so those
    answer every point with a neighbour that close; the rest (and sets too clustered for cells)
    are compared with every point."""
    pts = np.asarray(pts, dtype=np.float64)
    n = len(pts)
    if n < 64:
        return _nearest_other_sq_brute(pts)
    lo = pts.min(axis=0)
    ext = np.maximum(pts.max(axis=0) - lo, 1e-9)
    c = max(2.0 * float(np.sqrt(ext[0] * ext[1] / n)), 1e-9 * float(ext.max()))
    dims = np.minimum((ext // c).astype(np.int64) + 1, 1 << 20)
    cell = np.minimum(((pts - lo) // c).astype(np.int64), dims - 1)
    key = cell[:, 0] * dims[1] + cell[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, n])
    if counts.max() > 32:  # too clustered for cells of this size
        return _nearest_other_sq_brute(pts)
    # the occupied cells as a sorted key table, their points' coordinates padded with inf (cells, M)
    m = int(counts.max())
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n) - np.repeat(starts, counts)
    which = np.empty(n, dtype=np.int64)  # each point's row of the table
    which[order] = np.repeat(np.arange(len(starts)), counts)
    sx = np.full((len(starts), m), np.inf)
    sy = np.full((len(starts), m), np.inf)
    sx[which, rank], sy[which, rank] = pts[:, 0], pts[:, 1]
    ukeys = ks[starts]
    best = np.full(n, np.inf)
    px, py = pts[:, 0, None], pts[:, 1, None]
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx == 0 and dy == 0:
                pos, hit = which, np.ones(n, bool)
            else:
                nx, ny = cell[:, 0] + dx, cell[:, 1] + dy
                nk = nx * dims[1] + ny
                pos = np.minimum(np.searchsorted(ukeys, nk), len(ukeys) - 1)
                hit = (nx >= 0) & (nx < dims[0]) & (ny >= 0) & (ny < dims[1]) & (ukeys[pos] == nk)
            ex, ey = sx[pos] - px, sy[pos] - py
            d2 = ex * ex + ey * ey
            if dx == 0 and dy == 0:
                d2[np.arange(n), rank] = np.inf  # the point itself
            best = np.minimum(best, np.where(hit, d2.min(axis=1), np.inf))
    far = np.flatnonzero(best > c * c)
    if len(far):
        best[far] = _nearest_other_sq_brute(pts, far)
    return best


def nearest_neighbour_spacing(pts) -> float:
    """Median distance from each point to its nearest other point."""
    if len(pts) < 2:
        raise ValueError("need at least 2 points to estimate the spacing")
    return float(np.sqrt(np.median(nearest_other_sq(pts))))  # the root of the minima only


def _seed_basis(pts, grid, seed, spacing):
    """e1 (rightwards) and e2 (downwards) from the seed's neighbours, or None. Each direction must
    be confirmed by a neighbour on the opposite side (clutter rarely is)."""
    idx, _ = grid.near(pts[seed], 1.8 * spacing)
    vecs = pts[idx[1:13]] - pts[seed]
    if len(vecs) < 4:
        return None
    pairs = []
    for a in range(len(vecs)):
        for b in range(a + 1, len(vecs)):
            s = vecs[a] + vecs[b]
            la, lb = _norm(vecs[a]), _norm(vecs[b])
            if _norm(s) < 0.15 * min(la, lb) and 0.75 < la / lb < 1.33:
                pairs.append(0.5 * (vecs[a] - vecs[b]))
    if len(pairs) < 2:
        return None
    pairs.sort(key=_norm)
    e1 = e2 = None
    base = pairs[0]
    for v in pairs[1:]:
        cross = abs(base[0] * v[1] - base[1] * v[0]) / (_norm(base) * _norm(v))
        if cross > 0.85 and _norm(v) < 1.6 * _norm(base):  # not the diagonal (cross 0.71)
            e1, e2 = base, v
            break
    if e1 is None:
        return None
    # Lagrange-Gauss reduction: the shortest basis, never a diagonal of the lattice
    for _ in range(8):
        if _norm(e2) < _norm(e1):
            e1, e2 = e2, e1
        m = np.round(float(e1 @ e2) / float(e1 @ e1))
        if m == 0:
            break
        e2 = e2 - m * e1
    # a basis of diagonals spans only half the lattice (its seed's four neighbours were missing):
    # if points sit at the half-diagonal positions, the true basis is the half-diagonals
    for h1, h2 in ((0.5 * (e1 + e2), 0.5 * (e1 - e2)),):
        hits = 0
        for hv in (h1, -h1, h2, -h2):
            near, dist = grid.near(pts[seed] + hv, 0.2 * _norm(hv))
            hits += int(len(near) > 0)
        if hits >= 2:
            e1, e2 = h1, h2
            break
    if abs(e1[0]) / _norm(e1) < abs(e2[0]) / _norm(e2):
        e1, e2 = e2, e1
    e1 = e1 if e1[0] > 0 else -e1
    e2 = e2 if e2[1] > 0 else -e2
    return e1, e2


def label_lattice(points, image_size=None, tol=0.3, seed_point=None, spacing=None):
    """Label ``points`` (K, 2) with lattice indices.

    Args:
        points: (K, 2) candidate positions (px).
        image_size: (width, height); the seed is the candidate nearest its centre.
        tol: acceptance radius around a prediction, as a fraction of the local spacing.
        seed_point: (2,) position to seed from instead of the image centre.
        spacing: the points' :func:`nearest_neighbour_spacing`, if the caller has it already.

    Returns:
        ``(keep, indices)``: indices into ``points`` (M,) and their (i, j) (M, 2) int, i growing
        to the right and j downwards in the image, (0, 0) at the seed.

    Raises:
        ValueError: fewer than 5 points, or no lattice around the seed.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 5:
        raise ValueError(f"need at least 5 candidate points of shape (K, 2), got {pts.shape}")
    spacing = nearest_neighbour_spacing(pts) if spacing is None else float(spacing)
    grid = SpatialHash(pts, spacing)
    if seed_point is None:
        seed_point = (0.5 * (pts.min(0) + pts.max(0)) if image_size is None
                      else np.array([(image_size[0] - 1) / 2.0, (image_size[1] - 1) / 2.0]))
    order = np.argsort(np.hypot(*(pts - np.asarray(seed_point, dtype=np.float64)).T))
    best = None
    tried = 0
    for seed in order[:12]:
        basis = _seed_basis(pts, grid, seed, spacing)
        if basis is None:
            continue
        tried += 1
        keep, idx = _grow(pts, int(seed), basis, spacing, tol)
        if best is None or len(keep) > len(best[0]):
            best = (keep, idx)
        if len(keep) >= 0.5 * len(pts) or tried >= 3:
            break
    if best is None:
        raise ValueError("no lattice found around the image centre (neighbours not in two directions)")
    keep, idx = best
    if not len(keep):
        raise ValueError("no lattice found: no labelled point is confirmed by its neighbours")
    order = np.lexsort((idx[:, 0], idx[:, 1]))
    return keep[order], idx[order]


def _grow(pts, seed, basis, spacing, tol):
    """Region growing from ``seed`` with local ``basis``; returns verified (keep (M,), labels
    (M, 2)) int64 arrays (compiled: :func:`compcal_gpu.lattice_grow.grow`)."""
    from .lattice_grow import grow  # Numba, compiled on first use

    return grow(pts, seed, basis, spacing, tol)

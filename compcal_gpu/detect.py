"""Grid target detection: observed points with integer lattice indices.

- ``lines`` (the paper's target): adaptive threshold, a junction response (a box filter of the
  line mask counts about twice the ink at a crossing), connected-component labelling (the paper's
  centroids, kept as ``centroids``), lattice labelling, then sub-pixel refinement: each line of a
  crossing is located column by column (or row by row) on the pixel grid by iterated
  Gaussian-weighted centroids of its darkness, over nearly two cells on both sides of the
  crossing (skipping the other crossings on the line), fitted with a cubic; the two fits are
  intersected, and the fits' covariance gives each crossing a standard error (``stderr``).
  Crossings the candidate stage missed (cut by the border, beside an occlusion) are predicted
  from a model fitted to the others and refined the same way. Crossings far less certain than
  the rest (a line's centres on one side only, extrapolated) are dropped.
- ``chessboard`` (:mod:`compcal_gpu.chessboard`): with the board's count of inner corners,
  OpenCV's ``findChessboardCornersSB`` (accuracy flag), falling back to the classic detector,
  finds and orders the corners; without a count, or where OpenCV finds no whole board (one
  larger than the photo, partly hidden), our own detector: saddle points of the smoothed image,
  kept where nearly point-symmetric (X-junctions, not edges, blobs, texture or the board's outer
  L-shaped corners), lattice-labelled and completed by prediction. Each corner is refined to the
  centre of point symmetry of the image around it (:mod:`compcal_gpu.corners`).
- ``dots``: blob centres by intensity-weighted centroids, lattice-labelled. A blob's centroid is
  not the image of the dot's centre under perspective and lens distortion; that bias needs the
  model, so :func:`compcal_gpu.calibrate.calibrate_image` removes it (see ``dot_centre_bias``).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from .lattice import SpatialHash, label_lattice, nearest_neighbour_spacing, nearest_other_sq
from .models import MODELS

__all__ = ["Detection", "DetectionError", "detect", "TARGETS"]

TARGETS = ("lines", "chessboard", "dots")
HALO = 2.0  # across-line window beyond half the line width, px
INNER_PAD = 2.0  # columns (rows) skipped at a crossing: 0.75 line widths plus this, px
PASSES_W = 3  # iterations of the weighted centroid
TWO_PASS = True  # refine again from the refined positions (windows centred on the lines)
FIRST_ALONG = 1.9  # the first pass only centres the windows and directions: one cell each side
FIRST_PASSES = 1  # and one weighted-centroid iteration
COMPLETE_ROUNDS = 4  # rings of crossings added by prediction (corners of strong distortion)
COMPLETE_MARGIN = 2.0  # px from the border for a crossing found by prediction
COMPLETE_SCATTER = 4.0  # a predicted crossing's line fits may scatter this many times the typical
COMPLETE_REFIT = 0.02  # a completion round that added fewer than this share of points keeps its fit
COMPLETE_FIT_POINTS = 100  # with four times as many, the completion's model is fitted to a quarter
ALONG = 3.8  # along-line fit range, in half-spacings (nearly two cells each side)
SKIP_SLACK = 0.1  # samples skipped around the neighbouring crossings: r_in plus this many spacings
DEG = 3  # degree of the polynomial fitted to a line's centres
SE_K = 5.0  # a crossing whose standard error exceeds SE_K times the median and SE_FLOOR is dropped
SE_FLOOR = 0.03  # px
#: where no grid is found in the line mask, a second try thresholds a smoothed image, at least
#: this many times its noise (:func:`_noise_sigma`): a grid on a small part of the photo, where
#: 0.15 of the local contrast's spread is the noise's own size and the mask is mostly speckle, or
#: a dim and noisy photo
LINE_NOISE_K = 2.5
SPECKLE_AREA = 12  # px; smaller pieces of such a mask are dropped
LINES_RETRY = 12  # crossings; fewer from the line mask and the smoothed image's is tried too
LINE_SMOOTH = 1.0  # px, the Gaussian smoothing of the image such a mask is thresholded from
DOT_SMOOTH = 1.0  # Gaussian sigma (px) of the image the dot mask is thresholded from
DOT_MIN_AREA = 12  # px; smaller components are speckle, left out of the typical dot size


class DetectionError(ValueError):
    """No grid (or too little of one) was found."""


@dataclass
class Detection:
    """Detected grid points.

    Attributes:
        points: (N, 2) float64 sub-pixel positions (px).
        indices: (N, 2) int lattice indices (i right, j down; (0, 0) nearest the image centre).
        target: the target kind.
        image_size: (width, height).
        centroids: (N, 2) the paper-style connected-component centroids of the same points
            (lines only; NaN otherwise), for comparison.
        candidates: (K, 2) all candidate positions before labelling.
        spacing: median neighbour distance of the candidates (px).
        polarity: ``"dark"`` (dark target on light) or ``"light"``.
        radius: dots only: the blobs' median radius from their weighted second moments, px (for the ellipse-centre
            bias correction in :func:`compcal_gpu.calibrate.calibrate_image`).
        labeller: what labelled the points: ``"compcal"`` (our lattice labelling),
            ``"cv2.findCirclesGrid"``, ``"cv2.findChessboardCornersSB"`` or the classic detector;
            chessboards add ``"+symmetry"`` (``"compcal+symmetry"``: our own corner detector).
        stderr: lines only: (N,) each point's standard error from its two line fits (px): the
            fits' residual scatter carried to the crossing through their covariance, so it grows
            where a line's centres lie on one side only and the fit is extrapolated.
    """

    points: np.ndarray
    indices: np.ndarray
    target: str
    image_size: tuple
    centroids: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    candidates: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    spacing: float = float("nan")
    polarity: str = "dark"
    radius: float = float("nan")  # dots: median radius of the blobs from their second moments, px
    labeller: str = "compcal"  # what gave the lattice indices
    stderr: np.ndarray = field(default_factory=lambda: np.empty(0))  # lines: (N,) px, see _refine_lines


def grey_levels(a, dtype=None) -> np.ndarray:
    """``a`` as float32 grey levels 0..255 (any shape): uint8 as it is, other integers scaled by
    their type's maximum, floats (any range: 0..1, 0..255, HDR) by the 99.9th percentile of their
    finite values, NaN and inf set to 0. ``dtype``: the type ``a`` was stored as, if it has been
    converted since (say, averaged over channels)."""
    dt = np.dtype(dtype if dtype is not None else np.asarray(a).dtype)
    a = np.asarray(a).astype(np.float32)
    if np.issubdtype(dt, np.integer) and dt != np.uint8:
        a *= 255.0 / float(np.iinfo(dt).max)
    elif np.issubdtype(dt, np.floating):
        finite = np.isfinite(a)
        if not finite.all():
            a = np.where(finite, a, 0.0).astype(np.float32)
        hi = float(np.percentile(a[finite], 99.9)) if finite.any() else 0.0
        if hi > 0:
            a *= 255.0 / hi
    return a


def _gray(image):
    import cv2

    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3:
        a = cv2.cvtColor(a[:, :, :3], cv2.COLOR_BGR2GRAY) if a.dtype == np.uint8 else a[:, :, :3].mean(axis=2)
    if a.ndim != 2:
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {np.shape(image)}")
    if a.shape[0] < 16 or a.shape[1] < 16:
        raise ValueError(f"image too small for a grid: {a.shape[1]}x{a.shape[0]}")
    # the thresholds work in grey levels
    return grey_levels(a, np.asarray(image).dtype)


def detect(image, target="lines", *, grid=None, min_points=6) -> Detection:
    """Detect a grid target.

    Args:
        image: (H, W) or (H, W, C) image: uint8, uint16 (scaled to 0..255) or float in any range
            (its 99.9th percentile taken as white).
        target: ``"lines"``, ``"chessboard"`` or ``"dots"``.
        grid: (cols, rows) of inner corners for ``"chessboard"`` (None: any count, and boards
            running off the photo, by our own detector, which OpenCV's falls back to when it
            finds no whole board of that count); for ``"dots"``, the
            dot grid's (cols, rows) lets ``cv2.findCirclesGrid`` label a whole symmetric grid
            (our own labelling otherwise, or when it fails); ignored for ``"lines"``.
        min_points: fewer labelled points than this raises :class:`DetectionError`.

    Raises:
        ValueError: bad arguments; DetectionError: no grid found.
    """
    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    g = _gray(image)
    if target == "chessboard":
        from .chessboard import detect_chessboard  # (it builds on this module's Detection)

        det = detect_chessboard(g, grid)
    elif target == "lines":
        det = _lines(g)
    else:
        det = _dots(g, grid)
    if len(det.points) < min_points:
        raise DetectionError(f"only {len(det.points)} grid point(s) found (need {min_points})")
    return det


# -- line grids ------------------------------------------------------------------------------
#: each thread's scratch images of the line-grid stages (see :func:`_scratch`)
_scratch_images = threading.local()


def _scratch(name, shape, dtype):
    """A thread's reusable scratch array (contents undefined). The line-grid stages' whole-image
    temporaries (about 8 MB each at 1080p) allocated afresh cost page faults on every call
    (about 10 ms a detection on the dev VM); these stay mapped. Only the current detection reads
    them."""
    a = getattr(_scratch_images, name, None)
    if a is None or a.shape != tuple(shape) or a.dtype != np.dtype(dtype):
        a = np.empty(shape, dtype)
        setattr(_scratch_images, name, a)
    return a


def _noise_sigma(g) -> float:
    """The image noise's standard deviation, from the median absolute difference of horizontal
    neighbours (a line grid's edges are a minority of the pixels; flat paper and background the
    rest): median |g(x + 1) - g(x)| / (0.6745 sqrt 2), on every fourth row."""
    rows = g[::4]
    return float(np.median(np.abs(rows[:, 1:] - rows[:, :-1]))) / (0.6745 * np.sqrt(2.0))


def _line_mask(g, smooth=False):
    """(mask (H, W) uint8 0/1 of the lines' pixels, polarity). ``smooth``: thresholded from the
    image smoothed by LINE_SMOOTH px, at least LINE_NOISE_K times the noise left in it, with its
    speckle dropped (for :func:`_lines`' second try)."""
    import cv2

    h, w = g.shape
    block = max(15, (min(h, w) // 16) | 1)
    if smooth:
        g = cv2.GaussianBlur(g, (0, 0), LINE_SMOOTH)
    diff = cv2.blur(g, (block, block), dst=_scratch("diff", g.shape, np.float32))
    cv2.subtract(g, diff, dst=diff)  # the image less its local mean
    c = max(3.0, 0.15 * float(cv2.meanStdDev(diff)[1][0, 0]))
    if smooth:
        c = max(c, LINE_NOISE_K * _noise_sigma(g))
    dark = np.less(diff, -c, out=_scratch("dark", g.shape, bool)).view(np.uint8)  # 0 or 1
    light = np.greater(diff, c, out=_scratch("light", g.shape, bool)).view(np.uint8)
    # the lines' side is the one with the long tail: the ink lies far from the local mean, the
    # paper between the lines just above it. (Counting the pixels beyond c on each side, the
    # sparser side, fails on faint photos: with 15 grey levels of contrast and noise of 1 the
    # paper's side is the sparser.)
    lo, hi = np.percentile(diff[::4, ::4], (0.5, 99.5))
    mask, polarity = (dark, "dark") if -lo >= hi else (light, "light")
    if smooth:  # what speckle is left
        n, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(mask, 8, cv2.CV_32S, cv2.CCL_GRANA)
        big = (stats[:, cv2.CC_STAT_AREA] >= SPECKLE_AREA).astype(np.uint8)
        big[0] = 0
        mask = big[labels]
    return mask, polarity


def _line_width(mask):
    import cv2

    dt = cv2.distanceTransform(mask, cv2.DIST_L2, 5, dst=_scratch("dt", mask.shape, np.float32))
    top = cv2.dilate(dt, np.ones((3, 3), np.uint8), dst=_scratch("dt_max", mask.shape, np.float32))
    ridge = np.greater_equal(dt, top, out=_scratch("ridge", mask.shape, bool))
    ridge &= mask.view(bool)  # (dt > 0 exactly on the mask)
    vals = dt[ridge]
    if vals.size == 0:
        raise DetectionError("no lines found")
    return float(max(1.0, 2.0 * np.median(vals)))


def _junctions(mask, lw):
    """Candidate crossings (K, 2): centroids of the plateaus where the box-filtered ink fraction
    is well above its value on a line. A k x k box centred anywhere within about (k - lw) / 2 of
    a crossing holds both lines' ink (about 2 - lw / k times a line's), so each crossing gives a
    plateau whose centroid is the paper's (biased) crossing estimate."""
    import cv2

    k = int(max(5, round(3.0 * lw))) | 1
    # the ink pixels in each k x k box: exact integers, in 16 bits while k * k < 2^16 (k <= 255,
    # lines up to about 85 px wide)
    wide = k * k >= 65536
    cnt = cv2.boxFilter(mask, cv2.CV_32S if wide else cv2.CV_16U, (k, k), normalize=False,
                        dst=_scratch("count", mask.shape, np.int32 if wide else np.uint16))
    hist = np.bincount(cnt[mask.view(bool)], minlength=k * k + 1).astype(np.int64)  # the responses on ink
    if not hist.sum():
        raise DetectionError("no line crossings found")
    line_only = min(_hist_median(hist), lw * k)  # a line's response, in pixels of ink
    # the threshold between the line and the crossing levels: Otsu on the ink pixels' responses
    # (two populations; exact, the responses being integers), kept within sane bounds of the line
    # level
    levels = np.arange(len(hist), dtype=np.float64)
    h2 = np.where(levels > 0.5 * line_only, hist, 0)
    w0 = np.cumsum(h2)
    w1 = w0[-1] - w0
    s0 = np.cumsum(h2 * levels)
    m0 = s0 / np.maximum(w0, 1)
    m1 = (s0[-1] - s0) / np.maximum(w1, 1)
    otsu = float(np.argmax(w0 * w1 * (m0 - m1) ** 2))  # the last level of the lower class
    thr = float(np.clip(otsu, 1.2 * line_only, 1.8 * line_only))
    strong = np.greater(cnt, thr, out=_scratch("strong", mask.shape, bool)).view(np.uint8)
    cv2.morphologyEx(strong, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8), dst=strong)
    # (Grana's block-based labelling: the same labels, stats and centroids as the default, in about
    # half the time on one thread)
    n, _, stats, cents = cv2.connectedComponentsWithStatsWithAlgorithm(
        strong, 8, cv2.CV_32S, cv2.CCL_GRANA, labels=_scratch("labels", mask.shape, np.int32))
    if n <= 1:
        raise DetectionError("no line crossings found")
    area = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
    keep = area >= max(2.0, 0.25 * np.median(area))
    cand, wgt = cents[1:][keep].astype(np.float64), area[keep]
    # fragments of one plateau (noise): merge centroids closer than k / 2, weighted by area, the
    # heaviest first; a centroid with no other that close (nearly all) stays as it is
    order = np.argsort(-wgt, kind="stable")
    alone = np.sqrt(nearest_other_sq(cand)) >= 0.5 * k
    out = (cand * wgt[:, None]) / wgt[:, None]  # (what the merge gives a lone centroid, to the bit)
    keep = alone.copy()
    used = alone.copy()
    buckets = SpatialHash(cand, 0.5 * k) if not alone.all() else None
    for c in order[~alone[order]]:
        if used[c]:
            continue
        near, dist = buckets.near(cand[c], 0.5 * k)
        close = near[(dist < 0.5 * k) & ~used[near]]
        used[close] = True
        out[c] = (cand[close] * wgt[close, None]).sum(0) / wgt[close].sum()
        keep[c] = True
    return out[order[keep[order]]].reshape(-1, 2)


def _hist_median(hist):
    """``np.median`` of the values whose histogram over 0, 1, 2, ... is ``hist`` (integer counts)."""
    n = int(hist.sum())
    cum = np.cumsum(hist)
    lo, hi = np.searchsorted(cum, [(n - 1) // 2 + 1, n // 2 + 1])
    return 0.5 * (float(lo) + float(hi))


def _lattice_lookup(indices, pad, rows=None):
    """``at(off)``: for each point (N,), or each of the points ``rows``, the index of the point at
    its lattice index plus ``off`` (up to ``pad`` steps on each axis), -1 where there is none."""
    idx = np.asarray(indices, dtype=np.int64)
    lo = idx.min(axis=0) - pad
    table = np.full(tuple(idx.max(axis=0) - lo + pad + 1), -1, dtype=np.int64)  # lattice -> point
    table[idx[:, 0] - lo[0], idx[:, 1] - lo[1]] = np.arange(len(idx))
    mine = idx if rows is None else idx[rows]

    def at(off):
        return table[mine[:, 0] - lo[0] + off[0], mine[:, 1] - lo[1] + off[1]]

    return at


def _neighbour_dirs(points, indices, rows=None):
    """Unit directions of the two lattice lines through each point (or each of the points
    ``rows``), and the half-distances to the neighbours along them; NaN where no direction can
    be had. The direction comes from the point's own neighbours along the line where they exist,
    else from the parallel line segment of a labelled neighbour row or column (a neighbour may be
    occluded or off the image)."""
    n = len(points) if rows is None else len(rows)
    dirs = np.full((n, 2, 2), np.nan)
    reach = np.full((n, 2), np.nan)
    if n == 0:
        return dirs, reach
    at = _lattice_lookup(indices, 1, rows)
    for a, (di, dj) in enumerate(((1, 0), (0, 1))):
        oi, oj = dj, di  # the other lattice direction
        pairs = [((di, dj), (-di, -dj), 0.25), ((di, dj), (0, 0), 0.5), ((0, 0), (-di, -dj), 0.5)]
        for s in (1, -1):
            ri, rj = s * oi, s * oj
            pairs += [((ri + di, rj + dj), (ri, rj), 0.5), ((ri, rj), (ri - di, rj - dj), 0.5)]
        todo = np.ones(n, bool)
        for f, b, scale in pairs:
            kf, kb = at(f), at(b)
            sel = todo & (kf >= 0) & (kb >= 0)
            v = points[kf[sel]] - points[kb[sel]]
            length = np.hypot(v[:, 0], v[:, 1])
            dirs[sel, a] = v / length[:, None]
            reach[sel, a] = scale * length
            todo &= ~sel
    return dirs, reach


def _crossings_along(points, indices, dirs, reach, rows=None):
    """Offsets (N, 2, 4, 2) from each point (or each of the points ``rows``, whose ``dirs`` and
    ``reach`` these are) to the crossings k = -2, -1, 1, 2 steps along each of its two lattice
    lines: the labelled points where they exist, else ``k * 2 * reach * dir`` (NaN where the
    direction is). The line fits skip the samples near them."""
    mine = points if rows is None else points[rows]
    n = len(mine)
    out = np.full((n, 2, 4, 2), np.nan)
    if n == 0:
        return out
    at = _lattice_lookup(indices, 2, rows)
    for a, step in enumerate(((1, 0), (0, 1))):
        for c, k in enumerate((-2, -1, 1, 2)):
            j = at((k * step[0], k * step[1]))
            guess = k * 2.0 * reach[:, a, None] * dirs[:, a]
            # dirs[:, a] points from the step -1 side to the step +1 side, so k * dir extrapolates
            out[:, a, c] = np.where((j >= 0)[:, None], points[np.maximum(j, 0)] - mine, guess)
    return out


def _line_centres(g, p, t, reach, lw, polarity, near=None, along=ALONG, passes=PASSES_W):
    """Centres of one line through each point, on the pixel grid (no interpolation).

    For a line closer to horizontal, each pixel column near the point gives the darkness-weighted
    centroid of the rows across the line (exact for a pixel-integrated straight line); for a line
    closer to vertical, each row gives it over columns. Columns or rows within the crossing, and
    near the other crossings on the line (``near`` (P, K, 2) offsets), are skipped; the windows
    themselves are :func:`compcal_gpu.line_samples.line_samples`. Returns (along (P, S), across
    (P, S), weight (P, S), column_mode (P,)) in coordinates relative to the point:
    ``across = f(along)``.
    """
    col = np.abs(t[:, 0]) >= np.abs(t[:, 1])
    # along/across axes per point: (x, y) for column mode, (y, x) for row mode
    pa = np.where(col, p[:, 0], p[:, 1])
    pc = np.where(col, p[:, 1], p[:, 0])
    slope = np.where(col, t[:, 1] / np.where(col, t[:, 0], 1.0), t[:, 0] / np.where(col, 1.0, t[:, 1]))
    r_in = np.full(len(p), np.ceil(0.75 * lw + INNER_PAD))
    proj = np.where(col, np.abs(t[:, 0]), np.abs(t[:, 1]))
    r_out = np.maximum(np.floor(along * reach * proj), r_in + 3)
    smax = int(r_out.max())
    if near is None:
        near_a = np.empty((len(p), 0))
    else:
        near_a = np.where(col[:, None], near[:, :, 0], near[:, :, 1])  # (P, K) along offsets
    slack = r_in + SKIP_SLACK * 2.0 * reach * proj
    half = int(np.ceil(0.5 * lw + HALO))
    # iterated Gaussian-weighted centroid: less noise than the plain one, and unbiased for a
    # symmetric profile at its fixed point (the weights are wide enough to sum smoothly)
    sw = max(1.2, 0.45 * lw)
    from .line_samples import line_samples  # Numba, compiled on first use

    rel, across, strength = line_samples(g, pa, pc, slope, col, r_in, r_out, near_a, slack, smax, half, sw, passes,
                                         polarity == "dark")
    ok = strength > 0
    med = np.median(strength[ok]) if ok.any() else 1.0
    wgt = (strength > 0.4 * med).astype(np.float64)
    return rel, across, wgt, col


def _fit_poly(x, y, wgt):
    """Weighted least squares ``y = q0 + q1 x + ... + qD x^D`` (D = DEG) per row: coefficients
    (P, D + 1), their unscaled covariance ``(A^T W A)^-1`` (P, D + 1, D + 1) and a validity mask."""
    # the normal equations from weighted power sums: (A^T W A)_ij = sum w x^(i+j) (a Hankel
    # matrix), (A^T W y)_i = sum w y x^i
    from .line_samples import power_sums

    m, atb, used = power_sums(x, y, wgt, DEG)
    ata = m[..., np.add.outer(np.arange(DEG + 1), np.arange(DEG + 1))]
    good = used >= 2 * (DEG + 1)
    ata[~good] = np.eye(DEG + 1)
    cov = np.linalg.inv(ata + 1e-9 * np.eye(DEG + 1))
    return np.einsum("pij,pj->pi", cov, atb), cov, good


def _polyval(q, x):
    """(P, S) values at x (P, S) of the polynomials with coefficients q (P, D + 1), lowest first
    (Horner)."""
    v = np.repeat(q[:, DEG, None], x.shape[-1], axis=-1)
    for k in range(DEG - 1, -1, -1):
        v *= x
        v += q[:, k, None]
    return v


def _powers(x):
    """(..., DEG + 1) powers 0..DEG of x."""
    out = np.empty(np.shape(x) + (DEG + 1,))
    out[..., 0] = 1.0
    for k in range(1, DEG + 1):
        out[..., k] = out[..., k - 1] * x
    return out


def _refine_lines(g, pts, indices, lw, polarity, only=None, along=ALONG, passes=PASSES_W):
    """Sub-pixel crossings by intersecting locally fitted line centres. Returns (points, ok,
    scatter): scatter is the larger RMS deviation of the two lines' centres from their fits (px).
    ``only`` (N,) bool limits the work to some points (the others only lend their positions to
    the line directions); the rest come back unchanged with ok False."""
    rows = np.arange(len(pts)) if only is None else np.flatnonzero(only)
    sub_dirs, sub_reach = _neighbour_dirs(pts, indices, rows)
    dirs = np.full((len(pts), 2, 2), np.nan)
    reach = np.full((len(pts), 2), np.nan)
    near = np.full((len(pts), 2, 4, 2), np.nan)
    dirs[rows], reach[rows] = sub_dirs, sub_reach
    near[rows] = _crossings_along(pts, indices, sub_dirs, sub_reach, rows)
    ok = np.isfinite(dirs).all(axis=(1, 2)) & np.isfinite(reach).all(axis=1)
    out = pts.copy()
    if not ok.any():
        return out, ok, np.full(len(pts), np.inf), np.full(len(pts), np.inf)
    p = pts[ok]
    fits, modes, covs, sds = [], [], [], []
    good = np.ones(len(p), bool)
    scatter = np.zeros(len(p))
    for a in range(2):
        rel, pos, wgt, col = _line_centres(g, p, dirs[ok, a], reach[ok].min(axis=1), lw, polarity, near[ok, a],
                                           along, passes)
        q, cov, gd = _fit_poly(rel, pos, wgt)
        fits.append(q)
        modes.append(col)
        covs.append(cov)
        good &= gd
        resid = pos - _polyval(q, rel)
        n_c, ss = wgt.sum(-1), (wgt * resid ** 2).sum(-1)
        sds.append(np.sqrt(ss / np.maximum(n_c - DEG - 1.0, 1.0)))
        scatter = np.maximum(scatter, np.sqrt(ss / np.maximum(n_c, 1.0)))
    # a point is (X, Y) relative to p; a column-mode line says Y = f(X), a row-mode line X = f(Y)
    sol = np.zeros((len(p), 2))
    for _ in range(5):
        f = np.empty((len(p), 2))
        jac = np.empty((len(p), 2, 2))
        for a in range(2):
            q, col = fits[a], modes[a]
            u = np.where(col, sol[:, 0], sol[:, 1])  # the along coordinate
            v = np.where(col, sol[:, 1], sol[:, 0])  # the across coordinate
            pw = _powers(u)
            fv = np.einsum("pi,pi->p", pw, q)
            dv = np.einsum("pi,pi->p", pw[:, :-1], q[:, 1:] * np.arange(1, DEG + 1))
            f[:, a] = v - fv
            jac[:, a, 0] = np.where(col, -dv, 1.0)
            jac[:, a, 1] = np.where(col, 1.0, -dv)
        det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
        good &= np.abs(det) > 0.2
        det = np.where(np.abs(det) > 1e-12, det, 1.0)
        sol -= np.stack([(jac[:, 1, 1] * f[:, 0] - jac[:, 0, 1] * f[:, 1]) / det,
                         (-jac[:, 1, 0] * f[:, 0] + jac[:, 0, 0] * f[:, 1]) / det], axis=1)
    good &= np.hypot(*sol.T) < 0.5 * lw + 2.0
    # standard error of the crossing: each fit's value at the crossing varies by sd * sqrt(b^T C b)
    # (b = the powers of u); the intersection carries it through the inverse Jacobian
    var = np.empty((len(p), 2))
    for a in range(2):
        u = np.where(modes[a], sol[:, 0], sol[:, 1])
        b = _powers(u)
        var[:, a] = sds[a] ** 2 * np.einsum("pi,pij,pj->p", b, covs[a], b)
    # the last Newton step's inverse Jacobian, rows (j11, -j01; -j10, j00) / det: the variance of
    # |delta sol|
    se = np.sqrt(((jac[:, 1, 1] ** 2 + jac[:, 1, 0] ** 2) * var[:, 0]
                  + (jac[:, 0, 1] ** 2 + jac[:, 0, 0] ** 2) * var[:, 1])) / np.abs(det)
    idx = np.flatnonzero(ok)
    out[idx[good]] = p[good] + sol[good]
    ok[idx[~good]] = False
    quality = np.full(len(pts), np.inf)
    quality[idx] = scatter
    stderr = np.full(len(pts), np.inf)
    stderr[idx] = se
    return out, ok, quality, stderr


def _lines(g):
    """A line grid; where the line mask gives none (or under LINES_RETRY crossings), a second try
    from a smoothed image's mask (a grid on a small part of the photo, or a dim and noisy one:
    the mask was mostly speckle), the better of the two kept."""
    try:
        first = _lines_from(g, *_line_mask(g))
    except DetectionError:
        first = None
    if first is not None and len(first.points) >= LINES_RETRY:
        return first
    try:
        second = _lines_from(g, *_line_mask(g, smooth=True))
    except DetectionError:
        if first is None:
            raise
        return first
    return second if first is None or len(second.points) > len(first.points) else first


def _lines_from(g, mask, polarity):
    lw = _line_width(mask)
    cand = _junctions(mask, lw)
    if len(cand) < 5:
        raise DetectionError(f"only {len(cand)} line crossing(s) found")
    h, w = g.shape
    spacing = nearest_neighbour_spacing(cand)
    try:
        keep, idx = label_lattice(cand, (w, h), spacing=spacing)
    except ValueError as exc:
        raise DetectionError(str(exc)) from None
    cents = cand[keep]
    # two passes: refine, then refine again from the refined positions (better directions)
    pts, ok, scatter, se = _refine_lines(g, cents, idx, lw, polarity, along=FIRST_ALONG, passes=FIRST_PASSES)
    if TWO_PASS:
        pts2, ok2, scatter, se = _refine_lines(g, np.where(ok[:, None], pts, cents), idx, lw, polarity)
        ok &= ok2
    else:
        pts2 = pts
    typical = float(np.median(scatter[ok])) if ok.any() else np.inf
    pts, idx, cents, se = pts2[ok], idx[ok], cents[ok], se[ok]
    params, n_old = None, 0
    for _ in range(COMPLETE_ROUNDS):
        n_before = len(pts)
        pts, idx, cents, se, params = _complete(g, pts, idx, cents, se, lw, polarity, spacing, typical, params,
                                                n_old)
        if len(pts) == n_before:
            break
        n_old = n_before
    # drop the crossings whose fits say they are far less certain than the rest (mostly at the
    # border, where a line's centres lie on one side and its fit is extrapolated)
    keep = se <= max(SE_K * float(np.median(se)), SE_FLOOR) if len(se) else np.ones(0, bool)
    return Detection(pts[keep], idx[keep], "lines", (w, h), cents[keep], cand, spacing, polarity, stderr=se[keep])


def _open_neighbours(idx):
    """The unlabelled 4-neighbours of the lattice indices ``idx`` (K, 2) int: (new (M, 2) sorted by
    (i, j), have: the labelled lattice as a bool array with a margin of one, lo: the index of its
    element [0, 0])."""
    lo = idx.min(axis=0) - 1
    have = np.zeros(tuple(idx.max(axis=0) - lo + 2), bool)
    have[idx[:, 0] - lo[0], idx[:, 1] - lo[1]] = True
    nb = (idx[:, None, :] + np.array([(1, 0), (-1, 0), (0, 1), (0, -1)])).reshape(-1, 2)
    return np.unique(nb[~have[nb[:, 0] - lo[0], nb[:, 1] - lo[1]]], axis=0), have, lo


def _complete(g, pts, idx, cents, se, lw, polarity, spacing, typical, x0=None, n_old=0):
    """Crossings the candidate stage missed (cut by the image border, or next to an occlusion):
    predict each unlabelled 4-neighbour of a labelled crossing from a model fitted to the labelled
    ones, refine it like the others, and keep it if it is in the image and within 1 px of the
    prediction (0.5 px), at least COMPLETE_MARGIN px inside the image, and with line fits that
    scatter at most COMPLETE_SCATTER times the ``typical`` scatter of the others. The model fit
    starts from ``x0`` (the previous round's parameters) when given. ``n_old`` > 0: the points
    before it were there in the previous round, the rest it added; only the candidates within two
    lattice steps of an added point can refine differently now, so only those are tried, and
    where the round added under COMPLETE_REFIT of the points the previous fit (``x0``) still
    predicts them. Returns the extended
    (points, indices, centroids, standard errors; centroids NaN for the new ones) and the fitted
    parameters (None if there was no fit)."""
    from .fitting import fit

    if len(pts) < 12:
        return pts, idx, cents, se, None
    idx = np.asarray(idx, dtype=np.int64)
    new, have, lo = _open_neighbours(idx)
    if not len(new):
        return pts, idx, cents, se, x0
    if n_old:  # only those near the crossings the last round added
        near = np.zeros_like(have)
        for di in range(-2, 3):
            for dj in range(-2, 3):
                near[np.clip(idx[n_old:, 0] - lo[0] + di, 0, near.shape[0] - 1),
                     np.clip(idx[n_old:, 1] - lo[1] + dj, 0, near.shape[1] - 1)] = True
        new = new[near[new[:, 0] - lo[0], new[:, 1] - lo[1]]]
        if not len(new):
            return pts, idx, cents, se, x0
    model = MODELS["projective"]
    if n_old and x0 is not None and len(pts) - n_old < COMPLETE_REFIT * len(pts):
        params = x0
    else:
        # (on every other row and column of a large lattice: a quarter of the points predict
        # the missing ones as well, the refinement has the last word)
        sub = ((idx[:, 0] % 2 == 0) & (idx[:, 1] % 2 == 0)) if len(pts) >= 4 * COMPLETE_FIT_POINTS else \
            np.ones(len(pts), bool)
        try:
            res = fit(idx[sub] * spacing, pts[sub], "projective", x0=x0, multistart=False)
            if x0 is not None and not res.success:
                res = fit(idx[sub] * spacing, pts[sub], "projective")
        except ValueError:
            return pts, idx, cents, se, None
        if not res.success:
            return pts, idx, cents, se, None
        params = res.params
    pred = model.forward(params, new * spacing)
    h, w = g.shape
    inside = (pred[:, 0] >= 1) & (pred[:, 0] <= w - 2) & (pred[:, 1] >= 1) & (pred[:, 1] <= h - 2)
    if not inside.any():
        return pts, idx, cents, se, params
    all_pts = np.vstack([pts, pred[inside]])
    all_idx = np.vstack([idx, new[inside]])
    m = len(pts)
    only = np.arange(len(all_pts)) >= m  # refine the predicted ones; the others lend directions
    out, ok, scatter, se_all = _refine_lines(g, all_pts, all_idx, lw, polarity, only)
    got = out[m:]
    margin = COMPLETE_MARGIN
    good = ok[m:] & (np.hypot(*(got - pred[inside]).T) < 0.5) & (got[:, 0] >= margin) & (got[:, 0] <= w - 1 - margin) \
        & (got[:, 1] >= margin) & (got[:, 1] <= h - 1 - margin) & (scatter[m:] <= COMPLETE_SCATTER * typical)
    return (np.vstack([pts, got[good]]), np.vstack([idx, new[inside][good]]),
            np.vstack([cents, np.full((int(good.sum()), 2), np.nan)]), np.concatenate([se, se_all[m:][good]]),
            params)


# -- dots --------------------------------------------------------------------------------------
def _circles_grid_indices(g, pts, grid, spacing):
    """Labels of our blob centres from ``cv2.findCirclesGrid`` on a whole symmetric grid of
    (cols, rows) dots, oriented i right and j down with (0, 0) nearest the image centre; None
    when OpenCV does not find the grid or its centres do not match ours one to one."""
    import cv2

    cols, rows = grid
    g8 = np.clip(g, 0, 255).astype(np.uint8)
    found, centres = cv2.findCirclesGrid(g8, (cols, rows), flags=cv2.CALIB_CB_SYMMETRIC_GRID)
    if not found and np.median(g8) < 128:  # light dots on dark
        found, centres = cv2.findCirclesGrid(255 - g8, (cols, rows), flags=cv2.CALIB_CB_SYMMETRIC_GRID)
    if not found:
        return None
    flat, idx = _oriented_grid(centres.reshape(rows, cols, 2), g.shape)
    d = np.hypot(pts[:, None, 0] - flat[None, :, 0], pts[:, None, 1] - flat[None, :, 1])
    nearest = d.argmin(axis=0)
    if np.any(d[nearest, np.arange(len(flat))] > spacing / 3) or len(set(nearest.tolist())) != len(flat):
        return None
    return nearest, idx


def _oriented_grid(c, shape):
    """A (rows, cols, 2) grid of points in OpenCV's order -> (points (N, 2), indices (N, 2)) with i
    growing to the right and j downwards in the image and (0, 0) the point nearest the centre
    (OpenCV may start at any corner and run either way)."""
    c = np.asarray(c, dtype=np.float64)
    if abs(np.mean(c[:, -1, 0] - c[:, 0, 0])) < abs(np.mean(c[-1, :, 0] - c[0, :, 0])):
        c = c.transpose(1, 0, 2)  # OpenCV's columns run down the image
    if np.mean(c[:, -1, 0] - c[:, 0, 0]) < 0:
        c = c[:, ::-1]
    if np.mean(c[-1, :, 1] - c[0, :, 1]) < 0:
        c = c[::-1]
    jj, ii = np.mgrid[0:c.shape[0], 0:c.shape[1]]
    flat = c.reshape(-1, 2)
    h, w = shape
    k0 = int(np.argmin(np.hypot(flat[:, 0] - (w - 1) / 2, flat[:, 1] - (h - 1) / 2)))
    return flat, np.column_stack([ii.ravel() - ii.ravel()[k0], jj.ravel() - jj.ravel()[k0]])


def _dots(g, grid=None):
    import cv2

    # the mask from a lightly smoothed image, so that noise does not break it into speckles
    mask, polarity = _line_mask(cv2.GaussianBlur(g, (0, 0), DOT_SMOOTH))
    n, lab, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 6:
        raise DetectionError("no dot grid found")
    area = stats[1:, cv2.CC_STAT_AREA].astype(float)
    big = area[area >= DOT_MIN_AREA]
    if len(big) < 5:
        raise DetectionError("no dot grid found")
    med = np.median(big)
    # (a dot cut by the photo's edge: its centroid is not its centre's image)
    x, y, bw, bh = (stats[1:, k] for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
    whole = (x > 0) & (y > 0) & (x + bw < g.shape[1]) & (y + bh < g.shape[0])
    sel = np.flatnonzero((area > 0.3 * med) & (area < 3.0 * med) & whole) + 1
    # intensity-weighted centroids inside each blob's bounding box
    h, w = g.shape
    pts, radii = [], []
    for c in sel:
        x, y, bw, bh = stats[c, :4]
        x0, y0, x1, y1 = max(x - 2, 0), max(y - 2, 0), min(x + bw + 2, w), min(y + bh + 2, h)
        patch = g[y0:y1, x0:x1]
        base = np.percentile(patch, 90 if polarity == "dark" else 10)
        wgt = np.clip(base - patch if polarity == "dark" else patch - base, 0, None)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        s = wgt.sum()
        if s > 0:
            mx, my = (wgt * xx).sum() / s, (wgt * yy).sum() / s
            pts.append((mx, my))
            # a uniform disc of radius R has second central moments R^2 / 4 along each axis
            radii.append(np.sqrt(2.0 * (wgt * ((xx - mx) ** 2 + (yy - my) ** 2)).sum() / s))
    pts = np.asarray(pts)
    if len(pts) < 5:
        raise DetectionError("no dot grid found")
    labelled = _circles_grid_indices(g, pts, grid, nearest_neighbour_spacing(pts)) if grid else None
    labeller = "cv2.findCirclesGrid"
    if labelled is not None:
        keep, idx = labelled
    else:
        labeller = "compcal"
        try:
            keep, idx = label_lattice(pts, (w, h))
        except ValueError as exc:
            raise DetectionError(str(exc)) from None
    return Detection(pts[keep], idx, "dots", (w, h), np.full((len(keep), 2), np.nan), pts,
                     nearest_neighbour_spacing(pts), polarity, float(np.median(radii)), labeller)

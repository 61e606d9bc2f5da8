"""Sub-pixel chessboard corners by point symmetry.

Near an inner corner a chessboard looks the same after a half turn about the corner: locally the
board's image is an affine image of two crossing edges, and a symmetric blur keeps that symmetry.
So the corner is the point ``c`` that minimises

    E(c) = sum_d [I(c + d) - I(c - d)]^2

over offsets ``d`` in a disc (a half disc suffices: ``d`` and ``-d`` give the same term), with
``I`` the image smoothed by a Gaussian (bilinear samples of a sharp edge are not symmetric at
sub-pixel offsets; smoothing takes that bias from about 0.06 to under 0.01 px on rendered
boards). Gauss-Newton on the residuals ``r_d = I(c + d) - I(c - d)``, whose gradient in ``c``
is ``grad I(c + d) - grad I(c - d)``. Unlike a gradient-orthogonality refinement (OpenCV's
``cornerSubPix``), it needs no edge model, and unlike a fixed window the disc is scaled to each
corner: ``RADIUS_FRAC`` times the distance to the nearest other corner of the grid (so that no
other corner is inside it) and kept inside the image. The offsets lie on a square grid of
``STEP`` = 1 px (coarser for discs wider than ``MAX_STEPS`` px), which samples every corner at the
same pair of mirrored sub-pixel phases (on the four sharp, noiseless renders below: 0.0075 px
mean error, against 0.0085 and 0.019 for grids of 21 and 31 samples across each disc). The iterations are compiled (Numba, like the
line-grid detector's hot loops): 30 ms for 1,081 corners of 32 px squares on one core of the dev
VM (as whole-array numpy passes: 190 ms); the smoothing covers only the board's bounding box.

Measured (dev VM, bench/bench_detect.py --sections chessboards,real): on 16 rendered 1280x960
boards the corners are 0.005-0.010 px RMS from the truth without noise or blur and 0.014-0.031 px
at noise 5-10 (mean 0.0176; OpenCV's ``findChessboardCornersSB`` with its accuracy flag:
0.018-0.024 and 0.033-0.064, mean 0.038); on OpenCV's 26 sample views the projective fit's
median RMS drops from 0.20 to 0.15 px.
"""
from __future__ import annotations

import warnings

import numba
import numpy as np

__all__ = ["lattice_near", "refine_corners", "symmetric_corners", "RADIUS_FRAC", "SMOOTH_SIGMA"]

RADIUS_FRAC = 0.4  # disc radius, in distances to the nearest other corner
SMOOTH_SIGMA = 1.2  # px, Gaussian smoothing of the image before sampling
MIN_RADIUS = 2.0  # px; a corner whose disc would be smaller (at the image border) keeps its start
MAX_ITER = 30
TOL = 1e-4  # px, the last Gauss-Newton step
STEP = 1.0  # px between the offsets (a square grid) ...
MAX_STEPS = 24  # ... or more, so that a disc's radius spans at most this many


@numba.njit(cache=True, nogil=True)
def _lerp(a, x0, y0, fx, fy):
    """Bilinear value of a (H, W) between taps (x0, y0) .. (x0 + 1, y0 + 1), weights fx, fy."""
    top = a[y0, x0] * (1.0 - fx) + a[y0, x0 + 1] * fx
    bottom = a[y0 + 1, x0] * (1.0 - fx) + a[y0 + 1, x0 + 1] * fx
    return top * (1.0 - fy) + bottom * fy


@numba.njit(cache=True, nogil=True)
def _taps(h, w, x, y):
    """(x0, y0, fx, fy): the top-left tap and weights of a bilinear sample of an (H, W) array at
    (x, y), clamped into [0, W - 1] x [0, H - 1]."""
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0 = min(int(x), w - 2)
    y0 = min(int(y), h - 2)
    return x0, y0, x - x0, y - y0


@numba.njit(cache=True, nogil=True)
def _sample3(f, gx, gy, x, y):
    """Bilinear samples of f, gx and gy (H, W each) at one position (x, y), clamped into
    [0, W - 1] x [0, H - 1]: the taps and weights found once for the three."""
    x0, y0, fx, fy = _taps(f.shape[0], f.shape[1], x, y)
    return _lerp(f, x0, y0, fx, fy), _lerp(gx, x0, y0, fx, fy), _lerp(gy, x0, y0, fx, fy)


@numba.njit(cache=True, nogil=True)
def _sample(f, x, y):
    """The bilinear sample of f (H, W) at (x, y), clamped as :func:`_sample3`'s."""
    x0, y0, fx, fy = _taps(f.shape[0], f.shape[1], x, y)
    return _lerp(f, x0, y0, fx, fy)


@numba.njit(cache=True, nogil=True)
def _gauss_newton(f, gx, gy, c, rad, steps, max_iter, tol):
    """Gauss-Newton on each corner of c (K, 2) in place: residuals f(c + d) - f(c - d) over the
    offsets d on a square grid of steps[k] px within rad[k] of the corner (a half disc: d and -d
    give the same residual). Returns (K,) bool: a sound normal matrix at every step."""
    good = np.ones(c.shape[0], np.bool_)
    for k in range(c.shape[0]):
        step = steps[k]
        m = int(rad[k] / step)
        r2max = (rad[k] / step) ** 2
        for _ in range(max_iter):
            a11 = a12 = a22 = b1 = b2 = 0.0
            for j in range(0, m + 1):
                for i in range(-m, m + 1):
                    if j == 0 and i <= 0 or i * i + j * j > r2max:
                        continue
                    dx = i * step
                    dy = j * step
                    px, py = c[k, 0] + dx, c[k, 1] + dy
                    mx, my = c[k, 0] - dx, c[k, 1] - dy
                    fp, gxp, gyp = _sample3(f, gx, gy, px, py)
                    fm, gxm, gym = _sample3(f, gx, gy, mx, my)
                    r = fp - fm
                    jx = gxp - gxm
                    jy = gyp - gym
                    a11 += jx * jx
                    a12 += jx * jy
                    a22 += jy * jy
                    b1 += jx * r
                    b2 += jy * r
            det = a11 * a22 - a12 * a12
            # a flat or one-edge neighbourhood: the normal matrix is (nearly) singular
            if not det > 1e-6 * max(a11 + a22, 1e-30) ** 2:
                good[k] = False
                break
            sx = min(max((a22 * b1 - a12 * b2) / det, -1.0), 1.0)  # each step clipped to a pixel
            sy = min(max((a11 * b2 - a12 * b1) / det, -1.0), 1.0)
            c[k, 0] -= sx
            c[k, 1] -= sy
            if max(abs(sx), abs(sy)) < tol:
                break
    return good


@numba.njit(cache=True, nogil=True)
def _asymmetry(f, c, rad, steps):
    """(K,) share of the image's variation around each corner of c (K, 2) that point symmetry
    does not explain: sum_d [f(c + d) - f(c - d)]^2 over 2 sum_d of both samples' squared
    deviations from their mean, over the offsets of :func:`_gauss_newton`. About 0 at a
    chessboard's inner corner (an X-junction); 2/3 at a corner of a single square (an L-junction:
    the outer corners of a board), 1/2 for unrelated samples, nan where flat."""
    out = np.full(c.shape[0], np.nan)
    for k in range(c.shape[0]):
        step = steps[k]
        m = int(rad[k] / step)
        r2max = (rad[k] / step) ** 2
        n = 0
        s1 = s2 = res = 0.0
        for j in range(0, m + 1):
            for i in range(-m, m + 1):
                if j == 0 and i <= 0 or i * i + j * j > r2max:
                    continue
                fp = _sample(f, c[k, 0] + i * step, c[k, 1] + j * step)
                fm = _sample(f, c[k, 0] - i * step, c[k, 1] - j * step)
                res += (fp - fm) ** 2
                s1 += fp + fm
                s2 += fp * fp + fm * fm
                n += 2
        var = s2 - s1 * s1 / max(n, 1)
        if var > 1e-12 * max(s2, 1e-30):
            out[k] = res / (2.0 * var)
    return out


def _nearest_other(grid):
    """(R * C,) distance from each corner of grid (R, C, 2) to the nearest of its 8 grid
    neighbours (a diagonal one is the nearest under strong shear)."""
    r, c, _ = grid.shape
    pad = np.full((r + 2, c + 2, 2), np.nan)
    pad[1:-1, 1:-1] = grid
    nb = np.stack([pad[1 + di:r + 1 + di, 1 + dj:c + 1 + dj]
                   for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj])  # (8, R, C, 2)
    d = np.hypot(nb[..., 0] - grid[..., 0], nb[..., 1] - grid[..., 1])
    return np.nanmin(d, axis=0).reshape(-1)


def lattice_near(points, indices):
    """(K,) distance from each of ``points`` (K, 2) to the nearest of its 8 lattice neighbours
    among them, by their integer ``indices`` (K, 2) (i, j); nan for a point with none."""
    idx = np.asarray(indices, dtype=np.int64)
    lo = idx.min(axis=0)
    n_i, n_j = idx.max(axis=0) - lo + 1
    grid = np.full((n_j, n_i, 2), np.nan)
    grid[idx[:, 1] - lo[1], idx[:, 0] - lo[0]] = points
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # (all-nan neighbourhoods: nan)
        near = _nearest_other(grid).reshape(n_j, n_i)
    return near[idx[:, 1] - lo[1], idx[:, 0] - lo[0]]


def symmetric_corners(image, grid, *, radius_frac=RADIUS_FRAC, sigma=SMOOTH_SIGMA):
    """Refine chessboard corners to the centres of point symmetry of the image around them.

    Args:
        image: (H, W) grey image, any real dtype.
        grid: (R, C, 2) start positions (x, y) of the board's inner corners in grid order
            (R, C >= 2), within about a quarter of a square of the truth (OpenCV's detectors give
            them to well under a pixel).
        radius_frac: the sampling disc's radius in distances to the nearest other corner, in
            (0, 0.5].
        sigma: Gaussian smoothing of the image in px (>= 0).

    Returns:
        (points (R * C, 2) float64, refined (R * C,) bool). A corner that could not be refined
        (its disc would be under MIN_RADIUS px at the image border, a flat or degenerate
        neighbourhood, or a result more than a quarter of the distance to the nearest corner
        from its start) keeps its start position with ``refined`` False.

    Raises:
        ValueError: bad ``image``, ``grid``, ``radius_frac`` or ``sigma`` (named with the value).
    """
    grid = np.asarray(grid, dtype=np.float64)
    if grid.ndim != 3 or grid.shape[2] != 2 or min(grid.shape[:2]) < 2:
        raise ValueError(f"grid must have shape (rows, cols, 2) with rows, cols >= 2, got {grid.shape}")
    if not np.isfinite(grid).all():
        raise ValueError("grid holds non-finite positions")
    out, refined, _ = refine_corners(image, grid.reshape(-1, 2), _nearest_other(grid), radius_frac=radius_frac,
                                     sigma=sigma)
    return out, refined


def refine_corners(image, points, near, *, radius_frac=RADIUS_FRAC, sigma=SMOOTH_SIGMA):
    """Refine corner candidates to the centres of point symmetry of the image around them, each
    within a disc of ``radius_frac * near`` px.

    Args:
        image: (H, W) grey image, any real dtype.
        points: (K, 2) start positions (x, y), finite.
        near: (K,) each point's distance to the nearest other corner, px (> 0).
        radius_frac, sigma: as in :func:`symmetric_corners`.

    Returns:
        (points (K, 2) float64, refined (K,) bool, asymmetry (K,) float64): as
        :func:`symmetric_corners`, with each refined corner's asymmetry at its result (see
        :func:`_asymmetry`: about 0 at an X-junction, 2/3 at an L-junction; nan where not refined).
    """
    import cv2

    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 3:
        raise ValueError(f"image must be a 2-D grey image of at least 3x3 pixels, got shape {img.shape}")
    start = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    near = np.asarray(near, dtype=np.float64).reshape(-1)
    if len(near) != len(start):
        raise ValueError(f"near must have one distance a point ({len(start)}), got {len(near)}")
    if not 0.0 < radius_frac <= 0.5:
        raise ValueError(f"radius_frac must be in (0, 0.5], got {radius_frac!r}")
    if not sigma >= 0.0:
        raise ValueError(f"sigma must be >= 0, got {sigma!r}")
    h, w = img.shape
    asym = np.full(len(start), np.nan)
    # the disc stays inside the image, with a pixel to spare for the bilinear samples
    border = np.minimum.reduce([start[:, 0], w - 1 - start[:, 0], start[:, 1], h - 1 - start[:, 1]]) - 1.0
    rad = np.minimum(radius_frac * near, border)
    ok = rad >= MIN_RADIUS
    if not ok.any():
        return start.copy(), np.zeros(len(start), bool), asym
    # smoothed image and its gradient over the points' bounding box only (plus the discs, a
    # quarter spacing of movement and the smoothing's reach)
    reach = float(np.max(rad[ok] + 0.25 * near[ok])) + 3.0 * sigma + 3.0
    x_lo = max(int(np.floor(start[ok, 0].min() - reach)), 0)
    y_lo = max(int(np.floor(start[ok, 1].min() - reach)), 0)
    x_hi = min(int(np.ceil(start[ok, 0].max() + reach)) + 1, w)
    y_hi = min(int(np.ceil(start[ok, 1].max() + reach)) + 1, h)
    f = img[y_lo:y_hi, x_lo:x_hi].astype(np.float32)
    if sigma > 0:
        f = cv2.GaussianBlur(f, (0, 0), sigma)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)  # central differences
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    origin = np.array([x_lo, y_lo], np.float64)
    c = start[ok] - origin  # positions in the crop
    r_ok = np.ascontiguousarray(rad[ok])
    steps = np.maximum(STEP, r_ok / MAX_STEPS)
    good = _gauss_newton(f, gx, gy, c, r_ok, steps, MAX_ITER, TOL)
    a = _asymmetry(f, c, r_ok, steps)
    c += origin
    good &= np.isfinite(c).all(axis=1) & (np.hypot(*(c - start[ok]).T) <= 0.25 * near[ok])
    out = start.copy()
    rows = np.flatnonzero(ok)
    out[rows[good]] = c[good]
    refined = np.zeros(len(start), bool)
    refined[rows[good]] = True
    asym[rows[good]] = a[good]
    return out, refined, asym

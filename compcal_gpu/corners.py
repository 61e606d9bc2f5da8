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
other corner is inside it) and kept inside the image.

Measured (dev VM, bench/bench_detect.py --sections chessboards,real): on 16 rendered 1280x960
boards the corners are 0.008-0.010 px RMS from the truth without noise or blur and 0.016-0.032 px
at noise 5-10 (mean 0.019; OpenCV's ``findChessboardCornersSB`` with its accuracy flag: 0.018-0.024
and 0.033-0.064, mean 0.038); on OpenCV's 26 sample views the projective fit's median RMS drops
from 0.20 to 0.15 px.
"""
from __future__ import annotations

import numpy as np

__all__ = ["symmetric_corners", "RADIUS_FRAC", "SMOOTH_SIGMA"]

RADIUS_FRAC = 0.4  # disc radius, in distances to the nearest other corner
SMOOTH_SIGMA = 1.2  # px, Gaussian smoothing of the image before sampling
MIN_RADIUS = 2.0  # px; a corner whose disc would be smaller (at the image border) keeps its start
MAX_ITER = 30
TOL = 1e-4  # px, the last Gauss-Newton step
_N = 21  # samples across the unit disc's diameter


def _bilinear(img, x, y):
    """Bilinear samples (same shape as x, y) of img (H, W) float32 at float64 positions inside
    [0, W - 1] x [0, H - 1]."""
    h, w = img.shape
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2)
    fx, fy = x - x0, y - y0
    top = img[y0, x0] * (1.0 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1.0 - fx) + img[y0 + 1, x0 + 1] * fx
    return top * (1.0 - fy) + bottom * fy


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
    import cv2

    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 3:
        raise ValueError(f"image must be a 2-D grey image of at least 3x3 pixels, got shape {img.shape}")
    grid = np.asarray(grid, dtype=np.float64)
    if grid.ndim != 3 or grid.shape[2] != 2 or min(grid.shape[:2]) < 2:
        raise ValueError(f"grid must have shape (rows, cols, 2) with rows, cols >= 2, got {grid.shape}")
    if not np.isfinite(grid).all():
        raise ValueError("grid holds non-finite positions")
    if not 0.0 < radius_frac <= 0.5:
        raise ValueError(f"radius_frac must be in (0, 0.5], got {radius_frac!r}")
    if not sigma >= 0.0:
        raise ValueError(f"sigma must be >= 0, got {sigma!r}")
    h, w = img.shape
    f = img.astype(np.float32)
    if sigma > 0:
        f = cv2.GaussianBlur(f, (0, 0), sigma)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)  # central differences
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    start = grid.reshape(-1, 2)
    near = _nearest_other(grid)
    # the disc stays inside the image, with a pixel to spare for the bilinear samples
    border = np.minimum.reduce([start[:, 0], w - 1 - start[:, 0], start[:, 1], h - 1 - start[:, 1]]) - 1.0
    rad = np.minimum(radius_frac * near, border)
    ok = rad >= MIN_RADIUS
    # a half disc of offsets on a unit grid, scaled to each corner's radius
    s = np.linspace(-1.0, 1.0, _N)
    ux, uy = (a.ravel() for a in np.meshgrid(s, s))
    half = (ux ** 2 + uy ** 2 <= 1.0) & ((uy > 0) | ((uy == 0) & (ux > 0)))
    dx = rad[ok, None] * ux[half]
    dy = rad[ok, None] * uy[half]
    c = start[ok].copy()
    good = np.ones(len(c), bool)
    lo, hi = np.zeros(2), np.array([w - 1.0, h - 1.0])
    for _ in range(MAX_ITER):
        px, py = c[:, :1] + dx, c[:, 1:] + dy
        mx, my = c[:, :1] - dx, c[:, 1:] - dy
        # (positions stay inside: each step is clipped to a pixel and a point that leaves its
        # start by a quarter of its spacing is discarded below)
        px, mx = np.clip(px, lo[0], hi[0]), np.clip(mx, lo[0], hi[0])
        py, my = np.clip(py, lo[1], hi[1]), np.clip(my, lo[1], hi[1])
        r = _bilinear(f, px, py) - _bilinear(f, mx, my)
        jx = _bilinear(gx, px, py) - _bilinear(gx, mx, my)
        jy = _bilinear(gy, px, py) - _bilinear(gy, mx, my)
        a11, a12, a22 = (jx * jx).sum(1), (jx * jy).sum(1), (jy * jy).sum(1)
        b1, b2 = (jx * r).sum(1), (jy * r).sum(1)
        det = a11 * a22 - a12 * a12
        # a flat or one-edge neighbourhood: the normal matrix is (nearly) singular
        good &= det > 1e-6 * np.maximum(a11 + a22, 1e-30) ** 2
        det = np.where(good, det, 1.0)
        step = np.stack([(a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det], axis=1)
        step = np.clip(np.where(good[:, None], step, 0.0), -1.0, 1.0)
        c -= step
        if np.abs(step).max(initial=0.0) < TOL:
            break
    good &= np.isfinite(c).all(axis=1) & (np.hypot(*(c - start[ok]).T) <= 0.25 * near[ok])
    out = start.copy()
    rows = np.flatnonzero(ok)
    out[rows[good]] = c[good]
    refined = np.zeros(len(start), bool)
    refined[rows[good]] = True
    return out, refined

"""Closed-form homography estimation (normalised DLT, Hartley & Zisserman, Alg. 4.2)."""
from __future__ import annotations

import numpy as np

__all__ = ["dlt_homography", "homography_to_params", "params_to_homography"]


def _similarity(points):
    """3x3 similarity moving ``points`` (N, 2) to zero mean and RMS radius sqrt(2)."""
    mean = points.mean(axis=0)
    rms = np.sqrt(np.mean(np.sum((points - mean) ** 2, axis=1)))
    s = np.sqrt(2.0) / max(rms, 1e-300)
    return np.array([[s, 0.0, -s * mean[0]], [0.0, s, -s * mean[1]], [0.0, 0.0, 1.0]])


def dlt_homography(src, dst) -> np.ndarray:
    """Homography H (3, 3), ``H[2, 2] = 1``, with ``dst ~ H @ [src, 1]`` in the algebraic
    least-squares sense after Hartley normalisation.

    Args:
        src: (N, 2) source points, N >= 4, not all collinear.
        dst: (N, 2) destination points.

    Raises:
        ValueError: fewer than 4 points, or a degenerate configuration (``H[2, 2]`` is 0).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape[0] < 4:
        raise ValueError(f"a homography needs at least 4 points, got {src.shape[0]}")
    ts, td = _similarity(src), _similarity(dst)
    s = src @ ts[:2, :2].T + ts[:2, 2]
    d = dst @ td[:2, :2].T + td[:2, 2]
    n = s.shape[0]
    a = np.zeros((2 * n, 9))
    one = np.ones(n)
    a[0::2, 0:3] = np.column_stack([s, one])
    a[0::2, 6:9] = -d[:, :1] * np.column_stack([s, one])
    a[1::2, 3:6] = np.column_stack([s, one])
    a[1::2, 6:9] = -d[:, 1:] * np.column_stack([s, one])
    _, _, vt = np.linalg.svd(a, full_matrices=False)
    hn = vt[-1].reshape(3, 3)
    h = np.linalg.solve(td, hn @ ts)
    if abs(h[2, 2]) < 1e-12 * np.abs(h).max():
        raise ValueError("degenerate point configuration: the homography maps the origin to infinity")
    return h / h[2, 2]


def homography_to_params(h) -> np.ndarray:
    """``[a1, a2, a3, b1, b2, b3, c1, c2]`` (8,) of the ``projective`` planar part from H (3, 3)."""
    h = np.asarray(h, dtype=np.float64) / h[2, 2]
    return np.array([h[0, 0] - 1.0, h[0, 1], h[0, 2], h[1, 0], h[1, 1] - 1.0, h[1, 2], h[2, 0], h[2, 1]])


def params_to_homography(p) -> np.ndarray:
    """H (3, 3) from ``[a1, a2, a3, b1, b2, b3, c1, c2]`` (8,)."""
    a1, a2, a3, b1, b2, b3, c1, c2 = np.asarray(p, dtype=np.float64)
    return np.array([[1.0 + a1, a2, a3], [b1, 1.0 + b2, b3], [c1, c2, 1.0]])

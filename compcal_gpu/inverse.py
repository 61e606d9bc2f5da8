"""Inverse maps: distorted -> ideal points.

- radial part, one coefficient: closed form (Cardano / trigonometric root of the cubic
  ``k r^3 + r - r_d = 0``), polished by two Newton steps;
- ``projective`` planar part: the inverse homography;
- ``paper`` planar part (Eq. 1 is not projective): Newton's method on the 2x2 system.

The radial map ``r -> r (1 + k r^2)`` is monotonic only for ``r < 1 / sqrt(-3 k)`` when ``k < 0``;
its image there is ``r_d < (2/3) / sqrt(-3 k)``, the *valid radius*. Points beyond it have no
inverse, and asking for one raises ``ValueError``.
"""
from __future__ import annotations

import numpy as np

from .homography import params_to_homography
from .models import MODELS, Model

__all__ = ["before_fold", "radial_valid_radius", "invert_radial", "undistort_points"]


def radial_valid_radius(k: float) -> float:
    """Largest distorted radius (px from the centre) that has an inverse: ``inf`` for k >= 0."""
    return np.inf if k >= 0 else (2.0 / 3.0) / np.sqrt(-3.0 * k)


def _radial_scale(w):
    """s with ``w s^3 + s - 1 = 0`` (the root continuous with s = 1 at w = 0), for w >= -4/27.

    ``w = k r_d^2``; the undistorted radius is ``s r_d``."""
    w = np.asarray(w, dtype=np.float64)
    s = np.empty_like(w)
    small = np.abs(w) < 1e-4
    ws = w[small]
    s[small] = 1.0 + ws * (-1.0 + ws * (3.0 + ws * (-12.0 + 55.0 * ws)))  # series of the root
    pos = (~small) & (w > 0)
    if pos.any():
        # one real root: Cardano on s^3 + p s + q = 0 with p = 1/w, q = -1/w
        wp = w[pos]
        p, q = 1.0 / wp, -1.0 / wp
        sq = np.sqrt(q * q / 4.0 + p ** 3 / 27.0)
        s[pos] = np.cbrt(-q / 2.0 + sq) + np.cbrt(-q / 2.0 - sq)
    neg = (~small) & (w < 0)
    if neg.any():
        # three real roots (w >= -4/27): the smallest positive one, k = 0 branch of the cosine form
        wn = w[neg]
        p, q = 1.0 / wn, -1.0 / wn
        m = 2.0 * np.sqrt(-p / 3.0)
        arg = np.clip(3.0 * q / (p * m), -1.0, 1.0)
        theta = np.arccos(arg) / 3.0
        roots = np.stack([m * np.cos(theta - 2.0 * np.pi * j / 3.0) for j in range(3)])
        roots = np.where(roots > 0, roots, np.inf)
        s[neg] = roots.min(axis=0)
    for _ in range(2):  # Newton polish
        f = (w * s * s + 1.0) * s - 1.0
        s = s - f / (3.0 * w * s * s + 1.0)
    return s


def before_fold(model: Model, params, ideal, margin: float = 1.0) -> np.ndarray:
    """(N,) bool: ideal points whose planar position lies inside the radial fold
    ``r < margin / sqrt(-3 k)`` (always true for k >= 0), where the forward map is one-to-one.
    Beyond the fold, barrel distortion maps far points back into the picture."""
    full = model.expand(params)
    ideal = np.asarray(ideal, dtype=np.float64)
    if not model.has_radial or full[0] >= 0:
        return np.ones(len(ideal), bool)
    p = model.forward(model.restrict(np.concatenate([[0.0], full[1:]])), ideal)
    return np.hypot(p[:, 0] - full[1], p[:, 1] - full[2]) < margin / np.sqrt(-3.0 * full[0])


def invert_radial(points, k: float, center) -> np.ndarray:
    """Undo ``d = p + k (p - c) |p - c|^2``.

    Args:
        points: (N, 2) distorted points.
        k: radial coefficient.
        center: (2,) distortion centre.

    Raises:
        ValueError: a point lies beyond :func:`radial_valid_radius`.
    """
    d = np.asarray(points, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    rd2 = np.einsum("ij,ij->i", d, d)
    w = k * rd2
    limit = radial_valid_radius(k)
    bad = rd2 > limit * limit
    if bad.any():
        i = int(np.argmax(bad))
        x, y = np.asarray(points, dtype=np.float64)[i]
        raise ValueError(f"{int(bad.sum())} point(s) lie outside the valid radius {limit:.6g} px of the radial "
                         f"model (k={k:.6g}); first: ({x:.6g}, {y:.6g}) at {np.sqrt(rd2[i]):.6g} px")
    return d * _radial_scale(w)[:, None] + center


def _invert_paper_planar(model: Model, full, p):
    """Newton's method for the paper's Eq. 1 (no closed form)."""
    planar = MODELS["paper_perspective"]
    prm = planar.restrict(full)
    a = np.array([[1.0 + full[3], full[4]], [full[6], 1.0 + full[7]]])
    x = np.linalg.solve(a, (p - full[[5, 8]]).T).T  # affine start
    for _ in range(50):
        f, _, jx = planar.forward(prm, x, jac=True)
        step = np.linalg.solve(jx, (f - p)[:, :, None])[:, :, 0]
        x = x - step
        if np.max(np.abs(step)) < 1e-12 * max(1.0, np.max(np.abs(x))):
            break
    else:
        raise ValueError("the paper-model inverse did not converge (the planar map is not invertible there)")
    return x


def undistort_points(model: Model, params, points) -> np.ndarray:
    """Distorted -> ideal for ``model`` at ``params`` (P,); points (N, 2)."""
    pts = np.asarray(points, dtype=np.float64)
    full = model.expand(params)
    p = invert_radial(pts, full[0], full[1:3]) if model.has_radial and full[0] != 0.0 else pts
    if model.family == "projective":
        hinv = np.linalg.inv(params_to_homography(full[3:]))
        xh = np.column_stack([p, np.ones(len(p))]) @ hinv.T
        x = xh[:, :2] / xh[:, 2:3]
    else:
        x = _invert_paper_planar(model, full, p)
    den = x @ full[9:11] + 1.0
    if np.any(den <= 0):
        raise ValueError(f"{int(np.sum(den <= 0))} point(s) map beyond the horizon of the perspective "
                         "(c1 x + c2 y + 1 <= 0): no ideal position")
    return x

"""Inverse maps: distorted -> ideal points.

- radial part, one coefficient: closed form (Cardano / trigonometric root of the cubic
  ``k r^3 + r - r_d = 0``), polished by two Newton steps; with ``k2`` (and ``k3``): Newton's
  method on ``r (1 + k r^2 + k2 r^4 + k3 r^6) = r_d``, kept inside a bisection bracket;
- tangential terms (``p1``, ``p2``): Newton's method on the lens part's 2x2 system, started from
  the radial inverse (:func:`invert_lens`);
- ``projective`` planar part: the inverse homography;
- ``paper`` planar part (Eq. 1 is not projective): Newton's method on the 2x2 system.

The radial map ``g(r) = r (1 + k r^2 + k2 r^4 + k3 r^6)`` is monotonic only up to its first
*fold*, the smallest positive root of ``g'(r) = 1 + 3 k r^2 + 5 k2 r^4 + 7 k3 r^6`` (``1 /
sqrt(-3 k)`` when ``k2 = k3 = 0`` and ``k < 0``; none, i.e. infinite, when g' has no positive
root); the image of [0, fold) is the
*valid radius* ``g(fold)``. Points beyond it have no inverse, and asking for one raises
``ValueError``. With tangential terms the fold is no circle: :func:`lens_fold` is the radius of
the largest disk about the centre inside it (where the lens part's Jacobian determinant first
turns non-positive along the nearest ray), and the valid radius is that circle's image's nearest
approach to the centre. Outside the disk the model has no image (:func:`has_image`), which leaves
out a thin crescent of the map that is not yet folded and shows nothing folded.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .homography import params_to_homography
from .models import K2, K3, LENS_TERMS, MODELS, P1, P2, Model, planar_only

__all__ = ["before_fold", "has_image", "lens_fold", "radial_fold", "radial_limit", "radial_valid_radius", "invert_lens",
           "invert_radial", "undistort_points"]


def radial_fold(k: float, k2: float = 0.0, k3: float = 0.0) -> float:
    """Undistorted radius (px) of the radial map's first fold, ``inf`` if it never folds."""
    k, k2, k3 = float(k), float(k2), float(k3)
    if k2 == 0.0 and k3 == 0.0:
        return np.inf if k >= 0 else 1.0 / np.sqrt(-3.0 * k)
    # 7 k3 x^3 + 5 k2 x^2 + 3 k x + 1 = 0 in x = r^2: the smallest positive real root. Scaled by
    # a typical x (so that the coefficients are of order one) for the eigenvalue solver
    x0 = 1.0 / max(abs(k), np.sqrt(abs(k2)), np.cbrt(abs(k3)))
    c = [7.0 * k3 * x0 ** 3, 5.0 * k2 * x0 ** 2, 3.0 * k * x0, 1.0]
    while c and c[0] == 0.0:
        c.pop(0)
    roots = np.roots(c) * x0
    real = roots[(np.abs(roots.imag) <= 1e-9 * np.abs(roots)) & (roots.real > 0)].real
    return float(np.sqrt(real.min())) if real.size else np.inf


def _lens_det(r, c, s, k, k2, k3, p1, p2):
    """The lens part's Jacobian determinant at radius ``r`` in direction (``c``, ``s``) (cos, sin)."""
    x, y, r2 = r * c, r * s, r * r
    g = 1.0 + (k + (k2 + k3 * r2) * r2) * r2
    gp = k + (2.0 * k2 + 3.0 * k3 * r2) * r2  # d g / d r^2
    xx = g + 2.0 * x * x * gp + 2.0 * p1 * y + 6.0 * p2 * x
    yy = g + 2.0 * y * y * gp + 6.0 * p1 * y + 2.0 * p2 * x
    xy = 2.0 * x * y * gp + 2.0 * p1 * x + 2.0 * p2 * y
    return xx * yy - xy * xy


def _ray_folds(theta, k, k2, k3, p1, p2, reach):
    """(len(theta),) radius of the first sign change of :func:`_lens_det` along each ray, up to
    ``reach`` (inf where none): a geometric scan, then bisection."""
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    r = reach * np.geomspace(1e-6, 1.0, 1200)[None, :]
    bad = _lens_det(r, c, s, k, k2, k3, p1, p2) <= 0
    hit = bad.any(axis=1)
    j = np.argmax(bad, axis=1)
    hi = np.where(hit, r[0, j], np.inf)
    lo = np.where(hit & (j > 0), r[0, np.maximum(j - 1, 0)], 0.0)
    c, s = c[:, 0], s[:, 0]
    for _ in range(60):
        mid = 0.5 * (lo + np.where(hit, hi, 0.0))
        neg = _lens_det(mid, c, s, k, k2, k3, p1, p2) <= 0
        hi = np.where(hit & neg, mid, hi)
        lo = np.where(hit & ~neg, mid, lo)
    return np.where(hit, lo, np.inf)


@lru_cache(maxsize=256)
def _tangential_fold(k, k2, k3, p1, p2) -> float:
    rf = radial_fold(k, k2, k3)
    scales = [1.0 / np.sqrt(abs(v)) ** (1.0 / e) for v, e in ((k, 1), (k2, 2), (k3, 3)) if v != 0.0]
    scales += [1.0 / max(abs(p1), abs(p2))]
    reach = 2.0 * rf if np.isfinite(rf) else 10.0 * max(scales)
    theta = np.linspace(0.0, 2.0 * np.pi, 721)[:-1]
    f = _ray_folds(theta, k, k2, k3, p1, p2, reach)
    if not np.isfinite(f).any():
        return np.inf
    i = int(np.argmin(f))  # and finer about the closest ray
    fine = _ray_folds(theta[i] + np.linspace(-1.0, 1.0, 201) * (theta[1] - theta[0]), k, k2, k3, p1, p2, reach)
    return float(min(f[i], fine.min()))


def lens_fold(full) -> float:
    """Undistorted radius (px from the centre) of the largest disk on which the lens part of a
    full parameter vector ``full`` (15,) is one-to-one: :func:`radial_fold` without tangential terms;
    with ``p1`` or ``p2``, the nearest point where the lens part's Jacobian determinant (radial and
    tangential terms) first turns non-positive along a ray from the centre (720 rays, refined about
    the nearest; bisected to 1e-12 of the radius). ``inf`` if it never folds."""
    k, k2, k3, p1, p2 = (float(full[i]) for i in LENS_TERMS)
    if p1 == 0.0 and p2 == 0.0:
        return radial_fold(k, k2, k3)
    return _tangential_fold(k, k2, k3, p1, p2)


def _lens_limit(full) -> tuple:
    """(:func:`lens_fold`, the distorted radius inside which every point has an inverse within
    it): without tangential terms :func:`_fold_and_limit`; with them the fold circle's image's
    nearest approach to the centre (4096 points)."""
    k, k2, k3, p1, p2 = (float(full[i]) for i in LENS_TERMS)
    if p1 == 0.0 and p2 == 0.0:
        return _fold_and_limit(k, k2, k3)
    fold = lens_fold(full)
    if not np.isfinite(fold):
        return fold, np.inf
    t = np.linspace(0.0, 2.0 * np.pi, 4097)[:-1]
    u = fold * np.column_stack([np.cos(t), np.sin(t)])
    lens = MODELS["radial+k2+k3+p"]
    prm = lens.restrict(np.concatenate([[k, 0.0, 0.0], np.zeros(8), [k2, k3, p1, p2]]))
    return fold, float(np.hypot(*lens.forward(prm, u).T).min())


def has_image(model: Model, params, points) -> np.ndarray:
    """(N,) bool: which ideal points (N, 2) the model maps to an image point: in front of the
    planar part's horizon (denominator ``c1 x + c2 y + 1 > 0``) and inside the lens part's first
    fold (:func:`lens_fold`; beyond it the map turns back). The correction kernels treat the
    others as outside the input (:mod:`kernels.remap`)."""
    pts = np.asarray(points, dtype=np.float64)
    full = model.expand(params)
    with np.errstate(all="ignore"):
        ok = pts @ full[9:11] + 1.0 > 0
        if model.has_radial:
            fold = lens_fold(full)
            if np.isfinite(fold):
                u = model.forward(model.restrict(planar_only(full)), pts) - full[1:3]
                ok &= np.einsum("ij,ij->i", u, u) < fold * fold
    return ok


def _radial_g(r, k, k2, k3):
    r2 = r * r
    return r * (1.0 + (k + (k2 + k3 * r2) * r2) * r2)


def radial_valid_radius(k: float, k2: float = 0.0, k3: float = 0.0) -> float:
    """Largest distorted radius (px from the centre) that has an inverse: ``inf`` when the radial
    map never folds (k >= 0 and k2 = k3 = 0, for example)."""
    return _fold_and_limit(k, k2, k3)[1]


def _fold_and_limit(k, k2, k3):
    """(:func:`radial_fold`, :func:`radial_valid_radius`): the fold radius and its image."""
    r = radial_fold(k, k2, k3)
    return r, (np.inf if not np.isfinite(r) else float(_radial_g(r, k, k2, k3)))


def radial_limit(model: Model, params):
    """(centre (2,), valid radius) of a model's lens part (radial and tangential terms: the
    distorted radius inside which every point has an inverse, :func:`lens_fold`); the radius is
    ``inf`` without a lens part."""
    full = model.expand(params)
    if not model.has_radial:
        return full[1:3], np.inf
    return full[1:3], _lens_limit(full)[1]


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
    """(N,) bool: ideal points whose planar position lies inside ``margin`` times the lens fold
    (:func:`lens_fold`; ``1 / sqrt(-3 k)`` for k alone, always true for k >= 0), where the forward
    map is one-to-one.
    Beyond the fold, barrel distortion maps far points back into the picture."""
    full = model.expand(params)
    ideal = np.asarray(ideal, dtype=np.float64)
    fold = lens_fold(full) if model.has_radial else np.inf
    if not np.isfinite(fold):
        return np.ones(len(ideal), bool)
    p = model.forward(model.restrict(planar_only(full)), ideal)
    return np.hypot(p[:, 0] - full[1], p[:, 1] - full[2]) < margin * fold


def _radial_root(rd, k, k2, k3, fold):
    """r in [0, fold) with ``r (1 + k r^2 + k2 r^4 + k3 r^6) = rd`` (rd (N,) below the valid radius):
    Newton's method from the one-coefficient root (closed form), each step kept inside a
    bracket that shrinks around the root (bisection where a step would leave it); points leave
    the loop as they converge."""
    lo = np.zeros_like(rd)
    if np.isfinite(fold):
        hi = np.full_like(rd, fold)
    else:  # no fold (g grows without bound): double an upper bound until g(hi) >= rd
        hi = np.maximum(rd, 1.0)
        for _ in range(200):
            short = _radial_g(hi, k, k2, k3) < rd
            if not short.any():
                break
            hi = np.where(short, 2.0 * hi, hi)
    # start: the root with k alone where it exists, else rd itself
    start = rd.copy()
    if k != 0.0:
        w = k * rd * rd
        fine = (w >= -4.0 / 27.0) if k < 0 else np.ones(rd.shape, bool)
        start[fine] = rd[fine] * _radial_scale(w[fine])
    r = np.clip(start, lo, hi)

    def step(ra, la, ha, da):
        r2 = ra * ra
        g = _radial_g(ra, k, k2, k3) - da
        la = np.where(g < 0, ra, la)
        ha = np.where(g > 0, ra, ha)
        dg = 1.0 + (3.0 * k + (5.0 * k2 + 7.0 * k3 * r2) * r2) * r2
        with np.errstate(divide="ignore", invalid="ignore"):
            nxt = ra - g / dg
        nxt = np.where((nxt >= la) & (nxt <= ha), nxt, 0.5 * (la + ha))
        return nxt, la, ha, (np.abs(nxt - ra) > 4e-16 * np.maximum(nxt, 1.0)) & (g != 0)

    # a few steps over every point (from that start Newton needs two or three), then only over
    # the points still moving
    for _ in range(4):
        r, lo, hi, moving = step(r, lo, hi, rd)
    active = np.flatnonzero(moving)
    for _ in range(100):
        if not active.size:
            break
        r[active], lo[active], hi[active], moving = step(r[active], lo[active], hi[active], rd[active])
        active = active[moving]
    return r


def invert_radial(points, k: float, center, k2: float = 0.0, k3: float = 0.0) -> np.ndarray:
    """Undo ``d = p + (k r2 + k2 r2^2 + k3 r2^3) (p - c)`` with ``r2 = |p - c|^2``.

    Args:
        points: (N, 2) distorted points.
        k: radial coefficient (px^-2).
        center: (2,) distortion centre.
        k2, k3: the r^4 and r^6 coefficients (px^-4, px^-6).

    Raises:
        ValueError: a point lies beyond :func:`radial_valid_radius`.
    """
    d = np.asarray(points, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    rd2 = np.einsum("ij,ij->i", d, d)
    fold, limit = _fold_and_limit(k, k2, k3)
    bad = rd2 > limit * limit
    if bad.any():
        i = int(np.argmax(bad))
        x, y = np.asarray(points, dtype=np.float64)[i]
        terms = f"k={k:.6g}" + (f", k2={k2:.6g}" if k2 else "") + (f", k3={k3:.6g}" if k3 else "")
        raise ValueError(f"{int(bad.sum())} point(s) lie outside the valid radius {limit:.6g} px of the radial "
                         f"model ({terms}); first: ({x:.6g}, {y:.6g}) at {np.sqrt(rd2[i]):.6g} px")
    if k2 == 0.0 and k3 == 0.0:
        return d * _radial_scale(k * rd2)[:, None] + center
    rd = np.sqrt(rd2)
    r = _radial_root(rd, float(k), float(k2), float(k3), fold)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(rd > 0, r / rd, 1.0)
    return d * scale[:, None] + center


def invert_lens(points, full) -> np.ndarray:
    """Undo the lens part (radial and tangential terms, :mod:`compcal_gpu.models`) of a full
    parameter vector ``full`` (15,) at distorted ``points`` (N, 2): the radial inverse
    (:func:`invert_radial`), then, with ``p1`` or ``p2``, Newton's method on the 2x2 system to
    1e-10 px.

    Raises:
        ValueError: a point lies beyond the radial part's valid radius, or Newton's method did
            not converge (the tangential terms fold the map there).
    """
    full = np.asarray(full, dtype=np.float64)
    d = np.asarray(points, dtype=np.float64)
    if full[P1] == 0.0 and full[P2] == 0.0:
        return invert_radial(d, full[0], full[1:3], full[K2], full[K3])
    fold, limit = _lens_limit(full)
    off = d - full[1:3]
    rd = np.hypot(off[:, 0], off[:, 1])
    bad = rd > limit
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{int(bad.sum())} point(s) lie outside the valid radius {limit:.6g} px of the lens "
                         f"(with tangential terms p1={full[P1]:.6g}, p2={full[P2]:.6g}); first: "
                         f"({d[i, 0]:.6g}, {d[i, 1]:.6g}) at {rd[i]:.6g} px")
    # the radial inverse as the start, from within the radial part's own valid radius
    rlim = _fold_and_limit(full[0], full[K2], full[K3])[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        shrink = np.where(rd > 0.999 * rlim, 0.999 * rlim / rd, 1.0)
    p = invert_radial(full[1:3] + off * shrink[:, None], full[0], full[1:3], full[K2], full[K3])
    lens = MODELS["radial+k2+k3+p"]
    prm = lens.restrict(full)
    for _ in range(50):
        f, _, jx = lens.forward(prm, p, jac=True)
        step = np.linalg.solve(jx, (f - d)[:, :, None])[:, :, 0]
        p = p - step
        if np.all(np.isfinite(step)) and np.max(np.abs(step), initial=0.0) < 1e-10 * max(1.0, np.max(np.abs(p))):
            if np.isfinite(fold) and np.any(np.hypot(*(p - full[1:3]).T) > fold * (1 + 1e-9)):
                break  # a root beyond the fold: not the inverse
            return p
    raise ValueError(f"the lens inverse did not converge (tangential terms p1={full[P1]:.6g}, p2={full[P2]:.6g} "
                     "fold the map there)")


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


def undistort_points(model: Model, params, points, beyond_horizon: str = "raise") -> np.ndarray:
    """Distorted -> ideal for ``model`` at ``params`` (P,); points (N, 2). Points whose ideal
    position lies beyond the perspective's horizon raise ``ValueError`` (``beyond_horizon="raise"``)
    or come back NaN (``"nan"``)."""
    pts = np.asarray(points, dtype=np.float64)
    full = model.expand(params)
    lens = model.has_radial and bool(np.any(full[list(LENS_TERMS)] != 0.0))
    p = invert_lens(pts, full) if lens else pts
    if model.family == "projective":
        hinv = np.linalg.inv(params_to_homography(full[3:11]))
        xh = np.column_stack([p, np.ones(len(p))]) @ hinv.T
        x = xh[:, :2] / xh[:, 2:3]
    else:
        x = _invert_paper_planar(model, full, p)
    den = x @ full[9:11] + 1.0
    if beyond_horizon == "nan":
        return np.where((den > 0)[:, None], x, np.nan)
    if np.any(den <= 0):
        raise ValueError(f"{int(np.sum(den <= 0))} point(s) map beyond the horizon of the perspective "
                         "(c1 x + c2 y + 1 <= 0): no ideal position")
    return x

"""How far apart two calibrations' corrections are, over the output frame (what mrcal's
``mrcal-show-projection-diff`` does for camera models).

For each output pixel ``x`` (on a grid that includes the frame's edges) the correction of
calibration A samples the photo at ``d_A(x)`` and that of B at ``d_B(T x)``; the difference is
``|d_A(x) - d_B(T x)|`` in photo pixels. ``T`` is the identity (``fit="none"``: the same output
pixel means the same ideal point in both, which holds for the lens-only correction, ``what="lens"``,
and for two calibrations of one grid placement), or the homography of the output frame that brings
B's correction closest to A's: ``fit="similarity"`` (a turn, scale and shift: two calibrations of
one fixed camera from the grid placed elsewhere on the plane have ideal frames that differ by just
that, so what is left is the difference of the cameras, a changed tilt included: "has the camera
moved?") or ``"homography"`` (which also absorbs any difference of the planar parts, a moved camera's
among them, and leaves the lenses' difference). ``T`` says how the frames differ. The fit is least
squares in photo pixels over the points where both have an image, started from the normalised DLT
(or the linear least-squares similarity) of ``x -> B^-1(d_A(x))``.

Where both calibrations carry their fit's covariance, the difference is also given in units of its
own noise: the Mahalanobis length ``sqrt(D^T (S_A + S_B)^-1 D)`` of ``D = d_A(x) - d_B(T x)`` with
``S_A``, ``S_B`` the sampled positions' covariances (:func:`compcal_gpu.uncertainty.position_covariance`;
the fitted ``T``'s own uncertainty is not counted). Below about 3 everywhere, the two calibrations
agree as well as their photos allow.

Samples where either correction has no image (beyond a fold or the horizon) or samples outside the
photo are left out (NaN).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .calibration import Calibration, _frame_samples
from .homography import dlt_homography, homography_to_params, params_to_homography
from .inverse import has_image, radial_limit, undistort_points
from .lm import levenberg_marquardt

__all__ = ["CalibrationDiff", "FITS", "compare_calibrations"]

#: ``fit`` choices of :func:`compare_calibrations`.
FITS = ("none", "similarity", "homography")


@dataclass
class CalibrationDiff:
    """What :func:`compare_calibrations` found.

    Attributes:
        xs: (Ws,) output-pixel x of the grid's columns.
        ys: (Hs,) output-pixel y of its rows.
        distance: (Hs, Ws) ``|d_A(x) - d_B(T x)|`` (photo px), NaN where not compared.
        noise: (Hs, Ws) the same in units of its standard deviation (Mahalanobis), or None where a
            calibration has no fit covariance.
        median, rms, max: of ``distance`` over the compared samples (px); ``max`` at ``max_at`` (x, y).
        centre: ``distance`` at the frame's centre (NaN where not compared there).
        noise_median, noise_max: of ``noise`` (None without it).
        transform: (3, 3) ``T``, output pixel of A -> output pixel of B (the identity for ``fit="none"``).
        compared: the fraction of the grid's samples compared.
        what, fit: as asked.
    """

    xs: np.ndarray
    ys: np.ndarray
    distance: np.ndarray
    noise: np.ndarray | None
    median: float
    rms: float
    max: float
    max_at: tuple
    centre: float
    noise_median: float | None
    noise_max: float | None
    transform: np.ndarray
    compared: float
    what: str
    fit: str

    def summary(self) -> str:
        """One line: the difference's median, rms, max (where) and centre, its noise units, the fit."""
        x, y = self.max_at
        noise = (f"; in units of the two fits' noise: median {self.noise_median:.3g}, max {self.noise_max:.3g}"
                 if self.noise is not None else "")
        frame = ""
        if self.fit != "none":
            t = self.transform
            frame = (f"; B's frame fitted to A's ({self.fit}: shift {t[0, 2]:.3g}, {t[1, 2]:.3g} px, "
                     f"scale {np.sqrt(abs(np.linalg.det(t[:2, :2]))):.6g})")
        return (f"difference of the {'lens-only ' if self.what == 'lens' else ''}corrections over "
                f"{100 * self.compared:.0f} % of the frame: median {self.median:.3g} px, rms {self.rms:.3g} px, "
                f"max {self.max:.3g} px at ({x:.0f}, {y:.0f}), centre {self.centre:.3g} px{noise}{frame}")

    def to_dict(self) -> dict:
        """The statistics as a JSON-ready dict (no grids)."""
        return {"what": self.what, "fit": self.fit, "compared_fraction": self.compared, "median_px": self.median,
                "rms_px": self.rms, "max_px": self.max, "max_at": list(self.max_at), "centre_px": self.centre,
                "noise_median": self.noise_median, "noise_max": self.noise_max,
                "transform": self.transform.tolist()}


def _apply(t, pts):
    q = pts @ t[:2, :2].T + t[:2, 2]
    return q / (pts @ t[2, :2] + t[2, 2])[:, None]


def _usable(cal: Calibration, pts) -> tuple:
    """(positions (N, 2) the correction samples for ideal ``pts`` (N, 2), (N,) bool where it has an
    image there that falls inside the photo)."""
    with np.errstate(all="ignore"):
        at = cal.distort(pts)
        ok = has_image(cal.model, cal.params, pts) & np.all(np.isfinite(at), axis=1) & cal._in_photo(at)
    return at, ok


def _homography_jacobian(p, pts):
    """(N, 2, 8) derivative of ``H(p) x`` for the ``a1..c2`` parameters (:func:`params_to_homography`)."""
    h = params_to_homography(p)
    x, y = pts[:, 0], pts[:, 1]
    w = h[2, 0] * x + h[2, 1] * y + 1.0
    u = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w
    v = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w
    j = np.zeros((len(pts), 2, 8))
    j[:, 0, 0], j[:, 0, 1], j[:, 0, 2] = x / w, y / w, 1.0 / w
    j[:, 1, 3], j[:, 1, 4], j[:, 1, 5] = x / w, y / w, 1.0 / w
    j[:, 0, 6], j[:, 0, 7] = -u * x / w, -u * y / w
    j[:, 1, 6], j[:, 1, 7] = -v * x / w, -v * y / w
    return j


def _similarity_jacobian(p, pts):
    """(N, 2, 4) derivative of ``[[a, -b, tx], [b, a, ty]] x`` for ``p = (a, b, tx, ty)``."""
    j = np.zeros((len(pts), 2, 4))
    j[:, 0, 0], j[:, 0, 1], j[:, 0, 2] = pts[:, 0], -pts[:, 1], 1.0
    j[:, 1, 0], j[:, 1, 1], j[:, 1, 3] = pts[:, 1], pts[:, 0], 1.0
    return j


def _similarity_matrix(p):
    a, b, tx, ty = p
    return np.array([[a, -b, tx], [b, a, ty], [0.0, 0.0, 1.0]])


def _fit_frame(a_at, pts, b: Calibration, kind="homography"):
    """The homography (``kind="homography"``) or similarity (``"similarity"``: turn, scale and
    shift) T (3, 3) of the output frame with ``d_B(T x)`` closest to ``a_at`` (N, 2) = ``d_A(x)``
    for ideal ``pts`` (N, 2), in photo px (see the module text)."""
    centre, limit = radial_limit(b.model, b.params)
    inside = np.hypot(*(a_at - centre).T) < 0.999 * limit if np.isfinite(limit) else np.ones(len(pts), bool)
    if inside.sum() < 8:
        raise ValueError("too few points where both calibrations have an image to fit the frame's homography")
    src, at = pts[inside], a_at[inside]
    with np.errstate(all="ignore"):  # those beyond B's horizon come back NaN
        dst = undistort_points(b.model, b.params, at, beyond_horizon="nan")
    keep = np.all(np.isfinite(dst), axis=1)
    if keep.sum() < 8:
        raise ValueError("too few points where both calibrations have an image to fit the frame's homography")
    src, at, dst = src[keep], at[keep], dst[keep]
    if kind == "homography":
        p0, matrix, dmatrix = homography_to_params(dlt_homography(src, dst)), params_to_homography, _homography_jacobian
    else:  # linear least squares for (a, b, tx, ty), then the same refinement in photo px
        rows = np.zeros((2 * len(src), 4))
        rows[0::2] = np.column_stack([src[:, 0], -src[:, 1], np.ones(len(src)), np.zeros(len(src))])
        rows[1::2] = np.column_stack([src[:, 1], src[:, 0], np.zeros(len(src)), np.ones(len(src))])
        p0 = np.linalg.lstsq(rows, dst.reshape(-1), rcond=None)[0]
        matrix, dmatrix = _similarity_matrix, _similarity_jacobian

    def fun(p, jac):
        q = _apply(matrix(p), src)
        if not jac:
            return (b.distort(q) - at).reshape(-1)
        d, _, jx = b.model.forward(b.params, q, jac=True)
        return (d - at).reshape(-1), np.einsum("nij,njk->nik", jx, dmatrix(p, src)).reshape(-1, len(p))

    res = levenberg_marquardt(fun, p0, max_iter=100)
    return matrix(res.x)


def compare_calibrations(a: Calibration, b: Calibration, what: str = "all", fit: str = "none",
                         samples: int = 64) -> CalibrationDiff:
    """The difference of calibration ``b``'s correction from ``a``'s over ``a``'s output frame
    (see the module text).

    Args:
        a, b: calibrations of photos of one size.
        what: "all" (the full correction) or "lens" (the lens-only one, ``--what lens``).
        fit: "none", "similarity" or "homography" (:data:`FITS`).
        samples: the grid has ``samples`` x ``samples`` output pixels, edges included (>= 2).

    Raises:
        ValueError: photos of different sizes, a bad ``what``, ``fit`` or ``samples``, or no output
            pixel where both corrections have an image.
    """
    if what not in ("all", "lens"):
        raise ValueError(f"what must be 'all' or 'lens', got {what!r}")
    if fit not in FITS:
        raise ValueError(f"fit must be one of {', '.join(FITS)}, got {fit!r}")
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 2:
        raise ValueError(f"samples must be an integer of at least 2, got {samples!r}")
    if tuple(a.size) != tuple(b.size):
        raise ValueError(f"the calibrations are of photos of different sizes ({a.size[0]}x{a.size[1]} and "
                         f"{b.size[0]}x{b.size[1]}): not comparable pixel for pixel")
    ua, ub = (a.lens_only(), b.lens_only()) if what == "lens" else (a, b)
    w, h = a.size
    n = int(samples)
    pts = np.vstack([_frame_samples(w, h, n), [(w - 1) / 2.0, (h - 1) / 2.0]])
    a_at, a_ok = _usable(ua, pts)
    if not a_ok.any():
        raise ValueError("calibration A's correction has no image anywhere in its frame")
    t = np.eye(3) if fit == "none" else _fit_frame(a_at[a_ok], pts[a_ok], ub, fit)
    with np.errstate(all="ignore"):
        q = _apply(t, pts)
    b_at, b_ok = _usable(ub, q)
    ok = a_ok & b_ok
    if not ok[:-1].any():
        raise ValueError("nowhere in the frame do both corrections have an image inside the photo: nothing to compare")
    dist = np.where(ok, np.hypot(*(a_at - b_at).T), np.nan)
    noise = None
    try:
        from .uncertainty import position_covariance

        with np.errstate(all="ignore"):  # NaN where a sample has no image
            s = position_covariance(a, pts, what) + position_covariance(b, q, what)
            d = a_at - b_at
            det = s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] ** 2
            m2 = (d[:, 0] ** 2 * s[:, 1, 1] - 2 * d[:, 0] * d[:, 1] * s[:, 0, 1] + d[:, 1] ** 2 * s[:, 0, 0]) / det
        noise = np.where(ok & (det > 0), np.sqrt(np.maximum(m2, 0.0)), np.nan)
    except ValueError:  # a calibration without a fit's covariance (written by hand or imported)
        pass
    grid, centre = dist[:-1].reshape(n, n), float(dist[-1])
    fin = grid[np.isfinite(grid)]
    k = int(np.nanargmax(grid))
    xs, ys = np.linspace(0.0, w - 1.0, n), np.linspace(0.0, h - 1.0, n)
    nz = None if noise is None else noise[:-1].reshape(n, n)
    nfin = None if nz is None else nz[np.isfinite(nz)]
    has_noise = nfin is not None and nfin.size > 0
    return CalibrationDiff(xs, ys, grid, nz if has_noise else None, float(np.median(fin)),
                           float(np.sqrt(np.mean(fin ** 2))), float(fin.max()), (float(xs[k % n]), float(ys[k // n])),
                           centre, float(np.median(nfin)) if has_noise else None,
                           float(nfin.max()) if has_noise else None, t, float(fin.size) / (n * n), what, fit)

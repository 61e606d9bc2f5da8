"""How far off the correction may be, and where: the fit's coefficient covariance carried to the
input position that each output pixel samples (what mrcal calls projection uncertainty).

The correction of output pixel ``x`` samples the photo at ``d(x; p)``; with the fitted
coefficients ``p`` uncertain by their covariance ``S`` (``sigma^2 (J^T J)^-1`` of the fit, in the
model's slot order), that position is uncertain by the 2x2 covariance ``D S D^T`` with
``D = d d / d p`` (the model's analytic Jacobian), to first order. Near the grid's points it is
about the detection noise divided by the square root of the points' number; beyond the grid it
grows with the distance the fit extrapolates over.

Only the detection noise is counted (the residuals' scatter): a model that cannot follow the lens
(a missing r^4 term) adds an error this does not see; the fit's residuals show that one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .calibration import Calibration
from .inverse import has_image
from .models import PLANAR_SLOTS

__all__ = ["UncertaintyMap", "position_covariance", "position_sigma", "uncertainty_map"]


def _covariance(cal: Calibration) -> np.ndarray:
    """The fit's (P, P) coefficient covariance, validated."""
    cov = cal.fit.get("covariance") if cal.fit else None
    if cov is None:
        raise ValueError("no fit covariance in the calibration (it was not made by a fit)")
    cov = np.asarray(cov, dtype=np.float64)
    p = cal.model.n_params
    if cov.shape != (p, p) or not np.all(np.isfinite(cov)):
        raise ValueError(f"the calibration's fit covariance must be a finite {p}x{p} matrix, got shape {cov.shape}")
    return cov


def position_covariance(cal: Calibration, points, what: str = "all") -> np.ndarray:
    """(N, 2, 2) covariance (px^2) of the input position the correction samples for each ideal
    point of ``points`` (N, 2): ``D S D^T`` (see the module text). ``what="lens"``: of the
    correction that removes only the lens part (``--what lens``): the lens-only map's Jacobian
    with respect to the lens coefficients (k, xc, yc, k2, k3, p1, p2) and their block of ``S``.

    Raises ``ValueError`` where the calibration has no fit covariance, ``points`` is not (N, 2)
    or ``what`` is not "all" or "lens"."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {pts.shape}")
    if what not in ("all", "lens"):
        raise ValueError(f"what must be 'all' or 'lens', got {what!r}")
    cov = _covariance(cal)
    used = cal.lens_only() if what == "lens" else cal
    with np.errstate(all="ignore"):  # on the horizon the map divides by zero: NaN there
        _, jp, _ = used.model.forward(used.params, pts, jac=True)
    if what == "lens":
        jp[:, :, [i for i, n in enumerate(cal.model.slots) if n in PLANAR_SLOTS]] = 0.0
    return np.einsum("nip,pq,njq->nij", jp, cov, jp)


def position_sigma(cal: Calibration, points, what: str = "all") -> np.ndarray:
    """(N,) 1-sigma uncertainty (px) of the sampled input position for each ideal point (N, 2) in
    its worst direction: the square root of the larger eigenvalue of :func:`position_covariance`
    (``what`` as there)."""
    c = position_covariance(cal, points, what)
    a, b, d = c[:, 0, 0], c[:, 0, 1], c[:, 1, 1]
    return np.sqrt(np.maximum(0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b), 0.0))


@dataclass
class UncertaintyMap:
    """:func:`position_sigma` on a grid of output pixels.

    Attributes:
        xs: (Ws,) output-pixel x of the grid's columns.
        ys: (Hs,) output-pixel y of its rows.
        sigma: (Hs, Ws) 1-sigma uncertainty (px), NaN where the model has no image.
        median: the median of ``sigma`` over the frame (px).
        max: its largest value (px), at ``max_at`` (x, y).
        centre: its value at the frame's centre (px).
    """

    xs: np.ndarray
    ys: np.ndarray
    sigma: np.ndarray
    median: float
    max: float
    max_at: tuple
    centre: float

    def within(self, points) -> float:
        """The largest ``sigma`` inside the convex hull of ``points`` (N, 2) output pixels, say the
        grid's ideal points (NaN where no grid node falls inside)."""
        import cv2

        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
            raise ValueError(f"points must have shape (N, 2) with N >= 3, got {pts.shape}")
        hull = cv2.convexHull(pts.astype(np.float32))[:, 0, :].astype(np.float64)
        edge = np.roll(hull, -1, axis=0) - hull
        xx, yy = np.meshgrid(self.xs, self.ys)
        g = np.column_stack([xx.ravel(), yy.ravel()])
        # a sample is inside (or on) the hull where it lies on one side of every edge
        side = edge[None, :, 0] * (g[:, None, 1] - hull[None, :, 1]) - edge[None, :, 1] * (g[:, None, 0] - hull[None, :, 0])
        inside = ((side >= 0).all(axis=1) | (side <= 0).all(axis=1)).reshape(self.sigma.shape)
        v = self.sigma[inside & np.isfinite(self.sigma)]
        return float(v.max()) if v.size else float("nan")


def uncertainty_map(cal: Calibration, size=None, samples: int = 64, what: str = "all") -> UncertaintyMap:
    """:func:`position_sigma` (``what`` as there) over an output frame (``size`` (width, height),
    default the calibration's) on a ``samples`` x ``samples`` grid that includes the frame's edges."""
    w, h = (int(v) for v in (size if size is not None else cal.size))
    if w < 1 or h < 1:
        raise ValueError(f"size must be two positive integers (width, height), got {size!r}")
    if int(samples) < 2:
        raise ValueError(f"samples must be at least 2, got {samples!r}")
    xs = np.linspace(0.0, w - 1.0, int(samples))
    ys = np.linspace(0.0, h - 1.0, int(samples))
    xx, yy = np.meshgrid(xs, ys)
    pts = np.column_stack([xx.ravel(), yy.ravel()])
    sig = position_sigma(cal, pts, what)
    used = cal.lens_only() if what == "lens" else cal
    sig[~has_image(used.model, used.params, pts)] = np.nan
    sig = sig.reshape(len(ys), len(xs))
    fin = np.isfinite(sig)
    if not fin.any():
        raise ValueError("the model has no image anywhere in the frame; no uncertainty to map")
    k = int(np.nanargmax(sig))
    centre = float(position_sigma(cal, [[(w - 1) / 2.0, (h - 1) / 2.0]], what)[0])
    return UncertaintyMap(xs, ys, sig, float(np.median(sig[fin])), float(sig.flat[k]),
                          (float(xx.flat[k]), float(yy.flat[k])), centre)

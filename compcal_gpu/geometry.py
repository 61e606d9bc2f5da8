"""Output geometry of a correction: which ideal point each output pixel shows.

Output pixel (xo, yo) shows the ideal point ``(xo * scale + origin[0], yo * scale + origin[1])``.

Modes:
- ``"same"`` (default): ``scale = 1`` and ``origin = (0, 0)`` unless given: output pixel (x, y) is
  the ideal point (x, y); the output size defaults to the input size.
- ``"full"``: scale and origin chosen so that the whole corrected field (every ideal point whose
  distorted position lies in the input image) fits in the output.
- ``"crop"``: the largest all-valid rectangle of the output's aspect ratio fills the output (no
  pixel outside the input).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .inverse import before_fold, radial_limit, undistort_points

__all__ = ["OutputGeometry", "output_geometry", "MODES"]

MODES = ("same", "full", "crop")


@dataclass(frozen=True)
class OutputGeometry:
    """Output size (width, height), and ideal = output pixel * scale + origin."""

    size: tuple
    scale: float
    origin: tuple


def _border_points(w, h, n=256):
    xs = np.linspace(0.0, w - 1.0, n)
    ys = np.linspace(0.0, h - 1.0, n)
    return np.concatenate([np.column_stack([xs, np.zeros(n)]), np.column_stack([xs, np.full(n, h - 1.0)]),
                           np.column_stack([np.zeros(n), ys]), np.column_stack([np.full(n, w - 1.0), ys])])


def _valid_forward(model, params, ideal, w, h):
    """Ideal points whose forward image lies inside the input and before the radial fold."""
    d = model.forward(params, ideal)
    ok = (d[:, 0] >= 0) & (d[:, 0] <= w - 1) & (d[:, 1] >= 0) & (d[:, 1] <= h - 1)
    return ok & before_fold(model, params, ideal)


def _field_points(model, params, w, h):
    """Ideal positions of the input border (those that have an inverse)."""
    pts = _border_points(w, h)
    centre, lim = radial_limit(model, params)
    if np.isfinite(lim):
        pts = pts[np.hypot(pts[:, 0] - centre[0], pts[:, 1] - centre[1]) < 0.999 * lim]
    if len(pts) == 0:
        raise ValueError("no point of the input border has an ideal position (distortion too strong)")
    return undistort_points(model, params, pts)


def _pair(value, name, form, kind=int):
    """Two numbers, else ``ValueError`` naming the argument."""
    try:
        a, b = value
        return kind(a), kind(b)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {form}, got {value!r}") from None


def output_geometry(model, params, input_size, output_size=None, mode="same", scale=None, origin=None):
    """Resolve the output geometry.

    Args:
        model, params: the distortion (the forward map ideal -> input pixels).
        input_size: (width, height) of the input.
        output_size: (width, height) of the output; default the input size.
        mode: one of :data:`MODES`.
        scale, origin: explicit values (mode ``"same"`` only).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    w, h = (int(v) for v in input_size)
    wo, ho = _pair(output_size or input_size, "output_size", "(width, height)")
    if wo < 1 or ho < 1:
        raise ValueError(f"output_size must be positive, got {output_size!r}")
    if mode == "same":
        s = 1.0 if scale is None else float(scale)
        o = (0.0, 0.0) if origin is None else _pair(origin, "origin", "(x, y)", float)
        if not (np.isfinite(s) and s > 0) or not np.all(np.isfinite(o)):
            raise ValueError(f"scale must be positive and origin finite, got scale={scale!r}, origin={origin!r}")
        return OutputGeometry((wo, ho), s, o)
    if scale is not None or origin is not None:
        raise ValueError(f"scale and origin are chosen by mode {mode!r}; give them only with mode 'same'")
    field = _field_points(model, params, w, h)
    if mode == "full":
        lo, hi = field.min(axis=0), field.max(axis=0)
        s = max((hi[0] - lo[0]) / max(wo - 1, 1), (hi[1] - lo[1]) / max(ho - 1, 1))
        centre = 0.5 * (lo + hi)
        return OutputGeometry((wo, ho), float(s), tuple(centre - s * np.array([(wo - 1) / 2, (ho - 1) / 2])))
    # crop: grow a rectangle of the output's aspect around the ideal image of the input centre
    centre = undistort_points(model, params, np.array([[(w - 1) / 2.0, (h - 1) / 2.0]]))[0]
    half = np.array([(wo - 1) / 2.0, (ho - 1) / 2.0])
    unit = _border_points(wo, ho, 128) - half  # the output border around its centre, in output px
    lo_s, hi_s = 0.0, 4.0 * max(w, h) / max(wo, ho, 1)
    if not _valid_forward(model, params, centre + lo_s * unit + 1e-9, w, h).all():
        raise ValueError("the input centre has no valid neighbourhood: cannot crop")
    for _ in range(60):
        mid = 0.5 * (lo_s + hi_s)
        if _valid_forward(model, params, centre + mid * unit, w, h).all():
            lo_s = mid
        else:
            hi_s = mid
    s = lo_s
    if s <= 0:
        raise ValueError("no all-valid rectangle found")
    return OutputGeometry((wo, ho), float(s), tuple(centre - s * half))

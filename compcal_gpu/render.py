"""Synthetic target renderer: line grids, chessboards and dot grids photographed through a model.

Every output (distorted) pixel is supersampled ``ss x ss`` times; each sample is taken back to the
ideal image through the exact inverse map and the target is evaluated there, so edges are
anti-aliased and the truth is exact. Optional blur, noise, uneven light, JPEG compression and
cropping follow. The truth lists every lattice point of the target with its index, ideal position,
distorted position and whether it is visible in the image.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from .calibration import Calibration
from .inverse import before_fold, radial_limit

__all__ = ["RenderSpec", "Rendered", "render"]

TARGETS = ("lines", "chessboard", "dots")


@dataclass
class RenderSpec:
    """What to render.

    Attributes:
        target: ``"lines"``, ``"chessboard"`` or ``"dots"``.
        size: (width, height) of the photo.
        spacing: lattice spacing in ideal px.
        origin: ideal position of lattice index (0, 0); default the image centre.
        extent: (i_min, i_max, j_min, j_max) of lattice indices drawn; default: far beyond the
            image (the target runs off every edge). Chessboard squares span [i_min, i_max) etc.
        line_width: line width in ideal px (lines); dot radius is ``dot_radius``.
        dot_radius: dot radius in ideal px.
        dark_on_light: dark target on a light background.
        supersample: samples per pixel along each axis.
        blur: Gaussian blur sigma in px (0 for none).
        noise: Gaussian noise sigma in grey levels.
        light: relative amplitude of a smooth illumination gradient (0 for even light).
        jpeg: JPEG quality 1..100, or 0 for none.
        crop: (x, y, width, height) of the photo to keep, or None.
        occlude: fraction of lattice points hidden under background-coloured discs.
        seed: random seed for noise, light and occlusion.
    """

    target: str = "lines"
    size: tuple = (1280, 960)
    spacing: float = 40.0
    origin: tuple | None = None
    extent: tuple | None = None
    line_width: float = 3.0
    dot_radius: float = 8.0
    dark_on_light: bool = True
    supersample: int = 4
    blur: float = 0.0
    noise: float = 0.0
    light: float = 0.0
    jpeg: int = 0
    crop: tuple | None = None
    occlude: float = 0.0
    seed: int = 0


@dataclass
class Rendered:
    """A rendered photo (H, W) uint8 and its truth."""

    image: np.ndarray
    indices: np.ndarray  # (M, 2) int lattice indices (i, j) of the target's points
    ideal: np.ndarray  # (M, 2) ideal positions
    points: np.ndarray  # (M, 2) true positions in the photo (after crop)
    visible: np.ndarray  # (M,) bool, inside the photo (1 px margin), in front of the fold, not occluded
    spec: RenderSpec = field(default_factory=RenderSpec)
    calibration: Calibration | None = None

    def truth_dict(self) -> dict:
        return {"format": "compcal-truth/1", "spec": {k: v for k, v in vars(self.spec).items()},
                "calibration": self.calibration.to_dict() if self.calibration else None,
                "points": [{"i": int(i), "j": int(j), "ideal": [float(a), float(b)], "x": float(x), "y": float(y),
                            "visible": bool(v)}
                           for (i, j), (a, b), (x, y), v in zip(self.indices, self.ideal, self.points, self.visible)]}

    def truth_json(self) -> str:
        return json.dumps(self.truth_dict(), indent=1, allow_nan=False)


def _pattern(spec: RenderSpec, u, v, valid):
    """Target coverage in [0, 1] (1 = ink) of one supersample at lattice coordinates u, v.

    Each supersample is itself a box 1/ss px wide across the nearest edge (coverage ramps
    linearly within half a sample of it), so that edge positions are not quantised to the sample
    grid: binary samples would bias rendered line centres by up to 1 / (2 ss) px."""
    i0, i1, j0, j1 = spec.extent
    ramp = spec.supersample * spec.spacing  # lattice units -> samples

    def soft(dist):  # signed distance (lattice units, > 0 inside) -> coverage
        return np.clip(0.5 + dist * ramp, 0.0, 1.0)

    ru, rv = np.round(u), np.round(v)
    if spec.target == "lines":
        half = 0.5 * spec.line_width / spec.spacing
        in_u = (ru >= i0) & (ru <= i1) & (v >= j0 - half) & (v <= j1 + half)
        in_v = (rv >= j0) & (rv <= j1) & (u >= i0 - half) & (u <= i1 + half)
        cov = np.maximum(np.where(in_u, soft(half - np.abs(u - ru)), 0.0),
                         np.where(in_v, soft(half - np.abs(v - rv)), 0.0))
    elif spec.target == "chessboard":
        fu, fv = np.floor(u), np.floor(v)
        inside = (fu >= i0) & (fu < i1) & (fv >= j0) & (fv < j1)
        # coverage of an even cell along each axis, ramped across the nearest edge
        pu = soft(np.where(fu % 2 == 0, 1.0, -1.0) * np.minimum(u - fu, fu + 1 - u))
        pv = soft(np.where(fv % 2 == 0, 1.0, -1.0) * np.minimum(v - fv, fv + 1 - v))
        cov = np.where(inside, pu * pv + (1 - pu) * (1 - pv), 0.0)
    else:
        r = spec.dot_radius / spec.spacing
        inside = (ru >= i0) & (ru <= i1) & (rv >= j0) & (rv <= j1)
        cov = np.where(inside, soft(r - np.hypot(u - ru, v - rv)), 0.0)
    return np.where(valid, cov, 0.0).astype(np.float32)


def render(cal: Calibration, spec: RenderSpec) -> Rendered:
    """Render ``spec`` as photographed through ``cal`` (ideal -> photo map)."""
    import cv2

    if spec.target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {spec.target!r}")
    w, h = (int(v) for v in spec.size)
    if w < 8 or h < 8:
        raise ValueError(f"size must be at least 8x8, got {spec.size!r}")
    if not spec.spacing > 2:
        raise ValueError(f"spacing must be > 2 px, got {spec.spacing!r}")
    for name in ("blur", "noise", "line_width", "dot_radius"):
        v = getattr(spec, name)
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
    if not 0 <= spec.light < 1:
        raise ValueError(f"light must be in [0, 1) (a relative amplitude), got {spec.light!r}")
    if not (spec.jpeg == 0 or 1 <= spec.jpeg <= 100):
        raise ValueError(f"jpeg must be a quality 1..100 or 0 for none, got {spec.jpeg!r}")
    if not 0 <= spec.occlude <= 1:
        raise ValueError(f"occlude must be a fraction in [0, 1], got {spec.occlude!r}")
    if int(spec.supersample) < 1:
        raise ValueError(f"supersample must be at least 1, got {spec.supersample!r}")
    if spec.crop is not None:
        cx, cy, cw, ch = (int(v) for v in spec.crop)
        if cx < 0 or cy < 0 or cw < 8 or ch < 8 or cx + cw > w or cy + ch > h:
            raise ValueError(f"crop must be x,y,w,h inside the {w}x{h} photo (w, h >= 8), got {spec.crop!r}")
    ss = int(spec.supersample)
    origin = spec.origin if spec.origin is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
    spec = RenderSpec(**{**vars(spec), "origin": tuple(float(v) for v in origin)})
    if spec.extent is None:
        n = int(np.ceil(2 * max(w, h) / spec.spacing)) + 2
        spec.extent = (-n, n, -n, n)
    # supersampled photo positions -> ideal positions
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    acc = np.zeros((h, w), np.float32)
    model, params = cal.model, cal.params
    centre, lim = radial_limit(model, params)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    for oy in offs:
        for ox in offs:
            pts = np.column_stack([(xs + ox).ravel(), (ys + oy).ravel()])
            valid = np.hypot(pts[:, 0] - centre[0], pts[:, 1] - centre[1]) < 0.999 * lim
            ideal = np.full_like(pts, np.nan)
            ideal[valid] = cal.undistort(pts[valid])
            u = (ideal[:, 0] - spec.origin[0]) / spec.spacing
            v = (ideal[:, 1] - spec.origin[1]) / spec.spacing
            acc += _pattern(spec, np.nan_to_num(u), np.nan_to_num(v), valid).reshape(h, w)
    cover = acc / (ss * ss)
    lo, hi = (40.0, 215.0) if spec.dark_on_light else (215.0, 40.0)
    rng = np.random.default_rng(spec.seed)
    # truth: every lattice point of the target, its photo position, and whether it is in front of
    # the radial fold (beyond it, barrel distortion folds far points back into the picture)
    i0, i1, j0, j1 = spec.extent
    jj, ii = np.mgrid[j0:j1 + 1, i0:i1 + 1]
    idx = np.column_stack([ii.ravel(), jj.ravel()])
    ideal = idx * spec.spacing + np.asarray(spec.origin)
    pts = cal.distort(ideal)
    front = before_fold(model, params, ideal, 0.999)
    hidden = np.zeros(len(pts), bool)
    if spec.occlude > 0:
        # discs of background over a random subset of the lattice points (a finger, dirt, a label)
        hidden = (rng.uniform(size=len(pts)) < spec.occlude) & front
        rad = int(round(0.3 * spec.spacing))
        for x, y in pts[hidden]:
            if -rad <= x <= w + rad and -rad <= y <= h + rad:
                cv2.circle(cover, (int(round(x)), int(round(y))), rad, 0.0, -1)
    img = hi + (lo - hi) * cover
    if spec.light:
        gx = np.linspace(-1, 1, w)[None, :]
        gy = np.linspace(-1, 1, h)[:, None]
        a, b, c = rng.uniform(-1, 1, 3)
        img = img * (1.0 + spec.light * (a * gx + b * gy + c * gx * gy) / 3.0)
    if spec.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), spec.blur)
    if spec.noise > 0:
        img = img + rng.normal(0, spec.noise, img.shape)
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    if spec.jpeg:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(spec.jpeg)])
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    cx, cy = 0, 0
    if spec.crop is not None:
        cx, cy, cw, ch = (int(v) for v in spec.crop)
        img = img[cy:cy + ch, cx:cx + cw].copy()
        pts = pts - [cx, cy]
    hh, ww = img.shape
    vis = front & (pts[:, 0] >= 1) & (pts[:, 0] <= ww - 2) & (pts[:, 1] >= 1) & (pts[:, 1] <= hh - 2)
    vis &= ~hidden
    return Rendered(img, idx, ideal, pts, vis, spec, cal)

"""The calibration object and its JSON file (``"format": "compcal/1"``, SPEC.md section 4).

Example file::

    {
      "format": "compcal/1",
      "model": "projective",
      "coefficients": {"k": -1e-06, "xc": 300.0, ...},
      "ideal": {"size": [600, 600], "spacing": 50.0, "origin": [300.0, 300.0]},
      "fit": {"rms": 0.12, "max": 0.31, "n_points": 81, "success": true, "message": "...",
              "covariance": [[...], ...], "stderr": {"k": 1e-9, ...}},
      "source": {"name": "grid.png", "sha256": "..."},
      "created_by": "compcal-gpu 0.1.0"
    }

``ideal.size`` is (width, height) of the corrected image; ``ideal.origin`` is the pixel position of
lattice index (0, 0) and ``ideal.spacing`` the grid spacing in px, so the ideal point of index
(i, j) is ``(i * spacing + origin[0], j * spacing + origin[1])`` (SPEC.md section 3). Optional
``ideal.pitch`` and ``ideal.unit`` (``calibrate --pitch 5mm``) are the grid's spacing on the plane,
say 5.0 and "mm": then an ideal point is at ``((x - origin[0]) / spacing * pitch, (y - origin[1]) /
spacing * pitch)`` on the plane, from the grid's point of index (0, 0) along its rows and columns
(:meth:`Calibration.to_plane`).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from ._io import atomic_write_bytes
from .inverse import has_image, radial_limit, undistort_points
from .models import Model, get_model, planar_only

__all__ = ["Calibration", "CalibrationError", "FORMAT", "UNITS", "file_sha256"]

FORMAT = "compcal/1"
#: The plane's length units ``ideal.unit`` may name.
UNITS = ("um", "mm", "cm", "m", "in")
_FLOAT32_MAX = float(np.finfo(np.float32).max)


class CalibrationError(ValueError):
    """A calibration file or object is invalid; the message names the file and the problem."""


def file_sha256(path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _finite_number(value, what):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CalibrationError(f"{what} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise CalibrationError(f"{what} is not finite ({value!r})")
    return float(value)


@dataclass
class Calibration:
    """A fitted distortion model plus the ideal-image geometry.

    Attributes:
        model: the :class:`~compcal_gpu.models.Model`.
        params: (P,) pixel-space coefficients in the model's slot order.
        size: (width, height) of the ideal (corrected) image, px.
        spacing: grid spacing in the ideal image, px (None if not from a grid).
        origin: (2,) ideal position of lattice index (0, 0), px.
        fit: fit statistics (``rms``, ``max``, ``n_points``, ``covariance``, ...).
        source: ``{"name": ..., "sha256": ...}`` of the calibration image, or None.
        pitch: the grid's spacing on the plane in ``unit`` (None: not known).
        unit: one of :data:`UNITS`.
    """

    model: Model
    params: np.ndarray
    size: tuple
    spacing: float | None = None
    origin: tuple = (0.0, 0.0)
    fit: dict = field(default_factory=dict)
    source: dict | None = None
    pitch: float | None = None
    unit: str = "mm"

    def __post_init__(self):
        self.model = get_model(self.model)
        self.params = np.asarray(self.params, dtype=np.float64)
        if self.params.shape != (self.model.n_params,):
            raise CalibrationError(f"params must have shape ({self.model.n_params},) for model "
                                   f"{self.model.name!r}, got {self.params.shape}")
        if not np.all(np.isfinite(self.params)):
            raise CalibrationError(f"coefficients must be finite, got {self.coefficients}")
        big = [s for s, v in zip(self.model.slots, self.params) if abs(v) > _FLOAT32_MAX]
        if big:
            raise CalibrationError(f"coefficient {big[0]!r} = {self.coefficients[big[0]]:g} is beyond float32 "
                                   f"range (the kernels' arithmetic); not a calibration of a camera")
        if (len(self.size) != 2 or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1
                                       for v in self.size)):
            raise CalibrationError(f"size must be two positive integers (width, height), got {self.size!r}")
        self.size = (int(self.size[0]), int(self.size[1]))
        if self.unit not in UNITS:
            raise CalibrationError(f"unit must be one of {', '.join(UNITS)}, got {self.unit!r}")
        if self.pitch is not None:
            if isinstance(self.pitch, bool) or not isinstance(self.pitch, (int, float)) or not (
                    math.isfinite(self.pitch) and self.pitch > 0):
                raise CalibrationError(f"pitch must be a positive number, got {self.pitch!r}")
            if not self.spacing:
                raise CalibrationError("a pitch needs the ideal grid's spacing (px), and this calibration has none")
            self.pitch = float(self.pitch)
        self._check_planar()

    def _check_planar(self):
        """The planar part must image the ideal frame's centre: ahead of its horizon, and with a
        nonsingular Jacobian there."""
        centre = np.array([[(self.size[0] - 1) / 2.0, (self.size[1] - 1) / 2.0]])
        full = planar_only(self.model.expand(self.params))
        if full[9] * centre[0, 0] + full[10] * centre[0, 1] + 1.0 <= 0.0:
            raise CalibrationError("the ideal frame's centre lies on or beyond the planar part's horizon "
                                   "(c1 x + c2 y + 1 <= 0 there); not a calibration of a camera")
        _, _, jx = get_model("perspective" if self.model.family == "projective" else "paper_perspective").forward(
            full[3:11], centre, jac=True)
        det = float(np.linalg.det(jx[0]))
        if not abs(det) > 1e-9:
            raise CalibrationError(f"the planar part is singular at the ideal frame's centre (Jacobian "
                                   f"determinant {det:g}); not a calibration of a camera")

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_fit(cls, result, size, spacing=None, origin=(0.0, 0.0), source_path=None) -> "Calibration":
        """Calibration from a :class:`~compcal_gpu.fitting.FitResult`.

        Raises ``CalibrationError`` if the fit did not succeed."""
        if not result.success:
            raise CalibrationError(f"the fit did not converge ({result.message}); refusing to build a calibration")
        fit = {"rms": result.rms, "max": result.max, "n_points": result.n_points,
               "success": bool(result.success), "message": result.message,
               "iterations": result.iterations, "sigma": result.sigma,
               "covariance": result.covariance.tolist(),
               "stderr": dict(zip(result.model.slots, result.stderr.tolist()))}
        source = None
        if source_path is not None:
            source = {"name": os.path.basename(str(source_path)), "sha256": file_sha256(source_path)}
        return cls(result.model, result.params, tuple(size), spacing, tuple(origin), fit, source)

    @property
    def coefficients(self) -> dict:
        return self.model.unpack(self.params)

    # -- points -----------------------------------------------------------------------------
    def distort(self, points) -> np.ndarray:
        """Ideal -> distorted; points (N, 2) -> (N, 2)."""
        return self.model.forward(self.params, _points(points))

    def undistort(self, points) -> np.ndarray:
        """Distorted -> ideal, the exact inverse of :meth:`distort`; points (N, 2) -> (N, 2).

        Raises ``ValueError`` for points outside :attr:`valid_radius` (or beyond the horizon)."""
        return undistort_points(self.model, self.params, _points(points))

    def lens_only(self) -> "Calibration":
        """The same calibration with the planar part dropped: correcting with it removes only the
        radial (lens) part and keeps the perspective."""
        full = self.model.expand(self.params)
        full[3:11] = 0.0  # a1..c2
        return Calibration(self.model, self.model.restrict(full), self.size, self.spacing, self.origin,
                           dict(self.fit), self.source, self.pitch, self.unit)

    def _plane_scale(self) -> float:
        """Plane units per ideal px; ``ValueError`` where the calibration knows no pitch or its
        planar part is not one plane's."""
        if self.pitch is None:
            raise ValueError("the calibration knows no grid pitch on the plane (calibrate with --pitch, e.g. 5mm)")
        if (self.fit or {}).get("planes") in ("each", "rigid"):
            raise ValueError(f"the calibration's photos lay on planes of their own (--planes "
                             f"{self.fit['planes']}): it measures no one plane")
        return self.pitch / self.spacing

    def to_plane(self, points) -> np.ndarray:
        """Photo pixels (N, 2) -> positions on the calibration's plane (N, 2) in :attr:`unit`, from
        the grid's point of index (0, 0) along its rows and columns (:meth:`undistort`, then the
        ideal frame's scale).

        Raises ``ValueError`` where the calibration knows no pitch (``calibrate --pitch``), was
        fitted to photos on planes of their own, or a point has no ideal position."""
        return self.ideal_to_plane(self.undistort(points))

    def ideal_to_plane(self, points) -> np.ndarray:
        """Ideal pixels (N, 2) (those of an image corrected with ``mode="same"``, ``what="all"``)
        -> positions on the plane (N, 2) in :attr:`unit` (:meth:`to_plane` without the undistortion)."""
        return (_points(points) - np.asarray(self.origin)) * self._plane_scale()

    def from_plane(self, points) -> np.ndarray:
        """Positions on the plane (N, 2) in :attr:`unit` -> photo pixels (N, 2), the inverse of
        :meth:`to_plane`."""
        s = self._plane_scale()
        return self.distort(_points(points) / s + np.asarray(self.origin))

    @property
    def valid_radius(self) -> float:
        """Distorted-image radius around (xc, yc) inside which :meth:`undistort` is defined."""
        return float(radial_limit(self.model, self.params)[1])

    def folded_fraction(self, size=None, samples: int = 64) -> float:
        """Fraction of an output frame (``size`` (width, height) of ideal pixels, default the
        calibration's) where the forward map folds: its Jacobian's determinant, by central
        differences on a ``samples`` x ``samples`` grid, has not the sign it has at the frame's
        centre (or is not finite) and the point lands inside the photo (``self.size``): there the
        map would show the photo mirrored, so the correction treats such pixels as outside
        (:func:`compcal_gpu.inverse.has_image`). A fit extrapolated far beyond its points, or a
        lens term of the wrong sign. 0.0 for a sane model."""
        w, h = (int(v) for v in (size if size is not None else self.size))
        pts = np.vstack([_frame_samples(w, h, samples), [(w - 1) / 2.0, (h - 1) / 2.0]])
        d = 0.5
        with np.errstate(all="ignore"):
            jx = (self.distort(pts + [d, 0.0]) - self.distort(pts - [d, 0.0])) / (2 * d)
            jy = (self.distort(pts + [0.0, d]) - self.distort(pts - [0.0, d])) / (2 * d)
            det = jx[:, 0] * jy[:, 1] - jx[:, 1] * jy[:, 0]
            at = self.distort(pts[:-1])
        sign = np.sign(det[-1]) if np.isfinite(det[-1]) and det[-1] != 0 else 1.0
        folded = ~np.isfinite(det[:-1]) | (det[:-1] * sign <= 0)
        # only where the fold lands inside the photo does the correction show anything of it
        return float((folded & self._in_photo(at)).mean())

    def empty_fraction(self, size=None, samples: int = 64) -> float:
        """Fraction of an output frame (``size`` (width, height), default the calibration's) that
        the correction leaves empty: ideal points on a ``samples`` x ``samples`` grid that map
        outside the photo or where the model has no image (:func:`compcal_gpu.inverse.has_image`).
        A few per cent at the corners is usual; most of the frame means coefficients in the
        wrong units (``k`` is px^-2: OpenCV's k1 / f^2) or a fit far from its points."""
        w, h = (int(v) for v in (size if size is not None else self.size))
        pts = _frame_samples(w, h, samples)
        with np.errstate(all="ignore"):
            at = self.distort(pts)
        return float(1.0 - (self._in_photo(at) & has_image(self.model, self.params, pts)).mean())

    def describe(self, size=None) -> dict:
        """What ``compcal info`` prints, as a JSON-ready dict: model, source, fit statistics (or,
        for a camera imported from OpenCV, its K, D and the measured deviation: ``fit["opencv"]``),
        ideal frame, coefficients and their standard errors, the radial part's valid radius (None:
        everywhere), and for images of ``size`` (width, height; default the calibration's) under
        ``--what all`` and ``lens``: the empty and folded fractions of the frame and the output
        geometry of ``--mode full`` and ``crop``; the correction's uncertainty
        (:func:`compcal_gpu.uncertainty.uncertainty_map`; None where the file has no covariance)
        and its one-line summary, and the same of the lens-only correction (``uncertainty_lens``)."""
        from .calibrate import uncertainty_line
        from .geometry import output_geometry
        from .uncertainty import uncertainty_map

        w, h = (int(v) for v in (size if size is not None else self.size))
        fit = {k: self.fit[k] for k in ("rms", "max", "n_points", "sigma", "success", "message", "iterations",
                                        "opencv", "planes", "focal_px", "focal_stderr_px") if k in (self.fit or {})}
        err = (self.fit or {}).get("stderr")
        d = {"model": self.model.name, "source": self.source, "fit": fit,
             "ideal": {"size": list(self.size), "spacing": self.spacing, "origin": list(self.origin),
                       **({"pitch": self.pitch, "unit": self.unit} if self.pitch is not None else {})},
             "coefficients": self.coefficients, "stderr": err if isinstance(err, dict) else None}
        if self.model.has_radial:
            r = self.valid_radius
            d["valid_radius"] = r if math.isfinite(r) else None
        d["input_size"] = [w, h]
        d["what"] = {}
        for what in ("all", "lens"):
            used = self.lens_only() if what == "lens" else self
            g = {"empty_fraction": used.empty_fraction((w, h)), "folded_fraction": used.folded_fraction((w, h))}
            for mode in ("full", "crop"):
                geo = output_geometry(used.model, used.params, (w, h), None, mode)
                g[mode] = {"size": list(geo.size), "scale": geo.scale, "origin": list(geo.origin)}
            d["what"][what] = g
        for what, key in (("all", "uncertainty"), ("lens", "uncertainty_lens")):
            try:
                um = uncertainty_map(self, (w, h), what=what)
            except ValueError as exc:  # no covariance: a calibration written by hand
                d[key], d[key + "_line"] = None, f"correction uncertainty: unknown, {exc}"
            else:
                d[key] = {"centre": um.centre, "median": um.median, "max": um.max, "max_at": list(um.max_at)}
                d[key + "_line"] = uncertainty_line(um, what=what)
        return d

    def _in_photo(self, at) -> np.ndarray:
        """(N,) bool: which distorted positions (N, 2) fall inside the photo (``self.size``)."""
        iw, ih = self.size
        return (at[:, 0] > -1) & (at[:, 0] < iw) & (at[:, 1] > -1) & (at[:, 1] < ih)

    # -- files ------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        from . import __version__

        d = {"format": FORMAT, "model": self.model.name, "coefficients": self.coefficients,
             "ideal": {"size": list(self.size), "spacing": self.spacing, "origin": [float(v) for v in self.origin]},
             "fit": self.fit, "source": self.source, "created_by": f"compcal-gpu {__version__}"}
        if self.pitch is not None:
            d["ideal"].update(pitch=self.pitch, unit=self.unit)
        return d

    def save(self, path) -> None:
        """Write the JSON file atomically (temporary file in the same folder, then rename).

        Raises ``CalibrationError`` where ``path`` is a folder."""
        if os.path.isdir(path):
            raise CalibrationError(f"{path}: is a folder; give the calibration file's name")
        text = json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"
        atomic_write_bytes(path, text.encode("utf-8"))

    @classmethod
    def from_dict(cls, d, where="calibration") -> "Calibration":
        """Validate and build; ``where`` names the source in error messages."""
        try:
            if not isinstance(d, dict):
                raise CalibrationError("top level must be a JSON object")
            fmt = d.get("format")
            if fmt is None:
                raise CalibrationError(f"no 'format' key: not a compcal calibration (expected \"format\": {FORMAT!r})")
            if fmt != FORMAT:
                raise CalibrationError(f"unknown format {fmt!r} (expected {FORMAT!r})")
            if "model" not in d:
                raise CalibrationError("no 'model' key")
            try:
                model = get_model(d.get("model"))
            except ValueError as exc:
                raise CalibrationError(str(exc)) from None
            coeffs = d.get("coefficients")
            if not isinstance(coeffs, dict):
                raise CalibrationError("'coefficients' must be an object of name: number")
            missing = [s for s in model.slots if s not in coeffs]
            extra = sorted(set(coeffs) - set(model.slots))
            if missing or extra:
                raise CalibrationError(f"coefficients for model {model.name!r} must be exactly {list(model.slots)}"
                                       + (f"; missing {missing}" if missing else "")
                                       + (f"; unexpected {extra}" if extra else ""))
            params = [_finite_number(coeffs[s], f"coefficient {s!r}") for s in model.slots]
            ideal = d.get("ideal")
            if not isinstance(ideal, dict):
                raise CalibrationError("'ideal' must be an object with 'size', 'spacing' and 'origin'")
            size = ideal.get("size")
            if not (isinstance(size, list) and len(size) == 2):
                raise CalibrationError(f"ideal.size must be [width, height], got {size!r}")
            spacing = ideal.get("spacing")
            if spacing is not None:
                spacing = _finite_number(spacing, "ideal.spacing")
                if spacing <= 0:
                    raise CalibrationError(f"ideal.spacing must be positive, got {spacing}")
            origin = ideal.get("origin", [0.0, 0.0])
            if not (isinstance(origin, list) and len(origin) == 2):
                raise CalibrationError(f"ideal.origin must be [x, y], got {origin!r}")
            origin = tuple(_finite_number(v, "ideal.origin") for v in origin)
            pitch = ideal.get("pitch")
            if pitch is not None:
                pitch = _finite_number(pitch, "ideal.pitch")
                if pitch <= 0:
                    raise CalibrationError(f"ideal.pitch must be positive, got {pitch}")
            unit = ideal.get("unit", "mm")
            if unit not in UNITS:
                raise CalibrationError(f"ideal.unit must be one of {', '.join(UNITS)}, got {unit!r}")
            fit = d.get("fit", {})
            if not isinstance(fit, dict):
                raise CalibrationError("'fit' must be an object")
            for key in ("rms", "max"):
                if key in fit:
                    _finite_number(fit[key], f"fit.{key}")
            cov = fit.get("covariance")
            if cov is not None:
                arr = np.asarray(cov, dtype=object)
                if arr.shape != (model.n_params, model.n_params):
                    raise CalibrationError(f"fit.covariance must be {model.n_params}x{model.n_params}")
                for v in arr.ravel():
                    _finite_number(v, "fit.covariance entry")
            source = d.get("source")
            if source is not None and not isinstance(source, dict):
                raise CalibrationError("'source' must be an object with 'name' and 'sha256'")
            return cls(model, np.array(params), tuple(size), spacing, origin, fit, source, pitch, unit)
        except CalibrationError as exc:
            raise CalibrationError(f"{where}: {exc}") from None

    @classmethod
    def load(cls, path) -> "Calibration":
        """Read and validate a calibration file; ``CalibrationError`` names the file and problem."""

        def reject_constant(name):
            raise CalibrationError(f"non-finite number {name} in the file")

        try:
            with open(path, "rb") as f:
                raw = f.read()
        except OSError as exc:
            raise CalibrationError(f"{path}: cannot read ({exc.strerror or exc})") from None
        try:
            d = json.loads(raw.decode("utf-8-sig"), parse_constant=reject_constant)  # (a BOM is allowed)
        except CalibrationError as exc:
            raise CalibrationError(f"{path}: {exc}") from None
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"{path}: not a JSON file ({exc})") from None
        return cls.from_dict(d, where=str(path))


def _frame_samples(w, h, samples) -> np.ndarray:
    """(samples**2, 2) points on an even grid over a w x h frame, corners included (samples >= 2)."""
    n = max(2, int(samples))
    gx, gy = np.meshgrid(np.linspace(0.0, w - 1.0, n), np.linspace(0.0, h - 1.0, n))
    return np.column_stack([gx.ravel(), gy.ravel()])


def _points(points) -> np.ndarray:
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("points contain NaN or inf")
    return a

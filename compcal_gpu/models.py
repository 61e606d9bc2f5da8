"""Distortion models: a name plus a flat, documented parameter vector.

Every model maps *ideal* pixel coordinates (x, y) (pixels of the corrected image) to *distorted*
pixel coordinates (xd, yd) (pixels of the captured image), in two steps (SPEC.md, section 1):

1. a planar part ``p = P(x)``:

   - ``projective`` (a true homography, SPEC section 2.1)::

         D  = c1 x + c2 y + 1
         xp = ((1 + a1) x + a2 y + a3) / D
         yp = (b1 x + (1 + b2) y + b3) / D

   - ``paper`` (the paper's Eq. 1, exactly as printed; not a projective transform)::

         xp = (a1 x + a2 y + a3) / D + x
         yp = (b1 x + b2 y + b3) / D + y

   With c1 = c2 = 0 both are the same affine map, so the translation and affine stage models are
   shared by the two families.

2. a radial part with a free centre: the paper's Eq. 2-3 (one coefficient ``k``), optionally with
   the r^4 and r^6 extensions ``k2``, ``k3`` (models ``projective+k2``, ``radial+k2``,
   ``projective+k2+k3``, ``radial+k2+k3``) and the tangential (decentring) extensions ``p1``,
   ``p2`` (models ending ``+p``: Brown-Conrady's terms, as OpenCV writes them)::

       u = xp - xc,  v = yp - yc,  r2 = u**2 + v**2,  s = k r2 + k2 r2**2 + k3 r2**3
       xd = xp + s u + 2 p1 u v + p2 (r2 + 2 u**2)
       yd = yp + s v + p1 (r2 + 2 v**2) + 2 p2 u v

   The lens part is ``u -> u (1 + s) + t(u)``, about the centre (xc, yc); its first fold and the
   valid radius of its inverse come from the radial terms alone (the tangential ones, small in
   real lenses, are left out of both: :mod:`compcal_gpu.inverse`).

Parameter vectors follow the paper's Table 2 order ``[k, xc, yc, a1, a2, a3, b1, b2, b3, c1, c2]``,
then SPEC's extensions ``k2, k3, p1, p2``, restricted to the slots a model uses (:data:`SLOT_ORDER`). Identity
parameters are all zero except ``xc, yc`` (which do nothing while the lens terms are zero). ``k``
has units px^-2, ``k2`` px^-4, ``k3`` px^-6 and ``p1``, ``p2`` px^-1 (OpenCV's k1, k2, k3, p1, p2 for
a focal length f and a distortion centre at the principal point are ``k f^2``, ``k2 f^4``,
``k3 f^6``, ``p1 f`` and ``p2 f``).

Coordinates follow OpenCV: x to the right, y down, (0, 0) the centre of the top-left pixel.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

#: Every slot a model may use: the paper's Table 2 order, then SPEC's extension slots k2, k3, p1, p2.
SLOT_ORDER = ("k", "xc", "yc", "a1", "a2", "a3", "b1", "b2", "b3", "c1", "c2", "k2", "k3", "p1", "p2")
K2, K3 = SLOT_ORDER.index("k2"), SLOT_ORDER.index("k3")
P1, P2 = SLOT_ORDER.index("p1"), SLOT_ORDER.index("p2")
#: The lens part's coefficients besides the centre (zero: no lens part), in slot order.
LENS_TERMS = (0, K2, K3, P1, P2)
_INDEX = {name: i for i, name in enumerate(SLOT_ORDER)}
#: The planar part's coefficients (the homography, or the paper's Eq. 1), in slot order.
PLANAR_SLOTS = ("a1", "a2", "a3", "b1", "b2", "b3", "c1", "c2")
_PLANAR = PLANAR_SLOTS

__all__ = ["Model", "MODELS", "PLANAR_SLOTS", "SLOT_ORDER", "get_model", "planar_only"]


@dataclass(frozen=True)
class Model:
    """A distortion model: a planar family plus the slots it fits.

    Attributes:
        name: registry name (``"projective"``, ``"paper"``, ``"radial"``, ``"translation"``, ...).
        family: ``"projective"`` (homography planar part) or ``"paper"`` (Eq. 1 planar part).
        slots: the parameter names, in :data:`SLOT_ORDER` order.
        description: one line for humans.
        base: for a model with extension slots (``k2``, ``k3``, ``p1``, ``p2``), the model
            without the last of them: its fit is the start of this model's fit.
    """

    name: str
    family: str
    slots: tuple
    description: str = ""
    base: str | None = None

    @property
    def n_params(self) -> int:
        return len(self.slots)

    @property
    def has_radial(self) -> bool:
        return "k" in self.slots or "k2" in self.slots or "k3" in self.slots

    @property
    def has_tangential(self) -> bool:
        return "p1" in self.slots

    @cached_property
    def _cols(self) -> np.ndarray:
        return np.array([_INDEX[s] for s in self.slots], dtype=np.intp)

    # -- parameter vectors ------------------------------------------------------------------
    def identity(self, center=(0.0, 0.0)) -> np.ndarray:
        """Identity parameters, shape (P,): all zero but ``xc, yc`` = ``center``."""
        if not self.has_radial:
            return np.zeros(self.n_params)
        return self.pack({"xc": float(center[0]), "yc": float(center[1])})

    def pack(self, values: dict) -> np.ndarray:
        """Parameter vector (P,) from a name -> value mapping; missing slots are zero.

        Raises ``ValueError`` for names the model does not have.
        """
        unknown = sorted(set(values) - set(self.slots))
        if unknown:
            raise ValueError(f"model {self.name!r} has no parameter(s) {unknown}; its slots are {list(self.slots)}")
        return np.array([float(values.get(s, 0.0)) for s in self.slots], dtype=np.float64)

    def unpack(self, params) -> dict:
        """Name -> value mapping from a parameter vector (P,)."""
        params = np.asarray(params, dtype=np.float64)
        if params.shape != (self.n_params,):
            raise ValueError(f"params for model {self.name!r} must have shape ({self.n_params},), got {params.shape}")
        return {s: float(v) for s, v in zip(self.slots, params)}

    def expand(self, params) -> np.ndarray:
        """Full vector (15,) in :data:`SLOT_ORDER`; absent slots are zero."""
        full = np.zeros(len(SLOT_ORDER))
        full[self._cols] = np.asarray(params, dtype=np.float64)
        return full

    def restrict(self, full) -> np.ndarray:
        """This model's vector (P,) taken from a full vector (15,)."""
        return np.asarray(full, dtype=np.float64)[self._cols].copy()

    # -- the map ------------------------------------------------------------------------------
    def forward(self, params, points, jac: bool = False):
        """Ideal -> distorted.

        Args:
            params: (P,) parameter vector.
            points: (N, 2) ideal pixel coordinates.
            jac: also return the Jacobians.

        Returns:
            ``dist`` (N, 2), or with ``jac=True`` the tuple ``(dist, d_dparams, d_dpoints)`` with
            ``d_dparams`` of shape (N, 2, P) and ``d_dpoints`` of shape (N, 2, 2)
            (``[n, i, j] = d dist[n, i] / d points[n, j]``).
        """
        pts = np.asarray(points, dtype=np.float64)
        dist, jp_full, jx = _forward_full(self.family, self.expand(params), pts, jac, self.has_radial)
        if not jac:
            return dist
        if self.n_params < len(SLOT_ORDER):
            jp_full = jp_full[:, :, self._cols]
        return dist, jp_full, jx

    def residual_jacobian(self, params, ideal, observed):
        """Residual vector ``r = forward(ideal) - observed`` flattened to (2N,), row-major
        ``[x0, y0, x1, y1, ...]``, and its Jacobian (2N, P)."""
        dist, jp, _ = self.forward(params, ideal, jac=True)
        return (dist - observed).reshape(-1), jp.reshape(-1, self.n_params)

    # -- similarity normalisation -----------------------------------------------------------
    def normalize(self, params, center, scale) -> np.ndarray:
        """Parameters of the same map expressed in normalised coordinates ``(x - center) / scale``
        (both ideal and distorted frames). Exact: ``forward_n(x_n) = (forward(x) - center) / scale``.

        Args:
            params: (P,) pixel-space parameters.
            center: (2,) pixel position that becomes the origin.
            scale: pixels per normalised unit (> 0).
        """
        full = _conjugate(self.family, self.expand(params), np.asarray(center, dtype=np.float64), float(scale))
        return self.restrict(full)

    def denormalize(self, params_n, center, scale) -> np.ndarray:
        """Inverse of :meth:`normalize`."""
        c = np.asarray(center, dtype=np.float64)
        return self.normalize(params_n, -c / scale, 1.0 / scale)


_EYE2 = np.eye(2)


def planar_only(full) -> np.ndarray:
    """A copy of the full vector (15,) with the lens coefficients (k, k2, k3, p1, p2) zeroed: the
    planar part."""
    out = np.array(full, dtype=np.float64)
    out[list(LENS_TERMS)] = 0.0
    return out


def _forward_full(family, full, pts, jac, radial):
    """Forward map with the full vector (15,). Returns (dist (N,2), J_params (N,2,15) or None,
    J_points (N,2,2) or None)."""
    k, k2, k3, p1, p2 = full[0], full[K2], full[K3], full[P1], full[P2]
    centre = full[1:3]
    a0 = np.array([[full[3], full[4]], [full[6], full[7]]])  # [[a1, a2], [b1, b2]]
    t = np.array([full[5], full[8]])
    c = full[9:11]
    inv_d = 1.0 / (pts @ c + 1.0)
    if family == "projective":
        lin = a0 + _EYE2  # p = ((I + A) x + t) / D
        p = (pts @ lin.T + t) * inv_d[:, None]
        q = p  # the quotient that multiplies -(x, y) / D in dp/dc
        base = 0.0
    elif family == "paper":
        lin = a0  # p = x + (A x + t) / D
        q = (pts @ lin.T + t) * inv_d[:, None]
        p = pts + q
        base = 1.0
    else:  # pragma: no cover - guarded by the registry
        raise ValueError(f"unknown model family {family!r}")
    if radial:
        u = p - centre
        r2 = np.einsum("ij,ij->i", u, u)
        s = (k + (k2 + k3 * r2) * r2) * r2  # the radial factor minus one
        dist = p + s[:, None] * u
        tangential = p1 != 0.0 or p2 != 0.0
        if tangential:
            uv2 = 2.0 * u[:, 0] * u[:, 1]
            dist[:, 0] += p1 * uv2 + p2 * (r2 + 2.0 * u[:, 0] ** 2)
            dist[:, 1] += p1 * (r2 + 2.0 * u[:, 1] ** 2) + p2 * uv2
    else:
        dist = p
    if not jac:
        return dist, None, None

    n = pts.shape[0]
    # dp/d(a1, a2, a3) = (x, y, 1) / D in the xp row, likewise (b1, b2, b3) in the yp row
    b = np.empty((n, 3))
    b[:, :2] = pts * inv_d[:, None]
    b[:, 2] = inv_d
    jfull = np.empty((n, 2, len(SLOT_ORDER)))
    if radial:
        # m = d dist / d p = (1 + s) I + 2 s' u u^T, s = k r2 + k2 r2^2 + k3 r2^3, s' = ds / dr2
        m = (2.0 * (k + (2.0 * k2 + 3.0 * k3 * r2) * r2))[:, None, None] * u[:, :, None] * u[:, None, :]
        m[:, 0, 0] += 1.0 + s
        m[:, 1, 1] += 1.0 + s
        uu, vv = u[:, 0], u[:, 1]
        if tangential:  # d t / d u
            m[:, 0, 0] += 2.0 * p1 * vv + 6.0 * p2 * uu
            m[:, 0, 1] += 2.0 * p1 * uu + 2.0 * p2 * vv
            m[:, 1, 0] += 2.0 * p1 * uu + 2.0 * p2 * vv
            m[:, 1, 1] += 6.0 * p1 * vv + 2.0 * p2 * uu
        jfull[:, :, 0] = u * r2[:, None]
        jfull[:, :, 1:3] = _EYE2 - m  # d/d(xc, yc)
        jfull[:, :, K2] = u * (r2 * r2)[:, None]
        jfull[:, :, K3] = u * (r2 * r2 * r2)[:, None]
        jfull[:, 0, P1] = 2.0 * uu * vv
        jfull[:, 1, P1] = r2 + 2.0 * vv * vv
        jfull[:, 0, P2] = r2 + 2.0 * uu * uu
        jfull[:, 1, P2] = 2.0 * uu * vv
    else:
        m = np.broadcast_to(_EYE2, (n, 2, 2))
        jfull[:, :, 0:3] = 0.0
        jfull[:, :, K2:] = 0.0
    jfull[:, :, 3:6] = m[:, :, 0:1] * b[:, None, :]
    jfull[:, :, 6:9] = m[:, :, 1:2] * b[:, None, :]
    jfull[:, :, 9:11] = -(m @ q[:, :, None]) * b[:, None, :2]
    # dp/dx = (L - q c^T) / D + base I
    jpx = (lin - q[:, :, None] * c) * inv_d[:, None, None]
    if base:
        jpx[:, 0, 0] += base
        jpx[:, 1, 1] += base
    return dist, jfull, m @ jpx


def _conjugate(family, full, c0, s):
    """Full parameters of the map x_n -> (F(s x_n + c0) - c0) / s."""
    k, xc, yc, a1, a2, a3, b1, b2, b3, c1, c2, k2, k3, p1, p2 = full
    out = np.empty(len(SLOT_ORDER))
    out[0] = k * s * s
    out[K2] = k2 * s ** 4
    out[K3] = k3 * s ** 6
    out[P1] = p1 * s
    out[P2] = p2 * s
    out[1] = (xc - c0[0]) / s
    out[2] = (yc - c0[1]) / s
    if family == "projective":
        h = np.array([[1.0 + a1, a2, a3], [b1, 1.0 + b2, b3], [c1, c2, 1.0]])
        t = np.array([[s, 0.0, c0[0]], [0.0, s, c0[1]], [0.0, 0.0, 1.0]])
        t_inv = np.array([[1.0 / s, 0.0, -c0[0] / s], [0.0, 1.0 / s, -c0[1] / s], [0.0, 0.0, 1.0]])
        hn = t_inv @ h @ t
        hn /= hn[2, 2]
        out[3:11] = [hn[0, 0] - 1.0, hn[0, 1], hn[0, 2], hn[1, 0], hn[1, 1] - 1.0, hn[1, 2], hn[2, 0], hn[2, 1]]
    else:
        d0 = 1.0 + c1 * c0[0] + c2 * c0[1]
        out[3] = a1 / d0
        out[4] = a2 / d0
        out[5] = (a1 * c0[0] + a2 * c0[1] + a3) / (s * d0)
        out[6] = b1 / d0
        out[7] = b2 / d0
        out[8] = (b1 * c0[0] + b2 * c0[1] + b3) / (s * d0)
        out[9] = c1 * s / d0
        out[10] = c2 * s / d0
    return out


_RADIAL = ("k", "xc", "yc")
_CORE = _RADIAL + _PLANAR

#: The registry of models, by name.
MODELS = {
    m.name: m
    for m in (
        Model("projective", "projective", _CORE,
              "true homography followed by one radial coefficient with a free centre (default)"),
        Model("projective+k2", "projective", _CORE + ("k2",),
              "'projective' with the r^4 radial term k2 (lenses one coefficient cannot follow)", base="projective"),
        Model("paper", "paper", _CORE,
              "Han & Kim 2001 Eq. 1-3 exactly as printed (planar part is not projective)"),
        Model("radial", "projective", _RADIAL,
              "traditional radial-only model (k, xc, yc), the paper's comparison baseline"),
        Model("projective+k2+k3", "projective", _CORE + ("k2", "k3"),
              "'projective+k2' with the r^6 term k3 (wide-angle lenses)", base="projective+k2"),
        Model("radial+k2", "projective", _RADIAL + ("k2",), "radial-only with the r^4 term k2", base="radial"),
        Model("radial+k2+k3", "projective", _RADIAL + ("k2", "k3"), "radial-only with the r^4 and r^6 terms",
              base="radial+k2"),
        Model("projective+k2+p", "projective", _CORE + ("k2", "p1", "p2"),
              "'projective+k2' with the tangential (decentring) terms p1, p2", base="projective+k2"),
        Model("projective+k2+k3+p", "projective", _CORE + ("k2", "k3", "p1", "p2"),
              "'projective+k2+k3' with the tangential terms p1, p2 (OpenCV's five-coefficient lens)",
              base="projective+k2+k3"),
        Model("radial+k2+p", "projective", _RADIAL + ("k2", "p1", "p2"), "radial+k2 with the tangential terms",
              base="radial+k2"),
        Model("radial+k2+k3+p", "projective", _RADIAL + ("k2", "k3", "p1", "p2"),
              "radial+k2+k3 with the tangential terms", base="radial+k2+k3"),
        Model("translation", "projective", ("a3", "b3"), "stage 1: translation"),
        Model("affine", "projective", ("a1", "a2", "a3", "b1", "b2", "b3"), "stage 2: affine"),
        Model("perspective", "projective", _PLANAR, "stage 3 of 'projective': homography"),
        Model("paper_perspective", "paper", _PLANAR, "stage 3 of 'paper': the paper's Eq. 1"),
    )
}


def get_model(model) -> Model:
    """A :class:`Model` from a name or a Model. Raises ``ValueError`` naming the unknown name."""
    if isinstance(model, Model):
        return model
    try:
        return MODELS[model]
    except (KeyError, TypeError):
        raise ValueError(f"unknown model {model!r}; choose one of {sorted(MODELS)}") from None

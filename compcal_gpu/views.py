"""One calibration from several photos of a grid moved about on the same plane.

A fixed camera looking at a plane (a conveyor, a table, a reader's platen) and a printed grid
smaller than its view: one photo pins the correction down only where the grid is (beyond it the
fit extrapolates; :mod:`compcal_gpu.uncertainty` says by how much). Photos of the same grid laid
at other places on the plane share the camera's whole distortion, the plane's perspective
included; only where the grid lies differs. So the joint model has the distortion's coefficients
once and, for each photo after the first, the grid's placement in the first photo's ideal frame
as a similarity (4 parameters: ``a, b, tx, ty``; a grid point at lattice position ``q`` (index
times spacing, px) lies at ``origin + [[a, -b], [b, a]] q + (tx, ty)``; the first photo's is the
identity). The scale is free, so grids printed at different sizes also serve.

A grid held at other tilts in each photo (a webcam user waving a printed chart) lies on another
plane each time: then only the lens part (k, xc, yc, k2, k3, p1, p2) is shared and each photo has
its own planar part (``planes="each"``); the calibration keeps the first photo's plane, and its lens
part (``--what lens``) serves for any scene. With ``planes="rigid"`` each photo's planar part is
moreover that of one pinhole camera, ``K [r1 r2 t]`` (:mod:`compcal_gpu.rigid`, started from the
``"each"`` fit).

The fit starts from the first photo's own fit (projective) and each other photo's points
undistorted through it (``"each"``: through its lens part) and placed by linear least squares (a
homography by DLT), solves the projective model jointly, then (``projective+k2``, ``+k3``) the
requested model from that; for those models a second chain starts the same way from the first
photo's own fit of the requested model, and the lower cost is kept. The coefficients' covariance
is the model's block of the joint covariance (the placements marginalised out).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .fitting import FitResult, StageResult, covariance, fit, validate_points
from .homography import dlt_homography, homography_to_params, params_to_homography
from .inverse import radial_limit, undistort_points
from .lm import levenberg_marquardt
from .models import PLANAR_SLOTS, get_model

__all__ = ["PLANES", "VIEW_MODELS", "Placement", "ViewsFit", "fit_views", "place", "place_grid",
           "with_planar"]

#: The models a joint fit of several photos takes (a planar part is needed to place the grids).
VIEW_MODELS = ("projective", "projective+k2", "projective+k2+k3", "projective+k2+p", "projective+k2+k3+p")


@dataclass
class ViewsFit:
    """What :func:`fit_views` returns.

    Attributes:
        fit: the model's :class:`~compcal_gpu.fitting.FitResult` over every photo's points
            (``residuals`` stacked in photo order, ``covariance`` the model's block).
        poses: ``planes="same"``: (M, 4) each photo's grid placement ``(a, b, tx, ty)`` (see the
            module text; row 0 is ``(1, 0, 0, 0)``); ``"each"``, ``"rigid"``: (M, 8) each photo's
            planar part ``(a1, a2, a3, b1, b2, b3, c1, c2)`` (row 0 the result's).
        view_rms: (M,) each photo's rms distance between fitted and observed points (px).
        view_points: (M,) each photo's number of points.
        planes: the ``planes`` of the fit.
        focal: ``planes="rigid"``: the camera's focal length (px), else None.
        focal_stderr: its standard error (px), else None.
    """

    fit: FitResult
    poses: np.ndarray
    view_rms: np.ndarray
    view_points: np.ndarray
    planes: str = "same"
    focal: float | None = None
    focal_stderr: float | None = None


def place(lattice, pose, origin) -> np.ndarray:
    """Ideal positions (N, 2) of lattice positions ``lattice`` (N, 2) under ``pose`` (a, b, tx, ty)
    in the frame whose lattice origin is ``origin`` (2,)."""
    q = np.asarray(lattice, dtype=np.float64)
    a, b, tx, ty = (float(v) for v in pose)
    return np.column_stack([a * q[:, 0] - b * q[:, 1] + tx, b * q[:, 0] + a * q[:, 1] + ty]) + np.asarray(origin)


def with_planar(model, params, planar) -> np.ndarray:
    """A copy of ``model``'s ``params`` (P,) with the planar part (:data:`~compcal_gpu.models.PLANAR_SLOTS`)
    set to ``planar`` (8,): the same lens seeing another plane."""
    out = np.array(params, dtype=np.float64)
    out[[model.slots.index(n) for n in PLANAR_SLOTS]] = planar
    return out


def _pose_columns(q) -> np.ndarray:
    """(N, 2, 4) derivative of :func:`place` with respect to (a, b, tx, ty)."""
    n = len(q)
    d = np.zeros((n, 2, 4))
    d[:, 0, 0], d[:, 1, 0] = q[:, 0], q[:, 1]
    d[:, 0, 1], d[:, 1, 1] = -q[:, 1], q[:, 0]
    d[:, 0, 2] = 1.0
    d[:, 1, 3] = 1.0
    return d


def _similarity(q, target) -> np.ndarray:
    """(a, b, tx, ty) placing lattice positions q (N, 2) on target (N, 2) - origin, least squares."""
    n = len(q)
    a = np.zeros((2 * n, 4))
    a[0::2, 0], a[0::2, 1], a[0::2, 2] = q[:, 0], -q[:, 1], 1.0
    a[1::2, 0], a[1::2, 1], a[1::2, 3] = q[:, 1], q[:, 0], 1.0
    sol, *_ = np.linalg.lstsq(a, target.reshape(-1), rcond=None)
    return sol


#: How the photos' grids relate: ``"same"`` plane (a similarity each), ``"each"`` its own plane
#: (a planar part each; only the lens part is shared) or ``"rigid"``: its own plane seen by one
#: pinhole camera (:mod:`compcal_gpu.rigid`: a pose each, one focal length).
PLANES = ("same", "each", "rigid")


class _Joint:
    """Every photo's points under one model and each further photo's own parameters (its
    "extras": the similarity placing its grid for ``planes="same"``, the 8 planar coefficients of
    its plane for ``"each"``).

    Two frames: pixels (``c0 = 0, s = 1``) and the normalised coordinates ``(x - origin) / scale``
    that :func:`~compcal_gpu.fitting.fit` solves in. Extras in a frame: ``(a, b, tx / s, ty / s)``,
    or the planar coefficients of the model's parameters normalised to it."""

    def __init__(self, model, lattice, observed, origin, scale, planes="same"):
        self.model, self.planes = model, planes
        self.origin = np.asarray(origin, dtype=np.float64)
        self.scale = float(scale)
        self.q = [np.asarray(v, dtype=np.float64) for v in lattice]
        self.obs = [np.asarray(v, dtype=np.float64) for v in observed]
        self.p = model.n_params
        self.k = 4 if planes == "same" else len(PLANAR_SLOTS)
        self.planar = np.array([model.slots.index(n) for n in PLANAR_SLOTS])

    def photo_params(self, params, extra):
        """The model parameters photo ``extra`` sees (``"each"``: its own planar part)."""
        return params if self.planes == "same" else with_planar(self.model, params, extra)

    def to_frame(self, params, extras, c0, s):
        """(params, extras) from pixels to the frame (c0, s); (``extras`` (M, K), row 0 unused)."""
        if self.planes == "same":
            return self.model.normalize(params, c0, s), np.asarray(extras, dtype=np.float64) / [1.0, 1.0, s, s]
        return (self.model.normalize(params, c0, s),
                np.array([self.model.normalize(self.photo_params(params, e), c0, s)[self.planar] for e in extras]))

    def from_frame(self, params, extras, c0, s):
        """Inverse of :meth:`to_frame`."""
        if self.planes == "same":
            return self.model.denormalize(params, c0, s), np.asarray(extras, dtype=np.float64) * [1.0, 1.0, s, s]
        return (self.model.denormalize(params, c0, s),
                np.array([self.model.denormalize(self.photo_params(params, e), c0, s)[self.planar] for e in extras]))

    def stack(self, params, extras, c0, s, jac=False):
        """Residuals (fitted - observed) of every photo in the frame (c0, s) for the model's
        ``params`` and the photos' (M, K) ``extras`` in that frame (row 0: the first photo's,
        ignored: the identity placement, or the model's own planar part), and with ``jac`` their
        Jacobian with respect to (params, extras[1:])."""
        rs, js = [], []
        off = (self.origin - c0) / s
        width = self.p + self.k * (len(self.q) - 1)
        shared = np.setdiff1d(np.arange(self.p), self.planar) if self.planes == "each" else np.arange(self.p)
        for m, (q, obs) in enumerate(zip(self.q, self.obs)):
            qs = q / s
            if self.planes == "same":
                src, pm = place(qs, extras[m] if m else (1.0, 0.0, 0.0, 0.0), off), params
            else:
                src, pm = qs + off, self.photo_params(params, extras[m]) if m else params
            dst = (obs - c0) / s
            if not jac:
                rs.append((self.model.forward(pm, src) - dst).reshape(-1))
                continue
            d, jp, jx = self.model.forward(pm, src, jac=True)
            rs.append((d - dst).reshape(-1))
            j = np.zeros((2 * len(q), width))
            block = slice(self.p + self.k * (m - 1), self.p + self.k * m)
            if self.planes == "same":
                j[:, :self.p] = jp.reshape(-1, self.p)
                if m:
                    j[:, block] = np.einsum("nij,njk->nik", jx, _pose_columns(qs)).reshape(-1, 4)
            else:
                jp = jp.reshape(-1, self.p)
                j[:, shared] = jp[:, shared]
                j[:, block if m else self.planar] = jp[:, self.planar]
            js.append(j)
        r = np.concatenate(rs)
        return (r, np.vstack(js)) if jac else r

    def solve(self, params, extras, max_iter):
        """LM in the normalised frame from pixel-space ``params`` and ``extras``; returns (the
        solver's result, params, extras) in pixel space."""
        pn, en = self.to_frame(params, extras, self.origin, self.scale)
        x0 = np.concatenate([pn, en[1:].reshape(-1)])

        def fun(x, jac):
            ex = np.vstack([en[:1], x[self.p:].reshape(-1, self.k)])
            return self.stack(x[:self.p], ex, self.origin, self.scale, jac)

        res = levenberg_marquardt(fun, x0, max_iter=max_iter)
        ex = np.vstack([en[:1], res.x[self.p:].reshape(-1, self.k)])
        out, extras = self.from_frame(res.x[:self.p], ex, self.origin, self.scale)
        if self.planes == "each":
            extras[0] = out[self.planar]
        return res, out, extras


def _starts(model, params, pairs, origin, planes) -> list:
    """Each photo's start extras from the first photo's fit (``model``, ``params``): its points
    undistorted through it (``"each"``: through its lens part) and placed by linear least squares
    (``"each"``: a homography by DLT)."""
    if planes == "same":
        extras = [np.array([1.0, 0.0, 0.0, 0.0])]
        centre, lim = radial_limit(model, params)
        for m, (q, obs) in enumerate(pairs[1:], start=2):
            ok = np.hypot(*(obs - centre).T) < lim
            if ok.sum() < 3:
                raise ValueError(f"photo {m}: its grid cannot be placed (its points lie beyond the first photo's fit)")
            extras.append(_similarity(q[ok], undistort_points(model, params, obs[ok]) - origin))
        return extras
    full = model.expand(params)
    extras = [full[3:11].copy()]
    full[3:11] = 0.0
    lens = model.restrict(full)
    centre, lim = radial_limit(model, lens)
    for m, (q, obs) in enumerate(pairs[1:], start=2):
        ok = np.hypot(*(obs - centre).T) < lim
        if ok.sum() < 4:
            raise ValueError(f"photo {m}: its plane cannot be found (its points lie beyond the first photo's fit)")
        extras.append(homography_to_params(dlt_homography(q[ok] + origin, undistort_points(model, lens, obs[ok]))))
    return extras


def _frame_scale(points, origin) -> float:
    """The normalised frame's scale: the points' (N, 2) rms distance from ``origin`` (1 if none)."""
    return float(np.sqrt(np.mean(np.sum((points - origin) ** 2, axis=1)))) or 1.0


def _stage(label, model, params, r, res) -> StageResult:
    """A :class:`~compcal_gpu.fitting.StageResult` of a joint solve from its pixel residuals ``r`` (2N,)."""
    dist = np.hypot(r[0::2], r[1::2])
    return StageResult(label, model, params, len(dist), float(np.sqrt(np.mean(dist ** 2))), float(dist.max()),
                       res.iterations, res.success, res.message)


def _chain(models, params, pairs, origin, planes, max_iter):
    """Joint solves of ``models`` in turn from the first photo's fit ``params`` (of ``models[0]``):
    (the last solver result, its cost, params, extras (M, K), residuals and Jacobian in pixels,
    the stages)."""
    extras = np.array(_starts(models[0], params, pairs, origin, planes))
    scale = _frame_scale(np.vstack([place(q, e, origin) if planes == "same" else q + origin
                                    for (q, _), e in zip(pairs, extras)]), origin)
    stages = []
    for stage in models:
        joint = _Joint(stage, [q for q, _ in pairs], [o for _, o in pairs], origin, scale, planes)
        start = np.concatenate([params, np.zeros(stage.n_params - len(params))])
        res, params, extras = joint.solve(start, extras, max_iter)
        r, jac = joint.stack(params, extras, np.zeros(2), 1.0, jac=True)
        stages.append(_stage(f"joint {stage.name}", stage, params, r, res))
    return res, 0.5 * float(r @ r), params, extras, r, jac, stages


def fit_views(lattice, observed, model="projective", *, origin, image_size=None, planes="same",
              max_iter=200, focal=None) -> ViewsFit:
    """Fit ``model`` (one of :data:`VIEW_MODELS`) to several photos of one grid.

    Args:
        lattice: M sequences (N_m, 2): each photo's points' lattice positions (index times the
            ideal spacing, px), in each photo's own labelling.
        observed: M sequences (N_m, 2): the same points in the photos (px).
        origin: (2,) ideal position of every photo's lattice index (0, 0) before placement.
        image_size: (width, height) of the photos, for the start's distortion centre.
        planes: ``"same"``: the grid moved about one plane (the whole distortion shared, a
            similarity placing each further grid); ``"each"``: the grid on another plane in each
            photo, held at other tilts (only the lens part k, xc, yc, k2, k3, p1, p2 shared, each
            photo its own planar part; the result's planar part is the first photo's); ``"rigid"``: as
            ``"each"``, each photo's planar part ``K [r1 r2 t]`` of one pinhole camera
            (:mod:`compcal_gpu.rigid`; started from the ``"each"`` fit).
        max_iter: solver step limit of each solve.
        focal: ``planes="rigid"``: the camera's focal length (px) where known, held fixed
            (:func:`~compcal_gpu.rigid.refine_rigid`); None: fitted.

    Returns:
        :class:`ViewsFit`; its ``fit.success`` is False where the joint solve did not converge.

    Raises:
        ValueError: bad model or planes, fewer than two photos, bad shapes or too few points, or
            a photo whose grid cannot be placed (its points beyond the first fit's valid radius).
    """
    model = get_model(model)
    if model.name not in VIEW_MODELS:
        raise ValueError(f"model must be one of {VIEW_MODELS} for several photos, got {model.name!r}")
    if planes not in PLANES:
        raise ValueError(f"planes must be one of {PLANES}, got {planes!r}")
    if len(lattice) != len(observed) or len(lattice) < 2:
        raise ValueError(f"lattice and observed must hold the same number (>= 2) of photos, got {len(lattice)} and "
                         f"{len(observed)}")
    base = get_model("projective")
    pairs = []
    for m, (q, o) in enumerate(zip(lattice, observed), start=1):
        try:  # the first photo starts the fit alone; the others need 3 points for a placement, 5 for a plane
            pairs.append(validate_points(q, o, base.n_params if m == 1 else 4 if planes == "same" else 8))
        except ValueError as exc:
            raise ValueError(f"photo {m}: {str(exc).replace('ideal', 'lattice')}") from None
    origin = np.asarray(origin, dtype=np.float64)
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"origin must be two finite numbers, got {origin!r}")
    # two chains where the model has lens terms beyond k: the projective joint fit, then the model from
    # it; and the model from the first photo's own fit of it; the lower cost is kept
    chains = [[base, model]] if model.name != base.name else [[model]]
    if model.name != base.name:
        chains.append([model])
    rigid, planes = planes == "rigid", "each" if planes == "rigid" else planes  # rigid: from the "each" fit
    if focal is not None and not (rigid and np.isfinite(focal) and focal > 0):
        raise ValueError(f"focal (the camera's known focal length) is for planes 'rigid' and must be a positive "
                         f"number of px, got {focal!r}")
    best, why = None, ""
    for chain in chains:
        first = fit(pairs[0][0] + origin, pairs[0][1], chain[0], image_size=image_size, ideal_center=origin)
        if not first.success:
            why = f"photo 1: the fit did not converge ({first.message})"
            continue
        try:
            got = _chain(chain, first.params, pairs, origin, planes, max_iter)
        except ValueError as exc:  # a photo this start cannot place
            why = str(exc)
            continue
        if best is None or (got[0].success, -got[1]) > (best[0].success, -best[1]):
            best = got
    if best is None:
        raise ValueError(why)
    res, _, params, extras, r, jac, stages = best
    focal_se = None
    if rigid:
        from .rigid import refine_rigid

        scale = _frame_scale(np.vstack([q + origin for q, _ in pairs]), origin)
        res, params, extras, focal, r, cov, focal_se = refine_rigid(model, params, extras, [q for q, _ in pairs],
                                                                    [o for _, o in pairs], origin, scale, max_iter,
                                                                    focal)
        rank = int(np.linalg.matrix_rank(cov)) if np.all(np.isfinite(cov)) else 0
        sigma2 = float(r @ r) / max(len(r) - len(res.x), 1)
        stages = stages + [_stage("joint rigid", model, params, r, res)]
        planes = "rigid"
    else:
        cov, rank, sigma2 = covariance(jac, r)
    dist = np.hypot(r[0::2], r[1::2])
    p = model.n_params
    ok = bool(res.success and np.all(np.isfinite(params)) and np.all(np.isfinite(r)))
    n = len(dist)
    result = FitResult(model=model, params=params, success=ok, message=res.message,
                       rms=float(np.sqrt(np.mean(dist ** 2))), max=float(dist.max()), cost=0.5 * float(r @ r),
                       n_points=n, iterations=res.iterations, nfev=res.nfev, residuals=r.reshape(n, 2),
                       covariance=cov[:p, :p], covariance_rank=min(rank, p), sigma=float(np.sqrt(sigma2)),
                       stages=stages, start=f"views ({planes} plane{'s' if planes != 'same' else ''})")
    counts = np.array([len(q) for q, _ in pairs])
    bounds = np.concatenate([[0], np.cumsum(counts)])
    view_rms = np.array([float(np.sqrt(np.mean(dist[bounds[i]:bounds[i + 1]] ** 2))) for i in range(len(pairs))])
    return ViewsFit(result, np.array(extras), view_rms, counts, planes, focal, focal_se)


@dataclass
class Placement:
    """What :func:`place_grid` returns.

    Attributes:
        pose: (4,) the grid's similarity ``(a, b, tx, ty)`` (``planes="same"``), (8,) the planar
            part of its own plane (``"each"``) or (6,) its rotation (a Rodrigues vector) and
            translation in front of the calibration's pinhole camera (``"rigid"``).
        residuals: (N, 2) the calibration's image of the placed grid minus the observed points (px).
        rms, max: of the residuals' lengths (px).
        success, message: the solver's outcome.
    """

    pose: np.ndarray
    residuals: np.ndarray
    rms: float
    max: float
    success: bool
    message: str


def place_grid(cal, lattice, observed, planes="same", max_iter=200, focal=None) -> Placement:
    """Place a photo's grid under the fixed calibration ``cal``: the similarity (``planes="same"``:
    the grid lies on the calibration's plane), the planar part (``"each"``: on a plane of its
    own; only the lens part is tested) or the pose in front of the calibration's pinhole camera
    (``"rigid"``: ``K [r1 r2 t]`` with ``K``'s focal length ``focal`` (px) and the lens centre as
    principal point; tests the lens part and the focal length) that best maps the lattice
    positions ``lattice`` (N, 2, index times spacing) onto the ``observed`` points (N, 2) through
    ``cal``. The residuals say whether the camera still has the calibration's distortion
    (``compcal check``).

    Raises ``ValueError`` for bad shapes, too few points or an unknown ``planes``, ``"rigid"``
    without a positive ``focal``, or where the points lie beyond the calibration's valid radius."""
    if planes not in PLANES:
        raise ValueError(f"planes must be one of {PLANES}, got {planes!r}")
    if planes == "rigid" and not (isinstance(focal, (int, float)) and np.isfinite(focal) and focal > 0):
        raise ValueError(f"planes 'rigid' needs the camera's focal length (a positive number of px), got {focal!r}")
    q, obs = validate_points(lattice, observed, 4 if planes == "same" else 8)
    origin = np.asarray(cal.origin, dtype=np.float64)
    model, params = cal.model, cal.params
    try:
        pose = _starts(model, params, [(q[:0], obs[:0]), (q, obs)], origin, "each" if planes == "rigid" else planes)[1]
    except ValueError:
        raise ValueError("the grid's points lie beyond the calibration's valid radius: not this camera's "
                         "distortion") from None
    planar = [model.slots.index(n) for n in PLANAR_SLOTS]
    if planes == "rigid":
        from .rigid import pose_from_homography, rigid_planar

        centre = (float(params[model.slots.index("xc")]), float(params[model.slots.index("yc")]))
        pose = np.concatenate(pose_from_homography(params_to_homography(pose), float(focal), centre))

    def fun(x, jac):
        if planes == "same":
            ideal, p = place(q, x, origin), params
        elif planes == "each":
            ideal, p = q + origin, with_planar(model, params, x)
        else:
            got = rigid_planar(float(focal), centre, x[:3], x[3:], jac)
            ideal, p = q + origin, with_planar(model, params, got[0] if jac else got)
        if not jac:
            return (model.forward(p, ideal) - obs).reshape(-1)
        d, jp, jx = model.forward(p, ideal, jac=True)
        if planes == "same":
            j = np.einsum("nij,njk->nik", jx, _pose_columns(q))
        elif planes == "each":
            j = jp[:, :, planar]
        else:  # through K [r1 r2 t]: the rotation's and translation's columns
            j = jp[:, :, planar] @ got[1][:, 3:]
        return (d - obs).reshape(-1), j.reshape(-1, len(x))

    res = levenberg_marquardt(fun, np.asarray(pose, dtype=np.float64), max_iter=max_iter)
    r = res.residual.reshape(-1, 2)
    dist = np.hypot(*r.T)
    return Placement(res.x, r, float(np.sqrt(np.mean(dist ** 2))), float(dist.max()), bool(res.success), res.message)

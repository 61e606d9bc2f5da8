"""Fitting a model to ideal / observed point pairs: staged starts (the paper's Algorithm 2),
Levenberg-Marquardt in normalised coordinates, and the fit's statistics."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .homography import dlt_homography, homography_to_params
from .lm import LMResult, levenberg_marquardt, paper_algorithm1
from .models import MODELS, SLOT_ORDER, Model, get_model, planar_only

__all__ = ["FitResult", "StageResult", "fit", "validate_points"]

#: The zones of Algorithm 2, as fractions of the largest ideal radius.
ZONES = {"translation": 0.25, "affine": 0.25, "perspective": 0.5, "compound": 1.0}
#: The fewest points a stage may use; a zone with fewer falls back to the nearest points.
_MIN_POINTS = {"translation": 1, "affine": 4, "perspective": 6}
_METHODS = ("lm", "paper")


@dataclass
class StageResult:
    """One stage of the staged fit (a row of the paper's Table 1).

    Attributes:
        stage: ``"translation"``, ``"affine"``, ``"perspective"`` or ``"compound"`` or ``"extension"`` (the extension slots, last).
        model: the model fitted in this stage.
        params: (P,) fitted pixel-space parameters.
        n_points: points in the stage's zone.
        rms: RMS point distance (px) over those points.
        max: largest point distance (px) over those points.
        iterations: accepted solver steps (0 for the closed-form translation).
        success, message: the solver's outcome.
    """

    stage: str
    model: Model
    params: np.ndarray
    n_points: int
    rms: float
    max: float
    iterations: int
    success: bool
    message: str

    @property
    def coefficients(self) -> dict:
        return self.model.unpack(self.params)


@dataclass
class FitResult:
    """The outcome of :func:`fit`.

    Attributes:
        model: the fitted :class:`~compcal_gpu.models.Model`.
        params: (P,) pixel-space parameters in the model's slot order.
        success: the final solve met a stopping test and everything is finite.
        message: why the solver stopped (or what went wrong).
        rms: RMS distance (px) between fitted and observed points.
        max: largest such distance (px).
        cost: ``0.5 * sum(residual**2)`` in px^2.
        n_points: number of point pairs.
        iterations: accepted steps of the final solve; ``stages`` has each stage's.
        nfev: residual evaluations over all stages and starts.
        residuals: (N, 2) fitted minus observed, px.
        covariance: (P, P) coefficient covariance ``sigma^2 (J^T J)^-1`` (pseudo-inverse where
            the Jacobian is rank deficient; then ``covariance_rank < P``).
        sigma: estimated noise per coordinate, ``sqrt(sum r^2 / (2N - P))`` px.
        stages: the per-stage results (the paper's Table 1), the last being the final fit.
        start: which start gave the final fit (``"staged"``, ``"staged+k"``, ``"dlt"``, ``"x0"``; for a model
            with extension slots the base model's start, then the model name).
    """

    model: Model
    params: np.ndarray
    success: bool
    message: str
    rms: float
    max: float
    cost: float
    n_points: int
    iterations: int
    nfev: int
    residuals: np.ndarray
    covariance: np.ndarray
    covariance_rank: int
    sigma: float
    stages: list = field(default_factory=list)
    start: str = ""

    @property
    def coefficients(self) -> dict:
        """Name -> fitted value."""
        return self.model.unpack(self.params)

    @property
    def stderr(self) -> np.ndarray:
        """(P,) standard errors, the square roots of the covariance diagonal."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    def summary(self) -> str:
        lines = [f"model {self.model.name}: {'converged' if self.success else 'NOT converged'} ({self.message})",
                 f"points {self.n_points}, rms {self.rms:.6g} px, max {self.max:.6g} px, "
                 f"iterations {self.iterations}, start {self.start}"]
        for name, v, e in zip(self.model.slots, self.params, self.stderr):
            lines.append(f"  {name:>3} = {v: .12g}  +- {e:.3g}")
        return "\n".join(lines)


def validate_points(ideal, observed, n_params: int):
    """Check and convert the point arrays; raise ``ValueError`` naming the problem.

    Args:
        ideal: (N, 2) ideal points.
        observed: (N, 2) observed points.
        n_params: coefficients to be fitted; at least ``n_params / 2 + 1`` points are needed.

    Returns:
        ``(ideal, observed)`` as float64 arrays.
    """
    out = []
    for name, arr in (("ideal", ideal), ("observed", observed)):
        try:
            a = np.asarray(arr, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be an (N, 2) array of numbers: {exc}") from None
        if a.ndim != 2 or a.shape[1] != 2:
            raise ValueError(f"{name} must have shape (N, 2), got {a.shape}")
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise ValueError(f"{name} has {int(bad.sum())} non-finite point(s) (NaN or inf), first at row {int(np.argmax(bad))}")
        out.append(a)
    ideal, observed = out
    if ideal.shape != observed.shape:
        raise ValueError(f"ideal and observed must have the same shape, got {ideal.shape} and {observed.shape}")
    n = ideal.shape[0]
    if 2 * n <= n_params:
        raise ValueError(f"too few points: {n} point(s) give {2 * n} equations for {n_params} coefficients "
                         f"(need at least {n_params // 2 + 1} points)")
    for name, a in (("ideal", ideal), ("observed", observed)):
        if n_params > 2 and _collinear(a):
            raise ValueError(f"{name} points are collinear (or coincident): the model is not determined")
    return ideal, observed


def _collinear(points) -> bool:
    c = points - points.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)
    return sv.size < 2 or sv[1] <= 1e-9 * max(sv[0], 1e-300)


def _zone(radii, fraction, min_points, points):
    """Indices of the points within ``fraction`` of the largest radius (boundary included); when
    fewer than ``min_points`` (or collinear), the nearest points instead."""
    order = np.argsort(radii, kind="stable")
    limit = fraction * radii.max() * (1.0 + 1e-9)
    n = max(int(np.count_nonzero(radii <= limit)), min(min_points, radii.size))
    while n < radii.size and min_points > 2 and _collinear(points[order[:n]]):
        n += 1
    return np.sort(order[:n])


class _Problem:
    """Point pairs, their normalisation and the solver choice."""

    def __init__(self, ideal, observed, ideal_center, method, max_iter):
        self.ideal = ideal
        self.observed = observed
        self.c0 = np.asarray(ideal_center, dtype=np.float64)
        radii = np.hypot(*(ideal - self.c0).T)
        self.radii = radii
        self.scale = float(np.sqrt(np.mean(radii ** 2))) or 1.0
        self.ideal_n = (ideal - self.c0) / self.scale
        self.observed_n = (observed - self.c0) / self.scale
        self.method = method
        self.max_iter = max_iter
        self.nfev = 0

    def solve(self, model: Model, params, idx) -> LMResult:
        """Fit ``model`` on the points ``idx`` from pixel-space ``params``; returns the solver's
        result with ``x`` in pixel space."""
        if self.method == "paper":
            src, dst = self.ideal[idx], self.observed[idx]
            x0 = params
        else:
            src, dst = self.ideal_n[idx], self.observed_n[idx]
            x0 = model.normalize(params, self.c0, self.scale)

        def fun(x, jac):
            if jac:
                return model.residual_jacobian(x, src, dst)
            return (model.forward(x, src) - dst).reshape(-1)

        if self.method == "paper":
            res = paper_algorithm1(fun, x0, max_iter=self.max_iter)
        else:
            solver = levenberg_marquardt if self.method == "lm" else self.method
            res = solver(fun, x0, max_iter=self.max_iter)
            res.x = model.denormalize(res.x, self.c0, self.scale)
        self.nfev += res.nfev
        return res

    def stage(self, name, model, params, idx) -> StageResult:
        if name == "translation":
            # closed form (Algorithm 2, step 3): the mean offset over the zone
            t = np.mean(self.observed[idx] - self.ideal[idx], axis=0)
            p = model.pack({"a3": t[0], "b3": t[1]})
            it, ok, msg = 0, True, "closed form"
        elif name == "affine" and self.method != "paper":
            # linear least squares: exact in one solve (the paper iterates Algorithm 1 instead)
            src = np.column_stack([self.ideal_n[idx], np.ones(idx.size)])
            sol, *_ = np.linalg.lstsq(src, self.observed_n[idx] - self.ideal_n[idx], rcond=None)
            pn = model.pack({"a1": sol[0, 0], "a2": sol[1, 0], "a3": sol[2, 0],
                             "b1": sol[0, 1], "b2": sol[1, 1], "b3": sol[2, 1]})
            p = model.denormalize(pn, self.c0, self.scale)
            it, ok, msg = 1, True, "closed form (linear least squares)"
        else:
            res = self.solve(model, params, idx)
            p, it, ok, msg = res.x, res.iterations, res.success, res.message
        d = np.hypot(*(model.forward(p, self.ideal[idx]) - self.observed[idx]).T)
        return StageResult(name, model, p, int(idx.size), float(np.sqrt(np.mean(d ** 2))), float(d.max()), it, ok, msg)


def _lift(target: Model, source: Model, params, extra=None) -> np.ndarray:
    """``source`` parameters carried into ``target``'s slots (missing slots zero, then ``extra``)."""
    full = source.expand(params)
    for name, value in (extra or {}).items():
        full[SLOT_ORDER.index(name)] = value
    return target.restrict(full)


def _linear_k(model: Model, params, ideal, observed) -> float:
    """Least-squares k for fixed planar part and centre (the residual is linear in k)."""
    full = model.expand(params)
    probe = model.restrict(planar_only(full))
    p = model.forward(probe, ideal)
    u = p - full[1:3]
    basis = u * np.sum(u * u, axis=1, keepdims=True)
    denom = float(np.sum(basis * basis))
    return float(np.sum(basis * (observed - p)) / denom) if denom > 0 else 0.0


def _dlt_start(prob: "_Problem", model: Model, center):
    """Compound start from a closed-form DLT homography of the 2/4 zone (for ``paper``, refined
    into the paper's planar form on that zone first) and the linear k; None if degenerate."""
    idx = _zone(prob.radii, ZONES["perspective"], _MIN_POINTS["perspective"], prob.ideal)
    try:
        hp = homography_to_params(dlt_homography(prob.ideal[idx], prob.observed[idx]))
    except (ValueError, np.linalg.LinAlgError):
        return None
    if not np.all(np.isfinite(hp)):
        return None
    if model.family == "paper":
        hp = prob.stage("perspective", MODELS["paper_perspective"], hp, idx).params
    planar = dict(zip(MODELS["perspective"].slots, hp))
    p = model.pack(dict(planar, xc=center[0], yc=center[1]))
    return _lift(model, model, p, {"k": _linear_k(model, p, prob.ideal, prob.observed)})


def _planar_chain(model: Model):
    """The stage models leading to ``model`` (the paper's Algorithm 2)."""
    persp = "paper_perspective" if model.family == "paper" else "perspective"
    chains = {
        "translation": ["translation"],
        "affine": ["translation", "affine"],
        "perspective": ["translation", "affine", "perspective"],
        "paper_perspective": ["translation", "affine", "paper_perspective"],
        "radial": [],
    }
    return chains.get(model.name, ["translation", "affine", persp])


def fit(ideal, observed, model="projective", *, method="lm", center=None, image_size=None,
        ideal_center=None, x0=None, multistart=True, max_iter=200) -> FitResult:
    """Fit a distortion model to point pairs.

    Args:
        ideal: (N, 2) ideal (corrected-image) pixel positions of the grid points.
        observed: (N, 2) observed (distorted-image) pixel positions of the same points.
        model: a model name (see :data:`~compcal_gpu.models.MODELS`) or a Model.
        method: ``"lm"`` (scaled LM in normalised coordinates, the default), ``"paper"`` (the
            faithful Algorithm 1 in pixel units, for reproduction), or a solver callable
            ``solver(fun, x0, max_iter=...) -> LMResult`` with the interface of
            :func:`~compcal_gpu.lm.levenberg_marquardt`, run in normalised coordinates like "lm".
        center: (2,) initial distortion centre ``(xc, yc)`` in px. Default: the centre of
            ``image_size`` if given, else the centre of the observed points' bounding box.
        image_size: (width, height) of the distorted image, used only for the default ``center``.
        ideal_center: (2,) centre of the zones of Algorithm 2. Default: centre of the ideal
            points' bounding box.
        x0: (P,) start parameters; skips the staged start.
        multistart: with ``method="lm"``, also start the final stage from a linear estimate of
            k and (``projective``) from a closed-form DLT homography, and keep the lowest cost.
        max_iter: solver step limit per stage.

    Returns:
        :class:`FitResult`. Non-convergence gives ``success=False`` and finite parameters.

    Raises:
        ValueError: bad model or method name, bad shapes, non-finite values, too few or
            collinear points.
    """
    model = get_model(model)
    if not (callable(method) or method in _METHODS):
        raise ValueError(f"method must be one of {_METHODS} or a solver callable, got {method!r}")
    ideal, observed = validate_points(ideal, observed, model.n_params)
    if not (isinstance(max_iter, (int, np.integer)) and max_iter > 0):
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    if ideal_center is None:
        ideal_center = 0.5 * (ideal.min(axis=0) + ideal.max(axis=0))
    if center is None:
        if image_size is not None:
            w, h = image_size
            center = ((w - 1) / 2.0, (h - 1) / 2.0)
        else:
            center = 0.5 * (observed.min(axis=0) + observed.max(axis=0))
    for name, v in (("center", center), ("ideal_center", ideal_center)):
        v = np.asarray(v, dtype=np.float64)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be two finite numbers, got {v!r}")
    center = np.asarray(center, dtype=np.float64)
    prob = _Problem(ideal, observed, ideal_center, method, int(max_iter))
    all_idx = np.arange(ideal.shape[0])
    stages: list[StageResult] = []

    if x0 is not None:
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.shape != (model.n_params,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be {model.n_params} finite numbers for model {model.name!r}, got {x0!r}")
        st = prob.stage("compound", model, x0, all_idx)
        return _finish(prob, model, st.params, [st], st, "x0")

    if model.base is not None:
        # extension slots (k2, k3, p1, p2): the base model's whole fit, then one more stage from its optimum
        # with the extensions at zero (so this fit's cost is never above the base model's)
        first = fit(ideal, observed, model.base, method=method, center=center, ideal_center=ideal_center,
                    multistart=multistart, max_iter=max_iter)
        prob.nfev = first.nfev
        st = prob.stage("extension", model, _lift(model, first.model, first.params), all_idx)
        start = f"{first.start}, then {model.name}"
        if multistart and method != "paper" and model.has_tangential and not get_model(model.base).has_tangential:
            # adding p1, p2: the base fit can have moved its centre and bent its planar part
            # towards what the tangential terms carry (a radial term about a shifted centre is
            # nearly a tangential one), a basin the extension stage may not leave; so also this
            # model's own staged fit (Algorithm 2's stages, then every slot at once), the lower
            # cost kept
            own = fit(ideal, observed, replace(model, base=None), method=method, center=center,
                      ideal_center=ideal_center, multistart=multistart, max_iter=max_iter)
            prob.nfev += own.nfev
            ext_cost = float(np.sum((model.forward(st.params, ideal) - observed) ** 2))
            if (own.success, -2.0 * own.cost) > (st.success, -ext_cost if np.isfinite(ext_cost) else -np.inf):
                return _finish(prob, model, own.params, list(own.stages), own.stages[-1],
                               f"{own.start} (own stages; the extension from {first.start} ended higher)")
        return _finish(prob, model, st.params, list(first.stages) + [st], st, start)

    prev_model, prev, affine = None, None, None
    for name in _planar_chain(model):
        m = MODELS[name]
        stage = "perspective" if name.endswith("perspective") else name
        idx = _zone(prob.radii, ZONES[stage], _MIN_POINTS[stage], ideal)
        p = _lift(m, prev_model, prev) if prev_model is not None else m.identity()
        st = prob.stage(stage, m, p, idx)
        stages.append(st)
        prev_model, prev = m, st.params
        if name == "affine":
            affine = st.params
        if m is model:
            return _finish(prob, model, st.params, stages, st, "staged")

    extra = {"k": 0.0, "xc": center[0], "yc": center[1]}
    base = _lift(model, prev_model, prev, extra) if prev_model is not None else model.pack(extra)

    def with_k(p):
        return _lift(model, model, p, {"k": _linear_k(model, p, ideal, observed)})

    # Starts of the final stage, lazily: the paper's (Algorithm 2) first, then the alternatives.
    starts = {"staged": lambda: base}
    if method != "paper" and multistart:
        if model.n_params == 11:
            starts["dlt"] = lambda: _dlt_start(prob, model, center)
            # the 1/4-zone affine map is the least disturbed by strong radial distortion
            starts["affine+k"] = lambda: with_k(_lift(model, MODELS["affine"], affine, extra))
        starts["staged+k"] = lambda: with_k(base)
        if model.family == "paper":
            starts = {key: starts[key] for key in ("staged", "affine+k", "dlt", "staged+k")}
    tried = []
    for i, (label, make) in enumerate(starts.items()):
        if i >= 2 and abs(tried[0][0] - tried[1][0]) <= 1e-6 * max(tried[0][0], tried[1][0]) + 1e-12 * len(ideal):
            break  # the first two starts agree: no need for the others
        p0 = make()
        if p0 is None:
            continue
        st = prob.stage("compound", model, p0, all_idx)
        cost = float(np.sum((model.forward(st.params, ideal) - observed) ** 2))
        tried.append((cost if np.isfinite(cost) else np.inf, st, label))
    best = min([t for t in tried if t[1].success] or tried, key=lambda t: t[0])
    stages.append(best[1])
    return _finish(prob, model, best[1].params, stages, best[1], best[2])


def covariance(jac, r):
    """``(sigma^2 (J^T J)^-1, its rank, sigma^2)`` for the Jacobian ``jac`` (M, P) and residual
    ``r`` (M,) at a least-squares solution, ``sigma^2 = r.r / (M - P)`` (NaN without spare
    residuals); column-scaled, through an SVD, a pseudo-inverse where ``jac`` is rank deficient."""
    m, p = jac.shape
    sigma2 = float(r @ r) / (m - p) if m > p else np.nan
    norms = np.sqrt(np.einsum("ij,ij->j", jac, jac))
    d = np.where(norms > 0, norms, 1.0)
    u, s, vt = np.linalg.svd(jac / d, full_matrices=False)
    keep = s > 1e-12 * s[0] if s.size else s
    s_inv2 = np.where(keep, 1.0 / np.where(keep, s, 1.0) ** 2, 0.0)
    return (vt.T * s_inv2) @ vt / np.outer(d, d) * sigma2, int(np.count_nonzero(keep)), sigma2


def _finish(prob: _Problem, model: Model, params, stages, last: StageResult, start: str) -> FitResult:
    ideal, observed = prob.ideal, prob.observed
    r, jac = model.residual_jacobian(params, ideal, observed)
    n = ideal.shape[0]
    dist = np.hypot(r[0::2], r[1::2])
    ok = bool(last.success and np.all(np.isfinite(params)) and np.all(np.isfinite(r)))
    message = last.message if np.all(np.isfinite(params)) else "non-finite parameters"
    cov, rank, sigma2 = covariance(jac, r)
    return FitResult(
        model=model, params=np.asarray(params, dtype=np.float64), success=ok, message=message,
        rms=float(np.sqrt(np.mean(dist ** 2))), max=float(dist.max()), cost=0.5 * float(r @ r),
        n_points=n, iterations=last.iterations, nfev=prob.nfev, residuals=r.reshape(n, 2),
        covariance=cov, covariance_rank=rank, sigma=float(np.sqrt(sigma2)),
        stages=stages, start=start)

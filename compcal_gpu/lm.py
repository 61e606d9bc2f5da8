"""Levenberg-Marquardt solvers for small dense least-squares problems.

Two solvers share one interface, ``solve(fun, x0) -> LMResult``, where ``fun(x, jac)`` returns the
residual vector ``r`` of shape (M,) and, when ``jac`` is true, also its Jacobian of shape (M, P):

- :func:`levenberg_marquardt`: the default. Column scaling (as MINPACK: running maximum of the
  Jacobian's column norms), damping ``lambda * I`` on the scaled normal matrix, a gain-ratio
  update of ``lambda`` (Nielsen 1999), and relative stopping tests on the cost, the step and the
  gradient. Zero columns (for example ``xc, yc`` while ``k = 0``) are harmless: their step is 0.
- :func:`paper_algorithm1`: the paper's Algorithm 1 kept for reproduction: ``lambda = 1e-3``,
  step ``-(J^T J + lambda I)^-1 J^T r`` through an SVD, ``lambda * 10`` after a rise and
  ``lambda * 0.1`` after a fall, stop when ``G < 1e-4`` px^2 or when the decrease of G stays below
  1e-3 px^2 for more than 4 accepted steps in a row. ``G = sum(r**2)`` (the paper's Eq. 8). The
  residual vector, not the paper's squared distances, is differentiated (SPEC.md, section 2.2).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LMResult", "levenberg_marquardt", "paper_algorithm1"]


@dataclass
class LMResult:
    """Outcome of one least-squares solve.

    Attributes:
        x: (P,) final parameters (the last accepted ones; always finite).
        cost: ``0.5 * sum(r**2)`` at ``x``.
        residual: (M,) residual vector at ``x``.
        jacobian: (M, P) Jacobian at ``x``.
        iterations: accepted steps.
        nfev: residual evaluations.
        success: a stopping test was met (not the iteration limit, not a numerical failure).
        message: which test stopped the solver.
    """

    x: np.ndarray
    cost: float
    residual: np.ndarray
    jacobian: np.ndarray
    iterations: int
    nfev: int
    success: bool
    message: str


def _finite(r) -> bool:
    return bool(np.all(np.isfinite(r)))


def levenberg_marquardt(fun, x0, *, ftol=1e-12, xtol=1e-12, gtol=1e-14, max_iter=200, lam0=1e-3,
                        stall_tol=1e-9, stall_steps=6):
    """Scaled Levenberg-Marquardt. ``fun(x, jac)`` as described in the module docstring.

    Args:
        fun: callable ``fun(x, jac) -> r`` or ``(r, J)``; r (M,), J (M, P).
        x0: (P,) start.
        ftol: stop when both the actual and the predicted relative decrease of the cost are below it.
        xtol: stop when the scaled step is below ``xtol * (|D x| + xtol)``.
        gtol: stop when the largest cosine between the residual and a Jacobian column is below
            it (the scaled gradient over ``|r|``), or the cost is exactly 0.
        max_iter: accepted plus rejected steps before giving up (success=False).
        lam0: initial damping relative to the largest diagonal entry of the scaled normal matrix.
        stall_tol, stall_steps: stop when the relative cost decrease stays below ``stall_tol``
            for ``stall_steps`` accepted steps in a row (a flat valley, e.g. an undetermined
            distortion centre while k is almost 0).
    """
    x = np.array(x0, dtype=np.float64)
    r, jac = fun(x, True)
    nfev = 1
    if not (_finite(r) and _finite(jac)):
        return LMResult(x, np.inf, r, jac, 0, nfev, False, "residuals or Jacobian are not finite at the start")
    cost = 0.5 * float(r @ r)
    p = x.size
    dscale = np.zeros(p)
    lam = None
    nu = 2.0
    accepted = 0
    message = "maximum number of iterations reached"
    success = False
    fresh = True  # Jacobian and its decomposition must be (re)computed
    stalled = 0
    for _ in range(max_iter):
        if fresh:
            norms = np.sqrt(np.einsum("ij,ij->j", jac, jac))
            dscale = np.maximum(dscale, norms)
            d = np.where(dscale > 0, dscale, 1.0)
            js = jac / d
            a = js.T @ js
            g = js.T @ r
            if cost == 0.0:
                success, message = True, "exact fit (zero cost)"
                break
            if np.max(np.abs(g)) <= gtol * np.sqrt(2.0 * cost):
                success, message = True, "gradient below gtol"
                break
            evals, evecs = np.linalg.eigh(a)
            evals = np.maximum(evals, 0.0)
            gv = evecs.T @ g
            if lam is None:
                lam = lam0 * max(float(evals[-1]), 1e-300)
            fresh = False
        step_s = -evecs @ (gv / (evals + lam))
        step = step_s / d
        if np.linalg.norm(step_s) <= xtol * (np.linalg.norm(d * x) + xtol):
            success, message = True, "step below xtol"
            break
        x_new = x + step
        # residual and Jacobian together: most trial steps are accepted, and a separate
        # Jacobian call after acceptance would evaluate the model twice
        r_new, jac_new = fun(x_new, True)
        nfev += 1
        cost_new = 0.5 * float(r_new @ r_new) if _finite(r_new) else np.inf
        predicted = 0.5 * float(step_s @ (lam * step_s - g))
        actual = cost - cost_new
        rho = actual / predicted if predicted > 0 else -1.0
        if rho > 0 and np.isfinite(cost_new) and _finite(jac_new):
            x, r, jac = x_new, r_new, jac_new
            old = cost
            cost = cost_new
            accepted += 1
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            fresh = True
            if actual <= ftol * old and predicted <= ftol * old:
                success, message = True, "relative cost decrease below ftol"
                break
            stalled = stalled + 1 if actual <= stall_tol * old else 0
            if stalled >= stall_steps:
                success, message = True, f"relative cost decrease below {stall_tol:g} for {stall_steps} steps"
                break
        else:
            if predicted <= ftol * cost and abs(actual) <= ftol * cost:
                # at the minimum: rounding decides the sign of a negligible change
                success, message = True, "relative cost decrease below ftol"
                break
            lam *= nu
            nu *= 2.0
            if not np.isfinite(lam) or lam > 1e300:
                success, message = True, "no further decrease possible (damping saturated)"
                break
    return LMResult(x, cost, r, jac, accepted, nfev, success, message)


def paper_algorithm1(fun, x0, *, g_stop=1e-4, small_decrease=1e-3, max_small=4, lam0=1e-3, max_iter=2000):
    """The paper's Algorithm 1 (see the module docstring). ``max_iter`` bounds accepted plus
    rejected steps, which the paper leaves unbounded; hitting it gives success=False."""
    x = np.array(x0, dtype=np.float64)
    r, jac = fun(x, True)
    nfev = 1
    if not (_finite(r) and _finite(jac)):
        return LMResult(x, np.inf, r, jac, 0, nfev, False, "residuals or Jacobian are not finite at the start")
    g_val = float(r @ r)
    lam = lam0
    count = 0
    accepted = 0
    success, message = False, "maximum number of iterations reached"
    h = jac.T @ jac
    grad = jac.T @ r
    for _ in range(max_iter):
        t = h + lam * np.eye(h.shape[0])
        u, s, vt = np.linalg.svd(t)
        s_inv = np.where(s > s[0] * 1e-15, 1.0 / s, 0.0)
        x_new = x - vt.T @ (s_inv * (u.T @ grad))
        r_new = fun(x_new, False)
        nfev += 1
        g_new = float(r_new @ r_new) if _finite(r_new) else np.inf
        if not g_new <= g_val:
            lam *= 10.0
            if lam > 1e300:
                message = "damping overflowed without a decrease"
                break
            continue
        accepted += 1
        if g_new < g_stop:
            x, g_val = x_new, g_new
            r, jac = fun(x, True)
            nfev += 1
            success, message = True, "G below 1e-4 px^2"
            break
        count = count + 1 if g_val - g_new < small_decrease else 0
        x, g_val = x_new, g_new
        r, jac = fun(x, True)
        nfev += 1
        if count > max_small:
            success, message = True, "decrease below 1e-3 px^2 for more than 4 accepted steps"
            break
        lam *= 0.1
        h = jac.T @ jac
        grad = jac.T @ r
    return LMResult(x, 0.5 * g_val, r, jac, accepted, nfev, success, message)

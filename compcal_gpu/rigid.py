"""Photos of a grid at other tilts, each plane seen by one pinhole camera (``planes="rigid"``).

With ``planes="each"`` every photo's planar part is a free homography (8 parameters). A grid
held at other tilts in front of one camera is more constrained than that: each photo's planar
part is ``K [r1 r2 t]`` (Zhang's form) with one camera matrix ``K = [[f, 0, xc], [0, f, yc],
[0, 0, 1]]`` for every photo, its principal point the lens part's centre, and a rotation (a
Rodrigues vector) and translation of its own (6 parameters). That is OpenCV's
``calibrateCamera`` model with square pixels (``CALIB_FIX_ASPECT_RATIO``), so the lens part
(k, xc, yc, k2, k3, p1, p2) is pinned down as there: the centre no longer trades against each
photo's tilt.

:func:`refine_rigid` starts from an ``"each"`` fit: f from the photos' homographies by Zhang's
closed form with the principal point known, each pose from its homography, then one
Levenberg-Marquardt solve in the normalised frame of :mod:`compcal_gpu.views` with the analytic
Jacobian (the model's, chained through ``K [r1 r2 t]`` and ``cv2.Rodrigues``'s derivative).
"""
from __future__ import annotations

import numpy as np

from .homography import homography_to_params, params_to_homography
from .lm import levenberg_marquardt
from .models import PLANAR_SLOTS

__all__ = ["focal_from_homographies", "pose_from_homography", "refine_rigid", "rigid_planar"]


def _rodrigues(rvec):
    """(R (3, 3), dR/drvec (3, 3, 3) with ``[k] = dR / d rvec[k]``)."""
    import cv2

    r, j = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return r, j.reshape(3, 3, 3)


def rigid_planar(f, centre, rvec, t, jac=False):
    """The planar part (8,) ``(a1, a2, a3, b1, b2, b3, c1, c2)`` of ``K [r1 r2 t]`` (normalised
    so its last entry is 1), and with ``jac`` its derivative (8, 9) with respect to
    ``(f, xc, yc, rvec (3), t (3))``."""
    r, dr = _rodrigues(rvec)
    cx, cy = centre
    k = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    base = np.column_stack([r[:, 0], r[:, 1], np.asarray(t, dtype=np.float64)])
    m = k @ base
    slots = homography_to_params(m)
    if not jac:
        return slots
    dm = np.zeros((9, 3, 3))  # d M / d theta
    dm[0] = np.diag([1.0, 1.0, 0.0]) @ base
    dm[1, 0, :] = base[2]
    dm[2, 1, :] = base[2]
    for i in range(3):
        dm[3 + i, :, 0] = k @ dr[i][:, 0]
        dm[3 + i, :, 1] = k @ dr[i][:, 1]
        dm[6 + i, :, 2] = k[:, i]
    m22 = m[2, 2]
    d = (dm * m22 - m[None] * dm[:, 2:3, 2:3]) / (m22 * m22)  # of M / M22
    flat = d.reshape(9, 9)[:, :8]  # a1 + 1, a2, a3, b1, b2 + 1, b3, c1, c2 in row-major order
    return slots, flat.T


def focal_from_homographies(homographies, centre) -> float:
    """f (px) with the principal point ``centre`` known, from plane homographies (3, 3) ideal
    plane -> photo (Zhang's two constraints a photo, least squares in 1 / f^2).

    Raises ``ValueError`` where the photos' tilts do not determine it: 1 / f^2 not above three
    of its standard errors (grids all nearly square to the camera or parallel to each other, or
    contradictory constraints)."""
    t = np.array([[1.0, 0.0, -centre[0]], [0.0, 1.0, -centre[1]], [0.0, 0.0, 1.0]])
    rows, rhs = [], []
    for h in homographies:
        a = t @ np.asarray(h, dtype=np.float64)
        a = a / np.linalg.norm(a[:, :2])
        rows += [a[0, 0] * a[0, 1] + a[1, 0] * a[1, 1], a[0, 0] ** 2 + a[1, 0] ** 2 - a[0, 1] ** 2 - a[1, 1] ** 2]
        rhs += [-a[2, 0] * a[2, 1], a[2, 1] ** 2 - a[2, 0] ** 2]
    rows, rhs = np.array(rows), np.array(rhs)
    w = float(rows @ rhs / (rows @ rows)) if rows @ rows > 0 else 0.0
    # its standard error from the constraints' scatter: a w within 3 of them of zero is no focal length
    se = float(np.sqrt(np.sum((rhs - rows * w) ** 2) / max(len(rhs) - 1, 1) / (rows @ rows))) if rows @ rows > 0 else 0
    if not (np.isfinite(w) and w > 3.0 * se and w > 0):
        raise ValueError("the photos' tilts do not determine the camera's focal length (grids held nearly square to "
                         "the camera?); tilt the grid more, or use planes 'each'")
    return float(1.0 / np.sqrt(w))


def pose_from_homography(h, f, centre):
    """(rvec (3,), t (3,)) of a plane homography ``h`` (3, 3) for ``K(f, centre)``: the nearest
    rotation to ``K^-1 h``'s first two columns, in front of the camera (t_z > 0)."""
    import cv2

    k_inv = np.linalg.inv(np.array([[f, 0.0, centre[0]], [0.0, f, centre[1]], [0.0, 0.0, 1.0]]))
    b = k_inv @ np.asarray(h, dtype=np.float64)
    lam = 2.0 / (np.linalg.norm(b[:, 0]) + np.linalg.norm(b[:, 1]))
    if b[2, 2] * lam < 0:
        lam = -lam
    r1, r2, t = lam * b[:, 0], lam * b[:, 1], lam * b[:, 2]
    u, _, vt = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    return cv2.Rodrigues(r)[0].ravel(), t


class _Rigid:
    """Residuals and Jacobian of every photo in the normalised frame ``(x - origin) / scale``:
    unknowns ``x = [the model's lens slots (normalised), f, (rvec, t) a photo]``."""

    def __init__(self, model, lattice, observed, origin, scale):
        self.model = model
        self.origin, self.scale = np.asarray(origin, dtype=np.float64), float(scale)
        self.x_n = [np.asarray(q, dtype=np.float64) / scale for q in lattice]
        self.dst = [(np.asarray(o, dtype=np.float64) - self.origin) / scale for o in observed]
        self.planar = np.array([model.slots.index(n) for n in PLANAR_SLOTS])
        self.lens = np.setdiff1d(np.arange(model.n_params), self.planar)
        self.ixc, self.iyc = model.slots.index("xc"), model.slots.index("yc")
        self.nl = len(self.lens)
        self.jxc, self.jyc = list(self.lens).index(self.ixc), list(self.lens).index(self.iyc)  # their columns

    def unpack(self, x):
        """(the model's normalised params with a zero planar part, f, poses (M, 6))."""
        params = np.zeros(self.model.n_params)
        params[self.lens] = x[:self.nl]
        return params, float(x[self.nl]), x[self.nl + 1:].reshape(-1, 6)

    def photo(self, params, f, pose, jac=False):
        centre = (params[self.ixc], params[self.iyc])
        got = rigid_planar(f, centre, pose[:3], pose[3:], jac)
        pm = params.copy()
        pm[self.planar] = got[0] if jac else got
        return (pm, got[1]) if jac else pm

    def __call__(self, x, jac=False):
        params, f, poses = self.unpack(x)
        rs, js = [], []
        width = self.nl + 1 + 6 * len(poses)
        for m, (xn, dst, pose) in enumerate(zip(self.x_n, self.dst, poses)):
            if not jac:
                rs.append((self.model.forward(self.photo(params, f, pose), xn) - dst).reshape(-1))
                continue
            pm, dslots = self.photo(params, f, pose, True)
            d, jp, _ = self.model.forward(pm, xn, jac=True)
            rs.append((d - dst).reshape(-1))
            jp = jp.reshape(-1, self.model.n_params)
            chain = jp[:, self.planar] @ dslots  # (2N, 9): f, xc, yc, rvec, t
            j = np.zeros((len(jp), width))
            j[:, :self.nl] = jp[:, self.lens]
            j[:, self.jxc] += chain[:, 1]  # the centre is the principal point too
            j[:, self.jyc] += chain[:, 2]
            j[:, self.nl] = chain[:, 0]
            j[:, self.nl + 1 + 6 * m:self.nl + 7 + 6 * m] = chain[:, 3:]
            js.append(j)
        r = np.concatenate(rs)
        return (r, np.vstack(js)) if jac else r

    def pixel_params(self, x):
        """The model's pixel-space params for each photo (M, P): its lens part and its plane."""
        params, f, poses = self.unpack(x)
        return np.array([self.model.denormalize(self.photo(params, f, p), self.origin, self.scale) for p in poses])


def refine_rigid(model, params, extras, lattice, observed, origin, scale, max_iter, focal=None):
    """The rigid solve from an ``"each"`` fit (``params`` (P,) pixel-space, ``extras`` (M, 8)
    each photo's planar part). Returns (the solver's result, params (P,) with the first photo's
    plane, extras (M, 8), focal length f (px), residuals (2N,), the covariance (P, P) of
    ``params``: the joint covariance carried through the map from the unknowns to them, and f's
    standard error (px)).

    Raises ``ValueError`` where the tilts do not determine f (its standard error above 10 %).
    ``focal`` (px): the camera's focal length where it is known (a lens's focal length over the
    sensor's pixel pitch), held fixed (its standard error 0), for photos whose tilts do not
    determine it.

    Starts: :func:`focal_from_homographies` where it gives f, and a log grid of f with each
    photo's pose from its homography (:func:`pose_from_homography`); the two of lowest cost are
    solved and the better result kept."""
    from .fitting import covariance
    from .views import with_planar

    solver = _Rigid(model, lattice, observed, origin, scale)
    lens_n = model.normalize(params, origin, scale)
    centre_n = (lens_n[solver.ixc], lens_n[solver.iyc])
    homs = [params_to_homography(model.normalize(with_planar(model, params, e), origin, scale)[solver.planar])
            for e in extras]

    def start(f):
        poses = [np.concatenate(pose_from_homography(h, f, centre_n)) for h in homs]
        return np.concatenate([lens_n[solver.lens], [f], np.concatenate(poses)])

    def cost(x):
        r = solver(x)
        return float(r @ r) if np.all(np.isfinite(r)) else np.inf

    # starts: Zhang's closed form where it gives a focal length, and a log grid of them (the "each"
    # fit's planes can be too far off for the closed form); the two cheapest are solved
    fs = list(np.geomspace(0.1, 100.0, 19)) if focal is None else [float(focal) / scale]
    if focal is None:
        try:
            fs.insert(0, focal_from_homographies(homs, centre_n))
        except ValueError:
            pass
    x0s = sorted((start(f) for f in fs), key=cost)[:2]
    nl = solver.nl
    if focal is None:
        res = min((levenberg_marquardt(solver, x0, max_iter=max_iter) for x0 in x0s),
                  key=lambda rr: (not rr.success, rr.cost))
        r, jac = solver(res.x, True)
        cov_x, _, _ = covariance(jac, r)
    else:  # f held: the solve without its column, the covariance with a zero row and column for it
        f_fixed = fs[0]

        def held(y, jac=False):
            got = solver(np.insert(y, nl, f_fixed), jac)
            return (got[0], np.delete(got[1], nl, axis=1)) if jac else got

        res = levenberg_marquardt(held, np.delete(x0s[0], nl), max_iter=max_iter)
        r, jac = held(res.x, True)
        cov_y, _, _ = covariance(jac, r)
        cov_x = np.insert(np.insert(cov_y, nl, 0.0, axis=0), nl, 0.0, axis=1)
        res.x = np.insert(res.x, nl, f_fixed)
    f_n, se_f = float(res.x[nl]), float(np.sqrt(max(cov_x[nl, nl], 0.0)))
    if not (np.isfinite(f_n) and f_n > 0 and np.isfinite(se_f) and se_f < 0.1 * f_n):
        raise ValueError(f"the photos' tilts do not determine the camera's focal length (f = {f_n * scale:.4g} "
                         f"+- {se_f * scale:.3g} px; grids held nearly square to the camera or parallel to each "
                         f"other?); tilt the grid more, or use planes 'each'")
    photos = solver.pixel_params(res.x)
    # d(first photo's pixel params) / dx by central differences of that closed-form map (no points)
    g = np.zeros((model.n_params, len(res.x)))
    for i in range(len(res.x)):
        h = 1e-6 * max(1.0, abs(res.x[i]))
        xp, xm = res.x.copy(), res.x.copy()
        xp[i] += h
        xm[i] -= h
        g[:, i] = (solver.pixel_params(xp)[0] - solver.pixel_params(xm)[0]) / (2 * h)
    cov = g @ cov_x @ g.T
    r_px = r * scale
    return res, photos[0], photos[:, solver.planar], f_n * scale, r_px, cov, se_f * scale

"""Synthetic point sets: the paper's experiment and random compound distortions."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .models import Model, get_model

__all__ = ["PAPER_TRUE", "PAPER_START", "SyntheticCase", "camera_distortion", "grid_points", "paper_case", "random_case",
           "tilted"]

#: The paper's true coefficients (section IV.1), for its Eq. 1-3 (model ``paper``).
PAPER_TRUE = {"k": -1e-6, "xc": 300.0, "yc": 300.0, "a1": 0.01, "a2": 0.0001, "a3": 20.0,
              "b1": 0.1, "b2": 0.0, "b3": 10.0, "c1": 1e-5, "c2": 1e-5}
#: The paper's initial (k, xc, yc), with k = 1 replaced by 0 (SPEC.md, section 1).
PAPER_START = {"k": 0.0, "xc": 310.0, "yc": 290.0}


@dataclass
class SyntheticCase:
    """Ideal points, their true distorted positions and noisy observations.

    Attributes:
        model: the true model.
        params: (P,) true parameters.
        ideal: (N, 2) ideal points.
        truth: (N, 2) noise-free distorted points.
        observed: (N, 2) ``truth`` plus noise.
        image_size: (width, height).
        sigma: noise standard deviation per coordinate, px.
    """

    model: Model
    params: np.ndarray
    ideal: np.ndarray
    truth: np.ndarray
    observed: np.ndarray
    image_size: tuple
    sigma: float


def grid_points(cols: int, rows: int, spacing: float, center) -> np.ndarray:
    """Ideal grid (cols * rows, 2), row by row, the grid's middle at ``center`` (2,)."""
    i = (np.arange(cols) - (cols - 1) / 2.0) * spacing + center[0]
    j = (np.arange(rows) - (rows - 1) / 2.0) * spacing + center[1]
    xx, yy = np.meshgrid(i, j)
    return np.column_stack([xx.ravel(), yy.ravel()])


def paper_case(sigma: float = 0.0, rng=None) -> SyntheticCase:
    """The paper's synthetic experiment: 600x600 image, 9x9 points from 100 to 500 step 50,
    :data:`PAPER_TRUE` through model ``paper``; optional Gaussian noise ``sigma`` px."""
    model = get_model("paper")
    params = model.pack(PAPER_TRUE)
    ideal = grid_points(9, 9, 50.0, (300.0, 300.0))
    truth = model.forward(params, ideal)
    observed = truth + (rng.normal(0.0, sigma, truth.shape) if sigma > 0 else 0.0)
    return SyntheticCase(model, params, ideal, truth, observed, (600, 600), sigma)


def random_case(rng, model="projective", grid=(9, 9), sigma: float = 0.3) -> SyntheticCase:
    """A random compound distortion of the ranges in issue 2: ``|a1|, |a2|, |b1|, |b2| <= 0.1``,
    ``|a3|, |b3| <= 40`` px, ``|c1|, |c2| <= 2e-4``, ``k r_max^2`` in [-0.15, 0.15], centre within
    60 px of the image centre. A 9x9 grid lies on a 600x600 image (spacing 50), a 15x11 grid on
    800x600 (spacing 40)."""
    model = get_model(model)
    cols, rows = grid
    spacing = 50.0 if cols <= 9 else 40.0
    size = (600, 600) if cols <= 9 else (800, 600)
    c = ((size[0] - 1) / 2.0, (size[1] - 1) / 2.0)
    ideal = grid_points(cols, rows, spacing, c)
    r_max = float(np.max(np.hypot(ideal[:, 0] - c[0], ideal[:, 1] - c[1])))
    ang, rad = rng.uniform(0, 2 * np.pi), 60.0 * np.sqrt(rng.uniform())
    values = {
        "a1": rng.uniform(-0.1, 0.1), "a2": rng.uniform(-0.1, 0.1), "a3": rng.uniform(-40, 40),
        "b1": rng.uniform(-0.1, 0.1), "b2": rng.uniform(-0.1, 0.1), "b3": rng.uniform(-40, 40),
        "c1": rng.uniform(-2e-4, 2e-4), "c2": rng.uniform(-2e-4, 2e-4),
        "k": rng.uniform(-0.15, 0.15) / r_max ** 2,
        "xc": c[0] + rad * np.cos(ang), "yc": c[1] + rad * np.sin(ang),
    }
    if "k2" in model.slots:  # drawn only here, so the other models' cases stay as they were
        values["k2"] = rng.uniform(-0.03, 0.03) / r_max ** 4
    if "k3" in model.slots:
        values["k3"] = rng.uniform(-0.01, 0.01) / r_max ** 6
    if model.has_tangential:  # decentring of up to 0.3 % of the radius at the grid's edge
        values["p1"] = rng.uniform(-0.003, 0.003) / r_max
        values["p2"] = rng.uniform(-0.003, 0.003) / r_max
    params = model.pack({s: values[s] for s in model.slots})
    truth = model.forward(params, ideal)
    observed = truth + rng.normal(0.0, sigma, truth.shape)
    return SyntheticCase(model, params, ideal, truth, observed, size, sigma)


def camera_distortion(model, w, h, seed=None):
    """Pixel-space parameters of a camera-like compound distortion for a w x h image.

    ``seed=None`` gives the preset (8 % barrel at the corners, a small tilt and shift); an integer
    gives a random one of the same kind (up to 12 % radial either way, shifts up to 20 px).
    """
    m = get_model(model)
    r = 0.5 * np.hypot(w, h)
    if seed is None:
        vals = {"k": -0.08 / r ** 2, "xc": w / 2, "yc": h / 2, "a1": 0.02, "a2": -0.03, "a3": 8.0, "b1": 0.02,
                "b2": 0.01, "b3": -6.0, "c1": 4e-5 * 1280 / w, "c2": 3e-5 * 960 / h, "k2": 0.02 / r ** 4,
                "k3": -0.01 / r ** 6, "p1": 0.002 / r, "p2": -0.001 / r}
    else:
        rng = np.random.default_rng(seed)
        vals = {"k": rng.uniform(-0.12, 0.12) / r ** 2, "xc": w / 2 + rng.uniform(-20, 20),
                "yc": h / 2 + rng.uniform(-20, 20), "a1": rng.uniform(-0.05, 0.05), "a2": rng.uniform(-0.05, 0.05),
                "a3": rng.uniform(-10, 10), "b1": rng.uniform(-0.05, 0.05), "b2": rng.uniform(-0.05, 0.05),
                "b3": rng.uniform(-10, 10), "c1": rng.uniform(-1e-4, 1e-4) * 1280 / w,
                "c2": rng.uniform(-1e-4, 1e-4) * 960 / h, "k2": rng.uniform(-0.03, 0.03) / r ** 4,
                "k3": rng.uniform(-0.01, 0.01) / r ** 6}
        if m.has_tangential:
            vals.update(p1=rng.uniform(-0.003, 0.003) / r, p2=rng.uniform(-0.003, 0.003) / r)
    return m.pack({k: vals[k] for k in m.slots})


def tilted(model, params, angles, focal) -> np.ndarray:
    """``params`` (P,) with the planar part of the grid's plane turned by ``angles`` (2 or 3
    numbers, degrees, a Rodrigues vector) in front of a pinhole camera of focal length ``focal``
    (px) whose principal point is the lens centre: ``K [r1 r2 t]``
    (:func:`compcal_gpu.rigid.rigid_planar`) with the plane ``focal`` px away, so that without a turn
    an ideal pixel is a photo pixel. Photos for ``calibrate --planes rigid``."""
    from .homography import homography_to_params, params_to_homography
    from .rigid import rigid_planar
    from .views import with_planar

    model = get_model(model)
    co = model.unpack(params)
    rvec = np.radians(list(angles) + [0.0] * (3 - len(angles)))
    plane = params_to_homography(rigid_planar(float(focal), (co["xc"], co["yc"]), rvec, (0.0, 0.0, float(focal))))
    shift = np.array([[1.0, 0.0, -co["xc"]], [0.0, 1.0, -co["yc"]], [0.0, 0.0, 1.0]])  # ideal px -> plane
    return with_planar(model, params, homography_to_params(plane @ shift))

import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.uncertainty import position_covariance, position_sigma, uncertainty_map

from reference import central_differences


def _fitted(rng, model="projective+k2", sigma=0.2):
    case = cc.random_case(rng, model, (9, 9), sigma)
    res = cc.fit(case.ideal, case.observed, image_size=case.image_size, model=model)
    assert res.success
    return case, cc.Calibration.from_fit(res, case.image_size)


def test_position_covariance_is_the_covariance_carried_by_finite_differences(rng):
    # D S D^T with D from central differences of Calibration.distort, not the model's analytic Jacobian
    _, cal = _fitted(rng)
    pts = np.array([[10.0, 20.0], [300.0, 310.0], [590.0, 5.0]])
    d = central_differences(lambda p: cc.Calibration(cal.model, p, cal.size).distort(pts), cal.params)
    d = d.reshape(len(pts), 2, -1)
    cov = np.asarray(cal.fit["covariance"])
    want = np.einsum("nip,pq,njq->nij", d, cov, d)
    np.testing.assert_allclose(position_covariance(cal, pts), want, rtol=1e-4, atol=1e-12)
    lam = np.linalg.eigvalsh(want)[:, -1]
    np.testing.assert_allclose(position_sigma(cal, pts), np.sqrt(lam), rtol=1e-4)


def test_predicted_uncertainty_matches_the_scatter_of_repeated_fits(rng):
    # 120 fits of the same grid under fresh noise: the spread of each fit's sampled position at the
    # centre, inside the grid and at the corners (extrapolated) is what the covariance predicts
    case, _ = _fitted(rng)
    pts = np.array([[299.5, 299.5], [120.0, 480.0], [0.0, 0.0], [599.0, 599.0]])
    at, pred = [], []
    for _ in range(120):
        obs = case.truth + rng.normal(0.0, 0.2, case.truth.shape)
        res = cc.fit(case.ideal, obs, image_size=case.image_size, model="projective+k2")
        cal = cc.Calibration.from_fit(res, case.image_size)
        at.append(cal.distort(pts))
        pred.append(position_covariance(cal, pts))
    at, pred = np.array(at), np.mean(pred, axis=0)
    emp = np.array([np.cov(at[:, k, :].T) for k in range(len(pts))])
    ratio = np.sqrt(np.einsum("kii->ki", emp) / np.einsum("kii->ki", pred))
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio
    # and the corners, beyond the grid (100..500 of 600), are far less certain than its middle
    assert np.sqrt(pred[2, 0, 0]) > 5 * np.sqrt(pred[0, 0, 0])


def test_uncertainty_map_summary(rng):
    case, cal = _fitted(rng)
    um = uncertainty_map(cal, samples=33)
    assert um.sigma.shape == (33, 33) and um.xs[0] == 0 and um.xs[-1] == 599
    np.testing.assert_allclose(um.sigma[16, 16], um.centre, rtol=1e-9)  # the grid's middle sample is the centre
    assert um.max == np.nanmax(um.sigma) and um.max_at in [(0.0, 0.0), (599.0, 0.0), (0.0, 599.0), (599.0, 599.0)]
    inside = um.within(case.ideal)
    assert um.centre <= inside < um.max
    # the grid's hull: the largest value at the samples inside 100..500
    box = (um.xs >= 100) & (um.xs <= 500)
    assert inside == pytest.approx(np.nanmax(um.sigma[np.ix_(box, box)]), rel=1e-12)


def test_uncertainty_map_leaves_out_where_the_model_has_no_image():
    # a strong pincushion folds at r = 20 px from the centre: no image (NaN) beyond it
    m = cc.get_model("radial")
    params = m.pack({"k": -1.0 / (3 * 20.0 ** 2), "xc": 31.5, "yc": 31.5})
    cov = np.diag([1e-12, 0.01, 0.01])
    cal = cc.Calibration("radial", params, (64, 64), fit={"covariance": cov.tolist()})
    um = uncertainty_map(cal, samples=64)
    r = np.hypot(*np.meshgrid(um.xs - 31.5, um.ys - 31.5))
    assert np.isnan(um.sigma[r > 20.5]).all() and np.isfinite(um.sigma[r < 19.5]).all()
    assert np.isfinite([um.median, um.max, um.centre]).all()


def test_uncertainty_refusals(rng):
    _, cal = _fitted(rng)
    bare = cc.Calibration(cal.model, cal.params, cal.size)
    with pytest.raises(ValueError, match=r"no fit covariance in the calibration \(it was not made by a fit\)"):
        position_sigma(bare, [[1.0, 2.0]])
    with pytest.raises(ValueError, match=r"points must have shape \(N, 2\), got \(3,\)"):
        position_covariance(cal, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="samples must be at least 2, got 1"):
        uncertainty_map(cal, samples=1)
    with pytest.raises(ValueError, match=r"size must be two positive integers \(width, height\), got \(0, 5\)"):
        uncertainty_map(cal, (0, 5))
    with pytest.raises(ValueError, match=r"points must have shape \(N, 2\) with N >= 3, got \(2, 2\)"):
        uncertainty_map(cal).within([[0.0, 0.0], [1.0, 1.0]])
    odd = cc.Calibration(cal.model, cal.params, cal.size, fit={"covariance": [[1.0]]})
    with pytest.raises(ValueError, match=r"must be a finite 12x12 matrix, got shape \(1, 1\)"):
        position_sigma(odd, [[1.0, 2.0]])


def test_lens_only_uncertainty_is_the_lens_block_carried_by_finite_differences(rng):
    _, cal = _fitted(rng)
    pts = np.array([[10.0, 20.0], [300.0, 310.0], [590.0, 5.0]])
    lens = cal.lens_only()
    slots = list(cal.model.slots)
    radial = [slots.index(n) for n in ("k", "xc", "yc", "k2")]
    d = central_differences(lambda p: cc.Calibration(cal.model, p, cal.size).distort(pts), lens.params, radial)
    d = d.reshape(len(pts), 2, -1)
    cov = np.asarray(cal.fit["covariance"])
    want = np.einsum("nip,pq,njq->nij", d, cov, d)
    np.testing.assert_allclose(position_covariance(cal, pts, "lens"), want, rtol=1e-4, atol=1e-12)
    assert uncertainty_map(cal, what="lens").max < uncertainty_map(cal).max  # the plane's extrapolation left out
    with pytest.raises(ValueError, match="what must be 'all' or 'lens', got 'planar'"):
        position_covariance(cal, pts, "planar")

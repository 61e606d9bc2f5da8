import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.models import MODELS
from compcal_gpu.synthetic import random_case


def paper_fit(**kw):
    case = cc.paper_case()
    return case, cc.fit(case.ideal, case.observed, "paper", center=(310, 290), ideal_center=(300, 300), **kw)


def test_noise_free_paper_case_recovers_every_coefficient():
    case, res = paper_fit()
    assert res.success, res.message
    for name, est in res.coefficients.items():
        true = cc.PAPER_TRUE[name]
        if true == 0:
            assert abs(est) <= 1e-12, name  # b2 = 0
        else:
            assert abs(est - true) / abs(true) <= 1e-9, (name, est, true)
    assert res.rms < 1e-9


def test_translation_stage_reproduces_the_papers_table1():
    # Table 1, row 1 of the paper: a3 = 22.675877967678, b3 = 39.400341309193 (the 1/4 zone, boundary included)
    _, res = paper_fit()
    t = res.stages[0]
    assert t.stage == "translation" and t.n_points == 9
    assert t.coefficients["a3"] == pytest.approx(22.675877967678, abs=5e-13)
    assert t.coefficients["b3"] == pytest.approx(39.400341309193, abs=5e-13)
    assert [s.stage for s in res.stages] == ["translation", "affine", "perspective", "compound"]
    assert [s.n_points for s in res.stages] == [9, 9, 25, 81]


def test_noise_free_projective_case_recovers_every_coefficient():
    m = MODELS["projective"]
    th = m.pack(cc.PAPER_TRUE)
    ideal = cc.grid_points(9, 9, 50.0, (300.0, 300.0))
    res = cc.fit(ideal, m.forward(th, ideal), "projective", image_size=(600, 600))
    assert res.success, res.message
    for name, est, true in zip(m.slots, res.params, th):
        assert (abs(est) <= 1e-12) if true == 0 else (abs(est - true) <= 1e-9 * abs(true)), name


def test_noise_free_k2_case_recovers_every_coefficient():
    m = MODELS["projective+k2"]
    th = m.pack(dict(cc.PAPER_TRUE, k2=2e-12))
    ideal = cc.grid_points(11, 11, 50.0, (300.0, 300.0))
    res = cc.fit(ideal, m.forward(th, ideal), m.name, image_size=(600, 600))
    assert res.success, res.message
    assert [s.stage for s in res.stages][-2:] == ["compound", "extension"]
    assert res.rms < 1e-9
    for name, est, true in zip(m.slots, res.params, th):
        assert (abs(est) <= 1e-11) if true == 0 else (abs(est - true) <= 1e-7 * abs(true)), name


def test_noise_free_k3_case_recovers_every_coefficient():
    # two extension stages: projective, then k2, then k3
    m = MODELS["projective+k2+k3"]
    th = m.pack(dict(cc.PAPER_TRUE, k2=2e-12, k3=-4e-18))
    ideal = cc.grid_points(13, 13, 40.0, (300.0, 300.0))
    res = cc.fit(ideal, m.forward(th, ideal), m.name, image_size=(600, 600))
    assert res.success, res.message
    assert [s.stage for s in res.stages][-3:] == ["compound", "extension", "extension"]
    assert res.rms < 1e-8
    for name, est, true in zip(m.slots, res.params, th):
        assert (abs(est) <= 1e-10) if true == 0 else (abs(est - true) <= 1e-5 * abs(true)), name


def test_noise_free_tangential_case_recovers_every_coefficient():
    m = MODELS["projective+k2+k3+p"]
    th = m.pack(dict(cc.PAPER_TRUE, k2=2e-12, k3=-4e-18, p1=3e-6, p2=-2e-6))
    ideal = cc.grid_points(13, 13, 40.0, (300.0, 300.0))
    res = cc.fit(ideal, m.forward(th, ideal), m.name, image_size=(600, 600))
    assert res.success, res.message
    assert res.rms < 1e-8
    for name, est, true in zip(m.slots, res.params, th):
        assert (abs(est) <= 1e-10) if true == 0 else (abs(est - true) <= 1e-5 * abs(true)), name


@pytest.mark.parametrize("name", ["projective+k2+p", "projective+k2+k3+p", "radial+k2+p"])
def test_tangential_fits_reach_the_truth_from_random_starts(name):
    # random compound distortions with decentring up to 0.3 % of the grid's radius (about 3 px at
    # its edge): every fit within 0.2 px of the true map (the noise floor gives about 0.05), the
    # same model without p1, p2 several times further off (it moves its centre to mimic them);
    # with the extension stage alone (no own staged fit beside it) 1 in 5 such fits had stalled
    # in the base model's basin, 2 px off
    rng = np.random.default_rng(11)
    m = MODELS[name]
    plain = MODELS[m.base]
    errors, plain_errors = [], []
    for _ in range(12):
        case = random_case(rng, name, grid=(15, 11), sigma=0.05)
        res = cc.fit(case.ideal, case.observed, name)
        assert res.success, res.message
        errors.append(np.abs(m.forward(res.params, case.ideal) - case.truth).max())
        assert errors[-1] < 0.2, res.start
        base = cc.fit(case.ideal, case.observed, plain)
        assert res.cost <= base.cost * (1 + 1e-9)
        plain_errors.append(np.abs(plain.forward(base.params, case.ideal) - case.truth).max())
    assert np.median(plain_errors) > 3 * np.median(errors)


def test_k2_fit_is_never_worse_than_its_base_and_helps_where_k2_is_real(rng):
    m = MODELS["projective+k2"]
    ideal = cc.grid_points(11, 9, 50.0, (300.0, 250.0))
    for k2 in (0.0, 3e-12):
        obs = m.forward(m.pack(dict(cc.PAPER_TRUE, k2=k2)), ideal) + rng.normal(0, 0.05, ideal.shape)
        base = cc.fit(ideal, obs, "projective", image_size=(600, 500))
        ext = cc.fit(ideal, obs, "projective+k2", image_size=(600, 500))
        assert ext.success and ext.cost <= base.cost * (1 + 1e-12)
        # with k2 the extension finds the noise floor (0.05 px a coordinate); without, it changes little
        assert ext.rms < 0.05 * np.sqrt(2) * 1.2
        if k2:
            assert base.rms > 2 * ext.rms
            assert abs(ext.coefficients["k2"] - k2) < 5 * ext.stderr[-1]


def test_affine_and_translation_models_stop_at_their_stage(rng):
    m = MODELS["affine"]
    th = m.pack({"a1": 0.02, "a2": -0.01, "a3": 5.0, "b1": 0.03, "b2": 0.01, "b3": -7.0})
    ideal = cc.grid_points(5, 5, 40.0, (100.0, 100.0))
    res = cc.fit(ideal, m.forward(th, ideal), "affine")
    assert [s.stage for s in res.stages] == ["translation", "affine"]
    np.testing.assert_allclose(res.params, th, atol=1e-11)


def test_statistical_efficiency_and_standard_errors():
    # sigma = 0.5 px, 500 trials: the fitted map's RMS error at the 81 points against the truth is
    # sigma * sqrt(11 / 81) for an efficient estimator; the reported standard errors match the spread.
    sigma, trials = 0.5, 500
    rng = np.random.default_rng(7)
    case = cc.paper_case()
    m = case.model
    errs, params, stderrs = [], [], []
    for _ in range(trials):
        obs = case.truth + rng.normal(0, sigma, case.truth.shape)
        res = cc.fit(case.ideal, obs, "paper", center=(310, 290))
        assert res.success, res.message
        errs.append(np.mean(np.sum((m.forward(res.params, case.ideal) - case.truth) ** 2, axis=1)))
        params.append(res.params)
        stderrs.append(res.stderr)
    rms_map = np.sqrt(np.mean(errs))
    expected = sigma * np.sqrt(11 / 81)
    assert abs(rms_map / expected - 1) <= 0.10, (rms_map, expected)
    spread = np.std(params, axis=0, ddof=1)
    reported = np.mean(stderrs, axis=0)
    np.testing.assert_array_less(np.abs(reported / spread - 1), 0.20)


@pytest.mark.parametrize("name", ["projective", "paper"])
def test_robust_start_reaches_the_global_optimum(name):
    # 1000 random compound distortions (issue 2's ranges, 9x9 and 15x11 grids, sigma = 0.3 px):
    # the default fit must reach the optimum found from the truth (rms within 1 %) in >= 99.5 %.
    mi = ["projective", "paper"].index(name)
    good = 0
    for t in range(1000):
        case = random_case(np.random.default_rng([1, mi, t]), name, grid=((9, 9), (15, 11))[t % 2], sigma=0.3)
        res = cc.fit(case.ideal, case.observed, name, image_size=case.image_size)
        ref = cc.fit(case.ideal, case.observed, name, x0=case.params)
        good += bool(res.success and res.rms <= 1.01 * ref.rms)
    assert good >= 995, good


def test_zone_with_too_few_points_falls_back_to_the_nearest():
    # a grid with a big hole in the middle: the 1/4 and 2/4 zones are (nearly) empty
    m = MODELS["projective"]
    th = m.pack(cc.PAPER_TRUE)
    ideal = cc.grid_points(9, 9, 50.0, (300.0, 300.0))
    keep = np.hypot(*(ideal - 300).T) > 150
    ideal = ideal[keep]
    res = cc.fit(ideal, m.forward(th, ideal), "projective", image_size=(600, 600), ideal_center=(300, 300))
    assert res.success
    assert res.stages[0].n_points >= 1 and res.stages[1].n_points >= 4 and res.stages[2].n_points >= 6
    np.testing.assert_allclose(res.params, th, rtol=1e-6, atol=1e-9)


def test_non_convergence_is_reported_not_hidden():
    case = cc.paper_case()
    res = cc.fit(case.ideal, case.observed, "paper", center=(310, 290), max_iter=2)
    assert not res.success
    assert "maximum number of iterations" in res.message
    assert np.all(np.isfinite(res.params))


def test_faithful_algorithm1_is_available_and_reports_its_stop():
    _, res = paper_fit(method="paper")
    assert "more than 4 accepted steps" in res.message or "G below" in res.message
    assert [s.stage for s in res.stages] == ["translation", "affine", "perspective", "compound"]


def test_result_statistics_are_consistent(rng):
    case = cc.paper_case(sigma=0.3, rng=rng)
    res = cc.fit(case.ideal, case.observed, "paper", center=(310, 290))
    d = np.hypot(*res.residuals.T)
    assert res.rms == pytest.approx(np.sqrt(np.mean(d ** 2)))
    assert res.max == pytest.approx(d.max())
    np.testing.assert_allclose(res.residuals, res.model.forward(res.params, case.ideal) - case.observed)
    assert res.covariance.shape == (11, 11) and res.covariance_rank == 11
    np.testing.assert_allclose(res.covariance, res.covariance.T, rtol=1e-10, atol=0)
    assert res.sigma == pytest.approx(0.3, rel=0.25)
    assert "converged" in res.summary()


# -- input validation: each check at the public boundary --------------------------------------
GRID = cc.grid_points(5, 5, 10.0, (50.0, 50.0))


@pytest.mark.parametrize("ideal, observed, pattern", [
    (GRID, GRID[:-1], "same shape"),
    (GRID[:, :1], GRID[:, :1], r"shape \(N, 2\)"),
    (np.where(np.arange(50).reshape(25, 2) == 7, np.nan, GRID), GRID, "non-finite"),
    (GRID, np.where(np.arange(50).reshape(25, 2) == 3, np.inf, GRID), "observed has 1 non-finite"),
    (GRID[:5], GRID[:5], "too few points: 5 point"),
    (np.column_stack([np.arange(10.0), 2 * np.arange(10.0)]),) * 2 + ("collinear",),
    ([["a", "b"]] * 8, GRID[:8], "array of numbers"),
])
def test_fit_rejects_bad_points(ideal, observed, pattern):
    with pytest.raises(ValueError, match=pattern):
        cc.fit(ideal, observed)


@pytest.mark.parametrize("kw, pattern", [
    ({"model": "nope"}, "unknown model"),
    ({"method": "gauss"}, "method must be one of"),
    ({"center": (1.0, np.nan)}, "center must be two finite numbers"),
    ({"ideal_center": (1.0,)}, "ideal_center must be two finite numbers"),
    ({"x0": np.zeros(3)}, "x0 must be 11 finite numbers"),
    ({"max_iter": 0}, "max_iter must be a positive integer"),
])
def test_fit_rejects_bad_options(kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        cc.fit(GRID, GRID + 1.0, **kw)

import numpy as np

from compcal_gpu.lm import levenberg_marquardt, paper_algorithm1


def rosenbrock(x, jac):
    r = np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])
    if not jac:
        return r
    return r, np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]])


def test_lm_solves_rosenbrock_to_machine_precision():
    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0])
    assert res.success, res.message
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-10)
    assert res.cost < 1e-20


def test_lm_handles_badly_scaled_parameters():
    # y = a exp(b t) with a ~ 1e6 and b ~ 1e-7 (pixel-scale coefficients): column scaling needed
    t = np.linspace(0, 1e6, 30)
    a0, b0 = 2.5e6, -1.3e-6
    y = a0 * np.exp(b0 * t)

    def fun(x, jac):
        e = np.exp(x[1] * t)
        r = x[0] * e - y
        return (r, np.column_stack([e, x[0] * t * e])) if jac else r

    res = levenberg_marquardt(fun, [1e6, -1e-6])
    assert res.success, res.message
    np.testing.assert_allclose(res.x, [a0, b0], rtol=1e-10)


def test_lm_iteration_limit_reports_failure_with_finite_parameters():
    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0], max_iter=2)
    assert not res.success
    assert "maximum number of iterations" in res.message
    assert np.all(np.isfinite(res.x))


def test_lm_reports_non_finite_start():
    res = levenberg_marquardt(lambda x, jac: (np.array([np.nan]), np.ones((1, 1))) if jac else np.array([np.nan]), [0.0])
    assert not res.success and "not finite" in res.message


def test_paper_algorithm1_stops_on_g_below_1e4():
    res = paper_algorithm1(rosenbrock, [-1.2, 1.0])
    assert res.success
    assert res.message.startswith("G below 1e-4")
    assert 2 * res.cost < 1e-4


def test_paper_algorithm1_stops_after_small_decreases():
    # a problem whose minimum G is large: G never drops below 1e-4, so the 'small decrease' rule stops it
    def fun(x, jac):
        r = np.array([x[0] - 1.0, x[0] + 1.0, 10.0])
        return (r, np.array([[1.0], [1.0], [0.0]])) if jac else r

    res = paper_algorithm1(fun, [5.0])
    assert res.success and "more than 4 accepted steps" in res.message
    np.testing.assert_allclose(res.x, [0.0], atol=1e-6)

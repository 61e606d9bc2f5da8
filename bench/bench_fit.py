"""Speed of the staged fit (issue 2): 81 and 10,000 points, one core, median over repeats, beside
``scipy.optimize.least_squares(method="lm")`` (MINPACK) on the same residuals, Jacobian and starts.

Both run the identical pipeline (zones, closed-form translation and affine stages, the same
multi-start final stage, normalised coordinates); only the iterative solver differs.

Usage: python bench/bench_fit.py [--repeats N]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import compcal_gpu as cc  # noqa: E402
from compcal_gpu.lm import LMResult  # noqa: E402


def scipy_solver(fun, x0, max_iter=200):
    """MINPACK's lmder through scipy, wrapped to the LMResult interface."""
    from scipy.optimize import least_squares

    res = least_squares(lambda x: fun(x, False), x0, jac=lambda x: fun(x, True)[1], method="lm",
                        xtol=1e-12, ftol=1e-12, gtol=1e-14, max_nfev=max_iter * 12)
    r, j = fun(res.x, True)
    return LMResult(res.x, 0.5 * float(r @ r), r, j, int(res.nfev), int(res.nfev), res.status > 0, res.message)


def cases():
    rng = np.random.default_rng(3)
    yield "81 points (paper case, sigma 0.3 px)", cc.paper_case(sigma=0.3, rng=rng), dict(center=(310, 290))
    m = cc.get_model("projective")
    ideal = cc.grid_points(100, 100, 18.0, (959.5, 959.5))
    r_max = float(np.max(np.hypot(*(ideal - 959.5).T)))
    th = m.pack({"k": -0.1 / r_max ** 2, "xc": 975.0, "yc": 940.0, "a1": 0.03, "a2": -0.02, "a3": 25.0,
                 "b1": 0.01, "b2": 0.04, "b3": -18.0, "c1": 4e-5, "c2": -3e-5})
    truth = m.forward(th, ideal)
    obs = truth + rng.normal(0, 0.3, truth.shape)
    yield "10,000 points (100x100, 1920x1920, sigma 0.3 px)", \
        cc.synthetic.SyntheticCase(m, th, ideal, truth, obs, (1920, 1920), 0.3), dict(image_size=(1920, 1920))


def timeit(fn, repeats):
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=30)
    a = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores visible, one thread; "
          f"numpy {np.__version__}")
    print(f"{'case':<50} {'model':<10} {'ours ms':>9} {'scipy ms':>9} {'scipy/ours':>10} {'rms ours':>9} {'rms scipy':>9}")
    for label, case, kw in cases():
        for model in ("projective", "paper") if case.ideal.shape[0] < 1000 else ("projective",):
            reps = a.repeats if case.ideal.shape[0] < 1000 else max(3, a.repeats // 6)
            ours = cc.fit(case.ideal, case.observed, model, **kw)
            ref = cc.fit(case.ideal, case.observed, model, method=scipy_solver, **kw)
            t_ours = timeit(lambda: cc.fit(case.ideal, case.observed, model, **kw), reps)
            t_sp = timeit(lambda: cc.fit(case.ideal, case.observed, model, method=scipy_solver, **kw), reps)
            print(f"{label:<50} {model:<10} {t_ours * 1e3:>9.2f} {t_sp * 1e3:>9.2f} {t_sp / t_ours:>10.2f} "
                  f"{ours.rms:>9.4f} {ref.rms:>9.4f}")


if __name__ == "__main__":
    main()

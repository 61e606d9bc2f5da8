"""Statistical efficiency of the fit (issue 2): the paper case with Gaussian noise, Monte Carlo.

Prints the RMS error of the fitted map against the true map at the 81 points beside the optimum
sigma * sqrt(11 / 81), and the mean reported standard error of each coefficient beside its
Monte-Carlo spread. Usage: python bench/bench_accuracy.py [--trials N] [--sigma S]"""
from __future__ import annotations

import argparse

import numpy as np

import compcal_gpu as cc


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=500)
    ap.add_argument("--sigma", type=float, default=0.5)
    a = ap.parse_args()
    rng = np.random.default_rng(7)
    case = cc.paper_case()
    m = case.model
    errs, params, stderrs = [], [], []
    for _ in range(a.trials):
        obs = case.truth + rng.normal(0, a.sigma, case.truth.shape)
        res = cc.fit(case.ideal, obs, "paper", center=(310, 290))
        errs.append(np.mean(np.sum((m.forward(res.params, case.ideal) - case.truth) ** 2, axis=1)))
        params.append(res.params)
        stderrs.append(res.stderr)
    rms = np.sqrt(np.mean(errs))
    opt = a.sigma * np.sqrt(11 / 81)
    print(f"sigma {a.sigma} px, {a.trials} trials: map RMS error {rms:.5f} px, optimum {opt:.5f} px, "
          f"ratio {rms / opt:.4f}")
    spread = np.std(params, axis=0, ddof=1)
    rep = np.mean(stderrs, axis=0)
    print(f"{'coef':>4} {'MC spread':>12} {'reported':>12} {'ratio':>7}")
    for n, s, r in zip(m.slots, spread, rep):
        print(f"{n:>4} {s:>12.4g} {r:>12.4g} {r / s:>7.3f}")


if __name__ == "__main__":
    main()

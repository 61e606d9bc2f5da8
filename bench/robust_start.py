"""Robust-start experiment (issue 2): random compound distortions, staged default fit versus a fit
started from the truth. Usage: python bench/robust_start.py [--trials N] [--seed S]"""
from __future__ import annotations

import argparse
import time

import numpy as np

import compcal_gpu as cc
from compcal_gpu.synthetic import random_case


def run(trials: int, seed: int, models=("projective", "paper"), method="lm", multistart=True):
    out = {}
    for mi, name in enumerate(models):
        fails = []
        t0 = time.perf_counter()
        for t in range(trials):
            rng = np.random.default_rng([seed, mi, t])
            case = random_case(rng, name, grid=((9, 9), (15, 11))[t % 2], sigma=0.3)
            res = cc.fit(case.ideal, case.observed, name, image_size=case.image_size, method=method,
                         multistart=multistart)
            ref = cc.fit(case.ideal, case.observed, name, x0=case.params)
            if not (res.success and res.rms <= 1.01 * ref.rms):
                fails.append((t, res.rms, ref.rms, res.message))
        out[name] = (trials - len(fails)) / trials, fails, time.perf_counter() - t0
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--methods", default="lm,paper", help="comma-separated: lm (default fit), paper "
                    "(faithful Algorithm 1 + 2)")
    ap.add_argument("--single-start", action="store_true", help="the paper's staged start only")
    a = ap.parse_args()
    for method in a.methods.split(","):
        for name, (rate, fails, dt) in run(a.trials, a.seed, method=method, multistart=not a.single_start).items():
            print(f"{name:>10} method={method}: global optimum in {100 * rate:.2f} % of {a.trials} ({dt:.1f} s)")
            for f in fails[:5]:
                print("    trial %d: rms %.4g vs %.4g from truth (%s)" % f)


if __name__ == "__main__":
    main()

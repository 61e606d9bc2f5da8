"""The paper's synthetic experiment (Han & Kim 2001, section IV.1), reproduced: Tables 1 and 2,
the traditional radial-only comparison (Fig. 9) and Figs. 5-10."""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .fitting import FitResult, fit
from .models import MODELS
from .synthetic import PAPER_START, PAPER_TRUE, paper_case

__all__ = ["PAPER_TABLE1", "PAPER_TABLE2", "PAPER_TRADITIONAL", "PaperRun", "run_paper", "accuracy",
           "format_tables", "write_figures"]

#: The paper's Table 1 as printed (stage -> coefficient -> value).
PAPER_TABLE1 = {
    "translation": {"a3": 22.675877967678, "b3": 39.400341309193},
    "affine": {"a1": 0.002034718231, "a2": -0.003733904624, "a3": 23.069135758841,
               "b1": 0.096980380253, "b2": -0.009805792697, "b3": 13.285943224894},
    "perspective": {"a1": -0.004657121612, "a2": 0.010860192833, "a3": 22.299780755363,
                    "b1": 0.086480240258, "b2": 0.011812667917, "b3": 12.355118338201,
                    "c1": -0.000372387188, "c2": 0.000587400112},
    "compound": {"k": -0.000000999982, "xc": 299.999749146012, "yc": 300.001238311913,
                 "a1": 0.010006788069, "a2": 0.000112232024, "a3": 20.000015049096,
                 "b1": 0.100010951638, "b2": 0.000008263817, "b3": 10.000471207928,
                 "c1": 0.000009982387, "c2": 0.000010026483},
}
#: The paper's Table 2 accuracy column (%), Eq. 12 (for b2 = 0 the paper prints 99.99917).
PAPER_TABLE2 = {"k": 99.99982, "xc": 99.99992, "yc": 99.99959, "a1": 99.93212, "a2": 98.77680,
                "a3": 99.99248, "b1": 99.98905, "b2": 99.99917, "b3": 99.99529, "c1": 99.82387,
                "c2": 99.73517}
#: The paper's traditional (radial-only) estimate of the compound data (Fig. 9).
PAPER_TRADITIONAL = {"k": -6.3967e-8, "xc": 286.914067237700, "yc": 189.685521212115}


def accuracy(true: float, est: float) -> float:
    """The paper's Eq. 12, ``(1 - |B - A| / |A|) * 100``; for A = 0 the absolute error instead."""
    return abs(est - true) if true == 0 else (1.0 - abs(est - true) / abs(true)) * 100.0


@dataclass
class PaperRun:
    """Fits of the paper's synthetic data."""

    proposed: FitResult  # model "paper", default solver
    faithful: FitResult  # model "paper", Algorithm 1 + 2 as printed
    traditional: FitResult  # model "radial", default solver
    traditional_faithful: FitResult  # model "radial", Algorithm 1
    case: object


def run_paper() -> PaperRun:
    case = paper_case()
    center = (PAPER_START["xc"], PAPER_START["yc"])
    kw = dict(center=center, ideal_center=(300.0, 300.0))
    return PaperRun(
        proposed=fit(case.ideal, case.observed, "paper", **kw),
        faithful=fit(case.ideal, case.observed, "paper", method="paper", **kw),
        traditional=fit(case.ideal, case.observed, "radial", **kw),
        traditional_faithful=fit(case.ideal, case.observed, "radial", method="paper", **kw),
        case=case,
    )


def format_tables(run: PaperRun) -> str:
    out = ["The paper's synthetic experiment: 600x600 ideal image, 9x9 points 100..500 step 50,",
           "true coefficients of Eq. 1-3; start (k, xc, yc) = (0, 310, 290).", "",
           "Table 1. Staged initial values (Algorithm 2) and each stage's result",
           f"{'stage':<12} {'points':>6} {'coef':>4} {'ours (LM)':>22} {'ours (Alg. 1)':>22} {'paper':>22}"]
    for ours, faithful in zip(run.proposed.stages, run.faithful.stages):
        paper = PAPER_TABLE1.get(ours.stage, {})
        for i, (name, value) in enumerate(ours.coefficients.items()):
            label = ours.stage if i == 0 else ""
            pts = str(ours.n_points) if i == 0 else ""
            pv = paper.get(name)
            out.append(f"{label:<12} {pts:>6} {name:>4} {value:>22.12f} {faithful.coefficients[name]:>22.12f} "
                       f"{'' if pv is None else format(pv, '22.12f'):>22}")
        out.append(f"{'':<12} {'':>6} {'rms':>4} {ours.rms:>22.6g} {faithful.rms:>22.6g}")
    out += ["", "Table 2. Extracted compound coefficients and accuracy (Eq. 12; for b2 = 0 the absolute error)",
            f"{'coef':>4} {'true':>12} {'estimated (LM)':>22} {'error':>12} {'accuracy %':>16} "
            f"{'Alg. 1 accuracy':>16} {'paper accuracy':>15}"]
    for name, est in run.proposed.coefficients.items():
        t = PAPER_TRUE[name]
        out.append(f"{name:>4} {t:>12.6g} {est:>22.15g} {est - t:>12.3g} {accuracy(t, est):>16.12f} "
                   f"{accuracy(t, run.faithful.coefficients[name]):>16.8f} {PAPER_TABLE2[name]:>15.5f}")
    out.append(f"rms: LM {run.proposed.rms:.3g} px ({run.proposed.iterations} iterations of the final stage, "
               f"{run.proposed.message}); Alg. 1 {run.faithful.rms:.3g} px ({run.faithful.message})")
    out += ["", "Fig. 9. The traditional radial-only model (k, xc, yc) fitted to the same compound data",
            f"{'coef':>4} {'ours (LM)':>18} {'ours (Alg. 1)':>18} {'paper':>18}"]
    for name in ("k", "xc", "yc"):
        out.append(f"{name:>4} {run.traditional.coefficients[name]:>18.8g} "
                   f"{run.traditional_faithful.coefficients[name]:>18.8g} {PAPER_TRADITIONAL[name]:>18.8g}")
    out.append(f"rms {run.traditional.rms:>17.4g} {run.traditional_faithful.rms:>18.4g}     (proposed: "
               f"{run.proposed.rms:.3g} px)")
    out.append("The radial-only model cannot represent the perspective part: its best fit stays "
               f"{run.traditional.rms:.1f} px rms off.")
    return "\n".join(out)


def _draw(title, points_sets, size=600, scale=1):
    """White image titled ``title`` with each (points (81, 2), BGR colour) drawn as a 9x9 grid of
    lines and dots."""
    import cv2

    img = np.full((size * scale, size * scale, 3), 255, np.uint8)
    cv2.putText(img, title, (12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    shift = 4
    for pts, colour in points_sets:
        g = np.round(pts.reshape(9, 9, 2) * scale * (1 << shift)).astype(np.int32)
        for j in range(9):
            cv2.polylines(img, [g[j]], False, colour, 1, cv2.LINE_AA, shift)
            cv2.polylines(img, [np.ascontiguousarray(g[:, j])], False, colour, 1, cv2.LINE_AA, shift)
        for p in g.reshape(-1, 2):
            cv2.circle(img, tuple(int(v) for v in p), 3 << shift, colour, -1, cv2.LINE_AA, shift)
    return img


def write_figures(run: PaperRun, out_dir) -> list:
    """Figs. 5-10 as PNG files in ``out_dir``; returns their paths. Each file is written atomically."""
    from ._io import atomic_imwrite

    os.makedirs(out_dir, exist_ok=True)
    case = run.case
    full = MODELS["paper"].expand(case.params)
    planar_only = MODELS["paper_perspective"].forward(MODELS["paper_perspective"].restrict(full), case.ideal)
    radial_only = MODELS["radial"].forward(MODELS["radial"].restrict(full), case.ideal)
    grey, black, red, blue = (170, 170, 170), (0, 0, 0), (0, 0, 220), (200, 80, 0)
    figs = {
        "fig05_ideal.png": ("Fig. 5 ideal points", [(case.ideal, black)]),
        "fig06_perspective.png": ("Fig. 6 planar perspective (Eq. 1)", [(case.ideal, grey), (planar_only, black)]),
        "fig07_radial.png": ("Fig. 7 radial distortion (Eq. 2-3)", [(case.ideal, grey), (radial_only, black)]),
        "fig08_compound.png": ("Fig. 8 compound distortion", [(case.ideal, grey), (case.observed, black)]),
        "fig09_traditional_estimate.png": (
            f"Fig. 9 traditional (radial-only) estimate, rms {run.traditional.rms:.3g} px",
            [(case.observed, grey), (run.traditional.model.forward(run.traditional.params, case.ideal), red)]),
        "fig10_proposed_estimate.png": (
            f"Fig. 10 proposed estimate, rms {run.proposed.rms:.2g} px",
            [(case.observed, grey), (run.proposed.model.forward(run.proposed.params, case.ideal), blue)]),
    }
    paths = []
    for name, (title, sets) in figs.items():
        path = os.path.join(out_dir, name)
        atomic_imwrite(path, _draw(title, sets))
        paths.append(path)
    return paths

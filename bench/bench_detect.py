"""Grid detection (issue 3): accuracy on rendered line grids, labelling over random renders, real
photos and speed. Usage:
python bench/bench_detect.py [--sections accuracy,hard_lines,chessboards,free_boards,uncertainty,labelling,real,speed]"""
from __future__ import annotations

import argparse
import glob
import os
import statistics
import sys
import time

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # "one core": numpy's matrix products on one thread too
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import compcal_gpu as cc  # noqa: E402
from compcal_gpu.detect import DetectionError, detect  # noqa: E402
from compcal_gpu.models import MODELS  # noqa: E402
from compcal_gpu.render import RenderSpec, render  # noqa: E402

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data")


def paper_like(w, h):
    """The paper's compound coefficients carried to a w x h image (its 600 x 600 experiment scaled)."""
    m = MODELS["paper"]
    s = max(w, h) / 600.0
    t = cc.PAPER_TRUE
    return cc.Calibration("paper", m.pack({"k": t["k"] / s ** 2, "xc": w / 2, "yc": h / 2, "a1": t["a1"], "a2": t["a2"],
                                           "a3": t["a3"] * s, "b1": t["b1"], "b2": t["b2"], "b3": t["b3"] * s,
                                           "c1": t["c1"] / s, "c2": t["c2"] / s}), (w, h))


def random_cal(rng, w, h):
    m = MODELS["projective"]
    r = 0.5 * np.hypot(w, h)
    return cc.Calibration("projective", m.pack({
        "k": rng.uniform(-0.12, 0.12) / r ** 2, "xc": w / 2 + rng.uniform(-30, 30), "yc": h / 2 + rng.uniform(-30, 30),
        "a1": rng.uniform(-0.06, 0.06), "a2": rng.uniform(-0.06, 0.06), "a3": rng.uniform(-15, 15),
        "b1": rng.uniform(-0.06, 0.06), "b2": rng.uniform(-0.06, 0.06), "b3": rng.uniform(-15, 15),
        "c1": rng.uniform(-1e-4, 1e-4) * 1280 / w, "c2": rng.uniform(-1e-4, 1e-4) * 960 / h}), (w, h))


def nearest_rms(points, truth):
    """RMS distance (px) from each of ``points`` (N, 2) to the nearest of ``truth`` (M, 2)."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    d = np.hypot(truth[None, :, 0] - p[:, None, 0], truth[None, :, 1] - p[:, None, 1]).min(1)
    return float(np.sqrt(np.mean(d ** 2)))


def truth_index(det, r):
    """(N,) index into the render's points of each detected point (-1: none), matching by lattice
    index up to one constant offset."""
    lut = {(int(i), int(j)): k for k, (i, j) in enumerate(r.indices)}
    vis = r.points[r.visible]
    # the offset between our labels and the truth: from the detected point nearest the truth's
    d = np.hypot(vis[None, :, 0] - det.points[:, None, 0], vis[None, :, 1] - det.points[:, None, 1])
    near = d.argmin(1)
    offsets = r.indices[r.visible][near] - det.indices
    vals, counts = np.unique(offsets, axis=0, return_counts=True)
    off = vals[np.argmax(counts)]
    return np.array([lut.get((int(i + off[0]), int(j + off[1])), -1) for i, j in det.indices])


def match(det, r):
    """(errors of the detected points, errors of the paper-style centroids, labelling offsets)
    against the truth, matching by lattice index up to one constant offset."""
    k = truth_index(det, r)
    truth = r.points[np.maximum(k, 0)]
    err = np.hypot(*(det.points - truth).T)
    cen = np.hypot(*(det.centroids - truth).T)
    cen = cen[np.isfinite(cen)]
    wrong = int(np.count_nonzero((k < 0) | (err > 0.5 * r.spec.spacing)))
    on_visible = int(np.count_nonzero((k >= 0) & r.visible[np.maximum(k, 0)] & (err <= 0.5 * r.spec.spacing)))
    return err, cen, wrong, on_visible


def accuracy():
    print("Accuracy, rendered 1280x960 line grids, spacing 40 px, lines 3 px, supersample 4")
    print(f"{'distortion':<12} {'noise':>5} {'blur':>4} {'found':>10} {'rms px':>8} {'max px':>7} {'centroid rms':>12}")
    rng = np.random.default_rng(5)
    for name, cal in (("paper", paper_like(1280, 960)), ("random 1", random_cal(rng, 1280, 960)),
                      ("random 2", random_cal(rng, 1280, 960))):
        for noise, blur in ((0, 0), (5, 1), (5, 2), (10, 1), (10, 2)):
            r = render(cal, RenderSpec("lines", (1280, 960), 40.0, line_width=3.0, noise=noise, blur=blur, seed=1))
            det = detect(r.image, "lines")
            err, cen, wrong, _ = match(det, r)
            print(f"{name:<12} {noise:>5} {blur:>4} {len(det.points):>5}/{int(r.visible.sum()):<4} "
                  f"{np.sqrt(np.mean(err ** 2)):>8.4f} {err.max():>7.3f} {np.sqrt(np.mean(cen ** 2)):>12.3f}"
                  + (f"  {wrong} WRONG" if wrong else ""), flush=True)


def hard_lines():
    """Line grids on a small part of the photo (a printed grid on a table) and dim, noisy ones."""
    print("Line grids, rendered 1280x960, spacing 40 px, lines 3 px, supersample 3: found of visible, mislabelled, rms px")
    rng = np.random.default_rng(8)
    for origin, extent in (((640, 480), (-4, 4, -3, 3)), ((300, 250), (-4, 4, -3, 3)), ((1000, 700), (-5, 3, -3, 3)),
                           ((640, 480), (-8, 8, -6, 6))):
        r = render(random_cal(rng, 1280, 960), RenderSpec("lines", (1280, 960), 40.0, origin=origin, extent=extent,
                                                          supersample=3, noise=3, blur=1, seed=1))
        det = detect(r.image, "lines")
        err, _, wrong, on = match(det, r)
        print(f"  {(extent[1] - extent[0]) + 1}x{(extent[3] - extent[2]) + 1} crossings at {origin}, noise 3 blur 1: "
              f"{on}/{int(r.visible.sum())}, {wrong} wrong, rms {np.sqrt(np.mean(err ** 2)):.4f} px", flush=True)
    base = render(paper_like(1280, 960), RenderSpec("lines", (1280, 960), 40.0, blur=1.0, supersample=3))
    for contrast, noise in ((10, 1), (8, 2), (6, 2), (12, 3), (20, 5), (40, 10)):
        a = base.image.astype(np.float64) * (contrast / 200.0) + 100
        dim = np.clip(a + np.random.default_rng(3).normal(0, noise, a.shape), 0, 255).round().astype(np.uint8)
        try:
            det = detect(dim, "lines")
        except DetectionError as exc:
            print(f"  contrast {contrast} grey levels, noise {noise}: none found ({exc})")
            continue
        err, _, wrong, on = match(det, base)
        print(f"  contrast {contrast} grey levels, noise {noise}: {on}/{int(base.visible.sum())}, {wrong} wrong, "
              f"rms {np.sqrt(np.mean(err ** 2)):.4f} px", flush=True)


def chessboards():
    import cv2

    print("Chessboards, rendered 1280x960, squares 50 px, 11x7 inner corners, supersample 3: corner rms against "
          "truth, px")
    print(f"{'distortion':<10} {'noise':>5} {'blur':>4} {'ours':>7} {'cv2 SB alone':>13} {'cv2 classic+cornerSubPix 5':>27}")
    rng = np.random.default_rng(3)
    flags = cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_EXHAUSTIVE
    sums = np.zeros(3)
    n = 0
    for t in range(16):
        cal, name = (paper_like(1280, 960), "paper") if t == 0 else (random_cal(rng, 1280, 960), f"random {t}")
        noise, blur = ((0, 0), (5, 1), (5, 2), (10, 1))[t % 4]
        r = render(cal, RenderSpec("chessboard", (1280, 960), 50.0, extent=(-6, 6, -4, 4), supersample=3, noise=noise,
                                   blur=blur, seed=t))
        truth = r.points[(np.abs(r.indices[:, 0]) <= 5) & (np.abs(r.indices[:, 1]) <= 3)]
        det = detect(r.image, "chessboard", grid=(11, 7))
        # (cv2.findChessboardCornersSB(img, (11, 7), flags=CALIB_CB_ACCURACY | CALIB_CB_EXHAUSTIVE);
        # cv2.findChessboardCorners + cv2.cornerSubPix(img, c, (5, 5), (-1, -1), (EPS | COUNT, 100, 1e-4)))
        _, sb = cv2.findChessboardCornersSB(r.image, (11, 7), flags=flags)
        okc, cl = cv2.findChessboardCorners(r.image, (11, 7))
        sub = cv2.cornerSubPix(r.image, cl, (5, 5), (-1, -1), (3, 100, 1e-4)) if okc else None
        row = (nearest_rms(det.points, truth), nearest_rms(sb, truth), nearest_rms(sub, truth) if okc else float("nan"))
        sums += row
        n += 1
        print(f"{name:<10} {noise:>5} {blur:>4} {row[0]:>7.4f} {row[1]:>13.4f} {row[2]:>27.4f}", flush=True)
    print(f"{'mean':<21} {sums[0] / n:>7.4f} {sums[1] / n:>13.4f} {sums[2] / n:>27.4f}")


def free_boards():
    """Chessboards without their count: whole boards and boards larger than the photo."""
    import cv2

    print("Chessboards without a count (compcal's own detector), rendered 1280x960, supersample 3: inner corners "
          "found of those visible, mislabelled, rms against truth (px), time; OpenCV SB given the count")
    rng = np.random.default_rng(11)
    flags = cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_EXHAUSTIVE
    tot = np.zeros(3)
    for t in range(16):
        cal, name = (paper_like(1280, 960), "paper") if t == 0 else (random_cal(rng, 1280, 960), f"random {t}")
        noise, blur = ((0, 0), (5, 1), (5, 2), (10, 1))[t % 4]
        spacing = (25.0, 50.0, 90.0)[t % 3]
        whole = t % 2 == 0
        half = (int(640 / spacing) - 2, int(480 / spacing) - 2)
        extent = (-half[0], half[0], -half[1], half[1]) if whole else None
        r = render(cal, RenderSpec("chessboard", (1280, 960), spacing, extent=extent, supersample=3, noise=noise,
                                   blur=blur, seed=t))
        if whole:
            i0, i1, j0, j1 = extent
            r.visible &= (r.indices[:, 0] > i0) & (r.indices[:, 0] < i1) & (r.indices[:, 1] > j0) & (r.indices[:, 1] < j1)
        t0 = time.perf_counter()
        det = detect(r.image, "chessboard")
        dt = time.perf_counter() - t0
        det.centroids = det.points
        err, _, wrong, on = match(det, r)
        rms = float(np.sqrt(np.mean(err ** 2)))
        cv = ""
        if whole:  # (cv2.findChessboardCornersSB(img, (2 * half[0] - 1, 2 * half[1] - 1), flags=ACCURACY | EXHAUSTIVE))
            found, _ = cv2.findChessboardCornersSB(r.image, (2 * half[0] - 1, 2 * half[1] - 1), flags=flags)
            cv = "found" if found else "not found"
        tot += (on / r.visible.sum(), wrong, rms)
        print(f"{name:<10} {'whole' if whole else 'larger':>6} squares {spacing:>4.0f} px noise {noise:>2} blur {blur}: "
              f"{on:>4}/{int(r.visible.sum()):<4} {wrong} wrong, rms {rms:.4f} px, {dt * 1e3:5.0f} ms   cv2 SB: "
              f"{cv or 'needs a whole board'}", flush=True)
    print(f"mean share found {tot[0] / 16:.4f}, mislabelled {int(tot[1])}, mean rms {tot[2] / 16:.4f} px")


def uncertainty():
    """The predicted uncertainty of the correction against its actual error on renders of known
    distortion: each detection fitted against the render's own ideal points (the truth's frame), the
    error |d_fit(x) - d_true(x)| and the predicted 1-sigma (worst direction) on a 32x32 grid of the
    frame, inside and outside the hull of the grid's points."""
    import cv2

    from compcal_gpu.uncertainty import position_sigma

    print("Uncertainty, rendered 1280x960 (supersample 3, noise 3, blur 1): actual error / predicted sigma over a "
          "32x32 grid of the frame (for a Gaussian error: median about 0.7-1.2, 95th percentile about 2-2.5)")
    rng = np.random.default_rng(21)
    xs, ys = np.meshgrid(np.linspace(0, 1279, 32), np.linspace(0, 959, 32))
    grid = np.column_stack([xs.ravel(), ys.ravel()])
    cases = [("lines", 40.0, (-4, 4, -3, 3)), ("lines", 40.0, (-7, 7, -5, 5)), ("lines", 40.0, None),
             ("chessboard", 50.0, (-3, 3, -2, 2)), ("chessboard", 50.0, (-6, 6, -4, 4)), ("chessboard", 50.0, None),
             ("dots", 50.0, (-4, 4, -3, 3)), ("dots", 50.0, (-10, 10, -7, 7))]
    for t, (target, spacing, extent) in enumerate(cases * 2):
        model = "projective" if t < len(cases) else "projective+k2"
        truth = random_cal(rng, 1280, 960)
        r = render(truth, RenderSpec(target, (1280, 960), spacing, extent=extent, supersample=3, noise=3, blur=1,
                                     seed=t))
        try:
            det = detect(r.image, target)
        except DetectionError as exc:
            print(f"  {target} {extent}: none found ({exc})")
            continue
        k = truth_index(det, r)
        ok = (k >= 0) & (np.hypot(*(det.points - r.points[np.maximum(k, 0)]).T) < 0.5 * spacing)
        res = cc.fit(r.ideal[k[ok]], det.points[ok], image_size=(1280, 960), model=model)
        fit = cc.Calibration.from_fit(res, (1280, 960))
        err = np.hypot(*(fit.distort(grid) - truth.distort(grid)).T)
        sig = position_sigma(fit, grid)
        hull = cv2.convexHull(r.ideal[k[ok]].astype(np.float32))
        inside = np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in grid])
        z = err / sig
        parts = []
        for name, m in (("inside", inside), ("outside", ~inside)):
            if m.any():
                parts.append(f"{name} {int(m.sum()):>4}: error max {err[m].max():7.3f} px, sigma max {sig[m].max():7.3f}"
                             f" px, ratio median {np.median(z[m]):5.2f} 95th {np.percentile(z[m], 95):5.2f}")
        print(f"  {target:<10} {str(extent or 'whole frame'):<16} {model:<13} {int(ok.sum()):>4} points: "
              + "; ".join(parts), flush=True)


def labelling(n=300):
    print(f"Labelling over {n} random renders (640x480 lines, spacing 32, 40 % crops, 10 % occluded, noise 3, blur 1)")
    wrong = found = visible = failed = 0
    t0 = time.time()
    for s in range(n):
        rng = np.random.default_rng(1000 + s)
        cal = random_cal(rng, 640, 480)
        cx, cy = int(rng.uniform(0, 0.4 * 640)), int(rng.uniform(0, 0.4 * 480))
        r = render(cal, RenderSpec("lines", (640, 480), 32.0, line_width=3.0, noise=3, blur=1.0, occlude=0.1,
                                   crop=(cx, cy, 384, 288), supersample=2, seed=s))
        visible += int(r.visible.sum())
        try:
            det = detect(r.image, "lines")
        except DetectionError:
            failed += 1
            continue
        _, _, w_, on_vis = match(det, r)
        wrong += w_
        found += on_vis
    print(f"mislabelled {wrong}; labelled {found} of {visible} visible ({100 * found / visible:.1f} %); "
          f"{failed} renders without a result; {time.time() - t0:.0f} s")


def real():
    import cv2

    base = os.path.join(DATA, "opencv-samples")
    if not os.path.isdir(base):
        print(f"real photos: {DATA} not present")
        return
    from compcal_gpu.calibrate import calibrate_detection, calibrate_image, read_image

    rows = []
    for f in sorted(glob.glob(os.path.join(base, "*.jpg"))):
        det = detect(read_image(f), "chessboard", grid=(9, 6))
        run = calibrate_detection(det, source_path=f)
        k2 = calibrate_detection(det, "projective+k2", source_path=f)
        rows.append((os.path.basename(f), run.fit.rms, k2.fit.rms))
    ok = sum(r[1] <= 0.25 for r in rows)
    print(f"OpenCV samples, chessboard 9x6, projective, one view at a time: {len(rows)} detected; "
          f"rms <= 0.25 px in {ok} of {len(rows)}, median {np.median([r[1] for r in rows]):.3f} px")
    print("  " + ", ".join(f"{n} {rms:.3f}" for n, rms, _ in rows))
    print(f"  projective+k2: rms <= 0.25 px in {sum(r[2] <= 0.25 for r in rows)} of {len(rows)}, "
          f"max {max(r[2] for r in rows):.3f} px")
    free, times = [], []
    for f in sorted(glob.glob(os.path.join(base, "*.jpg"))):
        img = read_image(f)
        ref = detect(img, "chessboard", grid=(9, 6))
        t0 = time.perf_counter()
        det = detect(img, "chessboard")
        times.append(time.perf_counter() - t0)
        d = np.hypot(ref.points[None, :, 0] - det.points[:, None, 0], ref.points[None, :, 1] - det.points[:, None, 1])
        free.append((len(det.points), int((d.min(1) < 0.05).sum()), calibrate_detection(det, source_path=f).fit.rms))
    print(f"  without the count (compcal's detector): {sum(n == 54 for n, _, _ in free)} of {len(free)} views with all "
          f"54 corners, fewest {min(n for n, _, _ in free)}, {sum(n - m for n, m, _ in free)} points not among OpenCV's; "
          f"projective rms <= 0.25 px in {sum(r <= 0.25 for _, _, r in free)}, median {np.median([r for *_, r in free]):.3f} "
          f"px; median {1e3 * np.median(times):.0f} ms a view")
    f = os.path.join(DATA, "discorpy", "line_pattern_01.jpg")
    run = calibrate_image(f, "lines")
    g = cv2.imread(f, 0)
    h, w = g.shape
    det = run.detection
    i0, i1 = det.indices[:, 0].min() - 2, det.indices[:, 0].max() + 2
    j0, j1 = det.indices[:, 1].min() - 2, det.indices[:, 1].max() + 2
    jj, ii = np.mgrid[j0:j1 + 1, i0:i1 + 1]
    pred = run.calibration.distort(np.column_stack([ii.ravel(), jj.ravel()]) * run.calibration.spacing
                                   + np.asarray(run.calibration.origin))
    vis = int(np.count_nonzero((pred[:, 0] >= 2) & (pred[:, 0] <= w - 3) & (pred[:, 1] >= 2) & (pred[:, 1] <= h - 3)))
    print(f"discorpy line_pattern_01.jpg: {len(det.points)} labelled of {vis} visible crossings "
          f"({100 * len(det.points) / vis:.1f} %), fit rms {run.fit.rms:.4f} px, max {run.fit.max:.4f} px")


def speed():
    import cv2

    cv2.setNumThreads(1)
    cal = paper_like(1920, 1080)
    r = render(cal, RenderSpec("lines", (1920, 1080), 48.0, line_width=3.0, noise=3, blur=1.0, supersample=2))
    img = r.image
    det = detect(img, "lines")
    ts = []
    for _ in range(5):
        t = time.perf_counter()
        detect(img, "lines")
        ts.append(time.perf_counter() - t)
    print(f"speed, one core: 1920x1080 line grid, {len(det.points)} crossings: {1e3 * statistics.median(ts):.0f} ms")
    # a chessboard of about as many corners (47 x 23 = 1,081; squares 32 px), through the same
    # distortion (until session 10: 29 x 17 = 493 corners of 48 px, which took SB the same time
    # within 20 %)
    rc = render(cal, RenderSpec("chessboard", (1920, 1080), 32.0, extent=(-24, 24, -12, 12), supersample=2))
    ts = []
    for _ in range(3):
        t = time.perf_counter()
        ok, c = cv2.findChessboardCornersSB(rc.image, (47, 23), flags=cv2.CALIB_CB_ACCURACY)
        ts.append(time.perf_counter() - t)
    print(f"  cv2.findChessboardCornersSB 47x23 (1,081 corners) on 1920x1080, one thread: "
          f"{1e3 * statistics.median(ts):.0f} ms (found: {bool(ok)})")


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sections", default="accuracy,hard_lines,chessboards,free_boards,labelling,real,speed")
    ap.add_argument("--renders", type=int, default=300)
    a = ap.parse_args()
    for s in a.sections.split(","):
        labelling(a.renders) if s == "labelling" else globals()[s]()


if __name__ == "__main__":
    main()

"""Grid detection against rendered truth and real photos (issue 3)."""
import glob
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.calibrate import calibrate_detection, calibrate_image, read_image
from compcal_gpu.detect import DetectionError, detect
from compcal_gpu.images import write_image
from compcal_gpu.models import MODELS
from compcal_gpu.render import RenderSpec, render

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "bench"))
from bench_detect import match, nearest_rms, paper_like, random_cal  # noqa: E402


def moderate(w, h):
    """A compound distortion with 10 % barrel at the corners, a tilt and a shear."""
    m = MODELS["projective"]
    return cc.Calibration("projective", m.pack(dict(k=-0.1 / (0.5 * np.hypot(w, h)) ** 2, xc=w / 2 + 10, yc=h / 2 - 10,
                                                    a1=0.03, a2=-0.04, a3=10, b1=0.02, b2=0.01, b3=-5,
                                                    c1=5e-5, c2=3e-5)), (w, h))


def check_render(cal, noise, blur, limit, seed):
    """Render a 1280x960 line grid (spacing 40 px, lines 3 px) through cal and check detection:
    no mislabel, >= 95 % of the visible crossings, rms error <= limit; returns the rms values."""
    r = render(cal, RenderSpec("lines", (1280, 960), 40.0, line_width=3.0, noise=noise, blur=blur,
                               supersample=3, seed=seed))
    det = detect(r.image, "lines")
    err, cen, wrong, on_visible = match(det, r)
    assert wrong == 0
    assert on_visible >= 0.95 * r.visible.sum()
    assert np.sqrt(np.mean(err ** 2)) <= limit
    return np.sqrt(np.mean(err ** 2)), np.sqrt(np.mean(cen ** 2))


@pytest.mark.parametrize("noise, blur, limit", [(5, 1.0, 0.05), (5, 2.0, 0.05), (10, 1.0, 0.10)])
def test_line_grid_subpixel_accuracy(noise, blur, limit):
    # the goals, met under this distortion
    rms, centroid_rms = check_render(moderate(1280, 960), noise, blur, limit, seed=1)
    assert centroid_rms > 2 * rms  # the paper's centroids are worse


@pytest.mark.parametrize("noise, blur, limit", [(5, 1.0, 0.05), (5, 2.0, 0.05), (10, 1.0, 0.10), (10, 2.0, 0.10)])
def test_line_grid_under_the_papers_distortion(noise, blur, limit):
    # the paper's coefficients scaled to 1280x960 (14 % barrel at the corners, 42 px shift): the
    # issue's goals, with the crossings whose fits are far less certain than the rest dropped
    check_render(paper_like(1280, 960), noise, blur, limit, seed=2)


@pytest.mark.parametrize("dark_lines", [True, False])
def test_a_faint_line_grid_is_found(dark_lines):
    """A grid of 10 grey levels' contrast with noise of 1 level (a dim photo): the lines' side is
    the one with the long tail of the local contrast. (Picking the sparser side took the paper
    between the lines there, and found nothing.)"""
    r = render(moderate(1280, 960), RenderSpec("lines", (1280, 960), 40.0, line_width=3.0, blur=1.0, supersample=3))
    a = r.image.astype(np.float64) if dark_lines else 255.0 - r.image
    faint = np.clip(a * 0.05 + 100 + np.random.default_rng(3).normal(0, 1, a.shape), 0, 255).round().astype(np.uint8)
    assert np.ptp(np.percentile(faint, (1, 99))) <= 16
    det = detect(faint, "lines")
    err, _, wrong, on_visible = match(det, r)
    assert wrong == 0 and on_visible >= 0.95 * r.visible.sum()
    assert np.sqrt(np.mean(err ** 2)) < 0.15


@pytest.mark.parametrize("origin, extent", [((640, 480), (-4, 4, -3, 3)), ((300, 250), (-4, 4, -3, 3)),
                                            ((1000, 700), (-5, 3, -3, 3))])
def test_a_line_grid_on_a_small_part_of_the_photo(origin, extent):
    """A printed grid on a table: most of the photo is blank and noisy, so the line mask at its
    usual threshold (0.15 of the local contrast's spread, here the noise's own size) was mostly
    speckle and nothing was found; the second try, from a smoothed image, finds it."""
    rng = np.random.default_rng(origin[0])
    r = render(random_cal(rng, 1280, 960), RenderSpec("lines", (1280, 960), 40.0, origin=origin, extent=extent,
                                                      supersample=3, noise=3, blur=1))
    det = detect(r.image, "lines")
    err, _, wrong, on_visible = match(det, r)
    assert wrong == 0 and on_visible >= 0.9 * r.visible.sum()
    assert np.sqrt(np.mean(err ** 2)) < 0.1


@pytest.mark.parametrize("contrast, noise", [(12, 3), (20, 5)])
def test_a_dim_noisy_line_grid_is_found(contrast, noise):
    # a signal of 4 noise levels: found from the smoothed image's mask, refined on the photo itself
    r = render(moderate(1280, 960), RenderSpec("lines", (1280, 960), 40.0, line_width=3.0, blur=1.0, supersample=3))
    a = r.image.astype(np.float64) * (contrast / 200.0) + 100
    dim = np.clip(a + np.random.default_rng(3).normal(0, noise, a.shape), 0, 255).round().astype(np.uint8)
    det = detect(dim, "lines")
    err, _, wrong, on_visible = match(det, r)
    assert wrong == 0 and on_visible >= 0.95 * r.visible.sum()
    assert np.sqrt(np.mean(err ** 2)) < 0.2


def test_noise_sigma_estimate(rng):
    from compcal_gpu.detect import _noise_sigma

    flat = (100 + rng.normal(0, 4.0, (400, 600))).astype(np.float32)
    assert _noise_sigma(flat) == pytest.approx(4.0, rel=0.05)
    r = render(moderate(640, 480), RenderSpec("lines", (640, 480), 40.0, supersample=2)).image.astype(np.float32)
    # (the lines' edges, 15 % of the neighbour pairs here, lift the median a little)
    assert _noise_sigma(r + rng.normal(0, 4.0, r.shape).astype(np.float32)) == pytest.approx(4.0, rel=0.2)


def test_line_fit_covariance_matches_numpy_polyfit(rng):
    # the line fits' coefficients and unscaled covariance against numpy.polyfit (weights enter
    # polyfit as the square roots: it weights residuals, we weight squared residuals)
    D = sys.modules["compcal_gpu.detect"]
    x = rng.uniform(-30, 30, (4, 40))
    y = 0.3 + 0.02 * x - 1e-3 * x ** 2 + 2e-5 * x ** 3 + rng.normal(0, 0.1, x.shape)
    wgt = (rng.uniform(size=x.shape) > 0.2).astype(float)
    q, cov, good = D._fit_poly(x, y, wgt)
    assert good.all()
    for i in range(len(x)):
        m = wgt[i] > 0
        ref, ref_cov = np.polyfit(x[i][m], y[i][m], D.DEG, cov="unscaled")  # highest power first
        np.testing.assert_allclose(q[i], ref[::-1], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(cov[i], ref_cov[::-1, ::-1], rtol=1e-5, atol=1e-12)


def test_uncertain_border_crossings_are_dropped():
    # the standard error of each crossing comes from its line fits: with noise, every kept point's
    # error stays within a few of its standard errors, and the kept ones exclude the most uncertain
    r = render(paper_like(1280, 960), RenderSpec("lines", (1280, 960), 40.0, line_width=3.0, noise=10, blur=2.0,
                                                 supersample=3, seed=3))
    det = detect(r.image, "lines")
    err, _, wrong, _ = match(det, r)
    assert wrong == 0 and det.stderr.shape == (len(det.points),) and np.all(det.stderr > 0)
    D = sys.modules["compcal_gpu.detect"]
    assert det.stderr.max() <= max(D.SE_K * np.median(det.stderr), D.SE_FLOOR) + 1e-12
    assert np.mean(err <= 4 * det.stderr) > 0.95


def test_light_lines_on_dark(rng):
    cal = random_cal(rng, 640, 480)
    r = render(cal, RenderSpec("lines", (640, 480), 32.0, dark_on_light=False, noise=3, blur=1.0, supersample=3))
    det = detect(r.image, "lines")
    err, _, wrong, on_visible = match(det, r)
    assert det.polarity == "light" and wrong == 0 and on_visible >= 0.9 * r.visible.sum()
    assert np.sqrt(np.mean(err ** 2)) < 0.06


def test_labelling_with_crops_and_occlusions_never_mislabels():
    # 40 % crops, 10 % of the crossings occluded (a smaller set than bench/bench_detect.py's 300)
    wrong = found = visible = 0
    for s in range(25):
        rng = np.random.default_rng(5000 + s)
        cal = random_cal(rng, 640, 480)
        cx, cy = int(rng.uniform(0, 0.4 * 640)), int(rng.uniform(0, 0.4 * 480))
        r = render(cal, RenderSpec("lines", (640, 480), 32.0, noise=3, blur=1.0, occlude=0.1, crop=(cx, cy, 384, 288),
                                   supersample=2, seed=s))
        det = detect(r.image, "lines")
        _, _, w_, on_vis = match(det, r)
        wrong += w_
        found += on_vis
        visible += int(r.visible.sum())
    assert wrong == 0
    assert found >= 0.95 * visible


def test_orientation_i_right_j_down(rng):
    r = render(random_cal(rng, 480, 360), RenderSpec("lines", (480, 360), 30.0, supersample=2))
    det = detect(r.image, "lines")
    p = {(int(i), int(j)): q for (i, j), q in zip(det.indices, det.points)}
    assert p[(1, 0)][0] > p[(0, 0)][0] and p[(0, 1)][1] > p[(0, 0)][1]


def test_calibrate_detection_fits_one_detection_with_each_model(rng):
    cal = random_cal(rng, 480, 360)
    r = render(cal, RenderSpec("lines", (480, 360), 30.0, supersample=2))
    det = detect(r.image, "lines")
    runs = {m: calibrate_detection(det, m, spacing=30.0) for m in ("projective", "projective+k2", "auto")}
    for m, run in runs.items():
        assert run.fit.success and run.detection is det and run.calibration.source is None
        assert run.calibration.spacing == 30.0 and len(run.ideal) == len(det.points)
    assert runs["projective+k2"].fit.rms <= runs["projective"].fit.rms + 1e-12
    # the image of the ideal points through the fitted model is where the detector put them
    assert runs["projective"].fit.rms < 0.1
    for bad in (0.0, -3.0, float("nan")):
        with pytest.raises(ValueError, match="spacing must be positive"):
            calibrate_detection(det, spacing=bad)


def test_float_images_in_any_range_detect_like_uint8(rng):
    r = render(random_cal(rng, 480, 360), RenderSpec("lines", (480, 360), 30.0, supersample=2, noise=2))
    ref = detect(r.image, "lines")
    f = r.image.astype(np.float32) / 255.0
    hdr = f * 40.0
    hdr[5, 7] = np.nan
    hdr[9, 3] = np.inf
    for img in (f, hdr, np.dstack([f, f, f]).astype(np.float64)):
        det = detect(img, "lines")
        assert len(det.points) == len(ref.points)
        np.testing.assert_allclose(det.points, ref.points, atol=0.02)


def test_dots_detected_and_labelled(rng):
    cal = random_cal(rng, 640, 480)
    r = render(cal, RenderSpec("dots", (640, 480), 40.0, dot_radius=8, extent=(-7, 7, -5, 5), supersample=3))
    det = detect(r.image, "dots")
    err, _, wrong, on_visible = match(det, r)
    assert wrong == 0 and on_visible >= 0.9 * r.visible.sum()
    assert np.sqrt(np.mean(err ** 2)) < 0.3  # plain blob centroids: no ellipse-centre correction yet


def test_chessboard_through_the_renderer(rng):
    cal = random_cal(rng, 800, 600)
    r = render(cal, RenderSpec("chessboard", (800, 600), 50.0, extent=(-5, 5, -4, 4), supersample=3, noise=2))
    det = detect(r.image, "chessboard", grid=(9, 7))
    truth = r.points[(np.abs(r.indices[:, 0]) <= 4) & (np.abs(r.indices[:, 1]) <= 3)]
    assert len(det.points) == 63 and nearest_rms(det.points, truth) < 0.1


def _inner_corner_truth(r):
    """The render's truth restricted to a chessboard's inner corners (a bounded board's outer
    lattice points are the corners of single squares, not X-junctions)."""
    if r.spec.extent is not None:
        i0, i1, j0, j1 = r.spec.extent
        inner = (r.indices[:, 0] > i0) & (r.indices[:, 0] < i1) & (r.indices[:, 1] > j0) & (r.indices[:, 1] < j1)
        r.visible = r.visible & inner
    return r


@pytest.mark.parametrize("extent, spacing, noise, blur", [
    ((-6, 6, -4, 4), 50.0, 5, 1.0),   # a whole board of 11x7 inner corners, no count given
    (None, 50.0, 5, 1.0),             # a board larger than the photo: OpenCV finds nothing here
    (None, 90.0, 10, 1.0),
    ((-7, 7, -5, 5), 20.0, 5, 2.0),   # small squares, blurred
])
def test_chessboard_without_its_count(extent, spacing, noise, blur):
    rng = np.random.default_rng(int(spacing) + noise)
    cal = random_cal(rng, 1280, 960)
    r = _inner_corner_truth(render(cal, RenderSpec("chessboard", (1280, 960), spacing, extent=extent, supersample=3,
                                                   noise=noise, blur=blur, seed=noise)))
    det = detect(r.image, "chessboard")
    assert det.labeller == "compcal+symmetry"
    det.centroids = det.points  # (match() compares centroids too)
    err, _, wrong, on_visible = match(det, r)
    assert wrong == 0 and len(det.points) == on_visible  # every point an inner corner, labelled right
    assert on_visible >= 0.97 * r.visible.sum()
    assert np.sqrt(np.mean(err ** 2)) < (0.06 if spacing < 30 else 0.04)
    k0 = np.argmin(np.hypot(det.points[:, 0] - 639.5, det.points[:, 1] - 479.5))
    assert tuple(det.indices[k0]) == (0, 0)
    run = calibrate_detection(det)  # and it calibrates: the fit sees the truth's model
    assert run.fit.success and run.fit.rms < 0.1


def test_chessboard_larger_than_the_photo_with_a_count_falls_back_to_ours(rng):
    cal = random_cal(rng, 800, 600)
    r = render(cal, RenderSpec("chessboard", (800, 600), 60.0, supersample=3, noise=3))
    det = detect(r.image, "chessboard", grid=(9, 6))  # OpenCV finds no whole 9x6 board in it
    assert det.labeller == "compcal+symmetry" and len(det.points) >= 0.97 * r.visible.sum()
    with pytest.raises(DetectionError, match="no 9x6 chessboard found, nor a lattice"):
        detect(np.full((300, 300), 128, np.uint8), "chessboard", grid=(9, 6))


def test_no_chessboard_in_texture_or_lines(rng):
    import cv2

    texture = cv2.GaussianBlur(rng.random((480, 640)).astype(np.float32) * 255, (0, 0), 2.0)
    with pytest.raises(DetectionError, match="no chessboard found"):
        detect(texture, "chessboard")
    # a line grid has crossings but no X-junctions of two tones: not taken for a chessboard
    lines = render(paper_like(640, 480), RenderSpec("lines", (640, 480), 40.0, supersample=2)).image
    with pytest.raises(DetectionError, match="no chessboard found"):
        detect(lines, "chessboard")


@pytest.mark.parametrize("grid", [(1, 5), (9,)])
def test_chessboard_grid_must_be_a_pair_of_counts(grid):
    with pytest.raises(ValueError, match="grid must be \\(cols, rows\\) of a chessboard.s inner corners"):
        detect(np.zeros((100, 100), np.uint8), "chessboard", grid=grid)


def test_no_grid_is_a_detection_error():
    with pytest.raises(DetectionError):
        detect(np.random.default_rng(0).integers(0, 255, (200, 200), dtype=np.uint8), "lines")


def test_bad_target_name():
    with pytest.raises(ValueError, match="target must be one of"):
        detect(np.zeros((50, 50), np.uint8), "hexagons")


# -- real photos -------------------------------------------------------------------------------
def test_opencv_sample_chessboards(shared_data):
    files = sorted(glob.glob(str(shared_data / "opencv-samples" / "*.jpg")))
    assert len(files) == 26
    rms, rms_k2 = {}, {}
    for f in files:
        det = detect(read_image(f), "chessboard", grid=(9, 6))
        run = calibrate_detection(det, source_path=f)
        assert len(run.detection.points) == 54
        assert run.detection.labeller.endswith("+symmetry")
        name = os.path.basename(f)
        rms[name] = run.fit.rms
        if name == "left05.jpg":  # SB finds no board here: the classic detector's path
            assert run.detection.labeller == "cv2.findChessboardCorners+symmetry"
        # the same points with the r^4 term: never worse than projective
        k2 = calibrate_detection(det, "projective+k2", source_path=f)
        assert k2.fit.success and k2.fit.rms <= run.fit.rms + 1e-9
        rms_k2[name] = k2.fit.rms
    # issue 3 asks for <= 0.25 px in every view; with the point-symmetric corners 24 of 26 views
    # meet it with one radial term (OpenCV's SB corners alone: 20 of 25 found, see
    # bench/opencv_one_view.py); right08 and right12 need the lens's r^4 term (its reference k2
    # is -0.11): projective+k2 takes every view to <= 0.25 px
    assert max(rms.values()) < 0.3
    assert sum(r <= 0.25 for r in rms.values()) >= 24, rms
    assert np.median(list(rms.values())) < 0.17
    assert max(rms_k2.values()) <= 0.25, rms_k2


def test_opencv_sample_chessboards_without_the_count(shared_data):
    """Our own corner detector on OpenCV's 26 views (a room behind the board): in every view at
    least 53 of the 54 corners that OpenCV's detector finds with the count, no other point, one
    labelling offset between the two, the same positions to 0.05 px (both refined by point
    symmetry, from different starts)."""
    files = sorted(glob.glob(str(shared_data / "opencv-samples" / "*.jpg")))
    assert len(files) == 26
    whole = 0
    for f in files:
        img = read_image(f)
        ref = detect(img, "chessboard", grid=(9, 6))
        det = detect(img, "chessboard")
        d = np.hypot(ref.points[None, :, 0] - det.points[:, None, 0], ref.points[None, :, 1] - det.points[:, None, 1])
        assert d.min(1).max() < 0.05, os.path.basename(f)  # each of ours is one of OpenCV's
        assert len(det.points) >= 53, os.path.basename(f)
        offsets = ref.indices[d.argmin(1)] - det.indices
        assert len(np.unique(offsets, axis=0)) == 1, os.path.basename(f)
        whole += len(det.points) == 54
    assert whole >= 24


def test_discorpy_line_grid(shared_data):
    run = calibrate_image(str(shared_data / "discorpy" / "line_pattern_01.jpg"), "lines")
    assert len(run.detection.points) >= 1300  # of about 1374 visible crossings
    assert run.fit.rms <= 0.2
    # a lens-only model cannot place this photo's grid on the ideal one: the error says why
    photo = str(shared_data / "discorpy" / "line_pattern_01.jpg")
    with pytest.raises(ValueError, match="line_pattern_01.jpg: the fit did not converge .*no planar part"):
        calibrate_detection(run.detection, "radial", source_path=photo)


# -- the command -------------------------------------------------------------------------------
def compcal(*args):
    return subprocess.run([sys.executable, "-m", "compcal_gpu.cli", *args], capture_output=True, text=True,
                          cwd=tempfile.gettempdir())


def test_synth_then_calibrate_with_report(tmp_path):
    img = tmp_path / "grid.png"
    p = compcal("synth", str(img), "--size", "640x480", "--spacing", "32", "--noise", "2", "--blur", "1")
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "grid.truth.json").exists()
    out = tmp_path / "calib.json"
    p = compcal("calibrate", str(img), "-o", str(out), "--report", str(tmp_path / "rep"), "--device", "cpu")
    assert p.returncode == 0, p.stderr
    assert "Table 3" in p.stdout
    # the grid fills the frame: the correction is certain everywhere (no warning), the line says how much
    assert "correction uncertainty (1 sigma, from the fit's covariance): " in p.stdout and "compcal: warning" not in p.stderr
    cal = cc.Calibration.load(out)
    assert cal.fit["rms"] < 0.1 and cal.source["name"] == "grid.png"
    assert sorted(f.name for f in (tmp_path / "rep").iterdir()) == ["before_after.png", "corrected.png", "detected.png",
                                                                    "residuals.png", "summary.txt", "uncertainty.png"]
    summary = (tmp_path / "rep" / "summary.txt").read_text()
    assert "(labelled by compcal)" in summary and "at most within the grid's points" in summary
    import cv2

    assert cv2.imread(str(tmp_path / "rep" / "uncertainty.png")).shape == (480, 640, 3)

    both = cv2.imread(str(tmp_path / "rep" / "before_after.png"))
    assert both.shape == (480, 1280, 3)  # full size up to 960 px wide
    # what the "after" half shows: the corrected grid's dark crossings sit on the ideal lattice
    fixed = cv2.imread(str(tmp_path / "rep" / "corrected.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    run = cc.calibrate_image(img, "lines")
    at = np.rint(run.ideal).astype(int)
    inside = (at[:, 0] >= 0) & (at[:, 0] < 640) & (at[:, 1] >= 0) & (at[:, 1] < 480)
    assert inside.sum() > 100 and fixed[at[inside, 1], at[inside, 0]].mean() < 0.5 * fixed.mean()


def test_synth_and_calibrate_a_chessboard_larger_than_the_photo(tmp_path):
    # the best view for one photo: the board fills the frame; no corner count needed
    img = tmp_path / "board.png"
    p = compcal("synth", str(img), "--target", "chessboard", "--cells", "0", "--size", "800x600", "--spacing", "50",
                "--noise", "3", "--blur", "1")
    assert p.returncode == 0, p.stderr
    out = tmp_path / "calib.json"
    p = compcal("calibrate", str(img), "--target", "chessboard", "-o", str(out), "--report", str(tmp_path / "rep"))
    assert p.returncode == 0, p.stderr
    assert "(labelled by compcal+symmetry)" in (tmp_path / "rep" / "summary.txt").read_text()
    cal = cc.Calibration.load(out)
    truth = json.loads((tmp_path / "board.truth.json").read_text())
    assert cal.fit["rms"] < 0.05 and cal.fit["n_points"] >= 0.97 * sum(q["visible"] for q in truth["points"])


@pytest.mark.parametrize("target", ["lines", "chessboard", "dots"])
def test_calibrate_with_the_target_found_automatically(tmp_path, target):
    # each target tried; the one that fits the most points within 0.5 px is kept (a chessboard's
    # squares also pass for dots, at half the count)
    img = tmp_path / f"{target}.png"
    p = compcal("synth", str(img), "--target", target, "--size", "640x480", "--spacing", "32", "--noise", "2",
                "--blur", "1", "--cells", "0")
    assert p.returncode == 0, p.stderr
    run = calibrate_image(img, "auto")
    assert run.detection.target == target and run.fit.rms < 0.5
    ref = calibrate_image(img, target)
    assert len(run.detection.points) == len(ref.detection.points) and run.fit.rms == pytest.approx(ref.fit.rms)
    if target == "chessboard":
        p = compcal("calibrate", str(img), "--target", "auto", "-o", str(tmp_path / "c.json"))
        assert p.returncode == 0, p.stderr
        assert "points of a chessboard target" in p.stdout and "warning" not in p.stderr


def test_calibrate_auto_names_every_target_it_tried(tmp_path):
    write_image(str(tmp_path / "blank.png"), np.full((200, 300), 200, np.uint8))
    with pytest.raises(ValueError, match=r"target must be one of \('lines', 'chessboard', 'dots', 'auto'\), got 'grid'"):
        calibrate_image(tmp_path / "blank.png", "grid")
    with pytest.raises(DetectionError, match=r"blank.png: no grid target found \(lines: .*; chessboard: .*; dots: "):
        calibrate_image(tmp_path / "blank.png", "auto")


@pytest.mark.parametrize("ext", [".tif", ".exr"])
def test_calibrate_and_report_a_float_image(tmp_path, rng, ext):
    # a float image in 0..1 (float TIFF / EXR convention): detected, fitted and previewed in 8 bits
    # (OpenCV's wheels read no EXR: that one comes through OpenImageIO)
    import cv2

    from compcal_gpu.calibrate import write_report
    from compcal_gpu.images import write_image

    r = render(random_cal(rng, 480, 360), RenderSpec("lines", (480, 360), 30.0, supersample=2, noise=2))
    path = tmp_path / f"grid{ext}"
    write_image(path, r.image.astype(np.float32) / 255.0)
    if ext == ".exr":
        assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is None
    run = calibrate_image(path, "lines")
    assert run.fit.rms < 0.1
    write_report(run, read_image(path), tmp_path / "rep", device="cpu")
    prev = cv2.imread(str(tmp_path / "rep" / "corrected.png"), cv2.IMREAD_UNCHANGED)
    # the preview shows the float range with its 99.9th percentile as white
    f = r.image.astype(np.float32) / 255.0
    shown = np.clip(f * (255.0 / np.percentile(f, 99.9)) + 0.5, 0, 255).astype(np.uint8)
    want = cc.correct(shown, run.calibration, device="cpu")
    assert prev.dtype == np.uint8 and prev.max() == 255 and np.abs(prev.astype(int) - want).max() <= 1


def test_synth_and_calibrate_with_k2(tmp_path):
    # a lens with an r^4 term: synth renders it, calibrate --model projective+k2 recovers the truth
    img = tmp_path / "grid.png"
    p = compcal("synth", str(img), "--size", "640x480", "--spacing", "32", "--model", "projective+k2")
    assert p.returncode == 0, p.stderr
    truth = json.loads((tmp_path / "grid.truth.json").read_text())
    out = tmp_path / "new" / "calib.json"  # a folder that does not exist yet: created
    p = compcal("calibrate", str(img), "-o", str(out), "--model", "projective+k2")
    assert p.returncode == 0, p.stderr
    cal = cc.Calibration.load(out)
    assert cal.model.name == "projective+k2" and cal.fit["rms"] < 0.05
    true = cc.Calibration.from_dict(truth["calibration"])
    assert true.coefficients["k2"] != 0
    # the radial part acts in image pixels after the planar part, so k, k2 and the centre do not
    # depend on the ideal frame the calibration chose
    c, t = cal.coefficients, true.coefficients
    assert abs(c["k2"] - t["k2"]) < 0.05 * abs(t["k2"]) and abs(c["k"] - t["k"]) < 0.02 * abs(t["k"])
    assert np.hypot(c["xc"] - t["xc"], c["yc"] - t["yc"]) < 1.0
    # --model auto takes the k2 model here, and plain projective for a lens without the r^4 term
    p = compcal("calibrate", str(img), "-o", str(tmp_path / "auto.json"), "--model", "auto")
    assert p.returncode == 0, p.stderr
    assert cc.Calibration.load(tmp_path / "auto.json").model.name == "projective+k2"
    plain = tmp_path / "plain.png"
    assert compcal("synth", str(plain), "--size", "640x480", "--spacing", "32", "--noise", "2").returncode == 0
    p = compcal("calibrate", str(plain), "-o", str(tmp_path / "auto2.json"), "--model", "auto")
    assert p.returncode == 0, p.stderr
    assert cc.Calibration.load(tmp_path / "auto2.json").model.name == "projective"


def test_calibrate_unreadable_and_gridless_images_exit_2(tmp_path):
    bad = tmp_path / "notes.png"
    bad.write_text("not an image")
    p = compcal("calibrate", str(bad), "-o", str(tmp_path / "c.json"))
    assert p.returncode == 2 and "notes.png: not a readable image" in p.stderr and "Traceback" not in p.stderr
    import cv2

    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((120, 160), 200, np.uint8))
    p = compcal("calibrate", str(blank), "-o", str(tmp_path / "c.json"))
    assert p.returncode == 2 and p.stderr.startswith("compcal: error:") and p.stderr.count("\n") == 1
    assert "blank.png: " in p.stderr  # the one line names the file
    assert not (tmp_path / "c.json").exists()
    p = compcal("calibrate", str(tmp_path / "missing.png"), "-o", str(tmp_path / "c.json"))
    assert p.returncode == 2 and "missing.png: no such file" in p.stderr
    cv2.imwrite(str(tmp_path / "tiny.png"), np.full((5, 5), 200, np.uint8))
    p = compcal("calibrate", str(tmp_path / "tiny.png"), "-o", str(tmp_path / "c.json"))
    assert p.returncode == 2 and "tiny.png: image too small for a grid: 5x5" in p.stderr


def test_calibrate_warns_of_a_poor_fit(tmp_path, shared_data):
    # OpenCV's chessboard photographed, calibrated as a line grid (the default target): a few
    # crossings on the squares' edges fit at 1.6 px rms; that was saved without a word
    left = shared_data / "opencv-samples" / "left01.jpg"
    p = compcal("calibrate", str(left), "-o", str(tmp_path / "c.json"))
    assert p.returncode == 0, p.stderr
    warn = [ln for ln in p.stderr.splitlines() if "the fit's rms is" in ln]
    assert len(warn) == 1 and warn[0].startswith(f"compcal: warning: {left}: the fit's rms is 1.")
    assert "--target chessboard or dots" in warn[0] and "suspect" in warn[0]
    fit = cc.Calibration.load(tmp_path / "c.json").fit["rms"]
    assert fit > 0.5 and f"{fit:.2f} px" in warn[0]
    # the same photo as the chessboard it is: no such warning
    p = compcal("calibrate", str(left), "-o", str(tmp_path / "c2.json"), "--target", "chessboard", "--grid", "9x6")
    assert p.returncode == 0, p.stderr
    assert "the fit's rms is" not in p.stderr and cc.Calibration.load(tmp_path / "c2.json").fit["rms"] < 0.5


def test_calibrate_refuses_a_damaged_photo_in_one_line(tmp_path):
    # a cut JPEG decodes (libjpeg fills the rest grey and warns on stderr): calibrate said "only N
    # line crossings found" below libjpeg's own line; it is the file that is at fault
    import cv2

    grid = tmp_path / "g.png"
    assert compcal("synth", str(grid), "--size", "320x240", "--spacing", "24").returncode == 0
    img = cv2.imread(str(grid), cv2.IMREAD_UNCHANGED)
    ok, data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data.tobytes()[:len(data) // 3])
    p = compcal("calibrate", str(cut), "-o", str(tmp_path / "c.json"))
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert p.stderr.startswith(f"compcal: error: {cut}: corrupt image data"), p.stderr
    assert not (tmp_path / "c.json").exists()
    # grey with alpha is read as its grey (OpenCV made it BGRA)
    ga = tmp_path / "ga.png"
    write_image(ga, np.dstack([img, np.full_like(img, 255)]))
    np.testing.assert_array_equal(read_image(ga), img)


def test_dot_centre_bias_correction_under_strong_perspective(tmp_path):
    # blob centroids are biased under perspective; calibrate_image removes the bias with the model
    from compcal_gpu.calibrate import calibrate_image, dot_centre_bias
    from compcal_gpu.synthetic import camera_distortion

    w, h = 1280, 960
    m = MODELS["projective"]
    vals = dict(zip(m.slots, camera_distortion(m, w, h)))
    vals.update(c1=3 * vals["c1"], c2=3 * vals["c2"], k=1.5 * vals["k"])
    cal = cc.Calibration(m, m.pack(vals), (w, h))
    r = render(cal, RenderSpec("dots", (w, h), 48.0, dot_radius=12, extent=(-12, 12, -9, 9), supersample=4))
    import cv2

    cv2.imwrite(str(tmp_path / "dots.png"), r.image)
    run = calibrate_image(tmp_path / "dots.png", "dots", spacing=48.0)
    def rms_to_truth(points):
        d = np.hypot(r.points[None, :, 0] - points[:, None, 0], r.points[None, :, 1] - points[:, None, 1])
        assert d.min(axis=1).max() < 1.0
        return np.sqrt(np.mean(d.min(axis=1) ** 2))

    raw_err = rms_to_truth(detect(r.image, "dots").points)
    fixed_err = rms_to_truth(run.detection.points)
    # the bias is the plain centroids' error: removing it must cut the error several times
    assert raw_err > 0.015 and fixed_err < raw_err / 4
    # and the bias formula itself: a pure translation has none
    shift = cc.Calibration(m, m.pack({"a3": 3.0, "b3": 1.0, "xc": 640.0, "yc": 480.0}), (w, h))
    np.testing.assert_allclose(dot_centre_bias(shift, [[100.0, 200.0]], 10.0), 0.0, atol=1e-9)


def test_noisy_dot_grid_is_detected(rng):
    # noise must not break the dot mask into speckles that set the typical dot size
    cal = random_cal(rng, 640, 480)
    r = render(cal, RenderSpec("dots", (640, 480), 40.0, dot_radius=8, extent=(-7, 7, -5, 5), supersample=3,
                               noise=4.0, seed=3))
    det = detect(r.image, "dots")
    err, _, wrong, on_visible = match(det, r)
    assert wrong == 0 and on_visible >= 0.9 * r.visible.sum() and np.sqrt(np.mean(err ** 2)) < 0.1


def test_dots_cut_by_the_photos_edge_are_left_out(rng):
    # a dot grid running off the photo: a cut dot's centroid lies inside the dot, pixels off its
    # centre's image (the fit's largest residual was 4.3 px with them)
    r = render(random_cal(rng, 640, 480), RenderSpec("dots", (640, 480), 32.0, dot_radius=7.0, supersample=3, noise=2,
                                                     blur=1))
    det = detect(r.image, "dots")
    margin = np.minimum.reduce([det.points[:, 0], 639 - det.points[:, 0], det.points[:, 1], 479 - det.points[:, 1]])
    assert margin.min() > 0.8 * det.radius
    run = calibrate_detection(det)
    assert run.fit.rms < 0.1 and run.fit.max < 0.5


def test_dots_with_grid_size_use_find_circles_grid_labels(rng):
    cal = random_cal(rng, 640, 480)
    r = render(cal, RenderSpec("dots", (640, 480), 40.0, dot_radius=8, extent=(-5, 5, -3, 3), supersample=3))
    own = detect(r.image, "dots")
    ocv = detect(r.image, "dots", grid=(11, 7))
    assert len(ocv.points) == 77 and ocv.labeller == "cv2.findCirclesGrid" and own.labeller == "compcal"
    # the same points and the same labels as our own labelling, which found the same grid
    a = {tuple(map(int, k)): p for k, p in zip(own.indices, own.points)}
    b = {tuple(map(int, k)): p for k, p in zip(ocv.indices, ocv.points)}
    assert a.keys() == b.keys()
    assert max(np.hypot(*(a[k] - b[k])) for k in a) < 1e-9


def _window_reference(g, a, c0, col, half, sw, passes, dark):
    """One line-centre window in float64 numpy, written from its definition (no sharing of
    windows, the Gaussian weights by np.exp): (position relative to c0, ink, wholly inside)."""
    h, w = g.shape
    n_across, n_along = (h, w) if col else (w, h)
    o = np.arange(-half, half + 1)
    cc_ = c0 + o
    inside = (cc_ >= 0) & (cc_ < n_across) & (0 <= a < n_along)
    aa = min(max(a, 0), n_along - 1)
    cl = np.clip(cc_, 0, n_across - 1)
    v = (g[cl, aa] if col else g[aa, cl]).astype(np.float64)
    base = 0.25 * (v[0] + v[1] + v[-2] + v[-1])
    ink = np.where(inside, base - v if dark else v - base, 0.0)
    st = ink.sum()
    pos = (ink * o).sum() / st if abs(st) > 1e-9 else 0.0
    for _ in range(passes):
        wt = ink * np.exp(-0.5 * (o - pos) ** 2 / sw ** 2)
        if abs(wt.sum()) > 1e-9:
            pos = (wt * o).sum() / wt.sum()
    return pos, st, bool(inside.all())


@pytest.mark.parametrize("dark", [True, False])
def test_line_samples_match_a_float64_reference(rng, dark):
    """The compiled line-centre sampler against the windows computed one by one from their
    definition: crossings inside, at and beyond the borders, both modes, skips near other
    crossings (NaN: none); shared windows give each sample its own window's result, and the
    window table is left as it was found (a second call gives the same)."""
    from compcal_gpu import line_samples as ls

    h, w = 60, 90
    g = (rng.random((h, w)) * 200).astype(np.float32)
    n = 40
    p = np.column_stack([rng.uniform(-8, w + 8, n), rng.uniform(-8, h + 8, n)])
    p[:6] = p[6:12]  # crossings at the same place share all their windows
    col = rng.random(n) < 0.5
    pa, pc = np.where(col, p[:, 0], p[:, 1]), np.where(col, p[:, 1], p[:, 0])
    slope = rng.uniform(-0.4, 0.4, n)
    r_in = np.full(n, 4.0)
    r_out = rng.uniform(7, 14, n)
    near_a = np.column_stack([rng.uniform(-15, 15, n), np.full(n, np.nan)])
    slack = np.full(n, 2.5)
    smax, half, sw, passes = 14, 5, 1.4, 3
    args = (g, pa, pc, slope, col, r_in, r_out, near_a, slack, smax, half, sw, passes, dark)
    rel, across, strength = ls.line_samples(*args)
    used = 0
    for i in range(n):
        for s in range(2 * smax + 1):
            a = int(np.round(pa[i])) - smax + s
            r = a - pa[i]
            assert rel[i, s] == pytest.approx(r, abs=1e-12)
            use = r_in[i] <= abs(r) <= r_out[i] and not np.any(np.abs(r - near_a[i]) < slack[i])
            if not use:
                assert across[i, s] == 0 and strength[i, s] == 0
                continue
            used += 1
            c0 = int(np.round(pc[i] + slope[i] * r))
            pos, st, allin = _window_reference(g, a, c0, col[i], half, sw, passes, dark)
            assert across[i, s] == pytest.approx(pos + c0 - pc[i], abs=1e-9)
            assert strength[i, s] == (pytest.approx(st, abs=1e-6) if allin else 0.0)
    assert used > 200
    again = ls.line_samples(*args)
    for x, y in zip((rel, across, strength), again):
        np.testing.assert_array_equal(x, y)
    assert (ls._tables.a == -1).all()


def test_power_sums_match_numpy(rng):
    from compcal_gpu.line_samples import power_sums

    x = rng.uniform(-20, 20, (7, 30))
    y = rng.normal(0, 3, (7, 30))
    wgt = (rng.random((7, 30)) < 0.6).astype(np.float64)
    wgt[3] = 0.0
    m, atb, used = power_sums(x, y, wgt, 3)
    np.testing.assert_allclose(m, np.stack([(wgt * x ** k).sum(1) for k in range(7)], 1), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(atb, np.stack([(wgt * y * x ** k).sum(1) for k in range(4)], 1), rtol=1e-12,
                               atol=1e-9)
    np.testing.assert_array_equal(used, (wgt > 0).sum(1))


def test_chessboard_grid_below_3x3_is_refused_in_one_line(tmp_path, capsys):
    # OpenCV's chessboard detectors take 3x3 inner corners and more (below: an OpenCV assertion, which
    # once came out as a traceback)
    import cv2

    from compcal_gpu.cli import main

    img = np.full((120, 160), 200, np.uint8)
    with pytest.raises(ValueError, match=r"each at least 3, or None; got \(2, 2\)"):
        cc.detect(img, "chessboard", grid=(2, 2))
    path = tmp_path / "g.png"
    cv2.imwrite(str(path), img)
    assert main(["calibrate", str(path), "--target", "chessboard", "--grid", "2x3", "-o", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "each at least 3" in err

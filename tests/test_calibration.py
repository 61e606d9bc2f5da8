import json
import os

import cv2
import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.calibration import CalibrationError
from compcal_gpu.inverse import invert_lens, invert_radial, radial_valid_radius
from compcal_gpu.models import MODELS




def calib(name="projective", **values):
    m = MODELS[name]
    base = {s: cc.PAPER_TRUE.get(s, 0.0) for s in m.slots}
    base.update(values)
    return cc.Calibration(name, m.pack(base), (600, 600), 50.0, (300.0, 300.0))


@pytest.mark.parametrize("name", ["projective", "paper", "radial"])
@pytest.mark.parametrize("k", [-1e-6, 0.0, 2e-6])
def test_round_trip_inside_the_valid_radius(name, k, rng):
    cal = calib(name, k=k)
    c = cal.coefficients
    x = rng.uniform(-50, 650, (2000, 2))
    d = cal.distort(x)
    # keep points whose undistorted-side radius is below the fold of the radial map
    p = MODELS["paper_perspective" if name == "paper" else "perspective"].forward(
        MODELS["paper_perspective" if name == "paper" else "perspective"].restrict(cal.model.expand(cal.params)), x) \
        if name != "radial" else x
    inside = (k >= 0) | (np.hypot(p[:, 0] - c["xc"], p[:, 1] - c["yc"]) < 0.999 / np.sqrt(-3 * k if k < 0 else 1))
    assert inside.sum() > 1000
    np.testing.assert_allclose(cal.undistort(d[inside]), x[inside], atol=1e-6)
    # and the other way round
    dd = rng.uniform(0, 600, (2000, 2))
    ok = np.hypot(dd[:, 0] - c["xc"], dd[:, 1] - c["yc"]) < 0.999 * cal.valid_radius
    np.testing.assert_allclose(cal.distort(cal.undistort(dd[ok])), dd[ok], atol=1e-6)


def test_undistort_outside_the_valid_radius_is_a_clear_error():
    cal = calib("projective", k=-1e-6)
    r = cal.valid_radius
    assert r == pytest.approx((2 / 3) / np.sqrt(3e-6))
    with pytest.raises(ValueError, match="outside the valid radius"):
        cal.undistort([[300 + 1.01 * r, 300.0]])


def test_radial_inverse_matches_opencv_undistort_points(rng):
    # OpenCV's k1 model with focal f equals ours with k = k1 / f^2 (see test_models).
    k, c, f = -9e-7, np.array([320.0, 240.0]), 500.0
    d = c + rng.uniform(-250, 250, (300, 2))
    cam = np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]])
    # reference: cv2.undistortPoints(d, cam, [k f^2, 0, 0, 0], R=None, P=cam, criteria=(COUNT + EPS, 200, 1e-14))
    # (OpenCV 4 names the variant with criteria undistortPointsIter)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    dist = np.array([k * f * f, 0, 0, 0.0])
    if hasattr(cv2, "undistortPointsIter"):
        ref = cv2.undistortPointsIter(d[:, None], cam, dist, None, cam, crit)[:, 0]
    else:
        ref = cv2.undistortPoints(d[:, None], cam, dist, R=None, P=cam, criteria=crit)[:, 0]
    np.testing.assert_allclose(invert_radial(d, k, c), ref, atol=1e-6)


def test_radial_inverse_closed_form_across_the_whole_range():
    # the cubic's root for w = k r_d^2 from the fold (-4/27) to large positive values
    for k in (-1e-6, -1e-9, 1e-9, 1e-6, 1e-3):
        r = np.linspace(0, min(radial_valid_radius(k), 1e4), 1001)[:-1]
        pts = np.column_stack([r, np.zeros_like(r)])
        p = invert_radial(pts, k, (0.0, 0.0))
        np.testing.assert_allclose(p[:, 0] * (1 + k * p[:, 0] ** 2), r, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("k, k2, k3", [(-1e-6, 2e-12, 0.0), (-1e-6, -1e-12, 0.0), (1e-6, -3e-12, 0.0),
                                       (0.0, -2e-12, 0.0), (2e-6, 1e-12, 0.0), (-1e-6, 2e-12, -2e-18),
                                       (-1e-6, 1e-12, 3e-18), (1e-6, 0.0, -2e-18)])
def test_k2_round_trip_and_valid_radius(k, k2, k3, rng):
    cal = calib("projective+k2+k3" if k3 else "projective+k2", k=k, k2=k2, **({"k3": k3} if k3 else {}))
    c = cal.coefficients
    # the fold by brute force: the first r where g(r) = r (1 + k r^2 + k2 r^4 + k3 r^6) stops growing
    r = np.linspace(0, 5000, 2_000_001)
    dg = 1 + 3 * k * r ** 2 + 5 * k2 * r ** 4 + 7 * k3 * r ** 6
    fold = r[np.argmax(dg <= 0)] if np.any(dg <= 0) else np.inf
    g = lambda x: x * (1 + k * x ** 2 + k2 * x ** 4 + k3 * x ** 6)  # noqa: E731
    assert cal.valid_radius == pytest.approx(g(fold) if np.isfinite(fold) else np.inf, rel=1e-5)
    dd = np.array([c["xc"], c["yc"]]) + rng.uniform(-700, 700, (3000, 2))
    ok = np.hypot(dd[:, 0] - c["xc"], dd[:, 1] - c["yc"]) < 0.999 * cal.valid_radius
    assert ok.sum() > 500
    np.testing.assert_allclose(cal.distort(cal.undistort(dd[ok])), dd[ok], atol=1e-6)
    if np.isfinite(cal.valid_radius):
        with pytest.raises(ValueError, match="outside the valid radius .* k2=" if k2 else "outside the valid radius"):
            cal.undistort([[c["xc"] + 1.01 * cal.valid_radius, c["yc"]]])


def test_k2_radial_inverse_matches_opencv_undistort_points(rng):
    # OpenCV's k1, k2 model with focal f equals ours with k = k1 / f^2, k2 = k2' / f^4
    k, k2, c, f = -9e-7, 2e-12, np.array([320.0, 240.0]), 500.0
    d = c + rng.uniform(-250, 250, (300, 2))
    cam = np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]])
    # reference: cv2.undistortPointsIter(d, cam, [k f^2, k2 f^4, 0, 0], None, cam, (COUNT + EPS, 200, 1e-14))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    dist = np.array([k * f ** 2, k2 * f ** 4, 0, 0.0])
    if hasattr(cv2, "undistortPointsIter"):
        ref = cv2.undistortPointsIter(d[:, None], cam, dist, None, cam, crit)[:, 0]
    else:
        ref = cv2.undistortPoints(d[:, None], cam, dist, R=None, P=cam, criteria=crit)[:, 0]
    np.testing.assert_allclose(invert_radial(d, k, c, k2), ref, atol=1e-6)
    # and with k3 (OpenCV's fifth distortion coefficient)
    k3 = -3e-18
    dist = np.array([k * f ** 2, k2 * f ** 4, 0, 0, k3 * f ** 6])
    if hasattr(cv2, "undistortPointsIter"):
        ref = cv2.undistortPointsIter(d[:, None], cam, dist, None, cam, crit)[:, 0]
    else:
        ref = cv2.undistortPoints(d[:, None], cam, dist, R=None, P=cam, criteria=crit)[:, 0]
    np.testing.assert_allclose(invert_radial(d, k, c, k2, k3), ref, atol=1e-6)


def test_tangential_lens_inverse_matches_opencv_undistort_points(rng):
    # OpenCV's k1, k2, p1, p2, k3 with focal f: ours with k = k1 / f^2, ..., p1 = p1' / f, p2 = p2' / f
    k, k2, k3, p1, p2, c, f = -9e-7, 2e-12, -3e-18, 5e-6, -4e-6, np.array([320.0, 240.0]), 500.0
    d = c + rng.uniform(-250, 250, (300, 2))
    cam = np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]])
    # reference: cv2.undistortPointsIter(d, cam, [k1, k2, p1, p2, k3], None, cam, (COUNT + EPS, 200, 1e-14))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    dist = np.array([k * f ** 2, k2 * f ** 4, p1 * f, p2 * f, k3 * f ** 6])
    if hasattr(cv2, "undistortPointsIter"):
        ref = cv2.undistortPointsIter(d[:, None], cam, dist, None, cam, crit)[:, 0]
    else:
        ref = cv2.undistortPoints(d[:, None], cam, dist, R=None, P=cam, criteria=crit)[:, 0]
    m = MODELS["radial+k2+k3+p"]
    full = m.expand(m.pack({"k": k, "k2": k2, "k3": k3, "p1": p1, "p2": p2, "xc": c[0], "yc": c[1]}))
    got = invert_lens(d, full)
    assert np.abs(got - invert_radial(d, k, c, k2, k3)).max() > 0.5  # the tangential terms matter here
    np.testing.assert_allclose(got, ref, atol=1e-6)
    # a whole calibration with them: undistort then distort returns the points
    cal = calib("projective+k2+k3+p", k=k, k2=k2, k3=k3, p1=p1, p2=p2)
    dd = rng.uniform(0, 600, (500, 2))
    np.testing.assert_allclose(cal.distort(cal.undistort(dd)), dd, atol=1e-8)


def test_homography_inverse_matches_opencv(rng):
    cal = calib("projective", k=0.0)
    c = cal.coefficients
    h = np.array([[1 + c["a1"], c["a2"], c["a3"]], [c["b1"], 1 + c["b2"], c["b3"]], [c["c1"], c["c2"], 1.0]])
    d = rng.uniform(0, 600, (100, 2))
    # reference: cv2.perspectiveTransform(d[None], inv(h))
    ref = cv2.perspectiveTransform(d[None], np.linalg.inv(h))[0]
    np.testing.assert_allclose(cal.undistort(d), ref, atol=1e-9)


def test_save_load_round_trip(tmp_path, rng):
    case = cc.paper_case(sigma=0.2, rng=rng)
    res = cc.fit(case.ideal, case.observed, "paper", center=(310, 290))
    src = tmp_path / "grid.png"
    src.write_bytes(b"not really a png, but bytes to hash")
    cal = cc.Calibration.from_fit(res, (600, 600), 50.0, (300.0, 300.0), source_path=src)
    path = tmp_path / "calib.json"
    cal.save(path)
    d = json.loads(path.read_text())
    assert d["format"] == "compcal/1" and d["model"] == "paper"
    assert set(d["fit"]) >= {"rms", "max", "n_points", "covariance"}
    assert d["source"]["name"] == "grid.png" and len(d["source"]["sha256"]) == 64
    back = cc.Calibration.load(path)
    np.testing.assert_array_equal(back.params, cal.params)
    assert back.size == (600, 600) and back.spacing == 50.0 and back.origin == (300.0, 300.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calib.json", "grid.png"]  # no temporaries left


def test_k2_calibration_file_round_trip(tmp_path, rng):
    case = cc.random_case(rng, "projective+k2", sigma=0.1)
    res = cc.fit(case.ideal, case.observed, "projective+k2", image_size=case.image_size)
    cal = cc.Calibration.from_fit(res, case.image_size, 50.0, (300.0, 300.0))
    cal.save(tmp_path / "calib.json")
    d = json.loads((tmp_path / "calib.json").read_text())
    assert d["model"] == "projective+k2" and set(d["coefficients"]) == set(MODELS["projective+k2"].slots)
    assert np.array(d["fit"]["covariance"]).shape == (12, 12)
    back = cc.Calibration.load(tmp_path / "calib.json")
    np.testing.assert_array_equal(back.params, cal.params)
    assert back.model.name == "projective+k2"


def test_from_fit_refuses_a_failed_fit():
    case = cc.paper_case()
    res = cc.fit(case.ideal, case.observed, "paper", max_iter=1)
    with pytest.raises(CalibrationError, match="did not converge"):
        cc.Calibration.from_fit(res, (600, 600))


def _good_dict():
    return calib().to_dict()


@pytest.mark.parametrize("mutate, pattern", [
    (lambda d: d.update(format="compcal/9"), "unknown format 'compcal/9'"),
    (lambda d: d.update(model="fisheye"), "unknown model 'fisheye'"),
    (lambda d: d["coefficients"].pop("k"), r"missing \['k'\]"),
    (lambda d: d["coefficients"].update(k3=1.0), r"unexpected \['k3'\]"),
    (lambda d: d["coefficients"].update(k="big"), "coefficient 'k' must be a number"),
    (lambda d: d["ideal"].update(size=[0, 10]), "size must be two positive integers"),
    (lambda d: d["ideal"].update(size=[600]), r"ideal.size must be \[width, height\]"),
    (lambda d: d["ideal"].update(spacing=-1.0), "spacing must be positive"),
    (lambda d: d["fit"].update(covariance=[[1.0]]), "covariance must be 11x11"),
    (lambda d: d.update(fit=[]), "'fit' must be an object"),
    (lambda d: d.pop("format"), "no 'format' key"),
    (lambda d: d.pop("model"), "no 'model' key"),
    (lambda d: d["coefficients"].update(k=1e300), "coefficient 'k' = 1e\\+300 is beyond float32 range"),
    # the planar part maps the whole frame to one line: a1 = -1 and a2 = 0 zero the first row of I + A
    (lambda d: d["coefficients"].update(a1=-1.0, a2=0.0, c1=0.0, c2=0.0), "planar part is singular"),
    (lambda d: d["coefficients"].update(c1=-1.0 / 150, c2=0.0), "beyond the planar part's horizon"),
])
def test_load_rejects_invalid_files(tmp_path, mutate, pattern):
    d = _good_dict()
    d["fit"] = {"rms": 0.1, "max": 0.2, "n_points": 81}
    mutate(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=pattern) as exc:
        cc.Calibration.load(path)
    assert str(path) in str(exc.value)


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_load_rejects_non_finite_numbers(tmp_path, literal):
    text = json.dumps(_good_dict()).replace('"k": -1e-06', f'"k": {literal}')
    path = tmp_path / "nan.json"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=f"nan.json: non-finite number {literal}"):
        cc.Calibration.load(path)


def test_load_accepts_a_byte_order_mark(tmp_path):
    """Editors on Windows save UTF-8 with a BOM; the file is the same calibration."""
    path = tmp_path / "bom.json"
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps(_good_dict()).encode())
    np.testing.assert_array_equal(cc.Calibration.load(path).params, calib().params)


def test_load_rejects_non_json_and_missing_files(tmp_path):
    p = tmp_path / "img.json"
    p.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(CalibrationError, match="img.json: not a JSON file"):
        cc.Calibration.load(p)
    with pytest.raises(CalibrationError, match="missing.json: cannot read"):
        cc.Calibration.load(tmp_path / "missing.json")


def test_failed_save_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "calib.json"
    cal = calib()
    cal.save(path)
    before = path.read_bytes()
    cal.fit = {"rms": float("nan")}  # cannot be written as JSON
    with pytest.raises(ValueError):
        cal.save(path)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["calib.json"]


def test_calibration_rejects_non_finite_coefficients():
    with pytest.raises(CalibrationError, match="coefficients must be finite"):
        cc.Calibration("radial", [np.nan, 0.0, 0.0], (10, 10))


def test_point_arguments_are_validated():
    cal = calib()
    with pytest.raises(ValueError, match=r"points must have shape \(N, 2\)"):
        cal.distort(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="NaN or inf"):
        cal.undistort([[np.nan, 1.0]])


@pytest.mark.parametrize("k", [-1e-5, -6e-5, -1e-4])
def test_folded_fraction_matches_the_radial_fold(k):
    # pure radial model about the frame's centre: the map r -> r (1 + k r^2) folds beyond
    # r = 1 / sqrt(-3 k); the fraction counts grid points beyond it whose image lies inside the photo
    w, h, n = 160, 120, 64
    cx, cy = (w - 1) / 2, (h - 1) / 2
    cal = cc.Calibration("radial", MODELS["radial"].pack({"k": k, "xc": cx, "yc": cy}), (w, h))
    gx, gy = np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, n))
    r2 = (gx - cx) ** 2 + (gy - cy) ** 2
    s = 1 + k * r2
    xd, yd = cx + (gx - cx) * s, cy + (gy - cy) * s
    inside = (xd > -1) & (xd < w) & (yd > -1) & (yd < h)
    want = np.mean((r2 > 1 / (-3 * k)) & inside)
    assert abs(cal.folded_fraction(samples=n) - want) <= 2.0 / n ** 2  # a point or two on the fold itself
    assert (want > 0) == (k < -2e-5)


def _map_determinant(mx, my):
    """(H-2, W-2) Jacobian determinant of a map (map_x, map_y) by central differences."""
    jxx, jxy = (mx[1:-1, 2:] - mx[1:-1, :-2]) / 2, (mx[2:, 1:-1] - mx[:-2, 1:-1]) / 2
    jyx, jyy = (my[1:-1, 2:] - my[1:-1, :-2]) / 2, (my[2:, 1:-1] - my[:-2, 1:-1]) / 2
    return jxx * jyy - jxy * jyx


@pytest.mark.parametrize("dist", [[-0.3, 0.0, 0.004, 0.002, 0.0], [-0.3, 0.05, -0.02, 0.015, 0.0]])
def test_tangential_fold_is_where_opencvs_map_folds(dist):
    # OpenCV's own map of a wide-angle camera with decentring terms: where it folds (its Jacobian's
    # determinant, by central differences, is not positive) our model has no image, so the correction
    # never shows the photo mirrored there; the second lens folds only through its tangential terms
    from compcal_gpu.inverse import has_image, lens_fold, radial_fold

    from test_opencv_model import opencv_maps

    k_cam = np.array([[300.0, 0.0, 322.0], [0.0, 300.0, 237.0], [0.0, 0.0, 1.0]])
    size = (640, 480)
    mx, my = (m.astype(np.float64) for m in opencv_maps(k_cam, dist, k_cam, size))
    folded = _map_determinant(mx, my) <= 0
    assert folded.sum() > 30
    cal = cc.from_opencv(k_cam, dist, size)
    xs, ys = np.meshgrid(np.arange(1, size[0] - 1.0), np.arange(1, size[1] - 1.0))
    img = has_image(cal.model, cal.params, np.column_stack([xs.ravel(), ys.ravel()])).reshape(folded.shape)
    assert not (folded & img).any()
    # the lens fold is a disk touching the fold (whose nearest point may lie beyond the frame's edge)
    full = cal.model.expand(cal.params)
    r = np.hypot(xs - full[1], ys - full[2])
    fold = lens_fold(full)
    assert np.all(r[folded] >= fold - 1) and r[folded].min() < fold + 10
    assert fold < radial_fold(full[0], full[11], full[12])


def test_lens_fold_touches_the_first_fold_of_the_tangential_map():
    # along the circle just inside lens_fold every Jacobian determinant (central differences of the
    # forward map) is positive; just outside, somewhere it is not; p -> 0 gives the radial fold back
    from compcal_gpu.inverse import lens_fold, radial_fold

    m = MODELS["radial+k2+k3+p"]
    full = m.expand(m.pack({"k": -4e-6, "k2": 3e-12, "p1": 6e-5, "p2": -4e-5}))
    fold = lens_fold(full)
    t = np.linspace(0.0, 2 * np.pi, 20000, endpoint=False)
    prm = m.restrict(full)

    def det(radius):
        u = radius * np.column_stack([np.cos(t), np.sin(t)])
        h = 1e-4
        jx = (m.forward(prm, u + [h, 0]) - m.forward(prm, u - [h, 0])) / (2 * h)
        jy = (m.forward(prm, u + [0, h]) - m.forward(prm, u - [0, h])) / (2 * h)
        return jx[:, 0] * jy[:, 1] - jx[:, 1] * jy[:, 0]

    assert np.all(det(fold * (1 - 1e-4)) > 0) and np.any(det(fold * (1 + 1e-4)) <= 0)
    small = m.expand(m.pack({"k": -4e-6, "k2": 3e-12, "p1": 1e-14}))
    assert lens_fold(small) == pytest.approx(radial_fold(-4e-6, 3e-12), rel=1e-6)
    # the inverse is defined inside the valid radius (the fold circle's image) and refused beyond it
    cal = cc.Calibration("radial+k2+k3+p", prm, (600, 600))
    limit = cal.valid_radius
    assert limit < fold
    d = 0.999 * limit * np.column_stack([np.cos(t[::50]), np.sin(t[::50])])
    np.testing.assert_allclose(cal.distort(cal.undistort(d)), d, atol=1e-8)
    assert np.all(np.hypot(*cal.undistort(d).T) < fold)
    with pytest.raises(ValueError, match="valid radius"):
        cal.undistort(1.01 * limit * np.column_stack([np.cos(t[::50]), np.sin(t[::50])]))


def test_folded_calibration_is_a_warning_on_the_command_line(tmp_path, capsys):
    from compcal_gpu.cli import main

    (tmp_path / "in").mkdir()
    cv2.imwrite(str(tmp_path / "in" / "a.png"), np.full((120, 160, 3), 90, np.uint8))
    m = MODELS["radial"]
    cc.Calibration("radial", m.pack({"k": -1e-4, "xc": 79.5, "yc": 59.5}), (160, 120)).save(tmp_path / "fold.json")
    cc.Calibration("radial", m.pack({"k": -1e-5, "xc": 79.5, "yc": 59.5}), (160, 120)).save(tmp_path / "ok.json")
    assert main(["correct", str(tmp_path / "in" / "a.png"), "-c", str(tmp_path / "ok.json"), "-o",
                 str(tmp_path / "o1"), "--device", "cpu", "--quiet"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert main(["correct", str(tmp_path / "in" / "a.png"), "-c", str(tmp_path / "fold.json"), "-o",
                 str(tmp_path / "o2"), "--device", "cpu", "--quiet"]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(err) == 1 and "fold.json: the model folds over" in err[0] and "160x120" in err[0]


def test_empty_fraction_and_its_warning(tmp_path, capsys):
    """A shift by a quarter of the width leaves a quarter of the frame empty (an independent count
    of the sample columns that land outside); OpenCV's k1 = -0.3 pasted as k (px^-2, so f^2 times
    too strong) leaves nearly all of it empty, which the command line says in one line."""
    from compcal_gpu.cli import main

    w, h = 160, 120
    shift = cc.Calibration("projective", MODELS["projective"].pack({"a3": 40.0, "xc": 80.0, "yc": 60.0}), (w, h))
    xs = np.linspace(0.0, w - 1.0, 64)
    assert shift.empty_fraction() == pytest.approx(np.mean(xs + 40.0 >= w))
    m = MODELS["radial"]
    pasted = cc.Calibration("radial", m.pack({"k": -0.3, "xc": 79.5, "yc": 59.5}), (w, h))
    assert pasted.empty_fraction() > 0.99
    pasted.save(tmp_path / "pasted.json")
    shift.save(tmp_path / "shift.json")
    (tmp_path / "in").mkdir()
    cv2.imwrite(str(tmp_path / "in" / "a.png"), np.full((h, w, 3), 90, np.uint8))
    for name, want in (("shift.json", False), ("pasted.json", True)):
        assert main(["correct", str(tmp_path / "in" / "a.png"), "-c", str(tmp_path / name), "-o",
                     str(tmp_path / f"o_{name}"), "--device", "cpu", "--quiet"]) == 0
        err = capsys.readouterr().err
        assert (f"{name}: the correction leaves" in err and "% of the frame empty" in err) == want, err


def test_save_into_a_folder_name_is_a_clear_error(tmp_path):
    cal = cc.Calibration("projective", MODELS["projective"].identity((32.0, 24.0)), (64, 48))
    (tmp_path / "d").mkdir()
    with pytest.raises(CalibrationError, match="d: is a folder; give the calibration file's name"):
        cal.save(tmp_path / "d")
    assert os.listdir(tmp_path / "d") == [] and sorted(os.listdir(tmp_path)) == ["d"]


def test_plane_pitch_round_trips_and_is_validated(tmp_path):
    cal = calib("projective", k=-1e-7)
    with pytest.raises(ValueError, match="knows no grid pitch"):
        cal.to_plane([[300.0, 300.0]])
    p = cc.Calibration(cal.model, cal.params, cal.size, 50.0, (300.0, 300.0), {}, None, 2.5, "cm")
    # index (i, j) of the ideal grid is (2.5 i, 2.5 j) cm on the plane, wherever the photo shows it
    ij = np.array([[0, 0], [1, 0], [-3, 2], [4, 4]], dtype=np.float64)
    photo = p.distort(ij * 50.0 + [300.0, 300.0])
    np.testing.assert_allclose(p.to_plane(photo), 2.5 * ij, atol=1e-9)
    np.testing.assert_allclose(p.from_plane(2.5 * ij), photo, atol=1e-9)
    p.save(tmp_path / "p.json")
    q = cc.Calibration.load(tmp_path / "p.json")
    assert (q.pitch, q.unit) == (2.5, "cm") and q.lens_only().pitch == 2.5
    assert cc.Calibration.load(tmp_path / "p.json").describe()["ideal"]["pitch"] == 2.5
    with pytest.raises(CalibrationError, match="unit must be one of um, mm, cm, m, in, got 'ft'"):
        cc.Calibration(cal.model, cal.params, cal.size, 50.0, (300.0, 300.0), {}, None, 2.5, "ft")
    with pytest.raises(CalibrationError, match="pitch must be a positive number, got 0"):
        cc.Calibration(cal.model, cal.params, cal.size, 50.0, (300.0, 300.0), {}, None, 0, "mm")
    with pytest.raises(CalibrationError, match="needs the ideal grid's spacing"):
        cc.Calibration(cal.model, cal.params, cal.size, None, (300.0, 300.0), {}, None, 1.0, "mm")
    with pytest.raises(ValueError, match="planes of their own"):
        cc.Calibration(cal.model, cal.params, cal.size, 50.0, (300.0, 300.0), {"planes": "each"}, None, 1.0).to_plane(
            [[1.0, 2.0]])
    d = json.loads((tmp_path / "p.json").read_text())
    d["ideal"]["unit"] = "yd"
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="bad.json: ideal.unit must be one of"):
        cc.Calibration.load(tmp_path / "bad.json")

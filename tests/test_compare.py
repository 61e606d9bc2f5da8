"""Comparing two calibrations' corrections (compcal diff), against OpenCV's maps and synthetic truth."""
import json

import cv2
import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.cli import main
from compcal_gpu.compare import compare_calibrations
from compcal_gpu.homography import homography_to_params, params_to_homography
from compcal_gpu.opencv_model import from_opencv

K = np.array([[520.0, 0.0, 331.0], [0.0, 520.0, 242.0], [0.0, 0.0, 1.0]])
D1 = np.array([-0.27, 0.05, 0.0012, -0.0004, 0.0])
D2 = np.array([-0.25, 0.03, 0.0, 0.0007, 0.01])
SIZE = (640, 480)


def _fitted(rng, case, sigma=0.2):
    obs = case.truth + rng.normal(0.0, sigma, case.truth.shape)
    res = cc.fit(case.ideal, obs, image_size=case.image_size, model=case.model.name)
    assert res.success
    return cc.Calibration.from_fit(res, case.image_size)


def test_difference_is_the_distance_between_opencv_maps():
    # two OpenCV cameras (one K, two distortions): the difference of their corrections at each output
    # pixel is the distance between OpenCV's own undistortion maps there
    size = (641, 481)  # 41 samples a side fall on whole pixels, where OpenCV's map is
    a, b = from_opencv(K, D1, size), from_opencv(K, D2, size)
    d = compare_calibrations(a, b, samples=41)
    # reference: cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_32FC1) of each camera, read at the samples
    maps = [cv2.initUndistortRectifyMap(K, dc, None, K, size, cv2.CV_32FC1) for dc in (D1, D2)]
    xx, yy = np.meshgrid(d.xs, d.ys)
    xi, yi = np.round(xx).astype(int), np.round(yy).astype(int)
    assert np.abs(xx - xi).max() < 1e-9 and np.abs(yy - yi).max() < 1e-9
    whole = np.isfinite(d.distance)
    assert whole.mean() > 0.9
    want = np.hypot(maps[0][0][yi, xi] - maps[1][0][yi, xi], maps[0][1][yi, xi] - maps[1][1][yi, xi])
    np.testing.assert_allclose(d.distance[whole], want[whole], atol=2e-4)
    assert d.max == pytest.approx(np.nanmax(d.distance)) and d.max > 1.0
    assert d.noise is None  # imported cameras carry no fit covariance
    assert compare_calibrations(a, a).max == 0.0


def test_homography_fit_recovers_a_moved_ideal_frame(rng):
    # B is A with its ideal frame turned, scaled and shifted (the grid placed elsewhere on the plane):
    # d_B(T x) = d_A(x) exactly; the fit finds T and nothing is left
    case = cc.random_case(rng, "projective+k2", (9, 9), 0.0)
    a = cc.Calibration(case.model, case.params, case.image_size)
    t = np.array([[1.02 * np.cos(0.05), -1.02 * np.sin(0.05), 13.0], [1.02 * np.sin(0.05), 1.02 * np.cos(0.05), -7.0],
                  [0.0, 0.0, 1.0]])
    planar = [case.model.slots.index(n) for n in ("a1", "a2", "a3", "b1", "b2", "b3", "c1", "c2")]
    q = np.array(case.params, dtype=np.float64)
    q[planar] = homography_to_params(params_to_homography(q[planar]) @ np.linalg.inv(t))
    b = cc.Calibration(case.model, q, case.image_size)
    assert compare_calibrations(a, b).median > 3.0  # without the fit: the frames' difference
    d = compare_calibrations(a, b, fit="homography")
    assert d.max < 1e-6
    np.testing.assert_allclose(d.transform / d.transform[2, 2], t, atol=1e-8)
    # the lens-only corrections do not see the planar part at all
    assert compare_calibrations(a, b, what="lens").max == 0.0
    # a similarity (the grid moved on the plane) is what --fit similarity takes up too
    sim = compare_calibrations(a, b, fit="similarity")
    assert sim.max < 1e-6
    np.testing.assert_allclose(sim.transform, t, atol=1e-8)


def test_similarity_fit_leaves_a_tilted_camera_visible(rng):
    # B's planar part differs from A's by a homography with perspective (the camera tilted): the
    # similarity fit (the grid's freedom on the plane) leaves that difference, the homography fit
    # takes it up
    case = cc.random_case(rng, "projective+k2", (9, 9), 0.0)
    a = cc.Calibration(case.model, case.params, case.image_size)
    t = np.array([[1.0, 0.01, 4.0], [-0.01, 1.0, -3.0], [2e-5, -1.5e-5, 1.0]])
    planar = [case.model.slots.index(n) for n in ("a1", "a2", "a3", "b1", "b2", "b3", "c1", "c2")]
    q = np.array(case.params, dtype=np.float64)
    q[planar] = homography_to_params(params_to_homography(q[planar]) @ np.linalg.inv(t))
    b = cc.Calibration(case.model, q, case.image_size)
    sim, hom = compare_calibrations(a, b, fit="similarity"), compare_calibrations(a, b, fit="homography")
    assert hom.max < 1e-6 and sim.max > 1.0, (sim.max, hom.max)
    assert sim.max < compare_calibrations(a, b).max


def test_noise_units_of_independent_fits_are_chi_distributed(rng):
    # two fits of the same grid under independent noise differ by D ~ N(0, S_A + S_B): the squared
    # Mahalanobis length has the chi-square distribution with 2 degrees of freedom (mean 2) everywhere
    case = cc.random_case(rng, "projective+k2", (9, 9), 0.2)
    sq = []
    for _ in range(40):
        d = compare_calibrations(_fitted(rng, case), _fitted(rng, case), samples=5)
        sq.append(d.noise ** 2)
    sq = np.array(sq)
    seen = np.isfinite(sq).all(axis=0)  # samples that land in the photo under every fit
    assert seen.sum() >= 15
    mean = sq[:, seen].mean(axis=0)
    assert 1.7 < mean.mean() < 2.4 and np.all((mean > 1.0) & (mean < 3.3)), mean
    # and in px the difference is small inside the grid, larger where it extrapolates
    assert d.noise_max >= d.noise_median > 0


def test_lens_only_difference_matches_opencv_maps_of_the_lens():
    # --what lens of two imports with another principal point is OpenCV's map of each lens alone
    k2 = K.copy()
    k2[0, 2] += 4.0
    a, b = from_opencv(K, D1, SIZE), from_opencv(k2, D1, SIZE)
    d = compare_calibrations(a, b, what="lens", samples=9)
    la, lb = a.lens_only(), b.lens_only()
    xx, yy = np.meshgrid(d.xs, d.ys)
    pts = np.column_stack([xx.ravel(), yy.ravel()])
    want = np.hypot(*(la.distort(pts) - lb.distort(pts)).T).reshape(d.distance.shape)
    ok = np.isfinite(d.distance)
    np.testing.assert_allclose(d.distance[ok], want[ok], atol=1e-9)
    assert d.max > 0.1


@pytest.mark.parametrize("kwargs, message", [({"what": "both"}, "what must be"), ({"fit": "affine"}, "fit must be"),
                                             ({"samples": 1}, "samples must be"), ({"samples": 2.5}, "samples must be")])
def test_compare_refusals(kwargs, message):
    a = from_opencv(K, D1, SIZE)
    with pytest.raises(ValueError, match=message):
        compare_calibrations(a, a, **kwargs)


def test_compare_refuses_different_photo_sizes():
    with pytest.raises(ValueError, match="640x480 and 800x600"):
        compare_calibrations(from_opencv(K, D1, SIZE), from_opencv(K, D1, (800, 600)))


def test_diff_command(tmp_path, capsys):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    from_opencv(K, D1, SIZE).save(a)
    from_opencv(K, D2, SIZE).save(b)
    pic = tmp_path / "d.png"
    assert main(["diff", str(a), str(b), "--picture", str(pic)]) == 0
    out = capsys.readouterr().out
    assert "difference of the corrections" in out and "max" in out
    img = cv2.imread(str(pic))
    assert img.shape == (480, 640, 3) and img.std() > 5
    # --tolerance: exit 1 when exceeded, 0 within
    assert main(["diff", str(a), str(b), "--tolerance", "0.5", "--json"]) == 1
    j = json.loads(capsys.readouterr().out)
    assert j["within"] is False and j["max_px"] > 0.5 and j["a"] == str(a)
    assert main(["diff", str(a), str(b), "--tolerance", str(j["max_px"] * 1.01)]) == 0
    assert "within the tolerance" in capsys.readouterr().out
    # the picture exists: kept unless --overwrite
    before = pic.read_bytes()
    assert main(["diff", str(a), str(b), "--picture", str(pic)]) == 2
    assert "exists already" in capsys.readouterr().err and pic.read_bytes() == before
    # drawn over a photo corrected by A
    photo = tmp_path / "p.png"
    cv2.imwrite(str(photo), np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8))
    assert main(["diff", str(a), str(b), "--picture", str(pic), "--image", str(photo), "--overwrite",
                 "--device", "cpu"]) == 0
    assert not np.array_equal(cv2.imread(str(pic)), img)


def test_diff_command_refusals(tmp_path, capsys):
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    from_opencv(K, D1, SIZE).save(a)
    from_opencv(K, D1, (800, 600)).save(b)
    assert main(["diff", str(a), str(b)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(a) in err and "different sizes" in err
    bad = json.loads(a.read_text())
    bad["coefficients"]["k"] = float("nan")
    c.write_text(json.dumps(bad))
    assert main(["diff", str(a), str(c)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(c) in err
    assert main(["diff", str(a), str(a), "--tolerance", "-1"]) == 2
    assert "--tolerance" in capsys.readouterr().err
    photo = tmp_path / "p.png"
    cv2.imwrite(str(photo), np.zeros((10, 20), np.uint8))
    assert main(["diff", str(a), str(a), "--picture", str(tmp_path / "x.png"), "--image", str(photo)]) == 2
    err = capsys.readouterr().err
    assert "20x10" in err and not (tmp_path / "x.png").exists()
    assert main(["diff", str(a), str(a), "--picture", str(tmp_path / "x.txt")]) == 2
    assert "--picture must end" in capsys.readouterr().err
    assert main(["diff", str(a), str(a), "--image", str(photo)]) == 2
    assert "give --picture OUT.png too" in capsys.readouterr().err


def test_compare_refuses_where_there_is_nothing_to_compare():
    # a correction that samples nothing inside the photo, and a fit of the frame with too few points
    # where both have an image
    m = cc.get_model("projective+k2")
    base = {s: 0.0 for s in m.slots}
    base.update(xc=320.0, yc=240.0)
    a = cc.Calibration(m, m.pack(base), SIZE)
    off = cc.Calibration(m, m.pack({**base, "a3": 5000.0}), SIZE)  # every sample lands far right of the photo
    with pytest.raises(ValueError, match="A's correction has no image anywhere"):
        compare_calibrations(off, a)
    with pytest.raises(ValueError, match="nowhere in the frame do both"):
        compare_calibrations(a, off)
    tight = cc.Calibration(m, m.pack({**base, "k": -1e-3}), SIZE)  # folds 18 px from its centre
    with pytest.raises(ValueError, match="too few points where both calibrations have an image"):
        compare_calibrations(a, tight, fit="homography")

import os

import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.render import RenderSpec, render
from compcal_gpu.views import _Joint, fit_views, place, with_planar

from reference import central_differences

W, H = 1280, 960
ORIGIN = np.array([(W - 1) / 2.0, (H - 1) / 2.0])


def _truth():
    m = cc.get_model("projective+k2")
    r = 0.5 * np.hypot(W, H)
    return cc.Calibration("projective+k2", m.pack({
        "k": -0.1 / r ** 2, "xc": 650.0, "yc": 470.0, "a1": 0.03, "a2": -0.04, "a3": 5.0, "b1": 0.02, "b2": 0.05,
        "b3": -8.0, "c1": 5e-5, "c2": -4e-5, "k2": 0.03 / r ** 4}), (W, H))


# where the small grid lies in each photo: its centre and turn on the plane (the first: the frame's centre)
PLACES = [(0.0, 0.0, 0.0), (-420.0, -300.0, 0.3), (430.0, 310.0, -0.2), (-400.0, 320.0, np.pi / 2), (420.0, -300.0, 0.1)]


def _views(rng, noise=0.1):
    truth = _truth()
    ii, jj = np.meshgrid(np.arange(-3, 4), np.arange(-2, 3))
    lattice, observed, poses = [], [], []
    for k, (tx, ty, th) in enumerate(PLACES):
        # each photo labels its own grid: its index (0, 0) is not the first photo's
        q = (np.column_stack([ii.ravel(), jj.ravel()]) + rng.integers(-3, 4, 2)) * 40.0
        pose = np.array([np.cos(th), np.sin(th), tx, ty])
        if k == 0:
            q = np.column_stack([ii.ravel(), jj.ravel()]) * 40.0
            pose = np.array([1.0, 0.0, 0.0, 0.0])
        ideal = place(q, pose, ORIGIN)
        lattice.append(q)
        observed.append(truth.distort(ideal) + rng.normal(0.0, noise, ideal.shape))
        poses.append(pose)
    return truth, lattice, observed, np.array(poses)


def _frame():
    xs, ys = np.meshgrid(np.linspace(0, W - 1, 33), np.linspace(0, H - 1, 25))
    return np.column_stack([xs.ravel(), ys.ravel()])


def test_photos_of_one_small_grid_moved_about_pin_down_the_whole_frame(rng):
    truth, lattice, observed, poses = _views(rng)
    vf = fit_views(lattice, observed, "projective+k2", origin=ORIGIN, image_size=(W, H))
    assert vf.fit.success and vf.fit.n_points == 35 * 5 and list(vf.view_points) == [35] * 5
    assert vf.fit.rms == pytest.approx(0.1 * np.sqrt(2), rel=0.25) and np.all(vf.view_rms < 0.25)
    np.testing.assert_allclose(vf.poses[:, :2], poses[:, :2], atol=2e-3)  # each grid's turn and scale
    np.testing.assert_allclose(place(lattice[3], vf.poses[3], ORIGIN), place(lattice[3], poses[3], ORIGIN), atol=0.5)
    cal = cc.Calibration.from_fit(vf.fit, (W, H))
    frame = _frame()
    err = np.hypot(*(cal.distort(frame) - truth.distort(frame)).T)
    assert err.max() < 1.0  # the corners too, beyond every grid
    sigma = cc.position_sigma(cal, frame)
    assert np.median(err / sigma) < 2.5
    # the first photo alone: its fit extrapolates wildly beyond its grid (and says so)
    single = cc.fit(lattice[0] + ORIGIN, observed[0], "projective+k2", image_size=(W, H), ideal_center=ORIGIN)
    one = cc.Calibration.from_fit(single, (W, H))
    assert np.hypot(*(one.distort(frame) - truth.distort(frame)).T).max() > 50 * err.max()
    assert cc.uncertainty_map(one).max > 50 * cc.uncertainty_map(cal).max


def test_joint_jacobian_matches_finite_differences(rng):
    truth, lattice, observed, poses = _views(rng)
    joint = _Joint(cc.get_model("projective+k2"), lattice, observed, ORIGIN, 300.0)
    params = truth.params
    r, jac = joint.stack(params, poses, np.zeros(2), 1.0, jac=True)
    x = np.concatenate([params, poses[1:].reshape(-1)])

    def resid(x):
        return joint.stack(x[:12], np.vstack([[1.0, 0, 0, 0], x[12:].reshape(-1, 4)]), np.zeros(2), 1.0)

    num = central_differences(resid, x)
    np.testing.assert_allclose(jac, num, rtol=1e-5, atol=1e-6 * np.abs(num).max())


@pytest.mark.parametrize("planes", ["same", "each"])
def test_joint_jacobian_with_tangential_terms_matches_finite_differences(planes, rng):
    truth, lattice, observed, poses = _views(rng) if planes == "same" else _tilted_views(rng)
    m = cc.get_model("projective+k2+k3+p")
    params = m.pack({**truth.coefficients, "k3": 2e-18, "p1": 2e-6, "p2": -1.5e-6})
    joint = _Joint(m, lattice, observed, ORIGIN, 300.0, planes)
    r, jac = joint.stack(params, poses, np.zeros(2), 1.0, jac=True)
    x = np.concatenate([params, poses[1:].reshape(-1)])
    p, k = m.n_params, poses.shape[1]

    def resid(x):
        return joint.stack(x[:p], np.vstack([poses[:1], x[p:].reshape(-1, k)]), np.zeros(2), 1.0)

    num = central_differences(resid, x)
    np.testing.assert_allclose(jac, num, rtol=1e-5, atol=1e-6 * np.abs(num).max())


def test_fit_views_refusals(rng):
    _, lattice, observed, _ = _views(rng)
    with pytest.raises(ValueError, match=r"model must be one of \('projective', 'projective\+k2', 'projective\+k2\+k3', "
                                         r"'projective\+k2\+p', 'projective\+k2\+k3\+p'\) for several photos, got 'paper'"):
        fit_views(lattice, observed, "paper", origin=ORIGIN)
    with pytest.raises(ValueError, match=r"the same number \(>= 2\) of photos, got 1 and 1"):
        fit_views(lattice[:1], observed[:1], origin=ORIGIN)
    with pytest.raises(ValueError, match="photo 2: too few points: 2 point"):
        fit_views([lattice[0], lattice[1][:2]], [observed[0], observed[1][:2]], origin=ORIGIN)
    with pytest.raises(ValueError, match=r"photo 3: lattice must have shape \(N, 2\)"):
        fit_views([lattice[0], lattice[1], lattice[2][:, 0]], observed[:3], origin=ORIGIN)
    with pytest.raises(ValueError, match="origin must be two finite numbers"):
        fit_views(lattice, observed, origin=(np.nan, 1.0))


def _photos(tmp_path, truth, places, size=(W, H)):
    import cv2

    paths = []
    for k, (x, y) in enumerate(places):
        r = render(truth, RenderSpec("chessboard", size, 50.0, origin=(x, y), extent=(-3, 3, -2, 2), noise=2,
                                     blur=1, supersample=2, seed=k))
        paths.append(tmp_path / f"p{k}.png")
        cv2.imwrite(str(paths[-1]), r.image)
    return paths


def test_calibrate_images_on_rendered_photos(tmp_path):
    truth = _truth()
    paths = _photos(tmp_path, truth, [tuple(ORIGIN), (250, 200), (1030, 200), (250, 760), (1030, 760)])
    run = cc.calibrate_images(paths, "chessboard", spacing=50.0, model="auto")
    cal = run.calibration
    assert run.fit.model.name == "projective+k2" and len(run.views) == 5  # the r^4 term is significant jointly
    views = cal.fit["views"]
    assert [v["name"] for v in views] == [p.name for p in paths] and all(v["n_points"] == 15 for v in views)
    assert views[0]["pose"] == [1.0, 0.0, 0.0, 0.0]
    for _, det, ideal in run.views:  # each photo's grid placed where it lay: the truth maps it onto its corners
        assert np.hypot(*(truth.distort(ideal) - det.points).T).max() < 0.1
    frame = _frame()
    err = np.hypot(*(cal.distort(frame) - truth.distort(frame)).T)
    assert err.max() < 0.2, err.max()
    # saved and loaded, the views' record stays
    cal.save(tmp_path / "c.json")
    assert cc.Calibration.load(tmp_path / "c.json").fit["views"] == views
    # the report shows where each photo's grid lay
    from compcal_gpu.calibrate import read_image, write_report

    names = [p.rsplit("/", 1)[-1] for p in write_report(run, read_image(paths[0]), tmp_path / "rep", device="cpu")]
    assert "coverage.png" in names
    assert "photo 5: p4.png, 15 points" in (tmp_path / "rep" / "summary.txt").read_text()


def test_calibrate_images_refusals(tmp_path):
    import cv2

    truth = _truth()
    paths = _photos(tmp_path, truth, [tuple(ORIGIN), (250, 200)])
    with pytest.raises(ValueError, match="paths must name at least two photos, got 1"):
        cc.calibrate_images(paths[:1], "chessboard")
    with pytest.raises(ValueError, match=r"model must be one of .* for several photos, got 'radial'"):
        cc.calibrate_images(paths, "chessboard", model="radial")
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((H, W), 200, np.uint8))
    with pytest.raises(cc.DetectionError, match="blank.png: "):
        cc.calibrate_images([paths[0], blank], "chessboard")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(paths[1])), (640, 480)))
    with pytest.raises(ValueError, match=r"small.png: 640x480, but .*p0.png is 1280x960: the photos must come from one"):
        cc.calibrate_images([paths[0], small], "chessboard")


def _tilted_views(rng, noise=0.1):
    """A lens (the truth's radial part) and 5 photos of a 9x7 grid, each on its own plane (a random
    tilt and place): the truth's planar part for the first, random homographies for the others."""
    truth = _truth()
    full = truth.params.copy()
    ii, jj = np.meshgrid(np.arange(-4, 5), np.arange(-3, 4))
    q = np.column_stack([ii.ravel(), jj.ravel()]) * 40.0
    lattice, observed, planars = [], [], []
    while len(lattice) < 5:
        p = full.copy()
        if lattice:
            p[3:11] = [rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(-350, 350),
                       rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(-250, 250),
                       rng.uniform(-3e-4, 3e-4), rng.uniform(-3e-4, 3e-4)]
        o = cc.Calibration(truth.model, p, (W, H)).distort(q + ORIGIN) + rng.normal(0, noise, q.shape)
        seen = (o[:, 0] >= 0) & (o[:, 0] < W) & (o[:, 1] >= 0) & (o[:, 1] < H)  # what a photo shows
        if seen.sum() < 30:
            continue
        lattice.append(q[seen])
        observed.append(o[seen])
        planars.append(p[3:11])
    return truth, lattice, observed, np.array(planars)


def test_photos_of_a_grid_at_other_tilts_share_the_lens(rng):
    truth, lattice, observed, planars = _tilted_views(rng)
    vf = fit_views(lattice, observed, "projective+k2", origin=ORIGIN, image_size=(W, H), planes="each")
    assert vf.fit.success and vf.planes == "each" and vf.poses.shape == (5, 8)
    assert vf.fit.rms == pytest.approx(0.1 * np.sqrt(2), rel=0.25)
    np.testing.assert_allclose(vf.poses[1:, 6:], planars[1:, 6:], atol=1e-5)  # each photo's tilt
    cal = cc.Calibration.from_fit(vf.fit, (W, H))
    frame = _frame()
    lens = np.hypot(*(cal.lens_only().distort(frame) - truth.lens_only().distort(frame)).T)
    # one photo alone pins the lens down only where its grid is
    single = cc.fit(lattice[0] + ORIGIN, observed[0], "projective+k2", image_size=(W, H), ideal_center=ORIGIN)
    one = cc.Calibration.from_fit(single, (W, H))
    lens1 = np.hypot(*(one.lens_only().distort(frame) - truth.lens_only().distort(frame)).T)
    assert lens.max() < 2.0 and lens1.max() > 30 * lens.max(), (lens.max(), lens1.max())


def test_joint_jacobian_of_other_planes_matches_finite_differences(rng):
    truth, lattice, observed, planars = _tilted_views(rng)
    joint = _Joint(cc.get_model("projective+k2"), lattice, observed, ORIGIN, 300.0, "each")
    r, jac = joint.stack(truth.params, planars, np.zeros(2), 1.0, jac=True)
    x = np.concatenate([truth.params, planars[1:].reshape(-1)])

    def resid(x):
        return joint.stack(x[:12], np.vstack([planars[:1], x[12:].reshape(-1, 8)]), np.zeros(2), 1.0)

    num = central_differences(resid, x)
    np.testing.assert_allclose(jac, num, rtol=1e-5, atol=1e-6 * np.abs(num).max())
    with pytest.raises(ValueError, match=r"planes must be one of \('same', 'each', 'rigid'\), got 'tilted'"):
        fit_views(lattice, observed, origin=ORIGIN, planes="tilted")


def test_calibrate_images_of_a_grid_at_other_tilts(tmp_path):
    # renders of one lens and a 9x7 line grid on a plane turned differently in each photo
    import cv2

    truth = _truth()
    rng = np.random.default_rng(5)
    paths, lens_truth = [], truth.lens_only()
    for k in range(4):
        p = truth.params.copy()
        if k:
            p[3:11] = [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-300, 300), rng.uniform(-0.1, 0.1),
                       rng.uniform(-0.1, 0.1), rng.uniform(-200, 200), rng.uniform(-2e-4, 2e-4),
                       rng.uniform(-2e-4, 2e-4)]
        r = render(cc.Calibration(truth.model, p, (W, H)), RenderSpec("lines", (W, H), 40.0, extent=(-5, 5, -4, 4),
                                                                       noise=2, blur=1, supersample=2, seed=k))
        paths.append(tmp_path / f"t{k}.png")
        cv2.imwrite(str(paths[-1]), r.image)
    run = cc.calibrate_images(paths, "lines", spacing=40.0, model="projective+k2", planes="each")
    cal = run.calibration
    assert cal.fit["planes"] == "each" and all("planar" in v for v in cal.fit["views"])
    frame = _frame()
    lens = np.hypot(*(cal.lens_only().distort(frame) - lens_truth.distort(frame)).T)
    one = cc.calibrate_image(paths[0], "lines", spacing=40.0, model="projective+k2").calibration
    lens1 = np.hypot(*(one.lens_only().distort(frame) - lens_truth.distort(frame)).T)
    assert lens.max() < 1.0 and lens1.max() > 10 * lens.max(), (lens.max(), lens1.max())
    assert all(v["rms"] < 0.1 for v in cal.fit["views"]) and run.table3["corrected_max"] < 0.2
    # the report maps the lens-only correction's uncertainty: what serves other scenes
    from compcal_gpu.calibrate import read_image, write_report

    write_report(run, read_image(paths[0]), tmp_path / "rep", device="cpu")
    assert "lens-only (--what lens) correction uncertainty" in (tmp_path / "rep" / "summary.txt").read_text()


def test_lens_from_opencvs_13_left_views_matches_opencvs_own_calibration(shared_data):
    # OpenCV's sample camera: 13 photos of a 9x6 chessboard at other tilts, and the intrinsics OpenCV's
    # calibrateCamera found from them (left_intrinsics.yml). Our lens part from all 13 (planes
    # "each") against OpenCV's distortion of the same undistorted pixels:
    #   cv2.projectPoints([(x - c) / f, 0], 0, 0, K, D)
    import glob

    import cv2

    d = shared_data / "opencv-samples"
    fs = cv2.FileStorage(str(d / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    k, dist = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat().ravel()
    paths = sorted(glob.glob(str(d / "left*.jpg")))
    assert len(paths) == 13
    xs, ys = np.meshgrid(np.linspace(0, 639, 33), np.linspace(0, 479, 25))
    grid = np.column_stack([xs.ravel(), ys.ravel()])
    xn = (grid - k[:2, 2]) / k[0, 0]
    ref, _ = cv2.projectPoints(np.column_stack([xn, np.zeros(len(xn))]).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                               k, dist)
    ref = ref.reshape(-1, 2)
    assert np.hypot(*(ref - grid).T).max() > 40  # a lens worth correcting: up to 52 px at the corners
    run = cc.calibrate_images(paths, "chessboard", grid=(9, 6), model="projective+k2+k3", planes="each")
    lens = run.calibration.lens_only()
    err = np.hypot(*(lens.distort(grid) - ref).T)
    near = np.hypot(*(grid - k[:2, 2]).T) < 200
    assert np.median(err) < 0.4 and err[near].max() < 0.75, (np.median(err), err[near].max())
    co = lens.coefficients
    assert np.hypot(co["xc"] - k[0, 2], co["yc"] - k[1, 2]) < 3.0
    # one photo alone pins the lens down less well
    one = cc.calibrate_image(paths[0], "chessboard", grid=(9, 6), model="projective+k2").calibration.lens_only()
    assert np.median(np.hypot(*(one.distort(grid) - ref).T)) > 2 * np.median(err)


def test_tilted_photos_converge_and_their_lens_uncertainty_is_right():
    # 25 random sets of 5 tilted photos: every joint fit converges to the noise (0.1 px), and the lens
    # part's actual error over the frame, divided by its predicted sigma, is distributed as a Gaussian
    # error's would be (median about 0.7-1.2, 95th percentile about 2-2.5)
    rng = np.random.default_rng(9)
    frame, z = _frame(), []
    for _ in range(25):
        truth, lattice, observed, _ = _tilted_views(rng)
        vf = fit_views(lattice, observed, "projective+k2", origin=ORIGIN, image_size=(W, H), planes="each")
        assert vf.fit.success and vf.fit.rms < 0.2, vf.fit.rms
        cal = cc.Calibration.from_fit(vf.fit, (W, H))
        err = np.hypot(*(cal.lens_only().distort(frame) - truth.lens_only().distort(frame)).T)
        z.append(err / cc.position_sigma(cal, frame, "lens"))
    assert 0.5 < np.median(z) < 1.5 and np.percentile(z, 95) < 3.5, (np.median(z), np.percentile(z, 95))


def test_check_photos_against_a_calibration(tmp_path):
    import cv2

    from compcal_gpu.calibrate import check_image
    from compcal_gpu.views import place_grid

    truth = _truth()
    places = [tuple(ORIGIN), (250, 200), (1030, 200), (250, 760), (1030, 760)]
    paths = _photos(tmp_path, truth, places)
    joint = cc.calibrate_images(paths, "chessboard", model="projective+k2").calibration
    alone = cc.calibrate_image(paths[0], "chessboard", model="projective+k2").calibration
    for p in paths:  # the camera unchanged: every photo of the grid on its plane fits the calibration
        r = check_image(joint, p, "chessboard")
        assert r.within and r.placement.rms < 0.05 and len(r.placement.residuals) == len(r.detection.points)
    # the centre photo's calibration extrapolates: the grid near the corners does not fit it
    assert check_image(alone, paths[0], "chessboard").within
    assert not check_image(alone, paths[1], "chessboard").within
    # another lens (the truth's k doubled): out of tolerance
    other = cc.Calibration(truth.model, truth.params * np.where(np.arange(12) == 0, 2.0, 1.0), (W, H))
    (tmp_path / "o").mkdir()
    moved = _photos(tmp_path / "o", other, [(250, 200)])
    r = check_image(joint, moved[0], "chessboard")
    assert not r.within and r.placement.rms > 1.0
    # a grid on a tilted plane: not the calibration's plane, but the same lens
    tilt = truth.params.copy()
    tilt[[9, 10]] = [2e-4, -1e-4]
    (tmp_path / "t").mkdir()
    tilted = _photos(tmp_path / "t", cc.Calibration(truth.model, tilt, (W, H)), [(300, 300)])
    assert not check_image(joint, tilted[0], "chessboard").within
    assert check_image(joint, tilted[0], "chessboard", planes="each").within
    # refusals
    with pytest.raises(ValueError, match="tolerance must be a positive number of px, got -1"):
        check_image(joint, paths[0], "chessboard", tolerance=-1)
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(paths[0])), (640, 480)))
    with pytest.raises(ValueError, match=r"small.png: 640x480, but the calibration is of 1280x960 photos"):
        check_image(joint, small, "chessboard")
    with pytest.raises(ValueError, match=r"planes must be one of \('same', 'each', 'rigid'\), got 'any'"):
        place_grid(joint, np.zeros((5, 2)), np.zeros((5, 2)), "any")
    with pytest.raises(ValueError, match="too few points: 2 point"):
        place_grid(joint, np.zeros((2, 2)), np.zeros((2, 2)))


def test_compcal_check_exit_codes_and_json(tmp_path, capsys):
    import json

    from compcal_gpu.cli import main

    truth = _truth()
    paths = [str(p) for p in _photos(tmp_path, truth, [tuple(ORIGIN), (250, 200), (1030, 760)])]
    c = tmp_path / "c.json"
    assert main(["calibrate", *paths, "--target", "chessboard", "--model", "projective+k2", "-o", str(c)]) == 0
    capsys.readouterr()
    assert main(["check", "-c", str(c), *paths, "--target", "chessboard"]) == 0
    out = capsys.readouterr().out
    assert out.count("within the tolerance (0.5 px)") == 3
    blank = tmp_path / "blank.png"
    import cv2

    cv2.imwrite(str(blank), np.full((H, W), 200, np.uint8))
    assert main(["check", "-c", str(c), str(blank), paths[1], "--target", "chessboard", "--json"]) == 1
    cap = capsys.readouterr()
    assert cap.err.startswith(f"compcal: error: {blank}: ") and cap.err.count("\n") == 1
    j = json.loads(cap.out)
    assert j["tolerance"] == 0.5 and j["images"][0]["image"] == str(blank) and "error" in j["images"][0]
    assert j["images"][1]["within"] is True and j["images"][1]["points"] > 10
    assert main(["check", "-c", str(c), paths[1], "--target", "chessboard", "--tolerance", "0.0001", "--report",
                 str(tmp_path / "rep")]) == 1
    assert "OUT OF TOLERANCE (rms > 0.0001 px)" in capsys.readouterr().out
    assert cv2.imread(str(tmp_path / "rep" / "p1.check.png")).shape == (H, W, 3)
    assert main(["check", "-c", str(c), paths[1], "--tolerance", "0"]) == 2
    assert "--tolerance must be a positive number of px, got 0.0" in capsys.readouterr().err
    # a folder: its photos (the blank one among them fails, named); not the report folder's pictures
    assert main(["check", "-c", str(c), str(tmp_path), "--target", "chessboard", "--json", "--report",
                 str(tmp_path / "rep")]) == 1
    rows = json.loads(capsys.readouterr().out)["images"]
    assert sorted(os.path.basename(r["image"]) for r in rows) == sorted(["blank.png"] + [os.path.basename(p)
                                                                                         for p in paths])


def _pinhole_views(rng, truth, f, noise=0.1, photos=6):
    """Photos of a 9x7 grid held at random tilts in front of one pinhole camera (focal ``f``,
    principal point the truth's lens centre) with the truth's lens part: each photo's planar part
    ``K [r1 r2 t]`` (grid points at their lattice positions, the camera ``f`` px from the plane)."""
    import cv2

    from compcal_gpu.homography import homography_to_params

    co = truth.coefficients
    k = np.array([[f, 0.0, co["xc"]], [0.0, f, co["yc"]], [0.0, 0.0, 1.0]])
    ii, jj = np.meshgrid(np.arange(-4, 5), np.arange(-3, 4))
    q = np.column_stack([ii.ravel(), jj.ravel()]) * 40.0
    shift = np.array([[1.0, 0.0, -ORIGIN[0]], [0.0, 1.0, -ORIGIN[1]], [0.0, 0.0, 1.0]])  # ideal px -> lattice
    lattice, observed, planars = [], [], []
    while len(lattice) < photos:
        rvec = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)])
        r = cv2.Rodrigues(rvec)[0]
        t = np.array([rng.uniform(-0.3, 0.3) * f, rng.uniform(-0.25, 0.25) * f, f * rng.uniform(0.9, 1.3)])
        planar = homography_to_params(k @ np.column_stack([r[:, 0], r[:, 1], t]) @ shift)
        p = with_planar(truth.model, truth.params, planar)
        o = cc.Calibration(truth.model, p, (W, H)).distort(q + ORIGIN) + rng.normal(0, noise, q.shape)
        seen = (o[:, 0] >= 0) & (o[:, 0] < W) & (o[:, 1] >= 0) & (o[:, 1] < H)
        if seen.sum() < 40:
            continue
        lattice.append(q[seen])
        observed.append(o[seen])
        planars.append(planar)
    return lattice, observed, np.array(planars)


def _decentred_truth():
    m = cc.get_model("projective+k2+k3+p")
    r = 0.5 * np.hypot(W, H)
    return cc.Calibration(m, m.pack({**_truth().coefficients, "xc": 610.0, "yc": 500.0, "k3": -0.01 / r ** 6,
                                     "p1": 0.002 / r, "p2": -0.0015 / r}), (W, H))


def test_rigid_planar_part_and_its_jacobian(rng):
    import cv2

    from compcal_gpu.homography import params_to_homography
    from compcal_gpu.rigid import rigid_planar

    f, c, rvec, t = 900.0, (630.0, 470.0), np.array([0.3, -0.2, 0.1]), np.array([50.0, -30.0, 1000.0])
    slots, jac = rigid_planar(f, c, rvec, t, jac=True)
    # reference: K [r1 r2 t] from cv2.Rodrigues, scaled to a last entry of 1
    r = cv2.Rodrigues(rvec)[0]
    ref = np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]]) @ np.column_stack([r[:, 0], r[:, 1], t])
    np.testing.assert_allclose(params_to_homography(slots), ref / ref[2, 2], rtol=1e-12)
    x = np.concatenate([[f], c, rvec, t])
    num = central_differences(lambda v: rigid_planar(v[0], v[1:3], v[3:6], v[6:9]), x)
    np.testing.assert_allclose(jac, num, rtol=1e-6, atol=1e-9 * np.abs(num).max())


def test_rigid_joint_jacobian_matches_finite_differences(rng):
    from compcal_gpu.rigid import _Rigid

    truth = _decentred_truth()
    lattice, observed, _ = _pinhole_views(rng, truth, 1000.0, photos=3)
    solver = _Rigid(truth.model, lattice, observed, ORIGIN, 300.0)
    lens_n = truth.model.normalize(truth.params, ORIGIN, 300.0)
    x = np.concatenate([lens_n[solver.lens], [3.2], [0.2, -0.1, 0.05, 0.1, -0.2, 3.0] * 3])
    r, jac = solver(x, True)
    # (a step of 1e-4 relative: the tiny normalised k3 and p terms, in which the residual is
    # linear, would otherwise lose the difference to rounding)
    num = central_differences(lambda v: solver(v), x, rel=1e-4)
    np.testing.assert_allclose(jac, num, rtol=1e-5, atol=1e-6 * np.abs(num).max())


def test_photos_of_one_pinhole_camera_pin_the_lens_down(rng):
    truth = _decentred_truth()
    f = 1000.0
    lattice, observed, planars = _pinhole_views(rng, truth, f)
    rigid = fit_views(lattice, observed, truth.model, origin=ORIGIN, image_size=(W, H), planes="rigid")
    assert rigid.fit.success and rigid.planes == "rigid" and rigid.poses.shape == (6, 8)
    assert rigid.fit.rms == pytest.approx(0.1 * np.sqrt(2), rel=0.25)
    assert rigid.focal == pytest.approx(f, rel=0.01)
    assert np.all(np.abs(rigid.poses - planars) <= 0.02 * np.abs(planars).max(axis=0) + 1e-6)  # each photo's plane
    each = fit_views(lattice, observed, truth.model, origin=ORIGIN, image_size=(W, H), planes="each")
    frame = _frame()
    seen = np.vstack(observed)  # the lens part is compared where the photos' points lie
    frame = frame[(frame[:, 0] > seen[:, 0].min()) & (frame[:, 0] < seen[:, 0].max())
                  & (frame[:, 1] > seen[:, 1].min()) & (frame[:, 1] < seen[:, 1].max())]

    def lens_error(vf):
        cal = cc.Calibration.from_fit(vf.fit, (W, H))
        return np.hypot(*(cal.lens_only().distort(frame) - truth.lens_only().distort(frame)).T)

    # each photo's free homography lets the centre and the decentring trade against the tilts: the
    # rigid camera pins them down (this case: 0.71 px at most against 1.31; other seeds 0.37-0.41
    # against 15.8-17.4)
    e_rigid, e_each = lens_error(rigid), lens_error(each)
    assert e_rigid.max() < 1.0 and e_rigid.max() < e_each.max(), (e_rigid.max(), e_each.max())
    co, tc = rigid.fit.coefficients, truth.coefficients
    assert np.hypot(co["xc"] - tc["xc"], co["yc"] - tc["yc"]) < 5.0
    assert np.all(np.isfinite(rigid.fit.covariance)) and rigid.fit.stderr[rigid.fit.model.slots.index("xc")] < 3.0


def test_rigid_check_sees_a_changed_focal_length(rng):
    # photos of the same lens at other tilts: placed in front of the calibration's pinhole camera
    # (planes "rigid": 6 unknowns a photo) they fit as well as with a free plane ("each": 8); a zoomed
    # camera (f 1000 -> 800, the same lens part in px) passes "each" but not "rigid"
    from compcal_gpu.views import place_grid

    truth = _decentred_truth()
    cal = cc.Calibration(truth.model, truth.params, (W, H), None, tuple(ORIGIN), {"focal_px": 1000.0})
    lattice, observed, _ = _pinhole_views(rng, truth, 1000.0, photos=4)
    for q, o in zip(lattice, observed):
        rigid, each = place_grid(cal, q, o, "rigid", focal=1000.0), place_grid(cal, q, o, "each")
        assert rigid.success and rigid.pose.shape == (6,) and rigid.rms < 0.2 and each.rms <= rigid.rms + 1e-9
    zoomed = _pinhole_views(rng, truth, 800.0, photos=4)
    rms = [(place_grid(cal, q, o, "rigid", focal=1000.0).rms, place_grid(cal, q, o, "each").rms)
           for q, o in zip(*zoomed[:2])]
    assert all(e < 0.2 for _, e in rms) and max(r for r, _ in rms) > 1.0, rms
    with pytest.raises(ValueError, match="needs the camera's focal length"):
        place_grid(cal, lattice[0], observed[0], "rigid")


def test_fit_views_focal_is_for_rigid(rng):
    truth = _decentred_truth()
    lattice, observed, _ = _pinhole_views(rng, truth, 1000.0, photos=3)
    with pytest.raises(ValueError, match="focal .* is for planes 'rigid' and must be a positive number of px, got 900"):
        fit_views(lattice, observed, truth.model, origin=ORIGIN, image_size=(W, H), planes="each", focal=900.0)
    with pytest.raises(ValueError, match="got -1"):
        fit_views(lattice, observed, truth.model, origin=ORIGIN, image_size=(W, H), planes="rigid", focal=-1.0)
    held = fit_views(lattice, observed, truth.model, origin=ORIGIN, image_size=(W, H), planes="rigid", focal=1000.0)
    assert held.focal == 1000.0 and held.focal_stderr == 0.0 and held.fit.success


def test_rigid_needs_tilted_photos(rng):
    # grids square to the camera (each photo's plane a similarity of the first's) say nothing of
    # the focal length
    truth = _truth()
    m = truth.model
    flat = cc.Calibration(m, with_planar(m, truth.params, np.zeros(8)), (W, H))
    _, lattice, _, poses = _views(rng)
    observed = [flat.distort(place(q, po, ORIGIN)) + rng.normal(0, 0.1, q.shape) for q, po in zip(lattice, poses)]
    with pytest.raises(ValueError, match="the photos' tilts do not determine the camera's focal length"):
        fit_views(lattice, observed, "projective+k2", origin=ORIGIN, image_size=(W, H), planes="rigid")


def test_rigid_fit_equals_opencvs_calibrate_camera_on_the_same_points(shared_data):
    # OpenCV's 13 left views: our rigid fit against cv2.calibrateCamera (CALIB_FIX_ASPECT_RATIO)
    # given the very points our detector found, the lens's distortion of a 33x25 grid of the frame
    import glob

    import cv2

    paths = sorted(glob.glob(str(shared_data / "opencv-samples" / "left*.jpg")))
    run = cc.calibrate_images(paths, "chessboard", grid=(9, 6), model="projective+k2+k3+p", planes="rigid")
    cal = run.calibration
    assert cal.fit["planes"] == "rigid"
    obj = [np.column_stack([d.indices, np.zeros(len(d.indices))]).astype(np.float32) for _, d, _ in run.views]
    img = [d.points.astype(np.float32) for _, d, _ in run.views]
    # reference: cv2.calibrateCamera(obj, img, (640, 480), None, None, flags=cv2.CALIB_FIX_ASPECT_RATIO)
    rms, k, dist, _, _ = cv2.calibrateCamera(obj, img, (640, 480), None, None, flags=cv2.CALIB_FIX_ASPECT_RATIO)
    assert cal.fit["focal_px"] == pytest.approx(k[0, 0], abs=0.01)
    assert np.hypot(cal.coefficients["xc"] - k[0, 2], cal.coefficients["yc"] - k[1, 2]) < 0.01
    assert cal.fit["rms"] * np.sqrt(2) == pytest.approx(rms * np.sqrt(2), rel=1e-3)
    xs, ys = np.meshgrid(np.linspace(0, 639, 33), np.linspace(0, 479, 25))
    grid = np.column_stack([xs.ravel(), ys.ravel()])
    xn = (grid - k[:2, 2]) / k[0, 0]
    ref, _ = cv2.projectPoints(np.column_stack([xn, np.zeros(len(xn))]).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                               k, dist)
    err = np.hypot(*(cal.lens_only().distort(grid) - ref.reshape(-1, 2)).T)
    assert err.max() < 0.01, err.max()
    # and OpenCV's own file (its detector's points): the centre within 2 px (15 px with planes "each" and p1, p2)
    fs = cv2.FileStorage(str(shared_data / "opencv-samples" / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    k0 = fs.getNode("camera_matrix").mat()
    assert np.hypot(cal.coefficients["xc"] - k0[0, 2], cal.coefficients["yc"] - k0[1, 2]) < 2.0


def test_calibrate_command_with_rigid_planes(tmp_path, capsys, shared_data):
    import glob
    import json

    from compcal_gpu.cli import main

    paths = sorted(glob.glob(str(shared_data / "opencv-samples" / "left*.jpg")))[:6]
    out = tmp_path / "cam.json"
    assert main(["calibrate", *paths, "--target", "chessboard", "--grid", "9x6", "--planes", "rigid", "--model",
                 "projective+k2", "-o", str(out), "--report", str(tmp_path / "report")]) == 0
    text = capsys.readouterr().out
    assert "one pinhole camera (--planes rigid): focal length" in text
    assert "one pinhole camera (--planes rigid): focal length" in (tmp_path / "report" / "summary.txt").read_text()
    fit = json.loads(out.read_text())["fit"]
    assert fit["planes"] == "rigid" and 500 < fit["focal_px"] < 570 and len(fit["views"]) == 6
    assert main(["info", str(out)]) == 0 and "focal length" in capsys.readouterr().out


def test_synth_tilted_photos_give_back_their_camera(tmp_path, capsys):
    # `compcal synth --tilt` renders a chessboard turned in front of a pinhole camera (focal 700 px):
    # calibrate --planes rigid finds that camera from four such photos
    import json

    from compcal_gpu.cli import main

    paths = []
    for i, tilt in enumerate(("0,0", "22,0", "0,22", "-16,-16,8")):
        out = tmp_path / f"t{i}.png"
        assert main(["synth", str(out), "--target", "chessboard", "--size", "640x480", "--model", "projective+k2",
                     f"--tilt={tilt}", "--focal", "700", "--spacing", "30", "--cells", "5", "--noise", "1"]) == 0
        paths.append(str(out))
    truth = json.loads((tmp_path / "t0.truth.json").read_text())["calibration"]["coefficients"]
    cal = tmp_path / "cam.json"
    assert main(["calibrate", *paths, "--target", "chessboard", "--planes", "rigid", "--model", "projective+k2", "-o",
                 str(cal)]) == 0
    fit = json.loads(cal.read_text())["fit"]
    co = json.loads(cal.read_text())["coefficients"]
    assert fit["focal_px"] == pytest.approx(700.0, rel=0.01)
    assert np.hypot(co["xc"] - truth["xc"], co["yc"] - truth["yc"]) < 3.0
    # each grid's tilt from square to the camera: the angle of the rendered turn's plane normal
    import cv2

    want = [np.degrees(np.arccos(abs(cv2.Rodrigues(np.radians([float(v) for v in t.split(",")] + [0.0] * (3 - len(
        t.split(",")))).reshape(3, 1))[0][2, 2]))) for t in ("0,0", "22,0", "0,22", "-16,-16,8")]
    np.testing.assert_allclose([v["tilt_deg"] for v in fit["views"]], want, atol=1.0)
    assert "the grids tilted" in capsys.readouterr().out
    # the folder of the photos (its truth files are no images) gives the same calibration, its report
    # folder inside it left out (an earlier run's pictures are no photos of the grid)
    by_folder = tmp_path / "folder.json"
    (tmp_path / "rep").mkdir()
    cv2.imwrite(str(tmp_path / "rep" / "detected.png"), np.zeros((480, 640), np.uint8))
    assert main(["calibrate", str(tmp_path), "--target", "chessboard", "--planes", "rigid", "--model",
                 "projective+k2", "-o", str(by_folder), "--report", str(tmp_path / "rep")]) == 0
    assert json.loads(by_folder.read_text())["fit"]["focal_px"] == pytest.approx(fit["focal_px"], rel=1e-9)
    (tmp_path / "empty").mkdir()
    capsys.readouterr()
    assert main(["calibrate", str(tmp_path / "empty"), "-o", str(tmp_path / "e.json")]) == 2
    assert "a folder with no image files" in capsys.readouterr().err
    capsys.readouterr()
    for bad, msg in (("--tilt=1", "--tilt must be RX,RY[,RZ] in degrees"), ("--tilt=85,0", "below 80")):
        assert main(["synth", str(tmp_path / "x.png"), bad]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_calibrate_leaves_out_photos_that_fail_and_exits_1(tmp_path, capsys):
    # several photos: one that is no image and one without a grid are named and left out, the rest
    # fitted and written, exit 1 (some inputs failed); with fewer than two left, nothing is written
    import json

    import cv2

    from compcal_gpu.cli import main

    good = []
    for i, tilt in enumerate(("0,0", "20,0", "0,-20")):
        out = tmp_path / f"t{i}.png"
        assert main(["synth", str(out), "--target", "chessboard", "--size", "480x360", f"--tilt={tilt}",
                     "--focal", "500", "--spacing", "24", "--cells", "5"]) == 0
        good.append(str(out))
    junk, blank = tmp_path / "junk.png", tmp_path / "blank.png"
    junk.write_bytes(b"not an image")
    cv2.imwrite(str(blank), np.full((360, 480), 200, np.uint8))
    cal = tmp_path / "c.json"
    capsys.readouterr()
    assert main(["calibrate", str(junk), good[0], str(blank), good[1], good[2], "--target", "chessboard",
                 "--planes", "each", "-o", str(cal), "--report", str(tmp_path / "rep")]) == 1
    err = capsys.readouterr().err
    assert f"left out: {junk}" in err and f"left out: {blank}" in err and "2 of 5 photos left out" in err
    views = json.loads(cal.read_text())["fit"]["views"]
    assert [v["name"] for v in views] == ["t0.png", "t1.png", "t2.png"]
    assert (tmp_path / "rep" / "coverage.png").exists()
    cal2 = tmp_path / "c2.json"
    assert main(["calibrate", str(junk), good[0], str(blank), "--target", "chessboard", "--planes", "each",
                 "-o", str(cal2)]) == 2
    assert "1 of 3 photos could be used" in capsys.readouterr().err and not cal2.exists()


def test_rigid_warns_where_the_tilts_barely_fix_the_focal_length(tmp_path, capsys):
    # three photos turned 1.5 degrees at most: the fit's f has a standard error of several per cent,
    # said in a warning with the tilts; the truth lies within a few of those errors
    import json

    from compcal_gpu.cli import main

    paths = []
    for i, tilt in enumerate(("0,0", "1.5,0", "0,1.5")):
        out = tmp_path / f"s{i}.png"
        assert main(["synth", str(out), "--target", "chessboard", "--size", "480x360", "--model", "projective+k2",
                     f"--tilt={tilt}", "--focal", "500", "--spacing", "24", "--cells", "5", "--noise", "4",
                     "--blur", "1"]) == 0
        paths.append(str(out))
    cal = tmp_path / "c.json"
    capsys.readouterr()
    assert main(["calibrate", *paths, "--target", "chessboard", "--planes", "rigid", "--model", "projective+k2",
                 "-o", str(cal)]) == 0
    out = capsys.readouterr()
    fit = json.loads(cal.read_text())["fit"]
    assert fit["focal_stderr_px"] > 0.01 * fit["focal_px"]
    assert abs(fit["focal_px"] - 500.0) < 4 * fit["focal_stderr_px"]
    assert "the focal length is uncertain by" in out.err and "tilted 0." in out.out
    assert max(v["tilt_deg"] for v in fit["views"]) < 2.0
    # the focal length known (--focal): held, no warning, the lens part as good as with f fitted
    held = tmp_path / "held.json"
    assert main(["calibrate", *paths, "--target", "chessboard", "--planes", "rigid", "--model", "projective+k2",
                 "--focal", "500", "-o", str(held)]) == 0
    out = capsys.readouterr()
    h = json.loads(held.read_text())
    assert h["fit"]["focal_px"] == 500.0 and h["fit"]["focal_stderr_px"] == 0.0
    assert "(--focal, held)" in out.out and "the focal length is uncertain" not in out.err
    truth = json.loads((tmp_path / "s0.truth.json").read_text())["calibration"]["coefficients"]
    assert np.hypot(h["coefficients"]["xc"] - truth["xc"], h["coefficients"]["yc"] - truth["yc"]) < 3.0
    assert main(["calibrate", *paths, "--target", "chessboard", "--planes", "each", "--focal", "500", "-o",
                 str(tmp_path / "x.json")]) == 2
    assert "--focal (the camera's known focal length, px) is for --planes rigid" in capsys.readouterr().err

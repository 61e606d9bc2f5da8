"""Importing OpenCV's camera (K, distortion) as a calibration, against OpenCV's own maps."""
import json

import cv2
import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.cli import main
from compcal_gpu.inverse import has_image
from compcal_gpu.opencv_model import from_opencv, opencv_deviation, read_opencv_file
from test_correct import smooth_image


def opencv_maps(k, d, p, size):
    # reference: cv2.initUndistortRectifyMap(K, D, None, P, size, cv2.CV_32FC1)
    return cv2.initUndistortRectifyMap(k, np.asarray(d, dtype=np.float64), None, p, size, cv2.CV_32FC1)


def ours_against_maps(cal, mx, my):
    """Largest distance between our input positions and OpenCV's map where it lands in the photo
    (and our model has an image: OpenCV's map goes on beyond a lens's fold, showing the photo
    mirrored, where the correction fills), and the number of such pixels."""
    h, w = mx.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1) & imaged(cal, w, h)
    ours = cal.distort(np.column_stack([xs[inside], ys[inside]]))
    return float(np.hypot(ours[:, 0] - mx[inside], ours[:, 1] - my[inside]).max()), int(inside.sum())


def imaged(cal, w, h):
    """(h, w) bool: output pixels where the model has an image (before its fold)."""
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return has_image(cal.model, cal.params, np.column_stack([xs.ravel(), ys.ravel()])).reshape(h, w)


CAMERAS = [("left_intrinsics.yml", None), ("intrinsics.yml", 1), ("intrinsics.yml", 2)]


@pytest.mark.parametrize("name, camera", CAMERAS)
@pytest.mark.parametrize("alpha", [None, 1.0])
def test_opencv_sample_cameras_correct_like_opencvs_undistortion(name, camera, alpha, shared_data):
    path = shared_data / "opencv-samples" / name
    k, d, size = read_opencv_file(path, camera)
    size = size or (640, 480)
    p = k if alpha is None else cv2.getOptimalNewCameraMatrix(k, d, size, alpha)[0]
    cal = from_opencv(k, d, size, None if alpha is None else p, source_path=path)
    assert cal.model.name == ("projective+k2+k3+p" if name == "left_intrinsics.yml" else "projective+k2")
    mx, my = opencv_maps(k, d, p, size)
    dmax, n = ours_against_maps(cal, mx, my)
    assert n > 0.5 * size[0] * size[1]
    assert dmax < 1e-3  # OpenCV's float32 maps: about 3e-5 px apart
    assert cal.fit["opencv"]["max_deviation_px"] < 1e-3 and cal.source["name"] == name
    # the distortion is real: up to tens of pixels from the identity
    xs, ys = np.meshgrid(np.arange(size[0]), np.arange(size[1]))
    assert np.hypot(mx - xs, my - ys).max() > 10
    # the correction itself, against cv2.remap with OpenCV's maps, on a smooth picture
    img = smooth_image(np.random.default_rng(0), size[1], size[0], 3, np.uint8)
    ref = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    out = cc.correct(img, cal, device="cpu")
    interior = (mx > 1) & (mx < size[0] - 2) & (my > 1) & (my < size[1] - 2) & imaged(cal, *size)
    assert np.abs(out.astype(int) - ref.astype(int))[interior].max() <= 1


def test_tangential_terms_and_a_new_camera_matrix_on_a_synthetic_camera(rng):
    w, h = 320, 240
    k = np.array([[300.0, 0, 165.0], [0, 300.0, 118.0], [0, 0, 1]])
    d = np.array([-0.21, 0.05, 0.004, -0.003, -0.01])
    p = np.array([[250.0, 0, 150.0], [0, 250.0, 125.0], [0, 0, 1]])
    cal = from_opencv(k, d, (w, h), p)
    assert cal.model.name == "projective+k2+k3+p"
    assert ours_against_maps(cal, *opencv_maps(k, d, p, (w, h)))[0] < 1e-3
    # and OpenCV's own point functions: cv2.projectPoints of P^-1 x' with (K, D) is our distort(x')
    pts = rng.uniform([0, 0], [w - 1, h - 1], (200, 2))
    n = (np.linalg.inv(p) @ np.column_stack([pts, np.ones(len(pts))]).T).T
    ref, _ = cv2.projectPoints(n.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, d)
    np.testing.assert_allclose(cal.distort(pts), ref[:, 0], atol=1e-9)
    # the longer vectors are taken where their extra terms are zero
    cal8 = from_opencv(k, np.concatenate([d, np.zeros(3)]), (w, h), p)
    np.testing.assert_array_equal(cal8.params, cal.params)


def test_non_square_pixels_are_measured_and_refused_beyond_the_tolerance():
    w, h = 320, 240
    d = np.array([-0.25, 0.06, 0.0, 0.0])
    k = np.array([[300.0, 0, 160.0], [0, 300.0 / 1.02, 120.0], [0, 0, 1]])
    with pytest.raises(ValueError, match=r"fx/fy = 1.02, skew 0\) differs from model projective\+k2 by up to "
                                         r"0\.\d+ px over the 320x240 frame .*above the tolerance 0.1 px"):
        from_opencv(k, d, (w, h))
    cal = from_opencv(k, d, (w, h), tolerance=1.0)
    dmax, _ = ours_against_maps(cal, *opencv_maps(k, d, k, (w, h)))
    assert 0.1 < dmax < 0.5  # OpenCV's lens acts on an ellipse 2 % out of round, ours on a circle
    assert cal.fit["opencv"]["max_deviation_px"] == pytest.approx(dmax, rel=1e-3)
    assert opencv_deviation(cal, k, d)[0] == pytest.approx(dmax, rel=1e-3)


@pytest.mark.parametrize("kw, pattern", [
    ({"camera_matrix": np.eye(2)}, r"camera_matrix must be a finite 3x3 matrix, got shape \(2, 2\)"),
    ({"camera_matrix": [[300, 0, 160], [0, -300, 120], [0, 0, 1]]}, "camera_matrix must be a camera matrix"),
    ({"camera_matrix": [[300, 0, 160], [0, 300, 120], [0, 0, 2]]}, "camera_matrix must be a camera matrix"),
    ({"dist_coeffs": [0.1, 0.0, 0.0]}, "dist_coeffs must be 4, 5, 8, 12, 14 finite numbers .*got 3"),
    ({"dist_coeffs": [0.1, np.nan, 0.0, 0.0]}, "dist_coeffs must be .* finite numbers"),
    ({"dist_coeffs": [0.1, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0]}, r"terms this model lacks .*: k4=0.2"),
    ({"dist_coeffs": [0.1] + [0.0] * 12 + [0.01]}, "tauy=0.01"),
    ({"size": (0, 240)}, "size must be positive, got 0x240"),
    ({"size": 320}, r"size must be \(width, height\), got 320"),
    ({"tolerance": 0.0}, "tolerance must be a positive number of pixels, got 0.0"),
    ({"new_camera_matrix": np.ones((3, 3))}, "new_camera_matrix must be a camera matrix"),
])
def test_from_opencv_rejects_bad_arguments(kw, pattern):
    args = {"camera_matrix": [[300, 0, 160], [0, 300, 120], [0, 0, 1]], "dist_coeffs": [-0.2, 0.05, 0, 0],
            "size": (320, 240), **kw}
    with pytest.raises(ValueError, match=pattern):
        from_opencv(**args)


def test_import_opencv_command(tmp_path, capsys, shared_data):
    src = shared_data / "opencv-samples" / "left_intrinsics.yml"
    out = tmp_path / "cam.json"
    assert main(["import-opencv", str(src), "-o", str(out)]) == 0
    line = capsys.readouterr().out
    assert "model projective+k2+k3+p, within" in line and "640x480" in line
    cal = cc.Calibration.load(out)
    assert cal.size == (640, 480) and json.loads(out.read_text())["fit"]["opencv"]["dist_coeffs"][0] < -0.2
    k, d, _ = read_opencv_file(src)
    assert ours_against_maps(cal, *opencv_maps(k, d, k, (640, 480)))[0] < 1e-3
    # a stereo file's second camera, whose file has no image size
    stereo = shared_data / "opencv-samples" / "intrinsics.yml"
    assert main(["import-opencv", str(stereo), "-o", str(tmp_path / "r.json"), "--camera", "2"]) == 2
    assert "no image_width / image_height in it: give --size" in capsys.readouterr().err
    assert main(["import-opencv", str(stereo), "-o", str(tmp_path / "r.json"), "--camera", "2", "--size",
                 "640x480", "--alpha", "0"]) == 0
    capsys.readouterr()
    k2, d2, _ = read_opencv_file(stereo, 2)
    p2 = cv2.getOptimalNewCameraMatrix(k2, d2, (640, 480), 0.0)[0]
    assert ours_against_maps(cc.Calibration.load(tmp_path / "r.json"), *opencv_maps(k2, d2, p2, (640, 480)))[0] < 1e-3


def test_check_rigid_under_an_imported_camera(tmp_path, capsys, shared_data):
    # OpenCV's left camera imported (it knows its focal length): its own photos posed in front of it fit
    # as a sharp chessboard does; a calibration that knows no focal length is refused up front (exit 2)
    d = shared_data / "opencv-samples"
    cam = tmp_path / "cam.json"
    assert main(["import-opencv", str(d / "left_intrinsics.yml"), "-o", str(cam)]) == 0
    capsys.readouterr()
    photos = [str(d / f"left0{i}.jpg") for i in (1, 2, 3)]
    assert main(["check", "-c", str(cam), "--target", "chessboard", "--grid", "9x6", "--planes", "rigid", "--json",
                 *photos]) == 0
    rows = json.loads(capsys.readouterr().out)["images"]
    assert all(r["within"] and r["rms"] < 0.25 for r in rows), rows
    plain = tmp_path / "plain.json"
    cal = cc.Calibration.load(cam)
    cc.Calibration(cal.model, cal.params, cal.size).save(plain)
    assert main(["check", "-c", str(plain), "--target", "chessboard", "--grid", "9x6", "--planes", "rigid",
                 photos[0]]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(plain) in err and "focal length" in err


def test_import_opencv_refusals_are_one_line_and_write_nothing(tmp_path, capsys, shared_data):
    src = shared_data / "opencv-samples" / "left_intrinsics.yml"
    out = tmp_path / "cam.json"
    bad = tmp_path / "bad.yml"
    bad.write_text("foo: [1\n")
    empty = tmp_path / "empty.yml"
    empty.write_text("%YAML:1.0\nfoo: 1\n")
    nan = tmp_path / "nan.yml"
    fs = cv2.FileStorage(str(nan), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[-0.2, np.nan, 0, 0]]))
    fs.release()
    photo = shared_data / "opencv-samples" / "left01.jpg"
    for args, msg in (([str(tmp_path / "none.yml")], "none.yml: no such file"),
                      ([str(photo)], "left01.jpg: not an OpenCV FileStorage file"),
                      ([str(bad)], "bad.yml: not an OpenCV FileStorage file"),
                      ([str(empty)], "empty.yml: no camera matrix and distortion in it"),
                      ([str(nan)], "nan.yml: dist_coeffs must be 4, 5, 8, 12, 14 finite numbers"),
                      ([str(src), "--alpha", "2"], "--alpha must lie in [0, 1], got 2"),
                      ([str(src), "--tolerance", "-1"], "tolerance must be a positive number of pixels")):
        assert main(["import-opencv", *args, "-o", str(out)]) == 2
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1, err
        assert not out.exists()
    out.write_text("{}")
    assert main(["import-opencv", str(src), "-o", str(out)]) == 2
    assert "exists already; pass --overwrite" in capsys.readouterr().err and out.read_text() == "{}"


def test_info_of_an_import_and_a_closed_stdout(tmp_path, shared_data):
    # `compcal info CALIB --json | head`: a reader that stops early ends the command quietly (exit
    # 128 + SIGPIPE, nothing on stderr), not with an error line or a traceback
    import os
    import signal
    import subprocess
    import sys
    import tempfile

    out = tmp_path / "cam.json"
    assert main(["import-opencv", str(shared_data / "opencv-samples" / "left_intrinsics.yml"), "-o", str(out)]) == 0
    p = subprocess.run([sys.executable, "-m", "compcal_gpu.cli", "info", str(out)], capture_output=True, text=True,
                       cwd=tempfile.gettempdir())
    assert p.returncode == 0 and "imported from OpenCV's camera (compcal import-opencv): within" in p.stdout
    r, w = os.pipe()
    os.close(r)
    try:
        p = subprocess.run([sys.executable, "-m", "compcal_gpu.cli", "info", str(out), "--json"], stdout=w,
                           stderr=subprocess.PIPE, text=True, cwd=tempfile.gettempdir())
    finally:
        os.close(w)
    assert p.returncode == 128 + signal.SIGPIPE and p.stderr == "", p.stderr



@pytest.mark.parametrize("focal", [None, 350.0])
def test_export_gives_opencvs_camera_for_the_lens_only_correction(focal, rng):
    # a fitted-like calibration with a perspective and OpenCV's five lens terms: OpenCV's undistortion
    # with the exported (K, D) is our lens-only correction, whatever the focal length
    from compcal_gpu.opencv_model import to_opencv
    from compcal_gpu.synthetic import camera_distortion

    w, h = 320, 240
    m = cc.get_model("projective+k2+k3+p")
    cal = cc.Calibration(m, camera_distortion(m, w, h), (w, h))
    k, d = to_opencv(cal, focal)
    assert k[0, 0] == (focal or 0.5 * np.hypot(w, h)) and k[0, 2] == cal.coefficients["xc"]
    mx, my = opencv_maps(k, d, k, (w, h))
    dmax, n = ours_against_maps(cal.lens_only(), mx, my)
    assert n > 0.9 * w * h and dmax < 1e-3
    # and an imported camera goes back out as it came in
    k0 = np.array([[300.0, 0, 165.0], [0, 300.0, 118.0], [0, 0, 1]])
    d0 = np.array([-0.21, 0.05, 0.004, -0.003, -0.01])
    k1, d1 = to_opencv(from_opencv(k0, d0, (w, h)))
    np.testing.assert_allclose(k1, k0, rtol=1e-12)
    np.testing.assert_allclose(d1, d0, rtol=1e-10)


def test_export_opencv_command(tmp_path, capsys):
    from compcal_gpu.synthetic import camera_distortion

    m = cc.get_model("projective+k2")
    cal = cc.Calibration(m, camera_distortion(m, 320, 240), (320, 240))
    src = tmp_path / "cal.json"
    cal.save(src)
    for ext in (".yml", ".xml", ".json"):
        out = tmp_path / f"cam{ext}"
        assert main(["export-opencv", str(src), "-o", str(out), "--focal", "400"]) == 0
        line = capsys.readouterr().out
        assert "f = 400 px (--focal)" in line and "the planar part (perspective) is not an OpenCV camera" in line
        k, d, size = read_opencv_file(out)
        assert size == (320, 240) and k[0, 0] == 400.0 and d.shape == (5,)
        assert ours_against_maps(cal.lens_only(), *opencv_maps(k, d, k, size))[0] < 1e-3
    # refusals: one line, exit 2, nothing written
    paper = cc.Calibration("paper", cc.get_model("paper").pack(cc.PAPER_TRUE), (320, 240))
    paper.save(tmp_path / "paper.json")
    for args, msg in (([str(src), "-o", str(tmp_path / "c.txt")], "an OpenCV file must end .yml, .yaml, .xml, .json (or mrcal"),
                      ([str(src), "-o", str(tmp_path / "c.yml"), "--focal", "-3"], "focal must be a positive number"),
                      ([str(tmp_path / "paper.json"), "-o", str(tmp_path / "c.yml")], "is not OpenCV's camera"),
                      ([str(src), "-o", str(tmp_path / "cam.yml")], "exists already; pass --overwrite")):
        before = sorted(p.name for p in tmp_path.iterdir())
        assert main(["export-opencv", *args]) == 2
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1, err
        assert sorted(p.name for p in tmp_path.iterdir()) == before


MRCAL_TEXT = """# generated on 2026-12-18 with mrcal-calibrate-cameras (hand-written here in its layout)
{
    'lensmodel':  'LENSMODEL_OPENCV8',
    # intrinsics are fx,fy,cx,cy,distortion0,distortion1,....
    'intrinsics': [ 535.9, 535.9, 342.3, 235.6, -0.2664, -0.0386, 0.00178, -0.00028, 0.2384, 0.0, 0.0, 0.0,],
    'extrinsics': [ 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,],
    'imagersize': [ 640, 480 ],
    'optimization_inputs': b'AAAA',
}
"""


def test_mrcal_cameramodel_import_and_export(tmp_path, capsys):
    # mrcal's LENSMODEL_OPENCV8 is OpenCV's formula: the import corrects like OpenCV's own map of the
    # same K and D, and an export to .cameramodel reads back as that camera
    src = tmp_path / "cam.cameramodel"
    src.write_text(MRCAL_TEXT)
    out = tmp_path / "cam.json"
    assert main(["import-opencv", str(src), "-o", str(out)]) == 0
    assert "projective+k2+k3+p" in capsys.readouterr().out
    k = np.array([[535.9, 0, 342.3], [0, 535.9, 235.6], [0, 0, 1.0]])
    d = np.array([-0.2664, -0.0386, 0.00178, -0.00028, 0.2384])
    cal = cc.Calibration.load(out)
    assert ours_against_maps(cal, *opencv_maps(k, d, k, (640, 480)))[0] < 1e-3
    back = tmp_path / "back.cameramodel"
    assert main(["export-opencv", str(out), "-o", str(back)]) == 0
    capsys.readouterr()
    import ast

    m = ast.literal_eval(back.read_text())
    assert m["lensmodel"] == "LENSMODEL_OPENCV5" and m["imagersize"] == [640, 480]
    np.testing.assert_allclose(m["intrinsics"], [535.9, 535.9, 342.3, 235.6, *d], rtol=1e-9, atol=1e-12)
    k2, d2, size = read_opencv_file(back)
    np.testing.assert_allclose(k2, k, rtol=1e-9)
    np.testing.assert_allclose(d2, d, atol=1e-12)
    assert size == (640, 480)


@pytest.mark.parametrize("text, message", [
    ("{'lensmodel': 'LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=100', 'intrinsics': [1, 2],"
     " 'imagersize': [640, 480]}", "is not one of OpenCV's"),
    ("{'lensmodel': 'LENSMODEL_OPENCV4', 'intrinsics': [500, 500, 320], 'imagersize': [640, 480]}",
     "needs 8 finite intrinsics, got 3"),
    ("{'lensmodel': 'LENSMODEL_OPENCV8', 'intrinsics': [500, 500, 320, 240, -0.2, 0, 0, 0, 0, 0.1, 0, 0],"
     " 'imagersize': [640, 480]}", "rational, thin prism or tilt"),
    ("__import__('os').system('true')", "not an mrcal .cameramodel file"),
    ("[1, 2, 3]", "not a dict"),
    ("{'lensmodel': 'LENSMODEL_PINHOLE', 'intrinsics': [500, 500, 320, 240], 'imagersize': [640]}",
     "'imagersize' must be [width, height]"),
])
def test_mrcal_cameramodel_refusals(tmp_path, capsys, text, message):
    src = tmp_path / "bad.cameramodel"
    src.write_text(text)
    assert main(["import-opencv", str(src), "-o", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(src) in err and message in err
    assert not (tmp_path / "c.json").exists()


ROS_TEXT = """image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [535.9, 0, 342.3, 0, 535.9, 235.6, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.2664, -0.0386, 0.00178, -0.00028, 0.2384]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
"""


def test_ros_camera_info_import(tmp_path, capsys):
    # ROS's camera_info YAML (camera_calibration_parsers' layout): matrices as rows, cols, data
    src = tmp_path / "cam.yaml"
    src.write_text(ROS_TEXT)
    out = tmp_path / "cam.json"
    assert main(["import-opencv", str(src), "-o", str(out)]) == 0
    capsys.readouterr()
    k = np.array([[535.9, 0, 342.3], [0, 535.9, 235.6], [0, 0, 1.0]])
    d = np.array([-0.2664, -0.0386, 0.00178, -0.00028, 0.2384])
    assert ours_against_maps(cc.Calibration.load(out), *opencv_maps(k, d, k, (640, 480)))[0] < 1e-3
    for text, message in ((ROS_TEXT.replace("plumb_bob", "equidistant"), "a fisheye (equidistant) camera"),
                          (ROS_TEXT.replace("data: [535.9, 0, 342.3, 0, 535.9, 235.6, 0, 0, 1]", "data: [a, b]"),
                           "is not a matrix"),
                          ("camera_matrix: 3\ndistortion_coefficients: x\n", "is not a matrix")):
        src.write_text(text)
        assert main(["import-opencv", str(src), "-o", str(tmp_path / "x.json")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(src) in err and message in err, err
    assert not (tmp_path / "x.json").exists()
    # and back out as ROS's layout, read again (by OpenCV's FileStorage) as the same camera
    back = tmp_path / "back.yaml"
    assert main(["export-opencv", str(out), "-o", str(back), "--ros"]) == 0
    text = back.read_text()
    assert "distortion_model: plumb_bob" in text and "projection_matrix:\n  rows: 3\n  cols: 4" in text
    k2, d2, size = read_opencv_file(back)
    np.testing.assert_allclose(k2, k, rtol=1e-9)
    np.testing.assert_allclose(d2, d, atol=1e-12)
    assert size == (640, 480)
    capsys.readouterr()
    assert main(["export-opencv", str(out), "-o", str(tmp_path / "r.xml"), "--ros"]) == 2
    assert "--ros writes YAML" in capsys.readouterr().err and not (tmp_path / "r.xml").exists()


def test_mrcal_cameramodel_has_one_camera(tmp_path, capsys):
    src = tmp_path / "cam.cameramodel"
    src.write_text(MRCAL_TEXT)
    assert main(["import-opencv", str(src), "--camera", "2", "-o", str(tmp_path / "c.json")]) == 2
    assert "holds one camera" in capsys.readouterr().err
    from compcal_gpu.mrcal_model import write_cameramodel

    with pytest.raises(ValueError, match="must end .cameramodel"):
        write_cameramodel(tmp_path / "x.txt", np.eye(3), np.zeros(5), (640, 480))

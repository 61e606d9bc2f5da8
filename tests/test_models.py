import cv2
import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.models import MODELS, SLOT_ORDER

from conftest import random_params

ALL = sorted(MODELS)


def _step(name, value):
    # central-difference steps matched to each slot's scale
    return {"k": 1e-12, "k2": 1e-18, "k3": 1e-24, "c1": 1e-9, "c2": 1e-9}.get(name, 1e-6 * max(1.0, abs(value)))


@pytest.mark.parametrize("name", ALL)
def test_parameter_jacobian_matches_central_differences(name, rng):
    m = MODELS[name]
    for _ in range(5):
        th = random_params(rng, m)
        pts = rng.uniform(0, 600, (40, 2))
        _, jp, _ = m.forward(th, pts, jac=True)
        assert jp.shape == (40, 2, m.n_params)
        for j, slot in enumerate(m.slots):
            e = np.zeros(m.n_params)
            e[j] = _step(slot, th[j])
            fd = (m.forward(th + e, pts) - m.forward(th - e, pts)) / (2 * e[j])
            scale = np.abs(fd).max() + 1e-30
            assert np.abs(fd - jp[:, :, j]).max() <= 1e-6 * scale, slot


@pytest.mark.parametrize("name", ALL)
def test_point_jacobian_matches_central_differences(name, rng):
    m = MODELS[name]
    th = random_params(rng, m)
    pts = rng.uniform(0, 600, (40, 2))
    _, _, jx = m.forward(th, pts, jac=True)
    for j in range(2):
        e = np.zeros(2)
        e[j] = 1e-4
        fd = (m.forward(th, pts + e) - m.forward(th, pts - e)) / 2e-4
        np.testing.assert_allclose(jx[:, :, j], fd, atol=1e-7)


@pytest.mark.parametrize("name", ALL)
def test_residual_jacobian_layout(name, rng):
    m = MODELS[name]
    th = random_params(rng, m)
    ideal = rng.uniform(0, 600, (7, 2))
    obs = rng.uniform(0, 600, (7, 2))
    r, j = m.residual_jacobian(th, ideal, obs)
    np.testing.assert_allclose(r, (m.forward(th, ideal) - obs).reshape(-1))
    np.testing.assert_allclose(j, m.forward(th, ideal, jac=True)[1].reshape(14, m.n_params))


@pytest.mark.parametrize("name", ALL)
def test_identity_parameters_map_points_to_themselves(name, rng):
    m = MODELS[name]
    pts = rng.uniform(-100, 700, (30, 2))
    np.testing.assert_array_equal(m.forward(m.identity((123.0, 456.0)), pts), pts)


@pytest.mark.parametrize("name", ALL)
def test_normalisation_is_an_exact_conjugation(name, rng):
    m = MODELS[name]
    th = random_params(rng, m)
    c0, s = np.array([310.0, 280.0]), 173.0
    tn = m.normalize(th, c0, s)
    pts = rng.uniform(0, 600, (50, 2))
    np.testing.assert_allclose(m.forward(tn, (pts - c0) / s) * s + c0, m.forward(th, pts), atol=1e-9)
    np.testing.assert_allclose(m.denormalize(tn, c0, s), th, rtol=1e-12, atol=1e-15)


def test_projective_planar_part_matches_opencv_perspective_transform(rng):
    m = MODELS["projective"]
    th = random_params(rng, m)
    th[0] = 0.0  # no radial term
    c = m.unpack(th)
    h = np.array([[1 + c["a1"], c["a2"], c["a3"]], [c["b1"], 1 + c["b2"], c["b3"]], [c["c1"], c["c2"], 1.0]])
    pts = rng.uniform(0, 600, (100, 2))
    # reference: cv2.perspectiveTransform(pts[None], h)
    ref = cv2.perspectiveTransform(pts[None].astype(np.float64), h)[0]
    np.testing.assert_allclose(m.forward(th, pts), ref, rtol=0, atol=1e-9)


def test_radial_part_matches_opencv_project_points(rng):
    # Our d = p + k (p - c) |p - c|^2 is OpenCV's k1 model with focal f: k1 = k f^2.
    m = MODELS["radial"]
    k, xc, yc, f = -8e-7, 310.0, 290.0, 400.0
    pts = rng.uniform(0, 600, (100, 2))
    obj = np.column_stack([(pts - [xc, yc]) / f, np.ones(len(pts))])
    cam = np.array([[f, 0, xc], [0, f, yc], [0, 0, 1.0]])
    # reference: cv2.projectPoints(obj, rvec=0, tvec=0, cam, [k1, 0, 0, 0, 0])
    ref, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), cam, np.array([k * f * f, 0, 0, 0, 0.0]))
    np.testing.assert_allclose(m.forward(m.pack({"k": k, "xc": xc, "yc": yc}), pts), ref[:, 0], atol=1e-9)


def test_k2_radial_part_matches_opencv_project_points(rng):
    # d = p + (k r2 + k2 r2^2) (p - c) is OpenCV's k1, k2 model with focal f: k1 = k f^2, k2' = k2 f^4
    m = MODELS["radial+k2"]
    k, k2, xc, yc, f = -8e-7, 3e-12, 310.0, 290.0, 400.0
    pts = rng.uniform(0, 600, (100, 2))
    obj = np.column_stack([(pts - [xc, yc]) / f, np.ones(len(pts))])
    cam = np.array([[f, 0, xc], [0, f, yc], [0, 0, 1.0]])
    # reference: cv2.projectPoints(obj, rvec=0, tvec=0, cam, [k1, k2, 0, 0, 0])
    ref, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), cam, np.array([k * f ** 2, k2 * f ** 4, 0, 0, 0.0]))
    np.testing.assert_allclose(m.forward(m.pack({"k": k, "k2": k2, "xc": xc, "yc": yc}), pts), ref[:, 0], atol=1e-9)


def test_k3_radial_part_matches_opencv_project_points(rng):
    # OpenCV's k1, k2, k3 with focal f: k1 = k f^2, k2' = k2 f^4, k3' = k3 f^6
    m = MODELS["radial+k2+k3"]
    k, k2, k3, xc, yc, f = -8e-7, 3e-12, -4e-18, 310.0, 290.0, 400.0
    pts = rng.uniform(0, 600, (100, 2))
    obj = np.column_stack([(pts - [xc, yc]) / f, np.ones(len(pts))])
    cam = np.array([[f, 0, xc], [0, f, yc], [0, 0, 1.0]])
    # reference: cv2.projectPoints(obj, rvec=0, tvec=0, cam, [k1, k2, 0, 0, k3])
    ref, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), cam,
                               np.array([k * f ** 2, k2 * f ** 4, 0, 0, k3 * f ** 6]))
    got = m.forward(m.pack({"k": k, "k2": k2, "k3": k3, "xc": xc, "yc": yc}), pts)
    np.testing.assert_allclose(got, ref[:, 0], atol=1e-9)


def test_tangential_lens_part_matches_opencv_project_points(rng):
    # OpenCV's five coefficients with focal f and the principal point at the distortion centre:
    # k1 = k f^2, k2' = k2 f^4, k3' = k3 f^6, p1' = p1 f, p2' = p2 f
    m = MODELS["radial+k2+k3+p"]
    k, k2, k3, p1, p2, xc, yc, f = -8e-7, 3e-12, -4e-18, 4e-6, -3e-6, 310.0, 290.0, 400.0
    pts = rng.uniform(0, 600, (100, 2))
    obj = np.column_stack([(pts - [xc, yc]) / f, np.ones(len(pts))])
    cam = np.array([[f, 0, xc], [0, f, yc], [0, 0, 1.0]])
    # reference: cv2.projectPoints(obj, rvec=0, tvec=0, cam, [k1, k2, p1, p2, k3])
    ref, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), cam,
                               np.array([k * f ** 2, k2 * f ** 4, p1 * f, p2 * f, k3 * f ** 6]))
    got = m.forward(m.pack({"k": k, "k2": k2, "k3": k3, "p1": p1, "p2": p2, "xc": xc, "yc": yc}), pts)
    radial = MODELS["radial+k2+k3"]
    without = radial.forward(radial.pack({"k": k, "k2": k2, "k3": k3, "xc": xc, "yc": yc}), pts)
    assert np.abs(ref[:, 0] - without).max() > 0.5  # the tangential terms matter here
    np.testing.assert_allclose(got, ref[:, 0], atol=1e-9)


def test_paper_model_is_eq1_as_printed():
    m = MODELS["paper"]
    th = m.pack(cc.PAPER_TRUE)
    x, y = 123.0, 456.0
    c = cc.PAPER_TRUE
    d = c["c1"] * x + c["c2"] * y + 1
    xp = (c["a1"] * x + c["a2"] * y + c["a3"]) / d + x
    yp = (c["b1"] * x + c["b2"] * y + c["b3"]) / d + y
    r2 = (xp - c["xc"]) ** 2 + (yp - c["yc"]) ** 2
    ref = [xp + c["k"] * (xp - c["xc"]) * r2, yp + c["k"] * (yp - c["yc"]) * r2]
    np.testing.assert_allclose(m.forward(th, [[x, y]])[0], ref, rtol=1e-15)


def test_slot_order_is_the_papers_table2_order():
    # Table 2's order, then SPEC's extension slots k2, k3, p1, p2
    assert SLOT_ORDER == ("k", "xc", "yc", "a1", "a2", "a3", "b1", "b2", "b3", "c1", "c2", "k2", "k3", "p1", "p2")
    assert MODELS["projective"].slots == SLOT_ORDER[:11]
    assert MODELS["projective+k2"].slots == SLOT_ORDER[:12]
    assert MODELS["projective+k2+k3"].slots == SLOT_ORDER[:13]
    assert MODELS["projective+k2+k3+p"].slots == SLOT_ORDER
    assert MODELS["projective+k2+p"].slots == SLOT_ORDER[:12] + ("p1", "p2")
    assert MODELS["radial"].slots == ("k", "xc", "yc")


def test_unknown_model_name_is_rejected():
    with pytest.raises(ValueError, match="unknown model 'fisheye'"):
        cc.get_model("fisheye")


def test_pack_rejects_unknown_slots():
    with pytest.raises(ValueError, match=r"has no parameter\(s\) \['c1'\]"):
        MODELS["affine"].pack({"c1": 1.0})


def test_unpack_rejects_wrong_length():
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        MODELS["radial"].unpack([1.0, 2.0])

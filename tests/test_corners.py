"""Chessboard corners by point symmetry (compcal_gpu.corners) against analytic and rendered truth."""
import os
import sys

import cv2
import numpy as np
import pytest

from compcal_gpu.corners import _asymmetry, lattice_near, refine_corners, symmetric_corners
from compcal_gpu.render import RenderSpec, render  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "bench"))
from bench_detect import nearest_rms, random_cal  # noqa: E402


def saddle_image(centres, shape, m, scale=3.0):
    """A float64 image (H, W) of smooth saddles tanh(u) tanh(v), u, v = m (p - centre) / scale,
    each point-symmetric about its centre exactly; the nearest centre rules each pixel."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    best = np.full(shape, np.inf)
    img = np.zeros(shape)
    for cx, cy in centres:
        d = np.hypot(xx - cx, yy - cy)
        u = (m[0, 0] * (xx - cx) + m[0, 1] * (yy - cy)) / scale
        v = (m[1, 0] * (xx - cx) + m[1, 1] * (yy - cy)) / scale
        near = d < best
        img[near] = (128 + 100 * np.tanh(u) * np.tanh(v))[near]
        best = np.minimum(best, d)
    return img


def test_affine_saddles_found_exactly():
    rng = np.random.default_rng(4)
    m = np.array([[1.0, 0.35], [-0.2, 0.8]])  # a sheared, rotated, squashed corner
    centres = np.array([[40 + 30 * i + rng.uniform(-0.5, 0.5), 35 + 30 * j + rng.uniform(-0.5, 0.5)]
                        for j in range(3) for i in range(3)])
    img = saddle_image(centres, (130, 130), m)
    start = (centres + rng.uniform(-0.8, 0.8, centres.shape)).reshape(3, 3, 2)
    pts, ok = symmetric_corners(img, start)
    assert ok.all()
    assert np.abs(pts - centres).max() < 0.01
    # and the start was really off: the refinement moved every corner
    assert np.abs(start.reshape(-1, 2) - centres).max() > 0.3


def test_rendered_boards_beat_opencv_sb():
    rng = np.random.default_rng(3)
    err_sb, err_sym = [], []
    # (the last: uneven light and JPEG compression)
    for seed, (noise, blur, light, jpeg) in enumerate(((0, 0, 0, 0), (5, 1, 0, 0), (10, 1, 0, 0), (5, 2, 0, 0),
                                                       (4, 1, 0.6, 75))):
        r = render(random_cal(rng, 800, 600), RenderSpec("chessboard", (800, 600), 40.0, extent=(-6, 6, -4, 4),
                                                          supersample=3, noise=noise, blur=blur, light=light,
                                                          jpeg=jpeg, seed=seed))
        ok, sb = cv2.findChessboardCornersSB(r.image, (11, 7), flags=cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_EXHAUSTIVE)
        assert ok
        truth = r.points[(np.abs(r.indices[:, 0]) <= 5) & (np.abs(r.indices[:, 1]) <= 3)]
        pts, refined = symmetric_corners(r.image, sb.reshape(7, 11, 2))
        assert refined.all()
        err_sb.append(nearest_rms(sb, truth))
        err_sym.append(nearest_rms(pts, truth))
    # a sharp, noiseless board: without the smoothing, bilinear samples of the edges bias the
    # centre by about 0.06 px
    assert err_sym[0] < 0.02
    assert max(err_sym) < 0.04
    assert np.mean(err_sym[1:]) < 0.75 * np.mean(err_sb[1:])


def test_corner_at_the_border_keeps_its_start():
    m = np.eye(2)
    centres = np.array([[1.5, 30.0], [31.5, 30.0], [1.5, 60.0], [31.5, 60.0]])
    img = saddle_image(centres, (90, 60), m)
    start = centres + 0.3
    pts, ok = symmetric_corners(img, start.reshape(2, 2, 2))
    assert ok.tolist() == [False, True, False, True]
    np.testing.assert_array_equal(pts[~ok], start[~ok])
    assert np.abs(pts[ok] - centres[ok]).max() < 0.01


def test_flat_image_refines_nothing():
    start = np.array([[[20.0, 20.0], [40.0, 20.0]], [[20.0, 40.0], [40.0, 40.0]]])
    pts, ok = symmetric_corners(np.full((64, 64), 90, np.uint8), start)
    assert not ok.any()
    np.testing.assert_array_equal(pts, start.reshape(-1, 2))


@pytest.mark.parametrize("kwargs, match", [
    (dict(image=np.zeros((5, 5, 3))), "image must be a 2-D grey image"),
    (dict(grid=np.zeros((4, 2))), "grid must have shape"),
    (dict(grid=np.full((2, 2, 2), np.nan)), "grid holds non-finite"),
    (dict(radius_frac=0.7), "radius_frac must be in"),
    (dict(sigma=-1.0), "sigma must be >= 0"),
])
def test_bad_arguments(kwargs, match):
    args = dict(image=np.zeros((50, 50)), grid=np.array([[[10.0, 10], [30, 10]], [[10, 30], [30, 30]]]))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        symmetric_corners(args.pop("image"), args.pop("grid"), **args)


def test_bad_refine_corners_arguments():
    with pytest.raises(ValueError, match="near must have one distance a point"):
        refine_corners(np.zeros((50, 50)), np.array([[10.0, 10], [30, 10]]), np.array([20.0]))


def test_asymmetry_of_x_and_l_junctions_and_texture():
    """0 at an X-junction (a chessboard's inner corner), 2/3 at an L-junction (one dark quadrant:
    the board's outer corners; half the pairs d, -d differ by the full contrast, over twice the
    samples' variance 3/16), 1/2 for unrelated samples (E (a - b)^2 = 2 var over 2 var a sample)."""
    y, x = np.mgrid[0:64, 0:64] - 31.5
    c, rad, step = np.array([[31.5, 31.5]]), np.array([12.0]), np.array([1.0])
    x_junction = ((x > 0) ^ (y > 0)) * 200.0
    l_junction = ((x > 0) & (y > 0)) * 200.0
    texture = np.random.default_rng(0).random((64, 64)) * 200.0
    assert _asymmetry(x_junction, c, rad, step)[0] < 1e-12
    assert abs(_asymmetry(l_junction, c, rad, step)[0] - 2.0 / 3.0) < 0.05
    assert 0.4 < _asymmetry(texture, c, rad, step)[0] < 0.6
    assert np.isnan(_asymmetry(np.full((64, 64), 7.0), c, rad, step)[0])  # flat: no variation to explain
    # and as refine_corners reports it at its result
    _, ok, asym = refine_corners(x_junction + 20.0 * np.tanh(x / 9.0), c + 0.6, np.array([30.0]))
    assert ok[0] and asym[0] < 0.05


def test_lattice_near_matches_a_brute_force_search(rng):
    idx = np.array([(i, j) for j in range(-2, 3) for i in range(-3, 4) if (i, j) not in ((0, 0), (2, 1))])
    pts = idx * np.array([30.0, 25.0]) + rng.normal(0, 2.0, (len(idx), 2))
    pts[idx[:, 0] == 3] += [0, 14.0]  # a sheared column: a diagonal neighbour is the nearest
    near = lattice_near(pts, idx)
    for k, (i, j) in enumerate(idx):
        nb = [m for m, (a, b) in enumerate(idx) if max(abs(a - i), abs(b - j)) == 1]
        assert near[k] == pytest.approx(min(np.hypot(*(pts[m] - pts[k])) for m in nb), abs=1e-12)
    lone = lattice_near(np.array([[0.0, 0], [100, 0]]), np.array([[0, 0], [5, 0]]))
    assert np.isnan(lone).all()

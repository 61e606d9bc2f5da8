import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu._kernels import kernels_module
from compcal_gpu.correct import kernel_rows
from compcal_gpu.geometry import OutputGeometry

from test_correct import random_calibration

wp = pytest.importorskip("warp")


@pytest.mark.parametrize("name", ["projective", "paper", "radial"])
@pytest.mark.parametrize("sub, off", [(1, (0.0, 0.0)), (2, (0.0, 0.5)), (2, (0.5, 0.5))])
def test_warp_map_position_matches_the_numpy_model(name, sub, off, rng):
    # the kernel's forward map (folded float32 row) against models.forward in float64
    cal = random_calibration(rng, name, 640, 480)
    geom = OutputGeometry((640, 480), 0.75, (20.0, -10.0))
    rows = wp.array(kernel_rows([cal], geom, sub, off), dtype=wp.float32, device="cpu")
    remap = kernels_module("remap")

    @wp.kernel
    def probe(cf: wp.array2d(dtype=wp.float32), pts: wp.array(dtype=wp.vec2), out: wp.array(dtype=wp.vec2)):
        i = wp.tid()
        out[i] = remap.map_position(remap.load_coef(cf, 0), pts[i][0], pts[i][1])

    plane = rng.uniform(0, 640 / sub, (500, 2))
    out = wp.zeros(500, dtype=wp.vec2, device="cpu")
    wp.launch(probe, dim=500, inputs=[rows, wp.array(plane.astype(np.float32), dtype=wp.vec2, device="cpu"), out],
              device="cpu")
    ideal = (plane * sub + off) * geom.scale + geom.origin
    expect = (cal.distort(ideal) - off) / sub
    np.testing.assert_allclose(out.numpy(), expect, atol=2e-3)


def test_remap_maps_are_the_forward_map(rng):
    cal = random_calibration(rng, "paper", 50, 40)
    mx, my = cc.remap_maps(cal, (50, 40))
    assert mx.shape == (40, 50) and mx.dtype == np.float32
    d = cal.distort(np.array([[7.0, 11.0]]))[0]
    assert (mx[11, 7], my[11, 7]) == pytest.approx(tuple(d), abs=1e-4)


def test_stmap_forward_and_backward_are_inverse(rng):
    w, h = 60, 40
    cal = random_calibration(rng, "projective", w, h)
    fwd = cc.stmap(cal, (w, h), "forward")
    bwd = cc.stmap(cal, (w, h), "backward")
    assert fwd.shape == (h, w, 3) and bwd.shape == (h, w, 3)
    # forward: output pixel (x, y) -> input uv; back through the backward map -> (x, y) again
    x, y = 30, 20
    u, v = fwd[y, x, :2]
    xi, yi = u * w - 0.5, (1 - v) * h - 0.5
    ideal = cal.undistort(np.array([[xi, yi]]))[0]
    assert tuple(ideal) == pytest.approx((x, y), abs=1e-3)
    i0, j0 = int(round(xi)), int(round(yi))
    ub, vb = bwd[j0, i0, :2]
    assert ub * w - 0.5 == pytest.approx(x + (i0 - xi) * 1.0, abs=0.6)
    assert (1 - vb) * h - 0.5 == pytest.approx(y + (j0 - yi) * 1.0, abs=0.6)


def test_write_stmap_exr_round_trip(tmp_path, rng):
    oiio = pytest.importorskip("OpenImageIO")
    cal = random_calibration(rng, "projective", 32, 24)
    path = tmp_path / "st.exr"
    cc.write_stmap(path, cal, (32, 24), "forward")
    inp = oiio.ImageInput.open(str(path))
    spec = inp.spec()
    data = inp.read_image("float")
    inp.close()
    assert (spec.width, spec.height, spec.nchannels) == (32, 24, 3)
    np.testing.assert_array_equal(data, cc.stmap(cal, (32, 24), "forward"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["st.exr"]


def test_stmap_rejects_bad_direction(rng):
    with pytest.raises(ValueError, match="direction must be"):
        cc.stmap(random_calibration(rng, "projective", 8, 8), (8, 8), "sideways")


@pytest.mark.parametrize("size, pattern", [((0, 0), "must be two positive integers"), ((-5, 8), "must be two positive"),
                                           (5, r"must be \(width, height\)")])
def test_maps_reject_bad_input_sizes(size, pattern, rng):
    cal = random_calibration(rng, "projective", 8, 8)
    for fn in (lambda: cc.remap_maps(cal, size), lambda: cc.stmap(cal, size)):
        with pytest.raises(ValueError, match="input_size " + pattern):
            fn()


def test_write_stmap_needs_an_exr_name_and_an_existing_folder(tmp_path, rng):
    cal = random_calibration(rng, "projective", 8, 8)
    with pytest.raises(ValueError, match="st.png: an STMap is a float EXR"):
        cc.write_stmap(tmp_path / "st.png", cal, (8, 8))
    with pytest.raises(FileNotFoundError, match="st.exr: its folder .*missing does not exist"):
        cc.write_stmap(tmp_path / "missing" / "st.exr", cal, (8, 8))
    assert list(tmp_path.iterdir()) == []

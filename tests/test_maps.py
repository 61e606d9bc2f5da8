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


def _nearest_reference(cal, w, h, wo=None, ho=None):
    """(Ho, Wo) nearest input pixel indices and mask from the calibration's own float64 forward map."""
    wo, ho = wo or w, ho or h
    yy, xx = np.mgrid[0:ho, 0:wo].astype(np.float64)
    d = cal.distort(np.column_stack([xx.ravel(), yy.ravel()])).reshape(ho, wo, 2)
    ix, iy = np.floor(d[..., 0] + 0.5), np.floor(d[..., 1] + 0.5)
    ok = (ix >= 0) & (ix <= w - 1) & (iy >= 0) & (iy <= h - 1)
    return ix, iy, ok


def test_ffmpeg_maps_name_the_nearest_input_pixel(rng):
    w, h = 61, 37
    cal = random_calibration(rng, "projective+k2", w, h)
    xmap, ymap = cc.ffmpeg_maps(cal, (w, h))
    assert xmap.shape == (h, w) and xmap.dtype == np.uint16
    ix, iy, ok = _nearest_reference(cal, w, h)
    assert 0 < ok.sum() < ok.size  # some pixels map outside the input: the test sees both kinds
    np.testing.assert_array_equal(xmap[ok], ix[ok])
    np.testing.assert_array_equal(ymap[ok], iy[ok])
    assert (xmap[~ok] == cc.maps.FFMPEG_OUTSIDE).all() and (ymap[~ok] == cc.maps.FFMPEG_OUTSIDE).all()


def test_ffmpeg_maps_mark_where_the_model_has_no_image():
    # a strong pincushion folds at r^2 = 1 / (3 |k|): beyond it the map names no pixel, though the
    # folded positions come back inside the frame
    w = h = 64
    cal = cc.Calibration("radial", cc.get_model("radial").pack({"k": -1.0 / (3 * 20.0 ** 2), "xc": 31.5, "yc": 31.5}),
                         (w, h))
    xmap, _ = cc.ffmpeg_maps(cal, (w, h))
    r = np.hypot(*np.mgrid[0:h, 0:w] - 31.5)
    assert (xmap[r > 20.5] == cc.maps.FFMPEG_OUTSIDE).all() and (xmap[r < 19.5] != cc.maps.FFMPEG_OUTSIDE).all()


def test_ffmpeg_maps_refuse_inputs_too_large_for_16_bits(rng):
    cal = random_calibration(rng, "projective", 8, 8)
    with pytest.raises(ValueError, match=r"input_size must be below 65535 pixels a side .*\(70000, 8\)"):
        cc.ffmpeg_maps(cal, (70000, 8))


def test_ffmpeg_remap_filter_with_our_map_files_samples_the_nearest_pixel(tmp_path, rng):
    # FFmpeg itself (PyAV's libavformat and libavfilter) reads the PGM files and runs its remap filter,
    # as `ffmpeg -i IN -i m_x.pgm -i m_y.pgm -lavfi remap OUT` does
    av = pytest.importorskip("av")
    import av.filter

    w, h = 64, 48
    cal = random_calibration(rng, "projective+k2", w, h)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    cc.write_ffmpeg_maps(tmp_path / "m_x.pgm", tmp_path / "m_y.pgm", cal, (w, h))
    frames = [av.VideoFrame.from_ndarray(img, format="rgb24")]
    for name in ("m_x.pgm", "m_y.pgm"):
        with av.open(str(tmp_path / name)) as c:
            frames.append(next(c.decode(video=0)))
    g = av.filter.Graph()
    srcs = [g.add_buffer(width=f.width, height=f.height, format=f.format.name, time_base="1/25") for f in frames]
    remap, sink = g.add("remap"), g.add("buffersink")
    for i, s in enumerate(srcs):
        s.link_to(remap, 0, i)
    remap.link_to(sink)
    g.configure()
    for s, f in zip(srcs, frames):
        f.pts = 0
        s.push(f)
    for s in srcs:
        s.push(None)
    out = sink.pull().to_ndarray(format="rgb24")
    ix, iy, ok = _nearest_reference(cal, w, h)
    ref = np.zeros_like(img)  # the filter's default fill: black
    ref[ok] = img[iy[ok].astype(int), ix[ok].astype(int)]
    np.testing.assert_array_equal(out, ref)


def test_write_opencv_maps_round_trip(tmp_path, rng):
    cal = random_calibration(rng, "paper", 40, 30)
    cc.write_opencv_maps(tmp_path / "m.npz", cal, (40, 30), mode="full")
    with np.load(tmp_path / "m.npz") as z:
        mx, my = cc.remap_maps(cal, (40, 30), mode="full")
        np.testing.assert_array_equal(z["map_x"], mx)
        np.testing.assert_array_equal(z["map_y"], my)
        assert tuple(z["input_size"]) == (40, 30) and tuple(z["output_size"]) == mx.shape[::-1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]


def test_map_writers_need_their_extension(tmp_path, rng):
    cal = random_calibration(rng, "projective", 8, 8)
    with pytest.raises(ValueError, match="m.npy: OpenCV maps are written as a NumPy .npz archive"):
        cc.write_opencv_maps(tmp_path / "m.npy", cal, (8, 8))
    with pytest.raises(ValueError, match="y.png: FFmpeg's remap maps are written as 16-bit PGM"):
        cc.write_ffmpeg_maps(tmp_path / "x.pgm", tmp_path / "y.png", cal, (8, 8))
    assert list(tmp_path.iterdir()) == []

"""The correction kernels on Warp's CPU device against independent float64 references."""
import sys

import cv2
import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.models import MODELS
from compcal_gpu._kernels import kernels_module

from reference import reference_correct, to_dtype

warp = pytest.importorskip("warp")

DTYPES = {np.uint8: 255, np.uint16: 65535, np.float32: 1.0}


def smooth_image(rng, h, w, c, dtype):
    """Band-limited random image (like a photo, unlike white noise) spanning the dtype's range."""
    small = rng.uniform(0, 1, (max(h // 4, 2), max(w // 4, 2), c))
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).reshape(h, w, c)
    img = np.clip(img + rng.normal(0, 0.02, img.shape), 0, 1) * DTYPES[dtype]
    return img.astype(dtype)


def random_calibration(rng, name, w, h):
    m = MODELS[name]
    r = 0.5 * np.hypot(w, h)
    full = {"k": rng.uniform(-0.12, 0.12) / r ** 2, "xc": w / 2 + rng.uniform(-5, 5), "yc": h / 2 + rng.uniform(-5, 5),
            "a1": rng.uniform(-0.05, 0.05), "a2": rng.uniform(-0.05, 0.05), "a3": rng.uniform(-3, 3),
            "b1": rng.uniform(-0.05, 0.05), "b2": rng.uniform(-0.05, 0.05), "b3": rng.uniform(-3, 3),
            "c1": rng.uniform(-1e-3, 1e-3) * 40 / w, "c2": rng.uniform(-1e-3, 1e-3) * 40 / h,
            "k2": rng.uniform(-0.05, 0.05) / r ** 4, "k3": rng.uniform(-0.02, 0.02) / r ** 6}
    if m.has_tangential:  # drawn only here, so the other models' draws stay as they were
        full.update(p1=rng.uniform(-0.01, 0.01) / r, p2=rng.uniform(-0.01, 0.01) / r)
    return cc.Calibration(name, m.pack({s: full[s] for s in m.slots}), (w, h))


def assert_close(out, ref, dtype):
    if np.issubdtype(dtype, np.integer):
        diff = np.abs(out.astype(np.int64) - to_dtype(ref, dtype).astype(np.int64))
        assert diff.max() <= 1, diff.max()
    else:
        scale = max(np.abs(ref).max(), 1e-30)
        assert np.abs(out - ref).max() <= 1e-4 * scale


@pytest.mark.parametrize("dtype", list(DTYPES))
@pytest.mark.parametrize("channels", [1, 3, 4])
@pytest.mark.parametrize("interp", ["bilinear", "bicubic"])
@pytest.mark.parametrize("border", ["constant", "replicate", "reflect"])
def test_matches_float64_reference(dtype, channels, interp, border, rng):
    name = ["projective", "paper", "radial", "projective+k2", "projective+k2+k3"][rng.integers(5)]
    h, w = int(rng.integers(1, 60)), int(rng.integers(1, 70))  # odd sizes and 1-pixel images included
    cal = random_calibration(rng, name, w, h)
    img = smooth_image(rng, h, w, channels, dtype)
    fill = 0.25 * DTYPES[dtype]
    out = cc.correct(img, cal, device="cpu", interp=interp, border=border, fill=fill)
    ref = reference_correct(img, cal.model, cal.params, interp=interp, border=border, fill=fill)
    assert out.shape == img.shape and out.dtype == img.dtype
    assert_close(out, ref, dtype)


@pytest.mark.parametrize("dtype", list(DTYPES))
@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("interp", ["bilinear", "bicubic"])
def test_tangential_terms_match_float64_reference(dtype, channels, interp, rng):
    # p1, p2 (decentring) in every kernel: the float kernels' map_position and the uint8 strip kernel
    h, w = 41, 67
    cal = random_calibration(rng, "projective+k2+k3+p", w, h)
    c = cal.coefficients
    cal = cc.Calibration(cal.model, cal.model.pack({**c, "p1": 0.012 / 40, "p2": -0.009 / 40}), (w, h))
    img = smooth_image(rng, h, w, channels, dtype)
    out = cc.correct(img, cal, device="cpu", interp=interp)
    ref = reference_correct(img, cal.model, cal.params, interp=interp)
    assert_close(out, ref, dtype)
    # the terms move the picture: without them the reference differs by more than the tolerance
    plain = MODELS["projective+k2+k3"]
    ref0 = reference_correct(img, plain, plain.pack({s: c[s] for s in plain.slots}), interp=interp)
    if np.issubdtype(dtype, np.integer):
        assert np.abs(to_dtype(ref0, dtype).astype(int) - to_dtype(ref, dtype).astype(int)).max() > 3
    else:
        assert np.abs(ref0 - ref).max() > 1e-2 * np.abs(ref).max()


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (5, 1), (2, 3)])
def test_tiny_images(shape, rng):
    img = rng.integers(0, 256, shape + (3,), dtype=np.uint8)
    cal = random_calibration(rng, "projective", shape[1], shape[0])
    out = cc.correct(img, cal, device="cpu")
    assert_close(out, reference_correct(img, cal.model, cal.params), np.uint8)


@pytest.mark.parametrize("interp", ["bilinear", "bicubic"])
@pytest.mark.parametrize("dtype", list(DTYPES))
def test_identity_returns_the_input_exactly(interp, dtype, rng):
    img = smooth_image(rng, 37, 53, 3, dtype)
    cal = cc.Calibration("projective", MODELS["projective"].identity((26.0, 18.0)), (53, 37))
    np.testing.assert_array_equal(cc.correct(img, cal, device="cpu", interp=interp), img)


@pytest.mark.parametrize("shift", [(3, 0), (0, -2), (5, 4), (-7, -1)])
def test_integer_translation_returns_the_shifted_input_exactly(shift, rng):
    img = rng.integers(0, 65536, (40, 50, 1), dtype=np.uint16)
    m = MODELS["projective"]
    cal = cc.Calibration("projective", m.pack({"a3": shift[0], "b3": shift[1], "xc": 25, "yc": 20}), (50, 40))
    out = cc.correct(img, cal, device="cpu", interp="bicubic", border="constant", fill=0)
    dx, dy = shift
    # output (x, y) shows input (x + dx, y + dy)
    ys, xs = np.mgrid[0:40, 0:50]
    sx, sy = xs + dx, ys + dy
    ok = (sx >= 0) & (sx < 50) & (sy >= 0) & (sy < 40)
    np.testing.assert_array_equal(out[ok], img[sy[ok], sx[ok]])
    assert (out[~ok] == 0).all()


def test_batches_and_per_frame_coefficients(rng):
    n, h, w = 4, 31, 45
    frames = np.stack([smooth_image(rng, h, w, 3, np.uint8) for _ in range(n)])
    cals = [random_calibration(rng, name, w, h) for name in ("projective", "paper", "radial", "radial+k2+k3")]
    out = cc.correct(frames, cals, device="cpu")
    for i in range(n):
        assert_close(out[i], reference_correct(frames[i], cals[i].model, cals[i].params), np.uint8)
    one = cc.correct(frames, cals[0], device="cpu")
    for i in range(n):
        assert_close(one[i], reference_correct(frames[i], cals[0].model, cals[0].params), np.uint8)


def test_every_output_pixel_is_written(rng):
    # poison a preallocated output, run, and check that no poison survives
    img = smooth_image(rng, 33, 47, 3, np.float32)
    cal = random_calibration(rng, "projective", 47, 33)
    corr = cc.Corrector(cal, (2,) + img.shape, np.float32, device="cpu", border="constant", fill=0.0)
    src = warp.array(np.stack([img, img]), dtype=warp.float32, device="cpu")
    dst = corr.empty_output()
    dst.fill_(float("nan"))
    corr.launch(src, dst)
    assert np.isfinite(dst.numpy()).all()


def test_output_geometry_scale_and_size(rng):
    img = smooth_image(rng, 40, 60, 1, np.float32)
    cal = random_calibration(rng, "projective", 60, 40)
    out = cc.correct(img, cal, device="cpu", output_size=(90, 25), scale=0.5, origin=(10.0, 5.0))
    assert out.shape == (25, 90, 1)
    ref = reference_correct(img, cal.model, cal.params, out_size=(90, 25), scale=0.5, origin=(10.0, 5.0))
    assert_close(out, ref, np.float32)


def test_full_and_crop_modes(rng):
    w, h = 80, 60
    m = MODELS["projective"]
    cal = cc.Calibration("projective", m.pack({"k": -0.1 / (50 ** 2), "xc": 40, "yc": 30, "a1": 0.05, "c1": 5e-4}), (w, h))
    img = np.full((h, w, 1), 200, np.uint8)
    crop = cc.correct(img, cal, device="cpu", mode="crop", border="constant", fill=0)
    assert crop.shape == img.shape
    assert (crop >= 199).all()  # every pixel inside the input: no fill value anywhere
    full = cc.correct(img, cal, device="cpu", mode="full", border="constant", fill=0)
    # the whole corrected field is visible: the input's border maps inside the output
    g = cc.geometry.output_geometry(cal.model, cal.params, (w, h), mode="full")
    border = cc.geometry._field_points(cal.model, cal.params, w, h)
    pix = (border - g.origin) / g.scale
    assert pix.min() >= -1e-6 and pix[:, 0].max() <= w - 1 + 1e-6 and pix[:, 1].max() <= h - 1 + 1e-6
    assert (full == 0).any() and (full >= 199).any()


def test_lens_mode_removes_only_the_radial_part(rng):
    w, h = 64, 48
    cal = random_calibration(rng, "projective", w, h)
    img = smooth_image(rng, h, w, 1, np.float32)
    out = cc.correct(img, cal, device="cpu", what="lens")
    c = cal.coefficients
    radial = MODELS["radial"]
    ref = reference_correct(img, radial, radial.pack({"k": c["k"], "xc": c["xc"], "yc": c["yc"]}))
    assert_close(out, ref, np.float32)


def test_agrees_with_cv2_remap_through_exported_maps(rng):
    w, h = 96, 72
    cal = random_calibration(rng, "projective", w, h)
    img = smooth_image(rng, h, w, 3, np.uint8)
    mx, my = cc.remap_maps(cal, (w, h))
    # reference: cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ref = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    out = cc.correct(img, cal, device="cpu")
    interior = (mx > 1) & (mx < w - 2) & (my > 1) & (my < h - 2)
    diff = np.abs(out.astype(int) - ref.astype(int))[interior]
    assert diff.max() <= 1


@pytest.mark.parametrize("kw, pattern", [
    ({"interp": "lanczos"}, "interp must be one of"),
    ({"border": "wrap"}, "border must be one of"),
    ({"what": "most"}, "what must be one of"),
    ({"mode": "stretch"}, "mode must be one of"),
    ({"fill": float("nan")}, "fill must be finite"),
    ({"device": "cuda:7"}, "device 'cuda:7' is not available"),
    ({"mode": "crop", "scale": 2.0}, "scale and origin are chosen by mode"),
    ({"origin": (1.0,)}, r"origin must be \(x, y\), got \(1.0,\)"),
    ({"output_size": 640}, r"output_size must be \(width, height\), got 640"),
])
def test_correct_rejects_bad_options(kw, pattern, rng):
    cal = random_calibration(rng, "projective", 20, 10)
    with pytest.raises(ValueError, match=pattern):
        cc.correct(np.zeros((10, 20, 3), np.uint8), cal, **({"device": "cpu"} | kw))


@pytest.mark.parametrize("frames, pattern", [
    (np.zeros((10, 20, 3), np.int32), "dtype must be one of"),
    (np.zeros((10, 20, 7), np.uint8), "one .H, W, C. image with C <= 4"),
    (np.zeros((2, 2, 10, 20, 3), np.uint8), "frames must be"),
])
def test_correct_rejects_bad_frames(frames, pattern, rng):
    cal = random_calibration(rng, "projective", 20, 10)
    with pytest.raises(ValueError, match=pattern):
        cc.correct(frames, cal, device="cpu")


def test_big_endian_and_float64_frames(rng):
    """Big-endian uint16 (FITS, some TIFF readers) is corrected as its native-order values; float64
    (scikit-image's default) goes through the float32 kernels and comes back float64."""
    cal = random_calibration(rng, "projective", 20, 10)
    a = rng.integers(0, 65535, (10, 20, 3)).astype(np.uint16)
    got = cc.correct(a.astype(">u2"), cal, device="cpu")
    np.testing.assert_array_equal(got, cc.correct(a, cal, device="cpu"))
    f = rng.random((10, 20, 3))
    got = cc.correct(f, cal, device="cpu")
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, cc.correct(f.astype(np.float32), cal, device="cpu").astype(np.float64))


def test_wrong_number_of_per_frame_calibrations(rng):
    cal = random_calibration(rng, "projective", 20, 10)
    with pytest.raises(ValueError, match="2 calibrations for a batch of 3 frames"):
        cc.correct(np.zeros((3, 10, 20, 1), np.uint8), [cal, cal], device="cpu")


def _yuv_reference(frame, cal, layout, siting, h, w, fills):
    """float64 reference of one packed 4:2:0 frame: each plane sampled at its own sites."""
    from reference import sample

    off = {"left": (0.0, 0.5), "center": (0.5, 0.5), "topleft": (0.0, 0.0)}[siting]  # luma px of chroma (0, 0)
    y = frame[:h].reshape(h, w, 1)
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    d = cal.distort(np.column_stack([xx.ravel(), yy.ravel()]))
    out_y = sample(y, d[:, 0].reshape(h, w), d[:, 1].reshape(h, w), fill=fills[0])
    ch, cw = h // 2, w // 2
    cy, cx = np.mgrid[0:ch, 0:cw].astype(float)
    dc = cal.distort(np.column_stack([cx.ravel() * 2 + off[0], cy.ravel() * 2 + off[1]]))
    sx, sy = ((dc[:, 0] - off[0]) / 2).reshape(ch, cw), ((dc[:, 1] - off[1]) / 2).reshape(ch, cw)
    rest = frame[h:].reshape(-1)
    if layout == "i420":
        planes = [rest[: ch * cw].reshape(ch, cw, 1), rest[ch * cw:].reshape(ch, cw, 1)]
    else:
        planes = [rest.reshape(ch, cw, 2)]
    outs = [sample(p, sx, sy, fill=fills[1]) for p in planes]
    return out_y, outs


@pytest.mark.parametrize("layout", ["i420", "nv12"])
@pytest.mark.parametrize("siting", ["left", "center"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("h, w", [(36, 50), (32, 48)])  # 48: the packed kernel on strided planes
def test_yuv420_planes_are_sampled_at_their_own_sites(layout, siting, dtype, h, w, rng):
    _check_yuv420(layout, siting, dtype, h, w, rng, "projective")


@pytest.mark.parametrize("layout", ["i420", "nv12"])
def test_yuv420_planes_with_tangential_terms(layout, rng):
    # p1, p2 in the chroma rows: the terms are in luma pixels from the centre, the plane's scale after
    _check_yuv420(layout, "left", np.uint8, 36, 50, rng, "projective+k2+k3+p")


def _check_yuv420(layout, siting, dtype, h, w, rng, name):
    n = 2
    cal = random_calibration(rng, name, w, h)
    bits = 8 if dtype == np.uint8 else 10
    frames = np.stack([(smooth_image(rng, h * 3 // 2, w, 1, np.float32)[..., 0] * ((1 << bits) - 1)).astype(dtype)
                       for _ in range(n)])
    out = cc.correct_yuv420(frames, cal, layout, device="cpu", siting=siting, bit_depth=bits)
    assert out.shape == frames.shape and out.dtype == frames.dtype
    fills = (16 << (bits - 8), 128 << (bits - 8))
    for i in range(n):
        ref_y, ref_c = _yuv_reference(frames[i], cal, layout, siting, h, w, fills)
        assert_close(out[i, :h].reshape(h, w, 1), ref_y, dtype)
        rest = out[i, h:].reshape(-1)
        ch, cw = h // 2, w // 2
        got = [rest[: ch * cw].reshape(ch, cw, 1), rest[ch * cw:].reshape(ch, cw, 1)] if layout == "i420" \
            else [rest.reshape(ch, cw, 2)]
        for g_, r_ in zip(got, ref_c):
            assert_close(g_, r_, dtype)


def test_yuv420_rejects_odd_sizes(rng):
    cal = random_calibration(rng, "projective", 11, 8)
    with pytest.raises(ValueError, match="even width and height"):
        cc.correct_yuv420(np.zeros((12, 11), np.uint8), cal, device="cpu")


@pytest.mark.parametrize("channels", [1, 3, 4])
@pytest.mark.parametrize("border", ["constant", "replicate", "reflect"])
@pytest.mark.parametrize("name", ["paper", "projective", "perspective", "projective+k2", "projective+k2+k3",
                                  "projective+k2+k3+p"])
def test_strip_uint8_kernel_equals_the_plain_kernel(channels, border, name, rng):
    # the strip kernel (fixed-point weights) against the one-pixel float kernel and the float64
    # reference: within one code value, and nearly always the same value; 75 px: a partial strip.
    # The models build the kernel with and without its alpha, radial and k2/k3 terms.
    n, h, w = 2, 30, 75
    frames = np.stack([smooth_image(rng, h, w, channels, np.uint8) for _ in range(n)])
    cal = random_calibration(rng, name, w, h)
    fast = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", border=border, fill=40.0)
    rows = fast.rows
    rm = kernels_module("remap")
    assert np.any(rows[:, list(rm.COLS_ALPHA)] != 0) == (name == "paper")
    assert np.any(rows[:, rm.COL_K] != 0) == (name != "perspective")
    assert np.any(rows[:, [rm.COL_K2, rm.COL_K3]] != 0) == name.startswith("projective+k2")
    assert np.any(rows[:, rm.COL_K3] != 0) == name.startswith("projective+k2+k3")
    assert np.any(rows[:, [rm.COL_P1, rm.COL_P2]] != 0) == name.endswith("+p")
    slow = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", border=border, fill=40.0, vectorize=False)
    assert fast.fast is not None and slow.fast is None
    a, b = fast(frames).astype(int), slow(frames).astype(int)
    assert np.abs(a - b).max() <= 1 and np.mean(a == b) > 0.98
    for i in range(n):
        assert_close(a[i].astype(np.uint8), reference_correct(frames[i], cal.model, cal.params, border=border,
                                                              fill=40.0), np.uint8)


@pytest.mark.parametrize("name", ["projective", "projective+k2+k3"])
def test_strip_kernel_hoist_variant_keeps_the_accuracy(name, rng):
    # the A/B candidate with q k formed once a thread (bench/bench_correct.py times it): the same
    # values as the default build within one code value, and the float64 reference's accuracy
    n, h, w = 2, 30, 75
    frames = np.stack([smooth_image(rng, h, w, 3, np.uint8) for _ in range(n)])
    cal = random_calibration(rng, name, w, h)
    base = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", fill=40.0)
    hoisted = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", fill=40.0)
    hoisted._pick_fast(hoist=True)
    assert hoisted.fast is not base.fast
    a, b = hoisted(frames).astype(int), base(frames).astype(int)
    assert np.abs(a - b).max() <= 1 and np.mean(a == b) > 0.98
    for i in range(n):
        assert_close(a[i].astype(np.uint8), reference_correct(frames[i], cal.model, cal.params, fill=40.0), np.uint8)


@pytest.mark.parametrize("w", [32, 4100])  # 4100 px: one fixed-point bit fewer
def test_strip_uint8_kernel_is_exact_for_identity_and_integer_shifts(w, rng):
    frames = smooth_image(rng, 24, w, 3, np.uint8)[None]
    for shift in [(0.0, 0.0), (3.0, -2.0), (-w - 5.0, 0.0)]:
        cal = cc.Calibration("projective", MODELS["projective"].pack(
            {"a3": shift[0], "b3": shift[1], "xc": w / 2, "yc": 12}), (w, 24))
        for border in ("replicate", "reflect"):
            corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", border=border)
            assert corr.fast is not None
            dx, dy = int(shift[0]), int(shift[1])
            idx_y, idx_x = np.arange(24) + dy, np.arange(w) + dx
            if border == "replicate":
                idx_y, idx_x = np.clip(idx_y, 0, 23), np.clip(idx_x, 0, w - 1)
            else:
                idx_y, idx_x = reflect101(idx_y, 24), reflect101(idx_x, w)
            np.testing.assert_array_equal(corr(frames)[0], frames[0][idx_y][:, idx_x])


def reflect101(i, n):
    """numpy reflect-101 indices (OpenCV's BORDER_REFLECT_101), as an independent reference."""
    period = 2 * (n - 1)
    j = np.abs(i) % period
    return np.where(j >= n, period - j, j)


def test_set_rows_rebuilds_the_strip_kernel_for_new_terms(rng):
    # a corrector built for perspective rows (no alpha, no radial terms) given paper rows later
    frames = np.stack([smooth_image(rng, 20, 48, 3, np.uint8)])
    simple, paper = random_calibration(rng, "perspective", 48, 20), random_calibration(rng, "paper", 48, 20)
    corr = cc.Corrector(simple, frames.shape, np.uint8, device="cpu")
    other = cc.Corrector(paper, frames.shape, np.uint8, device="cpu")
    corr.set_rows(other.rows)
    assert corr.fast is other.fast
    np.testing.assert_array_equal(corr(frames), other(frames))


def test_strip_kernel_is_skipped_for_a_fractional_fill(rng):
    cal = random_calibration(rng, "projective", 32, 24)
    assert cc.Corrector(cal, (1, 24, 32, 3), np.uint8, device="cpu", fill=10.5).fast is None


@pytest.mark.parametrize("vectorize", [True, False])
@pytest.mark.parametrize("k", [0.0, 1e-9])
def test_far_outside_and_nan_positions_take_the_fill_value(vectorize, k, rng):
    # maps that send pixels far outside (including past float32's range), or through a zero
    # denominator to inf/NaN positions: every pixel whose float64 position is not within one pixel
    # of the image gets the fill value (the strip kernel's interior test runs on unclamped
    # positions; k = 0 builds it without the radial factor)
    frames = smooth_image(rng, 16, 40, 3, np.uint8)[None]
    ys, xs = np.mgrid[0:16, 0:40].astype(float)
    model = MODELS["projective"]
    for params in ({"a3": 1e6, "xc": 20, "yc": 8}, {"a3": -3e5, "b3": 4e5, "xc": 20, "yc": 8},
                   {"a3": -1e30, "b3": 3e38, "xc": 20, "yc": 8}, {"a3": -4100.0, "xc": 20, "yc": 8},
                   {"c1": -1.0 / 20, "xc": 20, "yc": 8}):
        cal = cc.Calibration("projective", model.pack({**params, "k": k}), (40, 16))
        corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", fill=7.0, vectorize=vectorize)
        assert (corr.fast is not None) == vectorize
        with np.errstate(all="ignore"):
            pos = model.forward(cal.params, np.stack([xs.ravel(), ys.ravel()], 1))
        far = ~((pos[:, 0] > -1) & (pos[:, 0] < 40) & (pos[:, 1] > -1) & (pos[:, 1] < 16)).reshape(16, 40)
        assert far.sum() > 40
        assert np.all(corr(frames)[0][far] == 7)


def test_warp_array_input_returns_a_warp_array(rng):
    frames = np.stack([smooth_image(rng, 20, 24, 3, np.uint8) for _ in range(2)])
    cal = random_calibration(rng, "projective", 24, 20)
    out = cc.correct(warp.array(frames, dtype=warp.uint8, device="cpu"), cal)
    assert isinstance(out, warp.array) and out.shape == frames.shape
    np.testing.assert_array_equal(out.numpy(), cc.correct(frames, cal, device="cpu"))


def test_host_pipeline_yields_each_batch_in_order(rng):
    from compcal_gpu.stream import HostPipeline

    cal = random_calibration(rng, "projective", 24, 20)
    batches = [np.stack([smooth_image(rng, 20, 24, 1, np.uint16)]) for _ in range(5)]
    pipe = HostPipeline(cc.Corrector(cal, batches[0].shape, np.uint16, device="cpu"), depth=2)
    outs = list(pipe.run(batches, copy=True))
    assert len(outs) == 5
    for b, o in zip(batches, outs):
        np.testing.assert_array_equal(o, cc.correct(b, cal, device="cpu"))


@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("w", [101, 128])  # 128: whole strips for 1, 2 and 4 px a thread
def test_strip_kernel_pixels_per_thread_keep_the_accuracy(channels, w, rng):
    # longer strips evaluate the map incrementally along the row: still within one code value of
    # the float64 reference, and the same value nearly everywhere
    frames = np.stack([smooth_image(rng, 20, w, channels, np.uint8) for _ in range(2)])
    cal = random_calibration(rng, "paper", w, 20)
    one = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", strip=1)(frames)
    for strip in (2, 3, 4, 8):
        other = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", strip=strip)(frames)
        assert np.mean(other == one) > 0.995
        for i in range(len(frames)):
            assert_close(other[i], reference_correct(frames[i], cal.model, cal.params), np.uint8)
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match=f"strip must be an integer of at least 1, got {bad}"):
            cc.Corrector(cal, frames.shape, np.uint8, device="cpu", strip=bad)


def poisoned_runs(corr, src, dst):
    """``corr.launch(src, dst)`` into outputs poisoned with 0 and with 255: the two results, which
    are equal where every pixel was written."""
    got = []
    for value in (0, 255):
        dst.numpy()[...] = value  # a view of the CPU array
        corr.launch(src, dst)
        got.append(dst.numpy().copy())
    return got


@pytest.mark.parametrize("channels, border", [(1, "constant"), (3, "replicate"), (4, "reflect"), (3, "constant")])
def test_strip_kernel_frames_per_thread_gives_the_same_bytes(channels, border, rng):
    # the map evaluated once for several frames: every frame of a batch whose size is no multiple
    # of the frames a thread (7 = 4 + 3, 7 = 2 * 3 + 1) written (poisoned outputs), byte for byte
    # as with one frame a thread, and within one code value of the float64 reference
    n, h, w = 7, 23, 77
    frames = np.stack([smooth_image(rng, h, w, channels, np.uint8) for _ in range(n)])
    cal = random_calibration(rng, "projective+k2", w, h)
    src = warp.array(frames, dtype=warp.uint8, device="cpu")
    outs = {}
    for fpt in (1, 2, 4, 8, 16):
        corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", border=border, fill=40.0,
                            frames_per_thread=fpt)
        assert corr.fast is not None and corr.kernel_frames == min(fpt, n)
        outs[fpt] = poisoned_runs(corr, src, corr.empty_output())
        assert np.array_equal(outs[fpt][0], outs[fpt][1]), f"{fpt} frames a thread left pixels unwritten"
    for fpt in (2, 4, 8, 16):
        np.testing.assert_array_equal(outs[fpt][0], outs[1][0])
    for i in range(n):
        assert_close(outs[4][0][i], reference_correct(frames[i], cal.model, cal.params, border=border, fill=40.0),
                     np.uint8)
    # a launch on fewer frames than the Corrector was built for (as the JPEG path does): whole
    # groups (4 of 4 a thread) and ragged ones (3, 5) both write exactly their frames
    corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", border=border, fill=40.0, frames_per_thread=4)
    for m in (3, 4, 5):
        dst = warp.array(np.full((n,) + outs[1][0].shape[1:], 7, np.uint8), dtype=warp.uint8, device="cpu")
        corr.launch(src[:m], dst[:m])
        got = dst.numpy()
        np.testing.assert_array_equal(got[:m], outs[1][0][:m])
        assert (got[m:] == 7).all(), f"a launch on {m} frames wrote beyond them"


@pytest.mark.parametrize("fpt", [1, 4])
@pytest.mark.parametrize("words, wstore, pairs", [(True, False, False), (True, False, True), (False, True, False),
                                                  (True, True, False), (True, True, True)])
def test_strip_kernel_words_variant_gives_the_same_bytes(fpt, words, wstore, pairs, rng):
    # the builds reading an RGB row's two taps with aligned word loads (by offsets, or by
    # address with the taps weighed in pairs), and storing a warp's pixels as aligned words (on
    # the CPU device: the same test of which warps are whole, with byte stores; the GPU's shuffles
    # are checked by bench_correct.py's check rows): the same bytes as the byte loads and stores,
    # for taps at every alignment (pixels of 3 bytes, and a source that starts 1..3 bytes past an
    # aligned address), interior and border pixels, a row's last warp partly outside it (52 = 32 +
    # 20 pixels), an output 1..3 bytes past an aligned address (the byte build), poisoned outputs
    n, h, w = 4, 21, 52  # rows of 156 bytes: the build needs strides that are multiples of 4
    frames = np.stack([smooth_image(rng, h, w, 3, np.uint8) for _ in range(n)])
    cal = random_calibration(rng, "projective+k2", w, h)
    base = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", fill=40.0, frames_per_thread=fpt)
    variant = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", fill=40.0, frames_per_thread=fpt)
    variant.configure(variant.strip, fpt, words, wstore, pairs=pairs)
    assert variant.fast is not base.fast and (variant.fast_words, variant.fast_wstore) == (words, wstore)
    assert variant.fast_pairs == pairs
    ref = base(frames)
    for shift in range(4):
        buf = warp.array(np.zeros(frames.size + 8, np.uint8), dtype=warp.uint8, device="cpu")
        buf.numpy()[shift:shift + frames.size] = frames.ravel()
        src = warp.array(ptr=buf.ptr + shift, shape=frames.shape, dtype=warp.uint8, device="cpu")
        out = warp.array(np.full(frames.size + 8, 7, np.uint8), dtype=warp.uint8, device="cpu")
        dst = warp.array(ptr=out.ptr + shift, shape=frames.shape, dtype=warp.uint8, device="cpu")
        variant.launch(src, dst)
        np.testing.assert_array_equal(out.numpy()[shift:shift + frames.size].reshape(frames.shape), ref)
        assert (out.numpy()[:shift] == 7).all() and (out.numpy()[shift + frames.size:] == 7).all()
    # rows of 159 bytes: the words build cannot take them, so the launch takes the byte loads
    wide = np.stack([smooth_image(rng, h, w + 1, 3, np.uint8) for _ in range(n)])
    odd = cc.Corrector(cal, wide.shape, np.uint8, device="cpu", frames_per_thread=fpt)
    odd.configure(odd.strip, fpt, words=words, wstore=wstore)
    assert (odd.fast_words, odd.fast_wstore) == (words, wstore)
    np.testing.assert_array_equal(odd(wide), cc.Corrector(cal, wide.shape, np.uint8, device="cpu",
                                                          frames_per_thread=fpt)(wide))
    with pytest.raises(ValueError, match="the words build is for 3 channels"):
        kernels_module("strip_u8").get_kernel_strip(4, "constant", 11, words=True)
    with pytest.raises(ValueError, match="the pairs build is a form of the words build"):
        kernels_module("strip_u8").get_kernel_strip(3, "constant", 11, pairs=True)
    with pytest.raises(ValueError, match="pairs is a form of the words build: it needs words=True"):
        odd.configure(odd.strip, fpt, words=False, pairs=True)
    with pytest.raises(ValueError, match="the wstore build is for 3 channels"):
        kernels_module("strip_u8").get_kernel_strip(1, "constant", 11, wstore=True)


def test_strip_kernel_row_const_gives_the_same_bytes(rng):
    # the pairs form with the input's row stride built in: the same bytes as with it read at run
    # time, on a contiguous batch (the constant) and on a view whose rows lie further apart (the
    # launch takes the build without it); and its ValueErrors
    n, h, w = 4, 21, 52
    frames = np.stack([smooth_image(rng, h, w, 3, np.uint8) for _ in range(n)])
    cal = random_calibration(rng, "projective+k2", w, h)
    base = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", fill=40.0, frames_per_thread=4)
    base.configure(base.strip, 4, words=True, pairs=True, row_const=False)
    ref = base(frames)
    rc = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", fill=40.0, frames_per_thread=4)
    rc.configure(rc.strip, 4, words=True, pairs=True, row_const=True)
    assert rc.fast_row_const and not base.fast_row_const
    np.testing.assert_array_equal(rc(frames), ref)
    wide = np.zeros((n, h, 64, 3), np.uint8)  # rows of 192 bytes, of which the view takes 156
    wide[:, :, :w] = frames
    held = warp.array(wide, dtype=warp.uint8, device="cpu")
    view = warp.array(ptr=held.ptr, shape=frames.shape, strides=(h * 192, 192, 3, 1), dtype=warp.uint8, device="cpu")
    out = warp.array(np.full(frames.shape, 7, np.uint8), dtype=warp.uint8, device="cpu")
    rc.launch(view, out)
    np.testing.assert_array_equal(out.numpy(), ref)
    # rows of 159 bytes: no words build at launch, so nothing to build in (the plain build, the same bytes)
    odd = np.stack([smooth_image(rng, h, w + 1, 3, np.uint8) for _ in range(n)])
    oc = cc.Corrector(cal, odd.shape, np.uint8, device="cpu", frames_per_thread=4)
    oc.configure(oc.strip, 4, words=True, pairs=True, row_const=True)
    assert not oc.fast_row_const
    np.testing.assert_array_equal(oc(odd), cc.Corrector(cal, odd.shape, np.uint8, device="cpu",
                                                        frames_per_thread=4)(odd))
    with pytest.raises(ValueError, match="row_const is an option of the pairs form: it needs pairs=True"):
        rc.configure(rc.strip, 4, words=True, pairs=False, row_const=True)
    for bad in (6, -4, 1 << 23):
        with pytest.raises(ValueError, match="row_bytes .* must be 0, or a multiple of 4 below 2\\^23"):
            kernels_module("strip_u8").get_kernel_strip(3, "constant", 11, words=True, pairs=True, row_bytes=bad)
    with pytest.raises(ValueError, match="row_bytes .* with pairs=True"):
        kernels_module("strip_u8").get_kernel_strip(3, "constant", 11, words=True, row_bytes=156)


@pytest.mark.parametrize("pairs", [False, True])
def test_strip_kernel_stage_build_gives_the_same_bytes(pairs, rng):
    # the build storing a warp's run of each frame through shared memory (on the CPU device each
    # byte goes to its place at once: this checks the build's addresses, the frames of a group
    # short of the batch (5 frames, 4 a thread), rows of a whole run (4 px a thread: 128 pixels)
    # and one that overhangs them (52 more, stored byte by byte), and an output 1..3 bytes past
    # alignment (the build without it); the GPU's shared runs are checked by
    # bench/diag_pairs.py's rows); and its ValueErrors
    n, h, w = 5, 21, 180
    frames = np.stack([smooth_image(rng, h, w, 3, np.uint8) for _ in range(n)])
    cal = random_calibration(rng, "projective+k2", w, h)
    ref = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", fill=40.0, frames_per_thread=4, strip=4)(frames)
    st = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", fill=40.0, frames_per_thread=4)
    st.configure(4, 4, words=pairs, pairs=pairs, stage=True)
    assert st.fast_stage and st.fast_pairs == pairs
    for shift in range(4):
        out = warp.array(np.full(frames.size + 8, 7, np.uint8), dtype=warp.uint8, device="cpu")
        dst = warp.array(ptr=out.ptr + shift, shape=frames.shape, dtype=warp.uint8, device="cpu")
        st.launch(warp.array(frames, dtype=warp.uint8, device="cpu"), dst)
        np.testing.assert_array_equal(out.numpy()[shift:shift + frames.size].reshape(frames.shape), ref)
        assert (out.numpy()[:shift] == 7).all() and (out.numpy()[shift + frames.size:] == 7).all()
    with pytest.raises(ValueError, match="stage applies to the uint8 bilinear strip kernel on 3 channels"):
        st.configure(st.strip, 1, stage=True)
    with pytest.raises(ValueError, match="stage applies to .* no word stores"):
        st.configure(st.strip, 4, wstore=True, stage=True)
    with pytest.raises(ValueError, match="stage applies to .* at most 4 warps a block"):
        cc.Corrector(cal, frames.shape, np.uint8, device="cpu", block_dim=256).configure(None, 4, stage=True)
    with pytest.raises(ValueError, match="the stage build is for 3 channels, 2 or more frames"):
        kernels_module("strip_u8").get_kernel_strip(3, "constant", 11, frames=1, stage=True)


@pytest.mark.parametrize("channels, border", [(1, "constant"), (3, "replicate"), (4, "reflect")])
def test_strip_kernel_band_builds_give_the_same_bytes(channels, border, rng):
    # warps going down bands of rows (the GPU default is 8) write the same bytes as warps going
    # along a row: heights no multiple of the band (23 = 2 * 8 + 7: a short last band; 150 rows
    # split into the CPU device's row chunks, each with a short band at its end), a band taller
    # than the image (32), 7 frames at 4 a thread (a ragged group), poisoned outputs; and within
    # one code value of the float64 reference. One pixel a thread, so that a row holds several
    # warps (77 px: 3, 40 px: 2) and a band several columns of warps
    for h, w in ((23, 77), (150, 40)):
        frames = np.stack([smooth_image(rng, h, w, channels, np.uint8) for _ in range(7)])
        cal = random_calibration(rng, "projective+k2", w, h)
        src = warp.array(frames, dtype=warp.uint8, device="cpu")
        outs = {}
        for band in (1, 2, 8, 32):
            corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", border=border, fill=40.0,
                                frames_per_thread=4)
            corr.configure(1, 4, band=band)
            assert corr.band == band and corr.fast is not None and corr.fast_width // 32 == -(-w // 32)
            got = poisoned_runs(corr, src, corr.empty_output())
            assert np.array_equal(got[0], got[1]), f"band {band} left pixels of {h}x{w} unwritten"
            outs[band] = got[0]
        for band in (2, 8, 32):
            np.testing.assert_array_equal(outs[band], outs[1], err_msg=f"band {band}, {h}x{w}")
        for i in (0, 6):
            assert_close(outs[8][i], reference_correct(frames[i], cal.model, cal.params, border=border, fill=40.0),
                         np.uint8)


@pytest.mark.parametrize("channels, border", [(1, "constant"), (1, "replicate"), (1, "reflect"), (2, "constant"),
                                               (4, "replicate")])
def test_strip_kernel_quad_build_keeps_the_accuracy(channels, border, rng):
    # 4 consecutive output bytes a thread (the quad build: 4, 2 or 1 pixels): within one code
    # value of the byte build and of the float64 reference, nearly always the byte build's
    # value, every pixel written; widths of whole units (132: a warp of 128 bytes and more; 64),
    # a height with a short band (23), 7 frames at 4 and 1 a thread, strips of 1 and 2 quads
    for h, w in ((23, 132), (40, 64)):
        frames = np.stack([smooth_image(rng, h, w, channels, np.uint8) for _ in range(7)])
        cal = random_calibration(rng, "projective+k2", w, h)
        src = warp.array(frames, dtype=warp.uint8, device="cpu")
        base = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", border=border, fill=40.0)
        base.configure(4, 4, quad=False)
        ref = base(frames).astype(int)
        for strip, fpt, band in ((4, 4, 1), (8, 1, 8), (4, 4, 8)):
            corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", border=border, fill=40.0)
            corr.configure(strip, fpt, band=band, quad=True)
            assert corr.fast_quad and corr.fast is not base.fast
            got = poisoned_runs(corr, src, corr.empty_output())
            assert np.array_equal(got[0], got[1]), f"quad {strip} px {fpt} frames left pixels unwritten"
            d = np.abs(got[0].astype(int) - ref)
            assert d.max() <= 1 and np.mean(d == 0) > 0.99, (strip, fpt, d.max(), np.mean(d == 0))
            for i in (0, 6):
                assert_close(got[0][i], reference_correct(frames[i], cal.model, cal.params, border=border,
                                                          fill=40.0), np.uint8)


@pytest.mark.parametrize("channels", [1, 2, 4])
def test_strip_kernel_quad_build_equals_the_byte_build_where_positions_are_exact(channels, rng):
    # a translation by a quarter and a half pixel: every position is exact in float32, so the quad
    # build's word path (each unit inside, on two rows) must give the byte build's bytes exactly,
    # and both the float64 reference's within one code value
    n, h, w = 5, 21, 68
    frames = np.stack([smooth_image(rng, h, w, channels, np.uint8) for _ in range(n)])
    cal = cc.Calibration("projective", MODELS["projective"].pack({"a3": 1.25, "b3": -0.5, "xc": w / 2, "yc": 10}),
                         (w, h))
    for border in ("constant", "replicate"):
        outs = {}
        for quad in (False, True):
            corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", border=border, fill=9.0)
            corr.configure(4, 4, quad=quad)
            assert corr.fast_quad == quad
            outs[quad] = corr(frames)
        np.testing.assert_array_equal(outs[True], outs[False])
        assert_close(outs[True][2], reference_correct(frames[2], cal.model, cal.params, border=border, fill=9.0),
                     np.uint8)


def test_strip_kernel_quad_build_on_views_with_a_ragged_last_quad(rng):
    # views whose rows are 130 px of a 136-px stride: the strides take the quad build, whose last
    # quad of a row (2 px) goes pixel by pixel; the padding beyond the view stays untouched.
    # Strides no multiples of 4 (a 131-px row) fall back to the byte build with the same values
    n, h = 3, 19
    full = np.stack([smooth_image(rng, h, 136, 1, np.uint8) for _ in range(n)])
    cal = random_calibration(rng, "projective+k2", 130, h)
    src = warp.array(full, dtype=warp.uint8, device="cpu")
    src_view = warp.array(ptr=src.ptr, shape=(n, h, 130, 1), strides=src.strides, dtype=warp.uint8, device="cpu")
    out = warp.empty((n, h, 136, 1), dtype=warp.uint8, device="cpu")
    out_view = warp.array(ptr=out.ptr, shape=(n, h, 130, 1), strides=out.strides, dtype=warp.uint8, device="cpu")
    corr = cc.Corrector(cal, (n, h, 130, 1), np.uint8, device="cpu")
    corr.configure(4, 4, quad=True)
    got = poisoned_runs(corr, src_view, out_view)
    assert np.array_equal(got[0][..., :130, :], got[1][..., :130, :]), "pixels of the last quads left unwritten"
    assert np.all(got[0][..., 130:, :] == 0) and np.all(got[1][..., 130:, :] == 255), "wrote beyond the view"
    for i in range(n):
        assert_close(got[0][i, :, :130], reference_correct(full[i, :, :130], cal.model, cal.params), np.uint8)
    plain = cc.Corrector(cal, (n, h, 130, 1), np.uint8, device="cpu")
    plain.configure(4, 4, quad=False)
    d = np.abs(plain(np.ascontiguousarray(full[:, :, :130])).astype(int) - got[0][..., :130, :])
    assert d.max() <= 1 and np.mean(d == 0) > 0.99
    odd = np.stack([smooth_image(rng, h, 131, 1, np.uint8) for _ in range(n)])
    cal_odd = random_calibration(rng, "projective+k2", 131, h)
    a = cc.Corrector(cal_odd, odd.shape, np.uint8, device="cpu")
    a.configure(4, 4, quad=True)
    b = cc.Corrector(cal_odd, odd.shape, np.uint8, device="cpu")
    b.configure(4, 4, quad=False)
    np.testing.assert_array_equal(a(odd), b(odd))


def test_quad_build_rejects_what_it_cannot_take(rng):
    frames = np.zeros((1, 8, 16, 3), np.uint8)
    cal = random_calibration(rng, "projective", 16, 8)
    with pytest.raises(ValueError, match="quad applies to the uint8 bilinear strip kernel on 1, 2 or 4 channels"):
        cc.Corrector(cal, frames.shape, np.uint8, device="cpu").configure(4, 1, quad=True)
    with pytest.raises(ValueError, match="strip 6"):
        cc.Corrector(cal, (1, 8, 16, 1), np.uint8, device="cpu").configure(6, 1, quad=True)
    with pytest.raises(ValueError, match="2 channels, strip 3"):
        cc.Corrector(cal, (1, 8, 16, 2), np.uint8, device="cpu").configure(3, 1, quad=True)
    with pytest.raises(ValueError, match="quad applies"):
        cc.Corrector(cal, (1, 8, 16, 1), np.uint16, device="cpu").configure(4, 1, quad=True)
    with pytest.raises(ValueError, match="the quad build is for 1, 2 or 4 channels"):
        kernels_module("strip_u8").get_kernel_strip(3, "constant", 11, quad=True)
    with pytest.raises(ValueError, match="the quad build is for 1, 2 or 4 channels"):
        kernels_module("strip_u8").get_kernel_strip(1, "constant", 11, strip=2, quad=True)


@pytest.mark.parametrize("layout", ["i420", "nv12"])
def test_yuv420_quad_builds_keep_the_planes(layout, rng):
    # every plane (one channel; NV12's chroma two) in the quad build: within one code value of the
    # byte build's planes, nearly always equal
    n, h, w = 5, 34, 40  # chroma planes of 17 x 20
    frames = rng.integers(0, 256, (n, h * 3 // 2, w), dtype=np.uint8)
    cal = random_calibration(rng, "projective+k2", w, h)
    ref = cc.Yuv420Corrector(cal, n, h, w, layout, device="cpu", frames_per_thread=4)(frames).astype(int)
    yc = cc.Yuv420Corrector(cal, n, h, w, layout, device="cpu", frames_per_thread=4)
    for plane in (yc.luma, yc.chroma):
        plane.configure(4, 4, quad=plane.quad_build_applies)
    assert yc.luma.fast_quad and yc.chroma.fast_quad
    d = np.abs(yc(frames).astype(int) - ref)
    assert d.max() <= 1 and np.mean(d == 0) > 0.99


@pytest.mark.parametrize("quad", [True, False])
def test_launch_pair_corrects_both_planes_as_two_launches_do(quad, rng):
    # I420's U and V planes in one launch (the quad build's planes = 2: each map evaluation serves
    # both planes) or, without the quad build, a launch each: the bytes of one launch a plane, in
    # both planes, every pixel written, nothing written past the second plane; 7 frames at 4 a
    # thread (a ragged group), the planes at one pitch in a packed buffer with a frame stride of its own
    n, h, w = 7, 17, 40
    pitch = h * w
    frame = 2 * pitch + 24  # a gap after the V plane
    buf = rng.integers(0, 256, n * frame, dtype=np.uint8)
    cal = random_calibration(rng, "projective+k2", w, h)
    corr = cc.Corrector(cal, (n, h, w, 1), np.uint8, device="cpu", border="replicate")
    corr.configure(4, 4, quad=quad)
    src = warp.array(buf, dtype=warp.uint8, device="cpu")
    out = warp.empty(n * frame, dtype=warp.uint8, device="cpu")

    def view(a, k):
        return warp.array(ptr=a.ptr + k * pitch, shape=(n, h, w, 1), strides=(frame, w, 1, 1), dtype=warp.uint8,
                          device="cpu")

    want = np.zeros((2, n, h, w, 1), np.uint8)
    for k in range(2):
        one = corr.empty_output()
        corr.launch(view(src, k), one)
        want[k] = one.numpy()
    got = []
    for value in (0, 255):
        out.numpy()[...] = value
        corr.launch_pair(view(src, 0), view(out, 0), pitch)
        got.append(out.numpy().reshape(n, frame).copy())
    for g in got:
        for k in range(2):
            np.testing.assert_array_equal(g[:, k * pitch:(k + 1) * pitch].reshape(n, h, w, 1), want[k])
    assert np.all(got[0][:, 2 * pitch:] == 0) and np.all(got[1][:, 2 * pitch:] == 255), "wrote past the planes"
    for bad in (0, -3, 2.0, True):
        with pytest.raises(ValueError, match=f"pitch must be a positive integer of elements, got {bad!r}"):
            corr.launch_pair(view(src, 0), view(out, 0), bad)
    with pytest.raises(ValueError, match="planes must be 1, or 2 with the quad build, got 2"):
        kernels_module("strip_u8").get_kernel_strip(1, "constant", 11, planes=2)


@pytest.mark.parametrize("layout", ["i420", "nv12"])
def test_yuv420_band_builds_give_the_same_planes(layout, rng):
    n, h, w = 5, 34, 26  # chroma planes of 17 rows
    frames = rng.integers(0, 256, (n, h * 3 // 2, w), dtype=np.uint8)
    cal = random_calibration(rng, "projective+k2", w, h)
    ref = cc.Yuv420Corrector(cal, n, h, w, layout, device="cpu", frames_per_thread=4)(frames)
    for band in (4, 16):
        yc = cc.Yuv420Corrector(cal, n, h, w, layout, device="cpu", frames_per_thread=4)
        for plane in (yc.luma, yc.chroma):
            plane.configure(plane.strip, plane.frames_per_thread, band=band)
        assert (yc.luma.band, yc.chroma.band) == (band, band)
        np.testing.assert_array_equal(yc(frames), ref, err_msg=f"band {band}")


def test_launch_cache_replays_only_what_still_holds(rng):
    # a buffer pair's first launch is plain, its second records, later ones replay the record:
    # they read the buffers' current contents; new rows (set_rows) and a new build (configure)
    # record anew; at most LAUNCH_CACHE pairs are kept, the oldest dropped
    limit = sys.modules["compcal_gpu.correct"].LAUNCH_CACHE
    n, h, w = 2, 20, 48
    frames = np.stack([smooth_image(rng, h, w, 3, np.uint8) for _ in range(n)])
    cal_a, cal_b = random_calibration(rng, "projective+k2", w, h), random_calibration(rng, "paper", w, h)
    corr = cc.Corrector(cal_a, frames.shape, np.uint8, device="cpu")
    want_a = cc.Corrector(cal_a, frames.shape, np.uint8, device="cpu")
    want_b = cc.Corrector(cal_b, frames.shape, np.uint8, device="cpu")
    src = warp.array(frames, dtype=warp.uint8, device="cpu")
    dst = corr.empty_output()
    corr.launch(src, dst)
    np.testing.assert_array_equal(dst.numpy(), want_a(frames))
    assert len(corr._launches) == 0  # seen once: launched, not recorded
    for data in (frames[::-1], frames):  # new contents, same buffers: the record, then its replay
        src.numpy()[...] = data
        dst.numpy()[...] = 7
        corr.launch(src, dst)
        assert len(corr._launches) == 1
        np.testing.assert_array_equal(dst.numpy(), want_a(data))
    corr.set_rows(want_b.rows)  # new rows: not the old rows' launch
    for _ in range(3):
        dst.numpy()[...] = 7
        corr.launch(src, dst)
        np.testing.assert_array_equal(dst.numpy(), want_b(frames))
    src.numpy()[...] = frames[::-1]
    corr.configure(corr.strip, 1)
    assert len(corr._launches) == 0
    outs = [corr.empty_output() for _ in range(limit + 3)]
    for o in outs + outs:
        corr.launch(src, o)
    assert len(corr._launches) == limit
    for o in outs:
        np.testing.assert_array_equal(o.numpy(), want_b(frames[::-1]))
    assert (src.ptr, tuple(src.shape), tuple(src.strides), outs[0].ptr) not in {k[:4] for k in corr._launches}
    # the YUV corrector's plane views: kept a buffer, the launches right for new contents
    yuv = rng.integers(0, 256, (n, h * 3 // 2, w), dtype=np.uint8)
    yc = cc.Yuv420Corrector(cal_a, n, h, w, device="cpu")
    ysrc = warp.array(yuv, dtype=warp.uint8, device="cpu")
    ydst = warp.empty(yuv.shape, dtype=warp.uint8, device="cpu")
    for data in (yuv, yuv[::-1]):
        ysrc.numpy()[...] = data
        yc.launch(ysrc, ydst)
        np.testing.assert_array_equal(ydst.numpy(), cc.correct_yuv420(data, cal_a, device="cpu"))
    assert len(yc._plane_views) == 2


def test_launch_cache_is_shared_safely_by_threads(rng):
    # the worker threads of a device share a Corrector (multi.CorrectorCache): launches from 6
    # threads on buffers of their own, more pairs than the cache keeps (evictions racing puts),
    # each output right. (The race the cache's lock closes sits between two bytecodes under the
    # GIL: a lock-free cache passed this too; it guards the outputs of shared use.)
    from concurrent.futures import ThreadPoolExecutor

    limit = sys.modules["compcal_gpu.correct"].LAUNCH_CACHE
    n, h, w = 1, 12, 40
    frames = np.stack([smooth_image(rng, h, w, 3, np.uint8) for _ in range(n)])
    cal = random_calibration(rng, "projective+k2", w, h)
    corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu")
    want = cc.Corrector(cal, frames.shape, np.uint8, device="cpu")(frames)
    src = warp.array(frames, dtype=warp.uint8, device="cpu")

    def work(_):
        outs = [corr.empty_output() for _ in range(limit // 2)]
        for _ in range(4):
            for o in outs:
                o.numpy()[...] = 7
                corr.launch(src, o)
                np.testing.assert_array_equal(o.numpy(), want)
        return len(outs)

    with ThreadPoolExecutor(6) as pool:
        assert sum(pool.map(work, range(6))) == 6 * (limit // 2)
    assert len(corr._launches) == limit


@pytest.mark.parametrize("dtype, interp, border", [(np.uint16, "bilinear", "reflect"), (np.float32, "bicubic", "constant"),
                                                   (np.uint8, "bicubic", "replicate")])
def test_generic_kernel_frames_per_thread_gives_the_same_values(dtype, interp, border, rng):
    # the float kernel's frame loop (map, taps and weights once a pixel): every frame of a ragged
    # batch written (two poison values), the same values as one frame a thread, the reference's accuracy
    n, h, w = 7, 17, 29
    frames = np.stack([smooth_image(rng, h, w, 3, dtype) for _ in range(n)])
    cal = random_calibration(rng, "projective+k2", w, h)
    fill = 0.25 * DTYPES[dtype]
    src = warp.array(frames, device="cpu")
    outs = []
    for fpt in (1, 3, 4, 8):
        corr = cc.Corrector(cal, frames.shape, dtype, device="cpu", interp=interp, border=border, fill=fill,
                            vectorize=False, frames_per_thread=fpt)
        assert corr.fast is None and corr.kernel_frames == min(fpt, n)
        dst = corr.empty_output()
        got = []
        for value in (0, 1):
            dst.numpy()[...] = value
            corr.launch(src, dst)
            got.append(dst.numpy().copy())
        np.testing.assert_array_equal(got[0], got[1])
        outs.append(got[0])
    for o in outs[1:]:
        np.testing.assert_array_equal(o, outs[0])
    for i in range(n):
        assert_close(outs[2][i], reference_correct(frames[i], cal.model, cal.params, interp=interp, border=border,
                                                   fill=fill), dtype)


@pytest.mark.parametrize("layout", ["i420", "nv12"])
def test_yuv420_frames_per_thread_gives_the_same_planes(layout, rng):
    # both planes' kernels sample each position in several frames: the same bytes as one frame a
    # thread, on a batch of 5 (no multiple of 4)
    n, h, w = 5, 18, 26
    frames = rng.integers(0, 256, (n, h * 3 // 2, w), dtype=np.uint8)
    cal = random_calibration(rng, "projective+k2", w, h)
    one = cc.Yuv420Corrector(cal, n, h, w, layout, device="cpu", frames_per_thread=1)
    four = cc.Yuv420Corrector(cal, n, h, w, layout, device="cpu", frames_per_thread=4)
    assert (four.luma.kernel_frames, four.chroma.kernel_frames, one.luma.kernel_frames) == (4, 4, 1)
    np.testing.assert_array_equal(four(frames), one(frames))
    with pytest.raises(ValueError, match="frames_per_thread must be an integer of at least 1, got 0"):
        cc.Yuv420Corrector(cal, n, h, w, layout, device="cpu", frames_per_thread=0)


def test_yuv420_overlap_is_for_cuda_devices_only(rng):
    # the chroma launch beside the luma launch needs streams: off by default on the CPU device,
    # refused when asked for there, and a bool (or None) otherwise
    cal = random_calibration(rng, "projective", 26, 18)
    assert cc.Yuv420Corrector(cal, 2, 18, 26, device="cpu").overlap is False
    assert cc.Yuv420Corrector(cal, 2, 18, 26, device="cpu", overlap=False).overlap is False
    with pytest.raises(ValueError, match="overlap needs a CUDA device"):
        cc.Yuv420Corrector(cal, 2, 18, 26, device="cpu", overlap=True)
    for bad in (1, "yes"):
        with pytest.raises(ValueError, match=f"overlap must be True, False or None, got {bad!r}"):
            cc.Yuv420Corrector(cal, 2, 18, 26, device="cpu", overlap=bad)


def test_strip_kernel_frames_per_thread_is_one_for_per_frame_rows(rng):
    # rows of their own per frame cannot share a map; frames_per_thread must be at least 1
    frames = np.stack([smooth_image(rng, 12, 40, 3, np.uint8) for _ in range(3)])
    cals = [random_calibration(rng, "projective", 40, 12) for _ in range(3)]
    corr = cc.Corrector(cals, frames.shape, np.uint8, device="cpu", frames_per_thread=8)
    assert corr.kernel_frames == 1
    out = corr(frames)
    for i in range(3):
        assert_close(out[i], reference_correct(frames[i], cals[i].model, cals[i].params), np.uint8)
    for bad in (0, 2.5, "4", True):
        with pytest.raises(ValueError, match=f"frames_per_thread must be an integer of at least 1, got {bad!r}"):
            cc.Corrector(cals[0], frames.shape, np.uint8, device="cpu", frames_per_thread=bad)
    with pytest.raises(ValueError, match="frames must be 1 with per-frame rows"):
        kernels_module("strip_u8").get_kernel_strip(3, "constant", 11, False, 4, True, frames=2)
    with pytest.raises(ValueError, match="frames must be at least 1, got 0"):
        kernels_module("remap").get_kernel(warp.uint8, 3, "bilinear", "constant", 0)
    slow = cc.Corrector(cals, frames.shape, np.uint8, device="cpu", frames_per_thread=8, vectorize=False)
    assert slow.kernel_frames == 1
    out = slow(frames)
    for i in range(3):
        assert_close(out[i], reference_correct(frames[i], cals[i].model, cals[i].params), np.uint8)


def test_magic_division_constants_divide_exactly(rng):
    # the CUDA branch of kernels.strip_u8.divide, emulated with Python integers, against //

    divisor_magic = kernels_module("strip_u8").divisor_magic
    divisors = [1, 2, 3, 5, 7, 30, 32, 960, 1080, 2160, 4095, 65537, 2 ** 31 - 1] + list(rng.integers(1, 2 ** 20, 40))
    for d in divisors:
        _, m, s1, s2 = divisor_magic(int(d))
        i = np.concatenate([rng.integers(0, 2 ** 31, 2000), [0, 1, d - 1, d, d + 1, 2 ** 31 - 1]]).astype(object)
        i = [int(v) for v in i if v >= 0]
        for v in i:
            t = (m * v) >> 32
            assert (t + ((v - t) >> s1)) >> s2 == v // int(d), (d, v)
    with pytest.raises(ValueError, match="divisor must be positive"):
        divisor_magic(0)


def _masked_reference(img, cal, mask, **kw):
    """reference_correct with the pixels of ``mask`` (H, W) sampled far outside the input."""
    h, w, _ = img.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    with np.errstate(all="ignore"):  # the horizon case divides by zero on the horizon itself
        d = cal.model.forward(cal.params, np.column_stack([xs.ravel(), ys.ravel()]))
    d[mask.ravel()] = -100.0
    from reference import sample

    return sample(img, d[:, 0].reshape(h, w), d[:, 1].reshape(h, w), **kw), d


@pytest.mark.parametrize("dtype, interp", [(np.uint8, "bilinear"), (np.uint8, "bicubic"), (np.float32, "bilinear")])
@pytest.mark.parametrize("case", ["fold", "tangential fold", "horizon"])
@pytest.mark.parametrize("border", ["constant", "replicate"])
def test_no_image_beyond_the_fold_or_the_horizon(case, dtype, interp, border, rng):
    # beyond the radial map's fold (r > 1 / sqrt(-3 k): the map turns back) and on or behind the
    # planar part's horizon (1 + c1 x <= 0) the model has no image: those pixels are outside the
    # input (fill, or the replicated edge), never the photo mirrored
    w, h = 160, 120
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    if case == "fold":
        k = -1e-4
        cal = cc.Calibration("radial", MODELS["radial"].pack({"k": k, "xc": 79.5, "yc": 59.5}), (w, h))
        t = ((xs - 79.5) ** 2 + (ys - 59.5) ** 2) * (-3 * k)  # (r / fold)^2
    elif case == "tangential fold":  # the decentring terms move the fold: the disk inside it (lens_fold)
        from compcal_gpu.inverse import lens_fold

        prm = MODELS["radial+k2+p"].pack({"k": -1e-4, "p1": 2e-3, "p2": -1e-3, "xc": 79.5, "yc": 59.5})
        cal = cc.Calibration("radial+k2+p", prm, (w, h))
        fold = lens_fold(MODELS["radial+k2+p"].expand(prm))
        assert abs(fold - 1 / np.sqrt(3e-4)) > 2  # not the radial fold
        t = ((xs - 79.5) ** 2 + (ys - 59.5) ** 2) / fold ** 2
    else:
        # behind the horizon (x > 110) the homography's sign flips bring the photo back in view
        cal = cc.Calibration("projective", MODELS["projective"].pack({"c1": -1 / 110.0, "a3": -200.0, "b2": -1.3,
                                                                       "xc": 80, "yc": 60}), (w, h))
        t = xs / 110.0  # 1 + c1 x <= 0: t >= 1 on or behind the horizon
    mask = t >= 1
    edge = np.abs(t - 1) < 2e-3  # float32 and float64 may decide a pixel on the line differently
    img = smooth_image(rng, h, w, 3, dtype)
    fill = 64.0 if dtype == np.uint8 else 0.25  # an integer fill: the strip kernel takes uint8 bilinear
    ref, d = _masked_reference(img, cal, mask, interp=interp, border=border, fill=fill)
    # without the rule some of those pixels would show the photo
    with np.errstate(all="ignore"):
        raw = cal.model.forward(cal.params, np.column_stack([xs.ravel(), ys.ravel()]))
    seen = (raw[:, 0] > 2) & (raw[:, 0] < w - 3) & (raw[:, 1] > 2) & (raw[:, 1] < h - 3)
    assert (seen & mask.ravel()).sum() > 200
    out = cc.correct(img, cal, device="cpu", interp=interp, border=border, fill=fill)
    if dtype == np.uint8 and interp == "bilinear":
        assert cc.Corrector(cal, (1, h, w, 3), dtype, device="cpu", fill=fill).fast is not None  # the strip kernel
    keep = ~edge
    assert_close(out[keep], ref[keep], dtype)
    # the exported maps say the same: -1 (outside) where there is no image
    mx, my = cc.remap_maps(cal, (w, h))
    assert np.all(mx[mask & ~edge] == -1) and np.all(mx[~mask & ~edge] != -1)


def test_guarded_strip_kernel_only_where_needed(rng):
    from compcal_gpu.correct import kernel_rows, reaches_no_image
    from compcal_gpu.geometry import output_geometry

    def needs(cal):
        g = output_geometry(cal.model, cal.params, cal.size, None, "same", None, None)
        return reaches_no_image(kernel_rows([cal], g), g.size)

    m = MODELS["radial"]
    assert not needs(cc.Calibration("radial", m.pack({"k": -1e-5, "xc": 79.5, "yc": 59.5}), (160, 120)))
    assert needs(cc.Calibration("radial", m.pack({"k": -1e-4, "xc": 79.5, "yc": 59.5}), (160, 120)))
    for _ in range(20):  # the random models of the reference tests keep the unguarded kernel
        w, h = int(rng.integers(20, 200)), int(rng.integers(20, 200))
        assert not needs(random_calibration(rng, "projective+k2", w, h))


def test_quad_frames_default_follows_the_plane_size():
    # the quad build's frames a thread on a GPU: 16 for 4K planes and larger, 8 for smaller ones,
    # 4 for RGBA (H100, session 21); 8 on the CPU device
    correct_mod = sys.modules["compcal_gpu.correct"]
    assert correct_mod.quad_frames_default("cuda", (16, 2160, 3840, 1)) == 16
    assert correct_mod.quad_frames_default("cuda", (16, 2160, 4096, 2)) == 16
    assert correct_mod.quad_frames_default("cuda", (16, 1080, 1920, 1)) == 8
    assert correct_mod.quad_frames_default("cuda", (16, 2159, 3840, 1)) == 8
    assert correct_mod.quad_frames_default("cuda", (8, 2160, 3840, 4)) == 4
    assert correct_mod.quad_frames_default("cpu", (16, 2160, 3840, 1)) == 8
    assert correct_mod.quad_frames_default("cpu", (8, 2160, 3840, 4)) == 8

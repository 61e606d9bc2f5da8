"""The GPU TIFF path (kernels/tiff_lzw.py, compcal_gpu/gpu_tiff.py, compcal_gpu/tiff_file.py) on
Warp's CPU device, against libtiff (through OpenImageIO and OpenCV) as the independent codec."""
import os
import struct

import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.batch import BatchOptions, correct_files, plan_jobs
from compcal_gpu.correct import resolve_device
from compcal_gpu.gpu_tiff import TiffCodec, read_tiff
from compcal_gpu.images import read_image
from compcal_gpu.models import MODELS
from compcal_gpu.multi import CorrectorCache
from compcal_gpu.tiff_file import NotForGpu, read_layout, tiff_parts

oiio = pytest.importorskip("OpenImageIO")
W, H = 37, 23


def oiio_write(path, a, **attrs):
    """An OpenImageIO (libtiff) TIFF of ``a`` (H, W, C) with these spec attributes."""
    spec = oiio.ImageSpec(a.shape[1], a.shape[0], a.shape[2], oiio.UINT16 if a.dtype == np.uint16 else oiio.UINT8)
    for k, v in attrs.items():
        spec.attribute(k, v)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec) and out.write_image(a)
    out.close()


def libtiff_pixels(path, c):
    inp = oiio.ImageInput.open(str(path))
    try:
        return np.asarray(inp.read_image(0, 0, 0, c, oiio.UNKNOWN)).reshape(inp.spec().height, inp.spec().width, c)
    finally:
        inp.close()


def identity(w=W, h=H):
    return CorrectorCache(cc.Calibration("projective", MODELS["projective"].identity((w / 2, h / 2)), (w, h)))


def through_codec(src, dst, cache, **run):
    out = TiffCodec(resolve_device("cpu")).run(cache, [read_tiff(str(src), False)], **run)[0]
    assert out is not None
    with open(dst, "wb") as f:
        f.writelines(out.parts)
    out.block.release()


def test_read_layout_of_libtiff_files(tmp_path, rng):
    import cv2

    a = (rng.random((H, W, 3)) * 65535).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "cv.tif"), a)  # OpenCV: LZW, horizontal predictor
    oiio_write(tmp_path / "none.tif", a[..., :1].copy(), compression="none", **{"tiff:RowsPerStrip": 4})
    L = read_layout((tmp_path / "cv.tif").read_bytes())
    assert (L.width, L.height, L.channels, L.bps, L.compression, L.predictor, L.big) == (W, H, 3, 2, 5, 2, False)
    assert len(L.offsets) == -(-H // L.rows_per_strip)
    L = read_layout((tmp_path / "none.tif").read_bytes())
    assert (L.channels, L.compression, L.predictor, L.rows_per_strip) == (1, 1, 1, 4)
    np.testing.assert_array_equal(L.counts, [4 * W * 2] * 5 + [3 * W * 2])


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("c", [1, 3, 4])
def test_libtiff_files_decode_and_encode_exactly(tmp_path, rng, dtype, c):
    """libtiff's strips (OpenCV's and OpenImageIO's writers: LZW with and without the predictor,
    several strip heights, uncompressed) through our decoder and encoder with the identity
    correction: libtiff reads back the input's pixels exactly."""
    import cv2

    top = 255 if dtype == np.uint8 else 65535
    a = (rng.random((H, W, c)) * top).astype(dtype)
    a[:, : W // 2] = a[:1, : W // 2]  # runs, so that codes grow long
    cases = {"cv2": None, "none": dict(compression="none"),
             "lzw1": {"compression": "lzw", "tiff:Predictor": 1, "tiff:RowsPerStrip": 5},
             "lzw2": {"compression": "lzw", "tiff:Predictor": 2, "tiff:RowsPerStrip": 1}}
    for name, attrs in cases.items():
        src, dst = tmp_path / f"{name}.tif", tmp_path / f"{name}.out.tif"
        if attrs is None:
            cv2.imwrite(str(src), a[..., [2, 1, 0, 3][:c]] if c > 1 else a[..., 0])
        else:
            oiio_write(src, a, **attrs)
        ref = libtiff_pixels(src, c)
        np.testing.assert_array_equal(ref, a)
        through_codec(src, dst, identity())
        got = read_layout(dst.read_bytes())
        want = read_layout(src.read_bytes())
        assert (got.compression, got.predictor) == (want.compression, want.predictor), name
        np.testing.assert_array_equal(libtiff_pixels(dst, c), a, err_msg=name)


@pytest.mark.parametrize("predictor", [1, 2])
def test_long_strips_clear_the_string_table(tmp_path, rng, predictor):
    """Noise in strips of 72 KB fills the 4,094-entry table several times a strip (Clear codes
    and width resets inside a strip), both in libtiff's streams and ours."""
    w, h = 300, 40
    a = (rng.random((h, w, 3)) * 65535).astype(np.uint16)
    src, dst = tmp_path / "big.tif", tmp_path / "big.out.tif"
    oiio_write(src, a, compression="lzw", **{"tiff:Predictor": predictor, "tiff:RowsPerStrip": h})
    assert read_layout(src.read_bytes()).rows_per_strip == h
    through_codec(src, dst, identity(w, h))
    L = read_layout(dst.read_bytes())
    assert L.rows_per_strip == 8192 // (w * 6)  # the input's strips were over KEEP_STRIP_BYTES
    np.testing.assert_array_equal(libtiff_pixels(dst, 3), a)
    # a single strip of the whole image, coded by us: libtiff reads it too
    from compcal_gpu import gpu_tiff

    gpu_tiff.KEEP_STRIP_BYTES, saved = 1 << 30, gpu_tiff.KEEP_STRIP_BYTES
    try:
        through_codec(src, dst, identity(w, h))
    finally:
        gpu_tiff.KEEP_STRIP_BYTES = saved
    assert read_layout(dst.read_bytes()).rows_per_strip == h
    np.testing.assert_array_equal(libtiff_pixels(dst, 3), a)


def _big_endian_copy(src, dst, compression):
    """``src`` (little-endian, uncompressed) rewritten most significant byte first by hand: the
    samples byte-swapped with numpy and the IFD by :func:`tiff_parts`."""
    L = read_layout(src.read_bytes())
    data = src.read_bytes()
    strips = [np.frombuffer(data[o:o + n], "<u2").astype(">u2").tobytes() for o, n in zip(L.offsets, L.counts)]
    L.big = True
    L.entries = [(t, ty, cnt, _swap(raw, ty)) for t, ty, cnt, raw in L.entries]
    L.compression = compression
    with open(dst, "wb") as f:
        f.writelines(tiff_parts(L, L.width, L.height, L.rows_per_strip, [len(s) for s in strips], b"".join(strips)))


def _swap(raw, typ):
    size = {3: 2, 8: 2, 4: 4, 9: 4, 11: 4, 5: 4, 10: 4, 12: 8}.get(typ)
    if size is None:
        return raw
    return np.frombuffer(raw, f"<u{size}").astype(f">u{size}").tobytes()


def test_big_endian_files(tmp_path, rng):
    a = (rng.random((H, W, 3)) * 65535).astype(np.uint16)
    oiio_write(tmp_path / "le.tif", a, compression="none", **{"tiff:RowsPerStrip": 3})
    _big_endian_copy(tmp_path / "le.tif", tmp_path / "be.tif", 1)
    assert (tmp_path / "be.tif").read_bytes()[:2] == b"MM"
    np.testing.assert_array_equal(libtiff_pixels(tmp_path / "be.tif", 3), a)  # our writer, read by libtiff
    through_codec(tmp_path / "be.tif", tmp_path / "be.out.tif", identity())
    out = tmp_path / "be.out.tif"
    assert out.read_bytes()[:2] == b"MM" and read_layout(out.read_bytes()).big
    np.testing.assert_array_equal(libtiff_pixels(out, 3), a)


def test_gpu_path_matches_the_host_path(tmp_path, rng):
    """A real correction through correct_files: the GPU TIFF path's pixels equal OpenImageIO's host
    path's exactly (the same kernels correct both), in every output mode, with the metadata kept."""
    from test_batch import calibration, smooth

    (tmp_path / "in").mkdir()
    imgs = {"rgb16.tif": smooth(rng, H, W, 3, np.uint16), "grey8.tif": smooth(rng, H, W, 1, np.uint8),
            "rgba8.tif": smooth(rng, H, W, 4, np.uint8)}
    for name, a in imgs.items():
        oiio_write(tmp_path / "in" / name, a, compression="lzw", Orientation=6, ImageDescription="plate 7",
                   XResolution=300.0, YResolution=300.0, ResolutionUnit="in", **{"tiff:RowsPerStrip": 2})
    cal = calibration(W, H)
    cal.save(tmp_path / "c.json")
    for mode in ("same", "full"):
        for codecs in ("gpu", "cpu"):
            jobs, _ = plan_jobs([str(tmp_path / "in")], str(tmp_path / f"{codecs}-{mode}"), str(tmp_path / "c.json"))
            s = correct_files(cal, jobs, BatchOptions(device="cpu", codecs=codecs, tiff_batch=2, jobs=2, mode=mode))
            assert s.done == 3 and not s.failed, s.failed
        for name, a in imgs.items():
            g = read_image(tmp_path / f"gpu-{mode}" / name)
            h = read_image(tmp_path / f"cpu-{mode}" / name)
            np.testing.assert_array_equal(g.pixels, h.pixels, err_msg=f"{mode} {name}")
            ref = cc.correct(a, cal, device="cpu", mode=mode)
            np.testing.assert_array_equal(g.pixels, ref)
            assert g.spec.get_int_attribute("Orientation") == 6
            assert g.spec.get_string_attribute("ImageDescription") == "plate 7"
            assert g.spec.get_float_attribute("XResolution") == 300.0
            assert g.spec.get_string_attribute("compression") == "lzw"
            # the GPU path copies the input's tags byte for byte
            raw = {t: v for t, _, _, v in read_layout((tmp_path / "in" / name).read_bytes()).entries}
            out = {t: v for t, _, _, v in read_layout((tmp_path / f"gpu-{mode}" / name).read_bytes()).entries}
            assert raw == out


def test_no_metadata_keeps_only_the_pixel_tags(tmp_path, rng):
    from test_batch import calibration, smooth

    (tmp_path / "in").mkdir()
    a = smooth(rng, H, W, 3, np.uint16)
    oiio_write(tmp_path / "in" / "a.tif", a, compression="lzw", ImageDescription="plate 7", Orientation=3)
    cal = calibration(W, H)
    cal.save(tmp_path / "c.json")
    jobs, _ = plan_jobs([str(tmp_path / "in")], str(tmp_path / "out"), str(tmp_path / "c.json"))
    s = correct_files(cal, jobs, BatchOptions(device="cpu", codecs="gpu", metadata=False))
    assert s.done == 1
    tags = {t for t, *_ in read_layout((tmp_path / "out" / "a.tif").read_bytes()).entries}
    assert tags == {258, 259, 262, 277, 284, 317} | ({339} & tags)
    np.testing.assert_array_equal(read_image(tmp_path / "out" / "a.tif").pixels, cc.correct(a, cal, device="cpu"))


def _ifd_patch(data, tag, value):
    """``data`` with the first IFD's SHORT/LONG entry ``tag`` set to ``value`` (little-endian)."""
    data = bytearray(data)
    ifd = struct.unpack("<I", data[4:8])[0]
    for k in range(struct.unpack("<H", data[ifd:ifd + 2])[0]):
        at = ifd + 2 + 12 * k
        t, typ = struct.unpack("<HH", data[at:at + 4])
        if t == tag:
            data[at + 8:at + 12] = struct.pack("<H", value).ljust(4, b"\0") if typ == 3 else struct.pack("<I", value)
    return bytes(data)


def test_layouts_the_gpu_path_does_not_take(tmp_path, rng):
    a = (rng.random((H, W, 3)) * 255).astype(np.uint8)
    oiio_write(tmp_path / "ok.tif", a, compression="lzw")
    ok = (tmp_path / "ok.tif").read_bytes()
    f = (rng.random((H, W, 1))).astype(np.float32)
    spec = oiio.ImageSpec(W, H, 1, oiio.FLOAT)
    out = oiio.ImageOutput.create(str(tmp_path / "f.tif"))
    out.open(str(tmp_path / "f.tif"), spec)
    out.write_image(f)
    out.close()
    tiled = oiio.ImageSpec(W, H, 3, oiio.UINT8)
    tiled.tile_width = tiled.tile_height = 16
    out = oiio.ImageOutput.create(str(tmp_path / "t.tif"))
    out.open(str(tmp_path / "t.tif"), tiled)
    out.write_image(a)
    out.close()
    cases = {"not a TIFF file": b"\x89PNG\r\n\x1a\n" + bytes(40), "bits a sample": (tmp_path / "f.tif").read_bytes(),
             "tiled": (tmp_path / "t.tif").read_bytes(), "beyond the end": ok[: len(ok) // 2],
             "compression 8": _ifd_patch(ok, 259, 8), "planar": _ifd_patch(ok, 284, 2),
             "more than one image": ok[:4] + ok[4:8] + ok[8:]}
    ifd = struct.unpack("<I", ok[4:8])[0]
    n = struct.unpack("<H", ok[ifd:ifd + 2])[0]
    multi = bytearray(ok)
    multi[ifd + 2 + 12 * n:ifd + 6 + 12 * n] = struct.pack("<I", 8)  # a second IFD pointer
    cases["more than one image"] = bytes(multi)
    for typ in (13, 99):  # an IFD offset this path would not move; a type no TIFF version has
        retyped = bytearray(ok)
        for k in range(n):
            if struct.unpack("<H", ok[ifd + 2 + 12 * k:ifd + 4 + 12 * k])[0] == 284:
                retyped[ifd + 4 + 12 * k:ifd + 6 + 12 * k] = struct.pack("<H", typ)
        cases[f"tag 284 has field type {typ}"] = bytes(retyped)
    for reason, data in cases.items():
        with pytest.raises(NotForGpu, match=reason):
            read_layout(data)
    with pytest.raises(NotForGpu, match="the decoder takes 100"):
        read_layout(ok, max_strip_bytes=100)


def test_broken_strips_go_to_the_host_path_and_are_reported(tmp_path, rng):
    """A file whose LZW data is garbage (the GPU decoder flags its strips) and a truncated file
    (its layout points past the end): OpenImageIO gets them, fails, and the batch reports each by
    name on one line; the good file is written."""
    from test_batch import calibration, smooth

    (tmp_path / "in").mkdir()
    a = smooth(rng, H, W, 3, np.uint16)
    oiio_write(tmp_path / "in" / "good.tif", a, compression="lzw", **{"tiff:RowsPerStrip": 4})
    data = bytearray((tmp_path / "in" / "good.tif").read_bytes())
    L = read_layout(bytes(data))
    for o, n in zip(L.offsets, L.counts):
        data[o + 2:o + n] = rng.integers(0, 256, n - 2, dtype=np.uint8).tobytes()
    (tmp_path / "in" / "garbage.tif").write_bytes(bytes(data))
    (tmp_path / "in" / "short.tif").write_bytes((tmp_path / "in" / "good.tif").read_bytes()[:-700])
    # the GPU decoder alone: the garbage file's strips fail
    item = read_tiff(str(tmp_path / "in" / "garbage.tif"), False)
    cal = calibration(W, H)
    assert TiffCodec(resolve_device("cpu")).run(CorrectorCache(cal), [item]) == [None]
    cal.save(tmp_path / "c.json")
    jobs, _ = plan_jobs([str(tmp_path / "in")], str(tmp_path / "out"), str(tmp_path / "c.json"))
    s = correct_files(cal, jobs, BatchOptions(device="cpu", codecs="gpu", tiff_batch=3, jobs=1))
    failed = {os.path.basename(f["file"]): f["error"] for f in s.failed}
    assert s.done + len(failed) == 3 and "good.tif" not in failed
    for name, err in failed.items():
        assert name in err and "\n" not in err
        assert not (tmp_path / "out" / name).exists()
    np.testing.assert_array_equal(read_image(tmp_path / "out" / "good.tif").pixels, cc.correct(a, cal, device="cpu"))
    assert "short.tif" in failed  # OpenImageIO cannot read the cut strips either


def test_exif_tiffs_take_the_gpu_path_with_their_exif(tmp_path, rng):
    # EXIF TIFFs went to the host path (their EXIF IFD's offsets would move); the GPU path now
    # writes the IFD anew after IFD0, every entry's bytes as the input's
    from test_batch import _plain_tiff, calibration, smooth

    from compcal_gpu.tiff_file import add_exif, exif_entries

    (tmp_path / "in").mkdir()
    a = smooth(rng, H, W, 3, np.uint8)
    for order, name in (("<", "e.tif"), (">", "mm.tif")):
        _plain_tiff(tmp_path / "in" / name, a, order)
        add_exif(tmp_path / "in" / name, (order, [(33434, 5, 1, struct.pack(order + "II", 1, 100)),
                                                   (34855, 3, 1, struct.pack(order + "H", 640)),
                                                   (37510, 7, 9, b"ASCII\0\0\0x")]))
        layout = read_layout((tmp_path / "in" / name).read_bytes())
        assert [e[0] for e in layout.exif] == [33434, 34855, 37510]
    cal = calibration(W, H)
    cal.save(tmp_path / "c.json")
    jobs, _ = plan_jobs([str(tmp_path / "in")], str(tmp_path / "out"), str(tmp_path / "c.json"))
    s = correct_files(cal, jobs, BatchOptions(device="cpu", codecs="gpu"))
    assert s.done == 2 and not s.failed
    for name in ("e.tif", "mm.tif"):
        src, dst = tmp_path / "in" / name, tmp_path / "out" / name
        out = read_image(dst)
        assert abs(out.spec.get_float_attribute("ExposureTime") - 0.01) < 1e-9
        assert tuple(out.spec.getattribute("Exif:ISOSpeedRatings")) == (640,)
        np.testing.assert_array_equal(out.pixels, cc.correct(a, cal, device="cpu"))
        assert exif_entries(dst) == exif_entries(src)
        # the GPU path's output: the input's IFD0 entries byte for byte (OpenImageIO's would differ)
        assert read_layout(dst.read_bytes()).entries == read_layout(src.read_bytes()).entries
    # without metadata: no EXIF IFD
    jobs, _ = plan_jobs([str(tmp_path / "in")], str(tmp_path / "bare"), str(tmp_path / "c.json"))
    assert not correct_files(cal, jobs, BatchOptions(device="cpu", codecs="gpu", metadata=False)).failed
    assert exif_entries(tmp_path / "bare" / "e.tif") is None


def test_tiff_batch_is_validated():
    with pytest.raises(ValueError, match="tiff_batch must be at least 1, got 0"):
        BatchOptions(tiff_batch=0)


def test_host_blocks_are_reused_after_release():
    from compcal_gpu.buffers import HostPool

    pool = HostPool(pinned=False)
    a = pool.take(1000, users=2)
    assert a.view.size == 1000
    a.release()
    b = pool.take(1000)
    assert b.array is not a.array  # a still has a user
    a.release()
    c = pool.take(900)
    assert c.array is a.array and c.view.size == 900


def test_gpu_tiff_path_over_a_device_list(tmp_path, rng):
    """The multi-device code path (the same device twice, as CI can run it): the same files as one
    device, byte for byte."""
    from test_batch import calibration, smooth

    (tmp_path / "in").mkdir()
    for i in range(5):
        oiio_write(tmp_path / "in" / f"{i}.tif", smooth(rng, H, W, 3, np.uint16), compression="lzw")
    cal = calibration(W, H)
    cal.save(tmp_path / "c.json")
    for name, devices in (("one", "cpu"), ("two", "cpu,cpu")):
        jobs, _ = plan_jobs([str(tmp_path / "in")], str(tmp_path / name), str(tmp_path / "c.json"))
        s = correct_files(cal, jobs, BatchOptions(device=devices, codecs="gpu", tiff_batch=2, jobs=2))
        assert s.done == 5 and not s.failed
    for i in range(5):
        assert (tmp_path / "one" / f"{i}.tif").read_bytes() == (tmp_path / "two" / f"{i}.tif").read_bytes()

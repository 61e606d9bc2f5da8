"""The Warp JPEG encoder on Warp's CPU device, against libjpeg-turbo (OpenCV) and a float64 numpy
reference of the quantised DCT."""
import cv2
import numpy as np
import pytest

warp = pytest.importorskip("warp")

from compcal_gpu import jpeg_encode  # noqa: E402
from compcal_gpu.jpeg_encode import SUBSAMPLINGS, WarpJpegEncoder, jpeg_tables  # noqa: E402

FACTORS = {"4:4:4": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444, "4:2:2": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422,
           "4:2:0": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, "4:4:0": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_440,
           "4:1:1": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_411}


@pytest.fixture(scope="module")
def enc():
    return WarpJpegEncoder(warp.get_device("cpu"))


def photo_like(rng, h, w):
    """Smooth gradients, an edge and some noise: what JPEG is made for, with some detail."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.stack([128 + 100 * np.sin(x / 17 + y / 29), 128 + 90 * np.cos(x / 11 - y / 23),
                    60 + 120 * ((x + 2 * y) % 64 < 32)], axis=-1)
    return np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)


def libjpeg(img, quality, sub):
    # cv2.imencode(".jpg", BGR, [IMWRITE_JPEG_QUALITY, q, IMWRITE_JPEG_SAMPLING_FACTOR, f]): libjpeg-turbo
    ok, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality,
                                                     cv2.IMWRITE_JPEG_SAMPLING_FACTOR, FACTORS[sub]])
    return buf.tobytes()


def decode(data):
    out = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert out is not None, "not a decodable JPEG"
    return out[:, :, ::-1]


@pytest.mark.parametrize("sub", sorted(SUBSAMPLINGS))
@pytest.mark.parametrize("quality", [50, 95])
@pytest.mark.parametrize("shape", [(101, 157), (16, 16), (1, 1), (9, 35)])
def test_decodes_like_libjpeg(enc, rng, sub, quality, shape):
    """libjpeg-turbo decodes our stream to the size and, within the DCT's rounding, to what its
    own encoder gives at that quality; the error against the source is libjpeg's, give or take
    a little."""
    img = photo_like(rng, *shape)
    ours = enc.encode(warp.array(img[None], dtype=warp.uint8, device="cpu"), quality, sub)[0]
    theirs = libjpeg(img, quality, sub)
    a, b = decode(ours), decode(theirs)
    assert a.shape == img.shape
    err_a = np.abs(a.astype(int) - img).mean()
    err_b = np.abs(b.astype(int) - img).mean()
    slack = 0.1 if img.size > 1000 else 1.0  # a pixel or two: one rounding step is a big share
    assert err_a <= 1.05 * err_b + slack
    assert np.abs(a.astype(int) - b).mean() <= 0.5 * err_b + 5 * slack
    if img.size > 1000:
        assert 0.85 < len(ours) / len(theirs) < 1.15  # the same tables: about the same size


def reference_quantised(img, quality, sub):
    """(MCUs, blocks an MCU, 64) in float64: JFIF YCbCr, chroma averaged over its cell, edges
    replicated, level shift, orthonormal 2-D DCT-II, divided by libjpeg's table, rounded half
    away from zero, zigzag order."""
    hm, vm = SUBSAMPLINGS[sub]
    t = jpeg_tables(quality, sub)
    h, w, _ = img.shape
    mx, my = -(-w // (8 * hm)), -(-h // (8 * vm))
    pad = np.pad(img.astype(np.float64), ((0, my * 8 * vm - h), (0, mx * 8 * hm - w), (0, 0)), mode="edge")
    r, g, b = pad[..., 0], pad[..., 1], pad[..., 2]
    ycc = [0.299 * r + 0.587 * g + 0.114 * b, -0.168736 * r - 0.331264 * g + 0.5 * b + 128,
           0.5 * r - 0.418688 * g - 0.081312 * b + 128]
    chroma = [c.reshape(my * 8, vm, mx * 8, hm).mean(axis=(1, 3)) for c in ycc[1:]]
    u = np.arange(8)
    d = 0.5 * np.where(u[:, None] == 0, np.sqrt(0.5), 1.0) * np.cos((2 * u[None, :] + 1) * u[:, None] * np.pi / 16)

    def q(block, table):
        s = d @ (block - 128.0) @ d.T
        v = s.ravel() / table
        return (np.sign(v) * np.floor(np.abs(v) + 0.5))[jpeg_encode.ZIGZAG]

    out = []
    for j in range(my):
        for i in range(mx):
            blocks = [q(ycc[0][(j * vm + by) * 8:(j * vm + by + 1) * 8, (i * hm + bx) * 8:(i * hm + bx + 1) * 8], t.qt[0])
                      for by in range(vm) for bx in range(hm)]
            blocks += [q(c[j * 8:(j + 1) * 8, i * 8:(i + 1) * 8], t.qt[1]) for c in chroma]
            out.append(blocks)
    return np.array(out)


@pytest.mark.parametrize("sub", ["4:2:0", "4:4:4", "4:2:2"])
def test_quantised_coefficients_match_float64(enc, rng, sub):
    img = photo_like(rng, 37, 50)
    got = enc.quantised(warp.array(img[None], dtype=warp.uint8, device="cpu"), 90, sub)[0]
    want = reference_quantised(img, 90, sub)
    assert got.shape == want.shape
    diff = np.abs(got.astype(np.int64) - want)
    assert diff.max() <= 1 and np.count_nonzero(diff) <= 0.002 * diff.size  # float32 at rounding ties


def test_batch_keeps_images_apart(enc, rng):
    imgs = np.stack([photo_like(rng, 40, 56) for _ in range(3)])
    imgs[1] = 255 - imgs[1]
    imgs[2] = imgs[2][::-1]
    out = [decode(d).astype(int) for d in enc.encode(warp.array(imgs, dtype=warp.uint8, device="cpu"), 95, "4:2:0")]
    for k, img in enumerate(imgs):
        err_ref = np.abs(decode(libjpeg(img, 95, "4:2:0")).astype(int) - img).mean()
        assert np.abs(out[k] - img).mean() <= 1.05 * err_ref + 0.1
        assert all(np.abs(out[k] - other).mean() > 10 for j, other in enumerate(imgs) if j != k)


def test_restart_markers(enc, rng, monkeypatch):
    # 15 MCUs of 4:2:0 (3 x 5) in segments of 3 (whole rows here): RST0..RST3 and a DRI of 3;
    # and segments of 4, which cross rows: RST0..RST2, each image decoding the same
    monkeypatch.setattr(jpeg_encode, "RESTART_MCUS", 4)
    img = photo_like(rng, 70, 40)
    four = enc.encode(warp.array(img[None], dtype=warp.uint8, device="cpu"), 95, "4:2:0")[0]
    monkeypatch.setattr(jpeg_encode, "RESTART_MCUS", 3)
    data = enc.encode(warp.array(img[None], dtype=warp.uint8, device="cpu"), 95, "4:2:0")[0]
    assert data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9"
    dri = data.index(b"\xff\xdd")
    assert int.from_bytes(data[dri + 4:dri + 6], "big") == 3
    scan = data[data.index(b"\xff\xda"):]
    assert [scan.count(bytes([0xFF, 0xD0 + k])) for k in range(8)] == [1, 1, 1, 1, 0, 0, 0, 0]
    scan4 = four[four.index(b"\xff\xda"):]
    assert [scan4.count(bytes([0xFF, 0xD0 + k])) for k in range(8)] == [1, 1, 1, 0, 0, 0, 0, 0]
    np.testing.assert_array_equal(decode(four), decode(data))


def test_outgrown_slots_give_none(enc, rng, monkeypatch):
    """An image whose coded data would outgrow its slots comes back None (for another encoder);
    the others of the batch are unaffected."""
    imgs = np.stack([photo_like(rng, 32, 32), rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)])
    monkeypatch.setattr(jpeg_encode, "SLOT_BYTES_PER_BLOCK", 24)  # the photo takes about 12 a block, noise 40
    out = enc.encode(warp.array(imgs, dtype=warp.uint8, device="cpu"), 90, "4:4:4")
    assert out[1] is None
    err_ref = np.abs(decode(libjpeg(imgs[0], 90, "4:4:4")).astype(int) - imgs[0]).mean()
    assert np.abs(decode(out[0]).astype(int) - imgs[0]).mean() <= 1.05 * err_ref + 0.1


@pytest.mark.parametrize("arg,match", [
    (np.zeros((1, 8, 8, 3), np.uint8), "Warp array"),
    ("float", "uint8 Warp array"),
    ("gray", r"\(N, H, W, 3\)"),
])
def test_encode_rejects_bad_images(enc, arg, match):
    if isinstance(arg, str):
        arg = (warp.zeros((1, 8, 8, 3), dtype=warp.float32, device="cpu") if arg == "float"
               else warp.zeros((1, 8, 8, 1), dtype=warp.uint8, device="cpu"))
    with pytest.raises(ValueError, match=match):
        enc.encode(arg)


@pytest.mark.parametrize("quality,sub,match", [(0, "4:2:0", "quality"), (101, "4:2:0", "quality"),
                                               (95, "4:2:1", "subsampling")])
def test_tables_reject_bad_arguments(quality, sub, match):
    with pytest.raises(ValueError, match=match):
        jpeg_tables(quality, sub)


def test_codec_rejects_unknown_encoder():
    pytest.importorskip("nvidia.nvimgcodec", reason="nvImageCodec is not installed (pip install .[nvimgcodec])")
    from compcal_gpu.gpu_jpeg import JpegCodec

    with pytest.raises(ValueError, match="encoder must be one of nvimgcodec, warp, got 'x'"):
        JpegCodec(warp.get_device("cpu"), "x")


def test_large_batches_are_encoded_in_parts(enc, rng, monkeypatch):
    """A batch whose buffers would pass the 32-bit limit is encoded in parts, to the same bytes;
    an image beyond it on its own comes back None."""
    imgs = np.stack([photo_like(rng, 24, 40) for _ in range(5)])
    arr = warp.array(imgs, dtype=warp.uint8, device="cpu")
    whole = enc.encode(arr, 90, "4:2:0")
    per = WarpJpegEncoder._bytes_per_image(24, 40, 2, 2)
    monkeypatch.setattr(jpeg_encode, "MAX_BUFFER_BYTES", 2 * per)  # parts of 2, 2 and 1
    assert enc.encode(arr, 90, "4:2:0") == whole
    monkeypatch.setattr(jpeg_encode, "MAX_BUFFER_BYTES", per - 1)
    assert enc.encode(arr, 90, "4:2:0") == [None] * 5


def test_parts_equal_the_joined_stream(enc, rng, tmp_path):
    """as_parts gives header and data to write without joining: the same bytes, also once the
    encoder's buffers have served another batch, and written whole by atomic_write_bytes."""
    from compcal_gpu._io import atomic_write_bytes

    imgs = np.stack([photo_like(rng, 30, 44) for _ in range(2)])
    arr = warp.array(imgs, dtype=warp.uint8, device="cpu")
    joined = enc.encode(arr, 92, "4:2:2")
    parts = enc.encode(arr, 92, "4:2:2", as_parts=True)
    enc.encode(warp.array(255 - imgs, dtype=warp.uint8, device="cpu"), 92, "4:2:2")  # reuses the buffers
    assert [bytes(p) for p in parts] == joined and [len(p) for p in parts] == [len(j) for j in joined]
    atomic_write_bytes(tmp_path / "a.jpg", parts[0].parts())
    assert (tmp_path / "a.jpg").read_bytes() == joined[0]

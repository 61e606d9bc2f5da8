"""Several devices (issue 6) on what CI has: a list of one device and the same device twice take
the multi-device code path and must give exactly the single-device results, in order."""
import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.cli import main
from compcal_gpu.images import read_image, write_image
from compcal_gpu.multi import DevicePool, correct_batches, resolve_devices
from compcal_gpu.models import MODELS

W, H = 64, 48


def calibration():
    m = MODELS["projective"]
    return cc.Calibration("projective", m.pack({"k": -2e-5, "xc": 33.0, "yc": 23.0, "a3": 1.5, "c2": 1e-4}), (W, H))


def test_resolve_devices():
    assert [str(d) for d in resolve_devices("cpu")] == ["cpu"]
    assert [str(d) for d in resolve_devices("cpu,cpu")] == ["cpu", "cpu"]
    assert [str(d) for d in resolve_devices(["cpu", "cpu", "cpu"])] == ["cpu"] * 3
    import warp

    cuda = [str(d) for d in warp.get_devices() if d.is_cuda]
    assert [str(d) for d in resolve_devices("all")] == (cuda or ["cpu"])
    with pytest.raises(ValueError, match="not available"):
        resolve_devices("nonsense:7")
    with pytest.raises(ValueError, match="at least one device"):
        resolve_devices("cpu,")


def test_pool_deals_round_robin_and_keeps_order():
    with DevicePool("cpu,cpu,cpu") as pool:
        futs = [pool.submit(lambda dev, i: (str(dev), i), i) for i in range(7)]
        assert [f.result() for f in futs] == [("cpu", i) for i in range(7)]


def test_correct_batches_over_two_workers_equals_one_device(rng):
    batches = [rng.integers(0, 256, (2, H, W, 3), dtype=np.uint8) for _ in range(6)]
    cal = calibration()
    got = list(correct_batches(iter(batches), cal, ["cpu", "cpu"], interp="bicubic"))
    assert len(got) == 6
    for b, g in zip(batches, got):
        np.testing.assert_array_equal(g, cc.correct(b, cal, device="cpu", interp="bicubic"))


def test_folder_and_video_on_the_same_device_twice(tmp_path, rng):
    (tmp_path / "in").mkdir()
    for i in range(7):
        write_image(tmp_path / "in" / f"{i}.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    calibration().save(tmp_path / "c.json")
    args = ["correct", str(tmp_path / "in"), "-c", str(tmp_path / "c.json"), "--batch", "2", "--quiet"]
    assert main(args + ["-o", str(tmp_path / "one"), "--device", "cpu"]) == 0
    assert main(args + ["-o", str(tmp_path / "two"), "--device", "cpu,cpu"]) == 0
    for i in range(7):
        np.testing.assert_array_equal(read_image(tmp_path / "one" / f"{i}.png").pixels,
                                      read_image(tmp_path / "two" / f"{i}.png").pixels)
    av = pytest.importorskip("av", reason="PyAV is needed for video")
    from test_video import make_clip, video_frames  # the clip generator of the video tests

    make_clip(tmp_path / "clip.mp4", n=13, audio=False, size=(W, H))
    # lossless FFV1, so that the decoded outputs are exactly the corrected frames
    vargs = ["video", str(tmp_path / "clip.mp4"), "-c", str(tmp_path / "c.json"), "--batch", "2", "--quiet",
             "--codec", "ffv1"]
    assert main(vargs + ["-o", str(tmp_path / "v1.mkv"), "--device", "cpu"]) == 0
    assert main(vargs + ["-o", str(tmp_path / "v2.mkv"), "--device", "cpu,cpu,cpu"]) == 0
    a, b = video_frames(tmp_path / "v1.mkv"), video_frames(tmp_path / "v2.mkv")
    assert [p for p, _ in a] == [p for p, _ in b] and len(a) == 13
    for (_, x), (_, y) in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert av is not None


def test_stager_runs_batches_and_frame_lists_like_correct(rng):
    # the pinned-buffer path of the folder and video pipelines, on the CPU device (CUDA adds only
    # the pinned flag and a stream); a frame list is stacked into the buffer
    from compcal_gpu.correct import Corrector, resolve_device
    from compcal_gpu.stream import Stager

    cal = calibration()
    corr = Corrector(cal, (3, H, W, 3), np.uint8, "cpu")
    st = Stager(corr.launch, corr.input_shape, corr.output_shape, corr.wp_dtype, resolve_device("cpu"))
    for _ in range(2):  # the buffers are reused; each result is a new array
        b = rng.integers(0, 256, (3, H, W, 3), dtype=np.uint8)
        ref = cc.correct(b, cal, device="cpu")
        out = st(b)
        np.testing.assert_array_equal(out, ref)
        np.testing.assert_array_equal(st(list(b)), ref)
        np.testing.assert_array_equal(out, ref)
    with pytest.raises(ValueError, match="batch must be"):
        st(b[:2])
    with pytest.raises(ValueError, match="batch must be"):
        st(b.astype(np.uint16))  # no silent cast into the uint8 buffer


def test_pool_slots_and_worker_count_check():
    with DevicePool("cpu,cpu", cuda_workers=2) as pool:
        assert pool.slots == 2  # the CPU device gets one worker an entry
    with pytest.raises(ValueError, match="cuda_workers must be at least 1"):
        DevicePool("cpu", cuda_workers=0)


def test_built_once_builds_each_key_once_across_threads():
    import threading
    import time

    from compcal_gpu.multi import BuiltOnce

    built = BuiltOnce()
    calls = []

    def build(key):
        calls.append(key)
        time.sleep(0.01)  # a slow build: the other threads must wait for it, not build again
        return object()

    got = [None] * 16
    def worker(i):
        got[i] = built.get(i % 2, lambda: build(i % 2))

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(calls) == [0, 1]
    assert all(got[i] is got[i % 2] for i in range(16)) and got[0] is not got[1]


def test_fast_switching_lowers_and_restores_the_switch_interval():
    import sys

    from compcal_gpu.multi import fast_switching

    before = sys.getswitchinterval()
    with fast_switching(1e-4):
        assert sys.getswitchinterval() == pytest.approx(min(1e-4, before))
        with fast_switching(1e-4):  # nested: one saved value
            pass
        assert sys.getswitchinterval() == pytest.approx(min(1e-4, before))
    assert sys.getswitchinterval() == before
    # never raised above the current value
    with fast_switching(10.0):
        assert sys.getswitchinterval() == before
    assert sys.getswitchinterval() == before

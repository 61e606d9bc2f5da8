"""How much of a timed 4K RGB batch is the host's time to issue the launch (session 20).

The bench's rows time each call between two CUDA events; the Corrector's Python launch (argument
structs, a flat view of each array) runs on the host after the first event, before the kernel
can start, so a row of one call a sample adds that host time to the kernel's. This script times
the default build, the device copy and NPP (8 calls a batch) with 1 and 10 back-to-back calls a
sample, a CUDA graph of one launch replayed, and the host's microseconds a ``launch`` call
(since session 20 a Corrector records a buffer pair's launch at its second call and replays it
later; the first, plain call and the second, recording call of a pair are timed too).
"""
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

import compcal_gpu as cc  # noqa: E402
from bench_correct import demo_calibration  # noqa: E402
from compcal_gpu.tune import median_seconds  # noqa: E402

wp.config.quiet = True
wp.init()
dev = wp.get_device("cuda:0")
w, h, n = 3840, 2160, 8
nbytes = 2 * n * h * w * 3
src = wp.array(np.random.default_rng(0).integers(0, 256, (n, h, w, 3), dtype=np.uint8), device=dev)
dst = wp.empty((n, h, w, 3), dtype=wp.uint8, device=dev)
corr = cc.Corrector(demo_calibration(w, h), (n, h, w, 3), np.uint8, device=dev)
print(f"device {dev.name}; warp {wp.__version__}; {corr.strip} px, {corr.kernel_frames} frames, words {corr.fast_words}")


def show(label, fn, calls):
    t = median_seconds(fn, dev, 30, 5, calls)
    print(f"{label:58s} calls/sample {calls:3d}: {t * 1e6:8.1f} us a batch {n / t:10,.0f} frames/s "
          f"{nbytes / t / 1e9:7.1f} GB/s")
    return t


for calls in (1, 10, 50):
    show("device copy", lambda: wp.copy(dst, src), calls)
    show("compcal default (Corrector.launch)", lambda: corr.launch(src, dst), calls)
with wp.ScopedCapture(dev) as cap:
    corr.launch(src, dst)
for calls in (1, 10):
    show("compcal default, CUDA graph of one launch replayed", lambda: wp.capture_launch(cap.graph), calls)
wp.synchronize_device(dev)


def host_us(label, call, before=None):
    """The host's microseconds a ``call()`` (mean of 100), each after an untimed ``before()``."""
    spent = 0.0
    for _ in range(100):
        if before is not None:
            before()
        t0 = time.perf_counter()
        call()
        spent += time.perf_counter() - t0
    wp.synchronize_device(dev)
    print(f"host time a {label}: {spent / 100 * 1e6:.1f} us")


def second_of_pair():
    corr._forget_launches()
    corr.launch(src, dst)


for _ in range(3):
    host_us("Corrector.launch call (recorded launch)", lambda: corr.launch(src, dst))
    host_us("Corrector.launch call (a buffer pair's first: plain launch)", lambda: corr.launch(src, dst),
            corr._forget_launches)
    host_us("Corrector.launch call (a pair's second: recorded, then launched)", lambda: corr.launch(src, dst),
            second_of_pair)
    host_us("wp.copy call", lambda: wp.copy(dst, src))
corr.launch(src, dst)
check = dst.numpy()
with wp.ScopedCapture(dev) as cap2:
    corr.launch(src, dst)
dst.zero_()
wp.capture_launch(cap2.graph)
print("graph output equals the launch's:", bool(np.array_equal(dst.numpy(), check)))

"""A register cap on the strip kernel (``kernels.strip_u8.MAX_REGISTERS``, CUDA ``__maxnreg__``)
against the compiler's choice (session 20 experiment): the default build at 4K RGB (40 registers,
75 % occupancy) and at one 4K luma plane, 10 launches a sample, beside the device copy, and
whether each cap's bytes equal the uncapped build's."""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

import compcal_gpu as cc  # noqa: E402
from bench_correct import demo_calibration  # noqa: E402
from compcal_gpu._kernels import kernels_module  # noqa: E402
from compcal_gpu.tune import median_seconds  # noqa: E402

wp.config.quiet = True
wp.init()
dev = wp.get_device("cuda:0") if wp.is_cuda_available() else wp.get_device("cpu")
strip_u8 = kernels_module("strip_u8")
w, h = (3840, 2160) if dev.is_cuda else (384, 216)
cal = demo_calibration(w, h)
rng = np.random.default_rng(0)
jobs = {ch: (wp.array(rng.integers(0, 256, (n, h, w, ch), dtype=np.uint8), device=dev),
             wp.empty((n, h, w, ch), dtype=wp.uint8, device=dev)) for ch, n in ((3, 8), (1, 16))}
src, dst = jobs[3]
t = median_seconds(lambda: wp.copy(dst, src), dev, 20, 3, 10)
print(f"device {dev.name}; warp {wp.__version__}; copy 8x 4K RGB {8 / t:,.0f} frames/s "
      f"{2 * src.size / t / 1e9:.0f} GB/s")
ref = {}
for regs in (None, 32, 40, 48):
    strip_u8.MAX_REGISTERS = regs
    strip_u8.get_kernel_strip.cache_clear()
    for ch, (s_, d_) in jobs.items():
        corr = cc.Corrector(cal, tuple(s_.shape), np.uint8, device=dev)
        t = median_seconds(lambda: corr.launch(s_, d_), dev, 20, 3, 10)
        out = d_.numpy()
        ref.setdefault(ch, out)
        same = bool(np.array_equal(out, ref[ch]))
        print(f"regs cap {str(regs):4s} {ch} ch, {corr.strip} px, {corr.kernel_frames} frames, band {corr.band}: "
              f"{s_.shape[0] / t:10,.0f} frames/s {2 * s_.size / t / 1e9:7.0f} GB/s; bytes equal uncapped: {same}")

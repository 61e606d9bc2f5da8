"""Launch the uint8 strip kernel on a 4K RGB batch a few times, for a profiler (ncu) to capture one
launch: ``ncu --kernel-name regex:remap_strip --launch-skip 3 --launch-count 1 python bench/diag_strip.py``."""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

import compcal_gpu as cc  # noqa: E402
from bench_correct import demo_calibration  # noqa: E402

wp.init()
dev = wp.get_device("cuda:0")
w, h, n = 3840, 2160, 8
src = wp.array(np.random.default_rng(0).integers(0, 256, (n, h, w, 3), dtype=np.uint8), device=dev)
dst = wp.empty((n, h, w, 3), dtype=wp.uint8, device=dev)
corr = cc.Corrector(demo_calibration(w, h), (n, h, w, 3), np.uint8, device=dev)
for _ in range(6):
    corr.launch(src, dst)
wp.synchronize_device(dev)
print("strip", corr.strip, "block", corr.block_dim, "ok")

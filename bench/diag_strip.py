"""Launch the uint8 strip kernel on a 4K RGB batch a few times, for a profiler (ncu) to capture one
launch: ``ncu --kernel-name regex:remap_strip --launch-skip 3 --launch-count 1 python bench/diag_strip.py``
(``--band B --block T``: the strip kernel's band build and threads a block; ``--channels 1``: a
luma-like plane of 16 frames; ``--quad 1`` / ``0``: the quad build or not; ``--pairs``, ``--wstore``:
the RGB words build's pairs form and the word stores)."""
import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

import compcal_gpu as cc  # noqa: E402
from bench_correct import demo_calibration  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__)
ap.add_argument("--band", type=int, default=None)
ap.add_argument("--block", type=int, default=None)
ap.add_argument("--channels", type=int, default=3)
ap.add_argument("--quad", type=int, default=None, help="1: the quad build, 0: not (default: the device's)")
ap.add_argument("--pairs", type=int, default=None, help="RGB: 1 the words build's pairs form, 0 not (default: the device's)")
ap.add_argument("--wstore", type=int, default=0, help="RGB: 1 the word stores")
ap.add_argument("--stage", type=int, default=None, help="RGB: 1 the stage build, 0 not (default: the device's)")
a = ap.parse_args()
wp.init()
dev = wp.get_device("cuda:0")
w, h, ch = 3840, 2160, a.channels
n = 8 if ch == 3 else 16
src = wp.array(np.random.default_rng(0).integers(0, 256, (n, h, w, ch), dtype=np.uint8), device=dev)
dst = wp.empty((n, h, w, ch), dtype=wp.uint8, device=dev)
corr = cc.Corrector(demo_calibration(w, h), (n, h, w, ch), np.uint8, device=dev, block_dim=a.block)
corr.configure(corr.strip, corr.frames_per_thread, band=a.band, quad=None if a.quad is None else bool(a.quad),
               wstore=bool(a.wstore), pairs=None if a.pairs is None else bool(a.pairs),
               stage=None if a.stage is None else bool(a.stage))
for _ in range(6):
    corr.launch(src, dst)
wp.synchronize_device(dev)
print("strip", corr.strip, "frames", corr.kernel_frames, "words", corr.fast_words, "band", corr.band, "quad", corr.fast_quad,
      "pairs", corr.fast_pairs, "wstore", corr.fast_wstore, "stage", corr.fast_stage, "block",
      corr.block_dim, "ok")

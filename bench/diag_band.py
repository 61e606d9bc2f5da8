"""Where the band build's output differs from band 1's on a GPU (session 20: max |d| 1 code value
on an H100, 0 on the CPU device), and which of the two is nearer the float64 reference there.

For each build pair: the number of differing bytes of a 4K RGB batch, and for the first few the
pixel, both values, the float64 reference value and the float64 source position in 1/2048 px
(the strip kernel's fixed point) with its distance to the nearest rounding boundary."""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

import compcal_gpu as cc  # noqa: E402
from bench_correct import demo_calibration  # noqa: E402
from reference import sample  # noqa: E402

wp.config.quiet = True
wp.init()
dev = wp.get_device("cuda:0") if wp.is_cuda_available() else wp.get_device("cpu")
w, h, n = (3840, 2160, 8) if dev.is_cuda else (384, 216, 8)
rng = np.random.default_rng(3)
batch = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
cal = demo_calibration(w, h)
src = wp.array(batch, dtype=wp.uint8, device=dev)


def run(**opts):
    corr = cc.Corrector(cal, batch.shape, np.uint8, device=dev)
    corr.configure(opts.get("strip", corr.strip), opts.get("frames", corr.frames_per_thread), opts.get("words"),
                   band=opts.get("band", 1))
    outs = []
    for poison in (0, 255):
        dst = wp.full(batch.shape, poison, dtype=wp.uint8, device=dev)
        corr.launch(src, dst)
        outs.append(dst.numpy())
    if not np.array_equal(*outs):
        print(f"  {opts}: bytes left unwritten ({int((outs[0] != outs[1]).sum())})")
    return outs[0]


for base, other in (({"band": 1}, {"band": 8}), ({"band": 1, "frames": 1, "words": False},
                                                 {"band": 8, "frames": 1, "words": False}),
                    ({"band": 1}, {"band": 1, "frames": 1, "words": False})):
    a, b = run(**base), run(**other)
    diff = np.argwhere(a != b)
    print(f"{base} vs {other}: {len(diff)} bytes differ of {a.size}")
    for f, y, x, c in diff[:6]:
        d = cal.model.forward(cal.params, np.array([[float(x), float(y)]], dtype=np.float64))[0]
        ref = sample(batch[f], np.array([[d[0]]]), np.array([[d[1]]]))[0, 0, c]
        fx, fy = d * 2048
        print(f"  frame {f} y {y} x {x} ch {c}: {a[f, y, x, c]} vs {b[f, y, x, c]}, float64 ref {ref:.4f}; "
              f"position x {fx:.4f} y {fy:.4f} /2048 px (to the rounding edge {abs(fx % 1 - 0.5):.4f}, "
              f"{abs(fy % 1 - 0.5):.4f})")

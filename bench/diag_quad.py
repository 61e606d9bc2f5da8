"""The strip kernel's ``quad`` build (one channel: 4 consecutive pixels a thread, a quad's input
rows read as aligned words once for its four pixels, one word stored a frame) against the byte
build on a 4K luma plane and on whole 4K YUV 4:2:0 batches, beside a device copy of the same
bytes, and on 4K RGBA; every row's output compared with the byte build's (session 21).

    python bench/diag_quad.py [--reps 20] [--calls 10] [--n 16]
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

import compcal_gpu as cc  # noqa: E402
from bench_correct import demo_calibration, row  # noqa: E402
from compcal_gpu.tune import median_seconds  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("--reps", type=int, default=20)
ap.add_argument("--calls", type=int, default=10)
ap.add_argument("--n", type=int, default=16)
ap.add_argument("--small", action="store_true", help="a 384x216 plane (a dry run on the CPU device)")
ap.add_argument("--pair", action="store_true", help="only I420 with the chroma planes' frames a thread varied")
ap.add_argument("--overlap", action="store_true",
                help="only whole YUV 4:2:0 batches at the defaults, the chroma launch on its own stream or not")
a = ap.parse_args()
wp.config.quiet = True
wp.init()
dev = wp.get_device("cuda:0") if wp.is_cuda_available() else wp.get_device("cpu")
w, h, n = (384, 216, 4) if a.small else (3840, 2160, a.n)
cal = demo_calibration(w, h)
rng = np.random.default_rng(5)


def timed(fn):
    return median_seconds(fn, dev, a.reps, warm=3, calls=a.calls)


def compare(label, got, ref):
    d = np.abs(got.astype(np.int16) - ref)
    print(f"    {label}: {int((d > 0).sum())} of {d.size} bytes differ from the byte build, max {int(d.max())}")


print(f"device {dev.name if dev.is_cuda else 'cpu'}; {n} frames a batch, {a.calls} calls a sample, median of {a.reps}")
if a.pair:  # I420, U and V in one launch: the chroma planes' frames a thread (luma at its default)
    yshape = (n, h * 3 // 2, w)
    ysrc = wp.array(rng.integers(0, 256, yshape, dtype=np.uint8), device=dev)
    ydst = wp.empty(yshape, dtype=wp.uint8, device=dev)
    ycopy = row(f"device copy, {n}x {w}x{h} YUV 4:2:0", n, timed(lambda: wp.copy(ydst, ysrc)), 2 * ysrc.size)
    for frames, band in ((2, 8), (4, 8), (8, 8), (16, 8), (4, 4), (8, 16)):
        yc = cc.Yuv420Corrector(cal, n, h, w, "i420", device=dev)
        yc.chroma.configure(yc.chroma.strip, frames, band=band)
        pair = timed(lambda: yc.chroma.launch_pair(*[yc._views(b_)[1][0] for b_ in (ysrc, ydst)], (h // 2) * (w // 2)))
        t = timed(lambda: yc.launch(ysrc, ydst))
        row(f"i420, luma {yc.luma.kernel_frames} frames; chroma {frames} frames, band {band}: U+V launch "
            f"{pair * 1e3:.4f} ms", n, t, 2 * ysrc.size, ycopy)
    sys.exit(0)
if a.overlap:  # the defaults, with the chroma launch beside the luma launch (Yuv420Corrector overlap)
    yshape = (n, h * 3 // 2, w)
    ysrc = wp.array(rng.integers(0, 256, yshape, dtype=np.uint8), device=dev)
    ydst = wp.empty(yshape, dtype=wp.uint8, device=dev)
    for rnd in range(2):
        ycopy = row(f"device copy, {n}x {w}x{h} YUV 4:2:0", n, timed(lambda: wp.copy(ydst, ysrc)), 2 * ysrc.size)
        for layout in ("i420", "nv12"):
            ref = None
            for overlap in (False, True):
                yc = cc.Yuv420Corrector(cal, n, h, w, layout, device=dev, overlap=overlap and dev.is_cuda)
                t = timed(lambda: yc.launch(ysrc, ydst))
                views = [yc._views(b_) for b_ in (ysrc, ydst)]
                luma = timed(lambda: yc.luma.launch(views[0][0], views[1][0]))
                if layout == "i420":
                    chroma = timed(lambda: yc.chroma.launch_pair(views[0][1][0], views[1][1][0], (h // 2) * (w // 2)))
                else:
                    chroma = timed(lambda: yc.chroma.launch(views[0][1][0], views[1][1][0]))
                row(f"{layout}, overlap {yc.overlap} (alone: luma {luma * 1e3:.4f} ms, chroma {chroma * 1e3:.4f} ms,"
                    f" sum {(luma + chroma) * 1e3:.4f})", n, t, 2 * ysrc.size, ycopy)
                out = ydst.numpy().astype(np.int16)
                if ref is None:
                    ref = out
                else:
                    d = np.abs(out - ref)
                    print(f"    against overlap False: max |d| {int(d.max())}")
    sys.exit(0)
# -- one luma plane ---------------------------------------------------------------------------
shape = (n, h, w, 1)
src = wp.array(rng.integers(0, 256, shape, dtype=np.uint8), device=dev)
dst = wp.empty(shape, dtype=wp.uint8, device=dev)
nbytes = 2 * src.size
copy = row(f"device copy, {n}x {w}x{h} u8 plane", n, timed(lambda: wp.copy(dst, src)), nbytes)
ref = None
for strip, frames, band, quad in ((4, 4, 8, False), (4, 8, 8, False), (4, 4, 8, True), (4, 8, 8, True),
                                  (4, 16, 8, True), (8, 8, 8, True), (4, 8, 1, True), (4, 8, 4, True),
                                  (4, 8, 16, True)):
    if frames > n:
        continue
    corr = cc.Corrector(cal, shape, np.uint8, device=dev)
    corr.configure(strip, frames, band=band, quad=quad)
    t = timed(lambda: corr.launch(src, dst))
    row(f"luma {strip} px, {frames} frames, band {band}{', quad' if quad else ''}", n, t, nbytes, copy)
    out = dst.numpy()
    if ref is None:
        ref = out.astype(np.int16)
    else:
        compare("bytes", out, ref)
# -- 4K RGBA (the quad build: one pixel a unit) ------------------------------------------------
ashape = (8, h, w, 4)
asrc = wp.array(rng.integers(0, 256, ashape, dtype=np.uint8), device=dev)
adst = wp.empty(ashape, dtype=wp.uint8, device=dev)
acopy = row(f"device copy, 8x {w}x{h} RGBA u8", 8, timed(lambda: wp.copy(adst, asrc)), 2 * asrc.size)
aref = None
for frames, quad in ((4, False), (4, True), (8, True)):
    corr = cc.Corrector(cal, ashape, np.uint8, device=dev)
    corr.configure(4, frames, quad=quad)
    row(f"RGBA 4 px, {frames} frames{', quad' if quad else ''}", 8, timed(lambda: corr.launch(asrc, adst)),
        2 * asrc.size, acopy)
    out = adst.numpy()
    if aref is None:
        aref = out.astype(np.int16)
    else:
        compare("bytes", out, aref)
# -- whole YUV 4:2:0 batches ------------------------------------------------------------------
for layout in ("i420", "nv12"):
    yshape = (n, h * 3 // 2, w)
    ysrc = wp.array(rng.integers(0, 256, yshape, dtype=np.uint8), device=dev)
    ydst = wp.empty(yshape, dtype=wp.uint8, device=dev)
    ybytes = 2 * ysrc.size
    ycopy = row(f"device copy, {n}x {w}x{h} YUV 4:2:0", n, timed(lambda: wp.copy(ydst, ysrc)), ybytes)
    yref = None
    for frames, quad in ((4, False), (8, False), (4, True), (8, True), (16, True)):
        if frames > n:
            continue
        yc = cc.Yuv420Corrector(cal, n, h, w, layout, device=dev)
        for plane in (yc.luma, yc.chroma):
            plane.configure(plane.strip, frames, quad=quad and plane.quad_build_applies)
        t = timed(lambda: yc.launch(ysrc, ydst))
        row(f"{layout} {frames} frames{', quad' if quad else ''} (luma {yc.luma.fast_quad}, "
            f"chroma {yc.chroma.fast_quad})", n, t, ybytes, ycopy)
        out = ydst.numpy()
        if yref is None:
            yref = out.astype(np.int16)
        else:
            compare("bytes", out, yref)

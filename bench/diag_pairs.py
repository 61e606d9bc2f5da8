"""The RGB words build's ``pairs`` form (a row's words by address, each channel's two taps of a
row weighed by one byte permutation and one 2-way dot product; with ``row_const`` the input's row
stride built in) and the ``stage`` build (a warp's
run of each frame stored through shared memory as aligned words) against the plain words build,
on 4K and 1080p RGB u8 batches beside a device copy of the same bytes; every row's output
compared with the plain words build's at 4 frames a thread, and check rows for the stage build's
edges (session 23).

    python bench/diag_pairs.py [--reps 20] [--calls 10] [--rounds 2]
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
ap.add_argument("--rounds", type=int, default=2)
ap.add_argument("--small", action="store_true", help="384x216 frames (a dry run on the CPU device)")
ap.add_argument("--knobs", action="store_true",
                help="only 4K and 1080p RGB at the defaults with kernels.strip_u8's L2_FETCH and STREAM_STORES varied")
ap.add_argument("--sweep", action="store_true",
                help="only 4K RGB at the defaults with strips, bands and threads a block varied, and the tune")
a = ap.parse_args()
wp.config.quiet = True
wp.init()
dev = wp.get_device("cuda:0") if wp.is_cuda_available() else wp.get_device("cpu")
rng = np.random.default_rng(5)
print(f"device {dev.name if dev.is_cuda else 'cpu'}; {a.calls} calls a sample, median of {a.reps}")


def timed(fn):
    return median_seconds(fn, dev, a.reps, warm=3, calls=a.calls)


def rgb_batch(w, h, n, rnd):
    """(calibration, shape, source, destination, bytes moved, copy GB/s) of an n-frame RGB u8 batch,
    the copy of the same bytes timed (its row printed)."""
    shape = (n, h, w, 3)
    src = wp.array(rng.integers(0, 256, shape, dtype=np.uint8), device=dev)
    dst = wp.empty(shape, dtype=wp.uint8, device=dev)
    copy = row(f"round {rnd + 1}: device copy, {n}x {w}x{h} RGB u8", n, timed(lambda: wp.copy(dst, src)), 2 * src.size)
    return demo_calibration(w, h), shape, src, dst, 2 * src.size, copy


sizes = [((384, 216), 8)] if a.small else [((3840, 2160), 8), ((1920, 1080), 32)]
if a.knobs:
    from compcal_gpu._kernels import kernels_module

    # (L2_FETCH, STREAM_STORES, PREFETCH_NEXT, frames a thread, band)
    KNOBS = ((0, False, False, 4, 8), (256, False, False, 4, 8), (256, True, False, 4, 8), (256, False, True, 4, 8),
             (0, False, True, 4, 8), (256, False, False, 8, 8), (256, False, False, 4, 4), (256, False, False, 4, 16),
             (256, False, False, 2, 8), (128, False, False, 8, 8), (256, False, True, 8, 8))

    strip_u8 = kernels_module("strip_u8")
    for rnd in range(a.rounds):
        for (w, h), n in sizes:
            cal, shape, src, dst, nbytes, copy = rgb_batch(w, h, n, rnd)
            ref = None
            for fetch, stream, pre, frames, band in KNOBS:
                strip_u8.L2_FETCH, strip_u8.STREAM_STORES, strip_u8.PREFETCH_NEXT = fetch, stream, pre
                strip_u8.get_kernel_strip.cache_clear()
                corr = cc.Corrector(cal, shape, np.uint8, device=dev)
                corr.configure(corr.strip, frames, band=band)
                t = timed(lambda: corr.launch(src, dst))
                row(f"RGB {w}x{h} (pairs {corr.fast_pairs}, stage {corr.fast_stage}, {frames} frames, band {band}), "
                    f"L2 fetch {fetch}, streaming stores {stream}, prefetch next {pre}", n, t, nbytes, copy)
                out = dst.numpy().astype(np.int16)
                ref = out if ref is None else ref
                print(f"    against the first row: max |d| {int(np.abs(out - ref).max())}")
            strip_u8.L2_FETCH, strip_u8.STREAM_STORES, strip_u8.PREFETCH_NEXT = 0, False, False
            strip_u8.get_kernel_strip.cache_clear()
        # the quad build's loads with the L2 hint: whole 4K YUV 4:2:0 batches of 16 and 4K RGBA
        yshape = (16, 2160 * 3 // 2, 3840) if not a.small else (4, 216 * 3 // 2, 384)
        ysrc = wp.array(rng.integers(0, 256, yshape, dtype=np.uint8), device=dev)
        ydst = wp.empty(yshape, dtype=wp.uint8, device=dev)
        yw, yh = yshape[2], yshape[1] * 2 // 3
        ycopy = row(f"round {rnd + 1}: device copy, {yshape[0]}x {yw}x{yh} YUV 4:2:0", yshape[0],
                    timed(lambda: wp.copy(ydst, ysrc)), 2 * ysrc.size)
        for layout in ("i420", "nv12"):
            yref = None
            for fetch in (0, 128, 256):
                strip_u8.QUAD_L2_FETCH = fetch
                strip_u8.get_kernel_strip.cache_clear()
                yc = cc.Yuv420Corrector(demo_calibration(yw, yh), yshape[0], yh, yw, layout, device=dev)
                row(f"{layout} defaults, quad L2 fetch {fetch}", yshape[0], timed(lambda: yc.launch(ysrc, ydst)),
                    2 * ysrc.size, ycopy)
                out = ydst.numpy().astype(np.int16)
                yref = out if yref is None else yref
                print(f"    against the first row: max |d| {int(np.abs(out - yref).max())}")
        ashape = (8, yh, yw, 4)
        asrc = wp.array(rng.integers(0, 256, ashape, dtype=np.uint8), device=dev)
        adst = wp.empty(ashape, dtype=wp.uint8, device=dev)
        acopy = row(f"round {rnd + 1}: device copy, 8x {yw}x{yh} RGBA u8", 8, timed(lambda: wp.copy(adst, asrc)),
                    2 * asrc.size)
        for fetch in (0, 256):
            strip_u8.QUAD_L2_FETCH = fetch
            strip_u8.get_kernel_strip.cache_clear()
            ac = cc.Corrector(demo_calibration(yw, yh), ashape, np.uint8, device=dev)
            row(f"RGBA defaults, quad L2 fetch {fetch}", 8, timed(lambda: ac.launch(asrc, adst)), 2 * asrc.size, acopy)
        strip_u8.QUAD_L2_FETCH = 0
        strip_u8.get_kernel_strip.cache_clear()
    sys.exit(0)
if a.sweep:
    (w, h), n = sizes[0]
    for rnd in range(a.rounds):
        cal, shape, src, dst, nbytes, copy = rgb_batch(w, h, n, rnd)
        ref = None
        for strip, band, block in ((4, 8, 128), (4, 4, 128), (4, 16, 128), (4, 2, 128), (4, 32, 128), (4, 8, 64),
                                   (4, 16, 64), (2, 8, 128), (8, 8, 128), (8, 4, 64)):
            corr = cc.Corrector(cal, shape, np.uint8, device=dev, block_dim=block)
            corr.configure(strip, 4, band=band)
            t = timed(lambda: corr.launch(src, dst))
            row(f"RGB {w}x{h}, {strip} px, {corr.kernel_frames} frames, band {band}, {block} threads/block, "
                f"pairs {corr.fast_pairs}, stage {corr.fast_stage}", n, t, nbytes, copy)
            out = dst.numpy().astype(np.int16)
            if strip == 4:
                ref = out if ref is None else ref
                print(f"    against the first row: max |d| {int(np.abs(out - ref).max())}")
        tuned = cc.Corrector(cal, shape, np.uint8, device=dev)
        res = tuned.tune(src, reps=a.reps, cache=False)
        print(f"tune: {res.message}")
        row(f"RGB {w}x{h}, tuned", n, timed(lambda: tuned.launch(src, dst)), nbytes, copy)
    sys.exit(0)
# (frames a thread, pairs, stage, row_const)
builds = [(4, False, False, False), (4, True, False, False), (4, True, False, True), (4, False, True, False),
          (4, True, True, False), (8, True, False, False), (8, True, False, True), (2, True, False, False)]
# the stage build's edges on the GPU: a group of frames short of the batch, a row's overhanging
# last warp (300 = 2 x 128 + 44 pixels at 4 px a thread; runs of 32, 64, 128 and 256 pixels at
# 1, 2, 4 and 8), an output 1..3 bytes past alignment (the build without it)
cn, ch_, cw = 5, 97, 300
cframes = rng.integers(0, 256, (cn, ch_, cw, 3), dtype=np.uint8)
ccal = demo_calibration(cw, ch_, "projective+k2")
plain = cc.Corrector(ccal, cframes.shape, np.uint8, device=dev, strip=4)
plain.configure(4, 4, words=True, pairs=False, stage=False)
cref = plain(cframes)
for strip, fpt, pairs in ((4, 2, True), (4, 4, True), (4, 4, False), (2, 4, True), (8, 4, True), (1, 4, True)):
    if strip != 4:  # other strips evaluate the map at other pixels: their own plain build
        ref_ = cc.Corrector(ccal, cframes.shape, np.uint8, device=dev, strip=strip)
        ref_.configure(strip, 4, words=True, pairs=False, stage=False)
        cref_ = ref_(cframes)
    else:
        cref_ = cref
    cs = cc.Corrector(ccal, cframes.shape, np.uint8, device=dev, strip=strip)
    cs.configure(strip, fpt, words=True, pairs=pairs, stage=True)
    for shift in range(4):
        raw = wp.array(np.full(cframes.size + 8, 7, np.uint8), dtype=wp.uint8, device=dev)
        out = wp.array(ptr=raw.ptr + shift, shape=cframes.shape, dtype=wp.uint8, device=dev)
        cs.launch(wp.array(cframes, dtype=wp.uint8, device=dev), out)
        got = raw.numpy()
        d = np.abs(got[shift:shift + cframes.size].reshape(cframes.shape).astype(int) - cref_)
        print(f"check stage, {strip} px, {fpt} frames, pairs {pairs}, output {shift} bytes past alignment: max |out - plain| = "
              f"{int(d.max())}, bytes outside written: {int((got[:shift] != 7).sum() + (got[shift + cframes.size:] != 7).sum())}")
for rnd in range(a.rounds):
    for (w, h), n in sizes:
        cal, shape, src, dst, nbytes, copy = rgb_batch(w, h, n, rnd)
        ref = None
        for frames, pairs, stage, row_const in builds:
            if frames > n or (a.small and stage):
                continue
            corr = cc.Corrector(cal, shape, np.uint8, device=dev)
            corr.configure(corr.strip, frames, words=True, pairs=pairs, stage=stage, row_const=row_const)
            t = timed(lambda: corr.launch(src, dst))
            row(f"RGB {w}x{h}, {corr.strip} px, {frames} frames, band {corr.band}, words"
                f"{', pairs' if pairs else ''}{', stage' if stage else ''}{', row const' if row_const else ''}", n,
                t, nbytes, copy)
            out = dst.numpy().astype(np.int16)
            if ref is None:
                ref = out
            else:
                d = np.abs(out - ref)
                print(f"    against 4 frames, plain words: {int((d > 0).sum())} of {d.size} bytes differ, "
                      f"max {int(d.max())}")
        default = cc.Corrector(cal, shape, np.uint8, device=dev)
        row(f"RGB {w}x{h}, default ({default.kernel_frames} frames, pairs {default.fast_pairs}, "
            f"stage {default.fast_stage}, row const {default.fast_row_const})", n,
            timed(lambda: default.launch(src, dst)), nbytes, copy)

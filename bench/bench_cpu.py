"""Warp's CPU device against cv2.remap with the same map, on this machine's cores (issue 4).

Usage: python bench/bench_cpu.py [--size 1920x1080] [--reps N] [--batch 8]"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import compcal_gpu as cc  # noqa: E402
from bench_correct import demo_calibration  # noqa: E402


def median_time(fn, reps):
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--batch", type=int, default=8, help="frames a batch for the frames-a-thread rows")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    import warp as wp

    if hasattr(wp.config, "log_level"):
        wp.config.log_level = 0
    else:
        wp.config.quiet = True
    wp.init()
    cal = demo_calibration(w, h)
    img = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
    mx, my = cc.remap_maps(cal, (w, h))
    m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    print(f"{w}x{h} RGB u8 bilinear, {os.cpu_count()} cores, cv2 {cv2.__version__} with {cv2.getNumThreads()} threads")
    rows = {}
    for vec in (True, False):
        corr = cc.Corrector(cal, (1, h, w, 3), np.uint8, device="cpu", vectorize=vec)
        src = wp.array(img[None], dtype=wp.uint8, device="cpu")
        dst = corr.empty_output()
        kind = f"strip kernel, {corr.strip} px/thread" if corr.fast is not None else "float kernel, 1 px/thread"
        rows[f"warp cpu, {kind} (kernel only)"] = median_time(
            lambda: corr.launch(src, dst), a.reps)
    # a batch with shared rows: the map evaluated once for several frames (session 18), per frame
    frames = np.random.default_rng(1).integers(0, 256, (a.batch, h, w, 3), dtype=np.uint8)
    bsrc = wp.array(frames, dtype=wp.uint8, device="cpu")
    for fpt in (1, None):
        corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", frames_per_thread=fpt)
        bdst = corr.empty_output()
        rows[f"warp cpu, strip kernel, batch of {a.batch}, {corr.kernel_frames} frames/thread"] = median_time(
            lambda: corr.launch(bsrc, bdst), a.reps) / a.batch
    rows["cv2.remap float maps"] = median_time(lambda: cv2.remap(img, mx, my, cv2.INTER_LINEAR), a.reps)
    rows["cv2.remap fixed-point maps (CV_16SC2)"] = median_time(lambda: cv2.remap(img, m1, m2, cv2.INTER_LINEAR), a.reps)
    base = rows["cv2.remap float maps"]
    for k, t in rows.items():
        print(f"{k:<48} {1 / t:>8.1f} frames/s   {t / base:5.2f}x the cv2 float-map time")


if __name__ == "__main__":
    main()

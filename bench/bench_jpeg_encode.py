"""The Warp JPEG encoder against nvImageCodec's GPU encoder and libjpeg-turbo (OpenCV), on batches
of 1920x1080 RGB images resident on the GPU (issue 5's folder goal is bound by the encoder).

Usage: python bench/bench_jpeg_encode.py [--n 64] [--reps 7] [--quality 95]
Every row in one process on one card; medians of ``--reps`` after a warm-up; the images are
photo-like (smooth gradients, edges, noise of sigma 3), rotated over 4 batches (larger than L2).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def photo_like(rng, h, w, k):
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([128 + 100 * np.sin(x / (17 + k) + y / 29), 128 + 90 * np.cos(x / 11 - y / (23 + k)),
                    60 + 120 * (((x + 2 * y + 7 * k) % 64) < 32)], axis=-1)
    return np.clip(img + rng.normal(0, 3, img.shape).astype(np.float32), 0, 255).astype(np.uint8)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--quality", type=int, default=95)
    a = ap.parse_args()
    import cv2
    import warp as wp

    from compcal_gpu.jpeg_encode import WarpJpegEncoder

    wp.config.quiet = True
    wp.init()
    dev = wp.get_device("cuda" if wp.is_cuda_available() else "cpu")
    rng = np.random.default_rng(0)
    h, w = 1080, 1920
    base = [photo_like(rng, h, w, k) for k in range(8)]
    host = [np.stack([base[(b + i) % 8] for i in range(a.n)]) for b in range(4)]
    batches = [wp.array(x, dtype=wp.uint8, device=dev) for x in host]
    print(f"device {dev} ({wp.get_device(dev).name}); {a.n} images of {w}x{h} a batch, quality {a.quality}, 4:2:0")
    enc = WarpJpegEncoder(dev)
    enc.encode(batches[0], a.quality, "4:2:0")
    ts = []
    for r in range(a.reps):
        wp.synchronize_device(dev)
        t = time.perf_counter()
        out = enc.encode(batches[r % 4], a.quality, "4:2:0")
        ts.append(time.perf_counter() - t)
    t_w = statistics.median(ts)
    sizes = [len(o) for o in out if o is not None]
    print(f"  Warp encoder:         {a.n / t_w:9.1f} img/s  ({1e3 * t_w:.1f} ms a batch; mean {np.mean(sizes) / 1e3:.0f} kB; "
          f"{sum(o is None for o in out)} left to another encoder)")
    from compcal_gpu import jpeg_encode

    for r_mcus in (8, 2, 32, 120):  # the restart interval: threads of the Huffman stage
        jpeg_encode.RESTART_MCUS = r_mcus
        enc.stage_s = {}
        enc.encode(batches[0], a.quality, "4:2:0")
        enc.stage_s = {}
        for r in range(a.reps):
            enc.encode(batches[r % 4], a.quality, "4:2:0")
        print(f"  stages (synchronised), restart every {r_mcus:3d} MCUs: "
              + ", ".join(f"{k} {1e3 * v / a.reps:.2f}" for k, v in enc.stage_s.items()) + " ms a batch")
    enc.stage_s = None
    jpeg_encode.RESTART_MCUS = 8
    ref = host[(a.reps - 1) % 4]
    k_err = []
    for i in range(min(3, a.n)):
        dec = cv2.imdecode(np.frombuffer(out[i], np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1].astype(int)
        ok, lj = cv2.imencode(".jpg", ref[i][:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, a.quality])
        ld = cv2.imdecode(lj, cv2.IMREAD_COLOR)[:, :, ::-1].astype(int)
        k_err.append((np.abs(dec - ref[i]).mean(), np.abs(ld - ref[i]).mean(), len(out[i]) / len(lj)))
    print("  decoded by libjpeg-turbo: mean |error| against the source, ours / libjpeg's own encode, size ratio: "
          + "; ".join(f"{e:.3f} / {f:.3f}, {s:.3f}" for e, f, s in k_err))
    try:
        from nvidia import nvimgcodec as nv
    except ImportError:
        nv = None
    if nv is not None and dev.is_cuda:
        e = nv.Encoder(device_id=int(dev.ordinal))
        params = nv.EncodeParams(quality_type=nv.QualityType.QUALITY, quality_value=float(a.quality),
                                 chroma_subsampling=nv.ChromaSubsampling.CSS_420)
        views = [[nv.as_image(b[i]) for i in range(a.n)] for b in batches]
        e.encode(views[0], "jpeg", params=params)
        ts = []
        for r in range(a.reps):
            wp.synchronize_device(dev)
            t = time.perf_counter()
            got = e.encode(views[r % 4], "jpeg", params=params)
            ts.append(time.perf_counter() - t)
        t_n = statistics.median(ts)
        print(f"  nvImageCodec encoder: {a.n / t_n:9.1f} img/s  ({1e3 * t_n:.1f} ms a batch; mean "
              f"{np.mean([len(bytes(g)) for g in got]) / 1e3:.0f} kB)  -> Warp / nvImageCodec {t_n / t_w:.2f}x")
    cv2.setNumThreads(1)
    t = time.perf_counter()
    for i in range(8):
        cv2.imencode(".jpg", base[i][:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, a.quality])
    t_c = (time.perf_counter() - t) / 8
    print(f"  cv2.imencode, one core: {1 / t_c:7.1f} img/s")


if __name__ == "__main__":
    main()

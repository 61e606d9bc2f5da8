"""The GPU TIFF codec (compcal_gpu.gpu_tiff) on batches of 1920x1080 16-bit RGB LZW TIFFs (OpenCV's
writer: horizontal predictor, one-row strips), against libtiff through OpenCV on the host.

Usage: python bench/bench_tiff_codec.py [--n 32] [--reps 7]
Rows: TiffCodec.run (upload of the files' bytes from pinned blocks, LZW decode, predictor, the
correction, LZW encode, pack, download, the files' parts) a batch, with its stages; each kernel
alone, synchronised; cv2.imdecode and cv2.imencode of one file on one core (libtiff). Medians of
``--reps`` after a warm-up; the batches rotate over 3 sets of files (larger than L2).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--reps", type=int, default=7)
    a = ap.parse_args()
    import cv2
    import warp as wp

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_jpeg_encode import photo_like

    import compcal_gpu as cc
    from compcal_gpu.buffers import host_pool
    from compcal_gpu.gpu_tiff import TiffCodec, TiffItem
    from compcal_gpu.models import MODELS
    from compcal_gpu.multi import CorrectorCache
    from compcal_gpu.synthetic import camera_distortion
    from compcal_gpu.tiff_file import read_layout

    wp.config.quiet = True
    wp.init()
    dev = wp.get_device("cuda" if wp.is_cuda_available() else "cpu")
    rng = np.random.default_rng(0)
    h, w = 1080, 1920
    files = []
    for k in range(3 * a.n):
        img = photo_like(rng, h, w, k % 8).astype(np.uint16) * 257
        ok, buf = cv2.imencode(".tif", img)
        files.append(buf.tobytes())
    print(f"device {dev} ({wp.get_device(dev).name}); {a.n} files of {w}x{h} 16-bit RGB LZW a batch, "
          f"mean {np.mean([len(f) for f in files]) / 1e6:.2f} MB a file", flush=True)
    pool = host_pool(dev.is_cuda)

    def items(b):
        out = []
        for f in files[b * a.n:(b + 1) * a.n]:
            block = pool.take(len(f))
            block.view[:] = np.frombuffer(f, np.uint8)
            out.append(TiffItem(block, read_layout(block.view)))
        return out

    m = MODELS["projective"]
    cache = CorrectorCache(cc.Calibration(m, camera_distortion(m, w, h), (w, h)))
    codec = TiffCodec(dev)
    ts, stages = [], []
    for r in range(a.reps + 1):
        its = items(r % 3)
        before = dict(codec.stage_s)
        wp.synchronize_device(dev)
        t = time.perf_counter()
        out = codec.run(cache, its)
        ts.append(time.perf_counter() - t)
        stages.append({k: codec.stage_s[k] - before[k] for k in before})
        assert all(o is not None for o in out)
        sizes = [o.nbytes for o in out]
        for o in out:
            o.block.release()
    t_run = statistics.median(ts[1:])
    st = {k: 1e3 * statistics.median([s[k] for s in stages[1:]]) for k in stages[0]}
    print(f"  TiffCodec.run:       {a.n / t_run:9.1f} files/s ({1e3 * t_run:.1f} ms a batch; stages "
          + ", ".join(f"{k} {v:.1f} ms" for k, v in st.items()) + f"); output {np.mean(sizes) / 1e6:.2f} MB a file",
          flush=True)
    # the output decodes with libtiff to the corrected pixels
    its = items(0)
    ref = cache.get(dev, (1, h, w, 3), np.uint16)
    out = codec.run(cache, its)
    got = cv2.imdecode(np.frombuffer(b"".join(bytes(p) for p in out[0].parts), np.uint8), cv2.IMREAD_UNCHANGED)
    src = cv2.imdecode(np.frombuffer(files[0], np.uint8), cv2.IMREAD_UNCHANGED)
    want = ref(src[None])[0]
    print(f"  output vs the correction of the input (libtiff decodes both): max |d| "
          f"{np.abs(got.astype(np.int64) - want).max()}", flush=True)
    for o in out:
        o.block.release()
    # libtiff on one host core
    img = cv2.imdecode(np.frombuffer(files[0], np.uint8), cv2.IMREAD_UNCHANGED)
    td = statistics.median([_time(lambda: cv2.imdecode(np.frombuffer(files[0], np.uint8), cv2.IMREAD_UNCHANGED))
                            for _ in range(5)])
    te = statistics.median([_time(lambda: cv2.imencode(".tif", img)) for _ in range(5)])
    print(f"  libtiff (cv2) one core: decode {1e3 * td:.1f} ms, encode {1e3 * te:.1f} ms a file "
          f"({1 / (td + te):.1f} files/s a core for both)", flush=True)


def _time(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


if __name__ == "__main__":
    main()

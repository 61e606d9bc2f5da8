"""Where the GPU JPEG path's time goes (issue 5): JpegCodec.run alone on the benchmark's JPEGs,
by stage (decode / correct / encode), one thread and several, for a few batch sizes.

Usage: python bench/diag_gpu_jpeg.py [--n 128]
"""
import argparse
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from bench_pipeline import H, W, make_inputs  # noqa: E402
from compcal_gpu.correct import resolve_device  # noqa: E402
from compcal_gpu.gpu_jpeg import JpegCodec  # noqa: E402
from compcal_gpu.multi import CorrectorCache  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--work", default="/tmp/diag-jpeg")
    a = ap.parse_args()
    os.makedirs(a.work, exist_ok=True)
    truth, _, jdir, _, _ = make_inputs(a.work, a.n, 0, os.cpu_count())
    data = [open(os.path.join(jdir, f), "rb").read() for f in sorted(os.listdir(jdir))]
    dev = resolve_device("cuda")
    cache = CorrectorCache(truth)
    t0 = time.perf_counter()
    codecs = [JpegCodec(dev) for _ in range(4)]
    print(f"4 JpegCodec set-ups: {time.perf_counter() - t0:.2f} s", flush=True)
    for batch in (8, 32):
        for workers in (1, 2, 4):
            chunks = [data[i:i + batch] for i in range(0, len(data), batch)]
            for c in codecs:
                c.run(cache, chunks[0], 95, [None] * len(chunks[0]), (H, W, 3))  # warm
                c.stage_s = dict.fromkeys(c.stage_s, 0.0)
            t0 = time.perf_counter()
            with ThreadPoolExecutor(workers) as pool:
                list(pool.map(lambda k: codecs[k % workers].run(cache, chunks[k], 95, [None] * len(chunks[k]), (H, W, 3)),
                              range(len(chunks))))
            t = time.perf_counter() - t0
            st = {k: sum(c.stage_s[k] for c in codecs[:workers]) for k in codecs[0].stage_s}
            print(f"batch {batch:>2}, {workers} thread(s): {len(data) / t:8.1f} img/s; stage thread-seconds "
                  + ", ".join(f"{k} {v:.3f}" for k, v in st.items()), flush=True)


if __name__ == "__main__":
    main()

"""Probe (issue 5): where can a folder of 1080p JPEGs get 3x the cv2 job? Measures, in one run:

* nvImageCodec's hardware decode of a batch, alone and with the pixels downloaded to the host;
* cv2.imencode (libjpeg-turbo, q95 4:2:0) on 1, 8 and 16 host threads (it releases the GIL);
* nvImageCodec's GPU encode in one process and in two processes at once (does it scale past the
  ~1,000 img/s one process reaches?);
* GPU encode in one thread while 16 host threads run cv2.imencode (a split of the encode work).

Usage: python bench/probe_jpeg_split.py [--n 64] [--reps 5]
"""
import multiprocessing as mp
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_cpu import median_time  # noqa: E402
from probe_gpu_jpeg import jpegs, probe_args  # noqa: E402


def _encode_params(nv):
    return nv.EncodeParams(quality_type=nv.QualityType.QUALITY, quality_value=95.0,
                           chroma_subsampling=nv.ChromaSubsampling.CSS_420)


def _gpu_encode_worker(n, reps, start, out):
    """One process: decode n JPEGs on the GPU, then time `reps` batched encodes after `start`."""
    from nvidia import nvimgcodec as nv

    data = jpegs(n)
    dec, enc = nv.Decoder(), nv.Encoder()
    imgs = dec.decode([nv.CodeStream(d) for d in data])
    ep = _encode_params(nv)
    enc.encode(imgs, "jpeg", params=ep)  # warm up
    start.wait()
    t = time.perf_counter()
    for _ in range(reps):
        enc.encode(imgs, "jpeg", params=ep)
    out.put(n * reps / (time.perf_counter() - t))


def gpu_encode_processes(k, n, reps):
    ctx = mp.get_context("spawn")
    start, out = ctx.Barrier(k + 1), ctx.Queue()
    procs = [ctx.Process(target=_gpu_encode_worker, args=(n, reps, start, out)) for _ in range(k)]
    for p in procs:
        p.start()
    start.wait()
    t = time.perf_counter()
    rates = [out.get() for _ in procs]
    wall = time.perf_counter() - t
    for p in procs:
        p.join()
    return rates, k * n * reps / wall


def main():
    a = probe_args()
    from nvidia import nvimgcodec as nv

    data = jpegs(a.n)
    print(f"{a.n} 1920x1080 JPEGs q90, {sum(map(len, data)) / a.n / 1e3:.0f} kB each; {os.cpu_count()} cores",
          flush=True)
    dec, enc = nv.Decoder(), nv.Encoder()
    streams = [nv.CodeStream(d) for d in data]
    imgs = dec.decode(streams)
    t = median_time(lambda: dec.decode(streams), a.reps)
    print(f"  GPU decode: {a.n / t:8.1f} img/s", flush=True)
    t = median_time(lambda: [np.asarray(o.cpu()) for o in dec.decode(streams)], a.reps)
    print(f"  GPU decode + download to host arrays: {a.n / t:8.1f} img/s", flush=True)
    host = [np.asarray(o.cpu()) for o in imgs]
    prm = [cv2.IMWRITE_JPEG_QUALITY, 95, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]
    for threads in (1, 8, 16):
        with ThreadPoolExecutor(threads) as ex:
            list(ex.map(lambda im: cv2.imencode(".jpg", im, prm), host[:threads]))
            t = median_time(lambda: list(ex.map(lambda im: cv2.imencode(".jpg", im, prm), host)), a.reps)
        print(f"  cv2.imencode q95 4:2:0, {threads:2d} threads: {a.n / t:8.1f} img/s", flush=True)
    ep = _encode_params(nv)
    enc.encode(imgs, "jpeg", params=ep)
    t = median_time(lambda: enc.encode(imgs, "jpeg", params=ep), a.reps)
    gpu_one = a.n / t
    print(f"  GPU encode, this process: {gpu_one:8.1f} img/s", flush=True)
    for k in (1, 2, 3):
        rates, total = gpu_encode_processes(k, a.n, a.reps)
        print(f"  GPU encode, {k} processes at once: {total:8.1f} img/s in all "
              f"(each {', '.join(f'{r:.0f}' for r in rates)})", flush=True)
    # split: one thread encodes on the GPU while 16 threads encode on the host
    with ThreadPoolExecutor(16) as ex:
        def host_part():
            return list(ex.map(lambda im: cv2.imencode(".jpg", im, prm), host))

        def both():
            t0 = time.perf_counter()
            with ThreadPoolExecutor(1) as g:
                gf = g.submit(lambda: enc.encode(imgs, "jpeg", params=ep))
                host_part()
                th = time.perf_counter() - t0
                gf.result()
            return th, time.perf_counter() - t0

        both()
        ts = [both() for _ in range(a.reps)]
        th = float(np.median([x[0] for x in ts]))
        tw = float(np.median([x[1] for x in ts]))
    print(f"  split: GPU encode of {a.n} beside 16 host threads encoding {a.n}: host part {a.n / th:.1f} img/s, "
          f"both {2 * a.n / tw:.1f} img/s in all", flush=True)


if __name__ == "__main__":
    main()

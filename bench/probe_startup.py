"""Probe (issue 5): where a fresh process's start goes before its first corrected JPEG batch: the
imports, Warp's init, the CUDA context, the Corrector's kernels, nvImageCodec's codecs and the Warp
JPEG encoder, each timed in order in this process (run it twice: the second run finds every cache
the first one wrote). Prints whether Warp compiled or loaded each module (Warp's verbose lines).

    python bench/probe_startup.py [--jpegs 32]
"""
import argparse
import os
import shutil
import sys
import time

t_start = time.perf_counter()
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def stamp(label, t0=[t_start]):
    t = time.perf_counter()
    print(f"  {label:<58} {1e3 * (t - t0[0]):8.0f} ms", flush=True)
    t0[0] = t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--jpegs", type=int, default=32)
    ap.add_argument("--work", default="/tmp/probe-startup")
    ap.add_argument("--profile", action="store_true", help="cProfile the first correct_files (top functions)")
    ap.add_argument("--decoders", action="store_true",
                    help="is nvImageCodec's first-decode cost a decoder's or the process's? (tiny image first, "
                         "then a 1080p batch, on two decoders; and a decoder made in another thread)")
    ap.add_argument("--stages", action="store_true",
                    help="instead of correct_files: a JpegCodec's first batches stage by stage, each synchronised")
    a = ap.parse_args()
    import numpy as np

    stamp("python and numpy")
    import warp as wp

    stamp("import warp")
    import compcal_gpu as cc
    from compcal_gpu.batch import BatchOptions, correct_files, plan_jobs

    stamp("import compcal_gpu")
    wp.config.verbose = True
    wp.init()
    stamp("wp.init()")
    dev = wp.get_device("cuda:0")
    wp.empty(1, device=dev)
    wp.synchronize_device(dev)
    stamp("CUDA context (first allocation)")
    from compcal_gpu.gpu_jpeg import _nv

    _nv()
    stamp("import nvImageCodec")
    from bench_pipeline import make_inputs

    shutil.rmtree(a.work, ignore_errors=True)
    os.makedirs(a.work)
    truth, _, jdir, _, _ = make_inputs(a.work, a.jpegs, 0, os.cpu_count())
    cal_path = os.path.join(a.work, "calib.json")
    truth.save(cal_path)
    t0 = time.perf_counter()
    corr = cc.Corrector(truth, (8, 1080, 1920, 3), np.uint8, device=dev)
    out = corr(np.zeros((8, 1080, 1920, 3), np.uint8))
    print(f"  (inputs made, not counted; Corrector output {out.shape})", flush=True)
    stamp("Corrector built and run once (its kernels)", [t0])
    if a.stages:
        stages(a, jdir, truth, dev, wp, np)
        return
    if a.decoders:
        decoders(jdir, np)
        return
    jobs, _ = plan_jobs([jdir], os.path.join(a.work, "out"), cal_path)
    if a.profile:
        import cProfile
        import pstats

        prof = cProfile.Profile()
        prof.enable()
    s = correct_files(truth, jobs, BatchOptions(device="cuda:0", procs=1))
    if a.profile:
        prof.disable()
        pstats.Stats(prof).sort_stats("cumulative").print_stats(45)
    stamp(f"first correct_files of {len(jobs)} JPEGs (codecs, encoder), {s.wall_s:.2f} s inside")
    shutil.rmtree(os.path.join(a.work, "out"))
    s = correct_files(truth, jobs, BatchOptions(device="cuda:0", procs=1))
    stamp(f"second correct_files, {s.wall_s:.2f} s inside")
    print(f"  total {time.perf_counter() - t_start:.2f} s; Warp kernel cache {wp.config.kernel_cache_dir}", flush=True)
    shutil.rmtree(a.work, ignore_errors=True)


def decoders(jdir, np):
    import cv2
    from compcal_gpu.gpu_jpeg import _nv

    nv = _nv()
    data = [open(os.path.join(jdir, n), "rb").read() for n in sorted(os.listdir(jdir))]
    tiny = cv2.imencode(".jpg", np.full((16, 16, 3), 128, np.uint8))[1].tobytes()
    params = nv.DecodeParams(apply_exif_orientation=False, color_spec=nv.ColorSpec.SRGB)
    t0 = [time.perf_counter()]
    d1 = nv.Decoder(device_id=0)
    stamp("decoder 1 made", t0)
    d1.decode([nv.CodeStream(tiny)], params=params)
    stamp("decoder 1: first decode, a 16x16 JPEG", t0)
    d1.decode([nv.CodeStream(d) for d in data], params=params)
    stamp(f"decoder 1: {len(data)} 1080p JPEGs", t0)
    d1.decode([nv.CodeStream(d) for d in data], params=params)
    stamp(f"decoder 1: {len(data)} 1080p JPEGs again", t0)
    d2 = nv.Decoder(device_id=0)
    stamp("decoder 2 made", t0)
    d2.decode([nv.CodeStream(d) for d in data], params=params)
    stamp(f"decoder 2: first decode, {len(data)} 1080p JPEGs", t0)
    d2.decode([nv.CodeStream(d) for d in data], params=params)
    stamp(f"decoder 2: {len(data)} 1080p JPEGs again", t0)
    import threading

    def other():
        d3 = nv.Decoder(device_id=0)
        d3.decode([nv.CodeStream(d) for d in data[:8]], params=params)

    th = threading.Thread(target=other)
    th.start()
    th.join()
    stamp("decoder 3, in another thread: made and first decode of 8", t0)


def stages(a, jdir, truth, dev, wp, np):
    """A JpegCodec built, then three batches decoded, corrected and encoded with a synchronisation
    after each stage, so that each stage's first-time GPU work shows where it happens."""
    from compcal_gpu.gpu_jpeg import JpegCodec
    from compcal_gpu.multi import CorrectorCache

    data = [open(os.path.join(jdir, n), "rb").read() for n in sorted(os.listdir(jdir))]
    t0 = [time.perf_counter()]
    codec = JpegCodec(dev, "warp")
    stamp("JpegCodec(cuda, warp) built", t0)
    correctors = CorrectorCache(truth)
    nv = codec.nv
    cs = codec.stream.cuda_stream
    for rnd in range(3):
        imgs = codec.decoder.decode([nv.CodeStream(d) for d in data], params=codec.dparams, cuda_stream=cs)
        wp.synchronize_stream(codec.stream)
        stamp(f"batch {rnd}: decode {len(data)}", t0)
        h, w, c = imgs[0].shape
        corr = correctors.get(dev, (1, h, w, c), np.uint8)
        dst = wp.empty((len(imgs), h, w, c), dtype=wp.uint8, device=dev)
        for k, im in enumerate(imgs):
            corr.launch(codec._src(im), dst[k:k + 1], stream=codec.stream)
        wp.synchronize_stream(codec.stream)
        stamp(f"batch {rnd}: correct", t0)
        enc = codec.warp_encoder.encode(dst, 95, "4:2:0", stream=codec.stream, as_parts=True)
        wp.synchronize_stream(codec.stream)
        stamp(f"batch {rnd}: encode ({sum(e is not None for e in enc)} streams)", t0)


if __name__ == "__main__":
    main()

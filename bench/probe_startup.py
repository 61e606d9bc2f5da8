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


if __name__ == "__main__":
    main()

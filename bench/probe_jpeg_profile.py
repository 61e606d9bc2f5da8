"""Probe (issue 5): where does the GPU JPEG folder job spend the interpreter's time? The same
1080p JPEG folder as bench_pipeline, corrected with the defaults after an untimed warm-up: once
plain (the rate), then under yappi (every thread, CPU clock: the time each thread ran Python or
held the GIL in C code; and wall clock), printing CPU seconds by thread pool and the functions
with the most CPU time of their own. Needs yappi (`pip install yappi`; the device call carries its
wheel). Usage: python bench/probe_jpeg_profile.py [--jpegs 500] [--device cuda] [--codecs gpu]"""
from __future__ import annotations

import argparse
import collections
import os
import shutil
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def pool_of(name) -> str:
    """"decode_3" -> "decode": the thread pool a thread belongs to."""
    return (name or "?").rsplit("_", 1)[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--jpegs", type=int, default=500)
    ap.add_argument("--work", default="/tmp/probe-prof")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--codecs", default="gpu")
    ap.add_argument("--top", type=int, default=40)
    a = ap.parse_args()
    import threading

    import yappi

    yappi.set_context_name_callback(lambda: threading.current_thread().name)

    import compcal_gpu as cc
    from bench_pipeline import make_inputs
    from compcal_gpu.batch import BatchOptions, correct_files, plan_jobs

    shutil.rmtree(a.work, ignore_errors=True)
    os.makedirs(a.work)
    truth, _, jdir, _, _ = make_inputs(a.work, a.jpegs, 0, os.cpu_count())
    cal_path = os.path.join(a.work, "calib.json")
    truth.save(cal_path)
    cal = cc.Calibration.load(cal_path)
    opts = BatchOptions(device=a.device, codecs=a.codecs)
    names = sorted(os.listdir(jdir))

    def run(out, files=None):
        shutil.rmtree(out, ignore_errors=True)
        jobs, _ = plan_jobs([os.path.join(jdir, n) for n in (files or names)], out, cal_path)
        t0 = time.perf_counter()
        s = correct_files(cal, jobs, opts)
        return s, time.perf_counter() - t0

    run(os.path.join(a.work, "warm"), names[:64])
    s, wall = run(os.path.join(a.work, "o0"))
    print(f"{s.done} files, {len(s.failed)} failed: {s.done / wall:.1f} files/s ({wall:.3f} s) without the profiler")
    for clock in ("cpu", "wall"):
        yappi.clear_stats()
        yappi.set_clock_type(clock)
        yappi.start(builtins=True, profile_threads=True)
        s, wall = run(os.path.join(a.work, "o1"))
        yappi.stop()
        print(f"\n[{clock} clock] {s.done / wall:.1f} files/s ({wall:.3f} s) under the profiler")
        if clock == "wall":
            by_pool = collections.Counter()
            for t in yappi.get_thread_stats():
                by_pool[pool_of(t.name)] += t.ttot
            print("  thread seconds by pool: " + ", ".join(f"{k} {v:.2f}" for k, v in by_pool.most_common()))
            continue
        pools = collections.Counter()
        for t in yappi.get_thread_stats():
            pools[pool_of(t.name)] += t.ttot
        total = sum(pools.values())
        print(f"  CPU seconds by thread pool ({total:.2f} in all, {total / wall:.2f} cores busy on average): "
              + ", ".join(f"{k} {v:.2f}" for k, v in pools.most_common()))
        fs = yappi.get_func_stats()
        fs.sort("tsub")
        mods = collections.Counter()
        for f in fs:
            mods[os.path.basename(f.module) or f.module] += f.tsub
        print("  CPU seconds by module: " + ", ".join(f"{k} {v:.3f}" for k, v in mods.most_common(15)))
        print(f"  top {a.top} functions by own CPU time (ms, calls, ms a file):")
        for f in list(fs)[:a.top]:
            print(f"    {f.tsub * 1e3:9.1f} {f.ncall:7d} {f.tsub * 1e3 / max(s.done, 1):7.3f}  "
                  f"{os.path.basename(f.module)}:{f.lineno} {f.name}")
    shutil.rmtree(a.work, ignore_errors=True)


if __name__ == "__main__":
    main()

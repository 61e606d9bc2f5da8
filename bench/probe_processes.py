"""Probe (issue 5): is the GPU JPEG folder job bound by one interpreter? The same 1080p JPEG folder
corrected by 1, 2 and 3 processes at once, each running ``correct_files`` (GPU codecs, defaults)
on its share of the files after an untimed warm-up, all started together on one GPU; beside
cv2.imread + remap + imwrite on every core in the same call. The wall time runs from the common
start to the last process's end. Usage: python bench/probe_processes.py [--jpegs 500] [--procs 1,2,3]"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def child(names, folder, cal_path, out, go, ready, results, opts_fields):
    import compcal_gpu as cc
    from compcal_gpu.batch import BatchOptions, correct_files, plan_jobs

    cal = cc.Calibration.load(cal_path)
    o = BatchOptions(**opts_fields)
    warm = out + "_warm"
    correct_files(cal, plan_jobs([os.path.join(folder, n) for n in names[:64]], warm, cal_path)[0], o)
    shutil.rmtree(warm, ignore_errors=True)
    jobs, _ = plan_jobs([os.path.join(folder, n) for n in names], out, cal_path)
    ready.put(1)
    go.wait()
    t0 = time.perf_counter()
    s = correct_files(cal, jobs, o)
    results.put((s.done, len(s.failed), t0, time.perf_counter()))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--jpegs", type=int, default=500)
    ap.add_argument("--procs", default="1,2,3")
    ap.add_argument("--work", default="/tmp/probe-procs")
    ap.add_argument("--sync", type=int, default=1)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--codecs", default="gpu", help="gpu (the measurement) or cpu (a smoke run without a GPU)")
    a = ap.parse_args()
    import cv2
    import compcal_gpu as cc
    from bench_pipeline import make_inputs

    shutil.rmtree(a.work, ignore_errors=True)
    os.makedirs(a.work)
    threads = os.cpu_count()
    truth, maps, jdir, _, _ = make_inputs(a.work, a.jpegs, 0, threads)
    cal_path = os.path.join(a.work, "calib.json")
    truth.save(cal_path)
    names = sorted(os.listdir(jdir))
    mx, my = cc.remap_maps(truth, (1920, 1080))
    ref = os.path.join(a.work, "ref")
    os.makedirs(ref)
    cv2.setNumThreads(1)

    def one(name):
        img = cv2.imread(os.path.join(jdir, name), cv2.IMREAD_UNCHANGED)
        o = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        cv2.imwrite(os.path.join(ref, name), o, [cv2.IMWRITE_JPEG_QUALITY, 95])

    t0 = time.perf_counter()
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(one, names))
    cv_rate = len(names) / (time.perf_counter() - t0)
    print(f"{len(names)} 1080p JPEGs; cv2 imread+remap+imwrite on {threads} threads: {cv_rate:.1f} files/s", flush=True)
    ctx = mp.get_context("spawn")
    for rep in range(2):
        for p in [int(x) for x in a.procs.split(",")]:
            go, ready, results = ctx.Event(), ctx.Queue(), ctx.Queue()
            fields = {"codecs": a.codecs, "jobs": 0, "device": a.device, "sync": bool(a.sync)}
            procs = [ctx.Process(target=child, args=(names[k::p], jdir, cal_path, os.path.join(a.work, f"out{k}"),
                                                     go, ready, results, fields)) for k in range(p)]
            for pr in procs:
                pr.start()
            for _ in procs:
                ready.get(timeout=120)
            t0 = time.perf_counter()
            go.set()
            got = [results.get(timeout=300) for _ in procs]
            wall = max(r[3] for r in got) - t0
            for pr in procs:
                pr.join()
            done = sum(r[0] for r in got)
            print(f"  {p} process(es), {a.codecs} codecs, defaults: {done} done, {sum(r[1] for r in got)} failed, "
                  f"{done / wall:.1f} files/s ({wall:.2f} s), ratio to cv2 {done / wall / cv_rate:.2f}x; "
                  f"each process {', '.join(f'{r[3] - r[2]:.2f}' for r in got)} s", flush=True)
            for k in range(p):
                shutil.rmtree(os.path.join(a.work, f"out{k}"), ignore_errors=True)
    shutil.rmtree(a.work, ignore_errors=True)


if __name__ == "__main__":
    main()

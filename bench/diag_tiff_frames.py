"""Session 19 diagnosis: the GPU TIFF path's outputs, readable by libtiff (cv2) and equal to the host
path's, with the correction at 1 and at 4 frames a thread (FRAMES_DEFAULT["cuda"]).

Usage: python bench/diag_tiff_frames.py [--files 40] [--work /tmp/diag-tiff]
"""
import argparse
import os
import shutil
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import cv2  # noqa: E402

import compcal_gpu as cc  # noqa: E402
correct_mod = sys.modules["compcal_gpu.correct"]  # (the package's name `correct` is the function)
from bench_pipeline import make_inputs  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--files", type=int, default=40)
    ap.add_argument("--work", default="/tmp/diag-tiff")
    a = ap.parse_args()
    shutil.rmtree(a.work, ignore_errors=True)
    truth, _, _, tdir, _ = make_inputs(a.work, 0, a.files, 16)
    cal_path = os.path.join(a.work, "c.json")
    truth.save(cal_path)
    names = sorted(os.listdir(tdir))
    outs = {}
    for label, codecs, frames in (("host", "cpu", None), ("gpu f1", "gpu", 1), ("gpu f4", "gpu", 4), ("gpu f1 again", "gpu", 1),
                                  ("gpu f4 again", "gpu", 4)):
        if frames is not None:
            correct_mod.FRAMES_DEFAULT["cuda" if cc.resolve_devices(None)[0].is_cuda else "cpu"] = frames
        out = os.path.join(a.work, label.replace(" ", "_"))
        jobs, _ = cc.plan_jobs([tdir], out, cal_path)
        s = cc.correct_files(truth, jobs, cc.BatchOptions(batch=8, jobs=8, device=None, codecs=codecs))
        imgs = [cv2.imread(os.path.join(out, nm), cv2.IMREAD_UNCHANGED) for nm in names]
        bad = [nm for nm, im in zip(names, imgs) if im is None]
        outs[label] = imgs
        msg = f"{label}: done {s.done}, failed {len(s.failed)}, unreadable by cv2 {len(bad)} {bad[:4]}"
        if label != "host":
            d = [np.abs(x.astype(int) - y.astype(int)).max() for x, y in zip(imgs, outs["host"])
                 if x is not None and y is not None]
            msg += f"; max |d| against the host path {max(d) if d else '-'}"
        print(msg, flush=True)


if __name__ == "__main__":
    main()

import sys, os; sys.path.insert(0, os.getcwd()); sys.path.insert(0, os.path.join(os.getcwd(), "bench"))
import numpy as np, warp as wp, compcal_gpu as cc
from bench_correct import demo_calibration, gpu_time
from compcal_gpu.models import MODELS
wp.init(); dev = wp.get_device("cuda:0")
w, h, n = 3840, 2160, 8
for c in (3, 1):
    src = wp.array(np.random.default_rng(0).integers(0, 256, (n, h, w, c), dtype=np.uint8), device=dev)
    dst = wp.empty((n, h, w, c), dtype=wp.uint8, device=dev)
    for name, cal in (("demo", demo_calibration(w, h)),
                      ("identity", cc.Calibration("projective", MODELS["projective"].identity((w / 2, h / 2)), (w, h))),
                      ("shift 0.37", cc.Calibration("projective", MODELS["projective"].pack({"a3": 0.37, "b3": 0.21, "xc": w / 2, "yc": h / 2}), (w, h)))):
        corr = cc.Corrector(cal, (n, h, w, c), np.uint8, device=dev)
        t = gpu_time(lambda: corr.launch(src, dst), wp, dev, 20)
        print(f"C={c} {name:<10} {n / t:9,.0f} fr/s  {n * w * h / t / 1e9:6.1f} Gpx/s  {2 * n * w * h * c / t / 1e9:7.1f} GB/s", flush=True)

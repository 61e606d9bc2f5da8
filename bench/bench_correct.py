"""GPU correction throughput (issue 4), with every baseline measured in the same run on the same card.

Rows: our Warp kernel (GPU-resident batches), a device-to-device copy of the same bytes, NVIDIA NPP
``nppiRemap_8u_C3R_Ctx`` with precomputed float maps (ctypes), torch ``grid_sample`` on
uint8 -> float -> uint8, and ``cv2.remap`` on all host cores. Frames/s count whole frames; GB/s
count input plus output bytes once each. Timing: warm-up, CUDA events on the working stream,
median of repeats; GPU batches are larger than L2, so repeats do not measure the cache.

Usage: python bench/bench_correct.py [--sections resident,baselines,formats,host,cpu] [--frames N]
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import glob
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import compcal_gpu as cc  # noqa: E402
from compcal_gpu.models import MODELS  # noqa: E402
from compcal_gpu.tune import label as tune_label, median_seconds  # noqa: E402


def demo_calibration(w, h, model="projective"):
    """A realistic compound distortion for a w x h camera: 8 % barrel at the corners, a tilt
    (``projective+k2``: and a 2 % r^4 term; ``+k3``, ``+p``: a 1 % r^6 term, decentring)."""
    m = MODELS[model]
    r = 0.5 * np.hypot(w, h)
    vals = {"k": -0.08 / r ** 2, "xc": w / 2 + 7.0, "yc": h / 2 - 5.0, "a1": 0.02, "a2": -0.015, "a3": 12.0,
            "b1": 0.01, "b2": 0.025, "b3": -9.0, "c1": 2e-5 * 1920 / w, "c2": -1.5e-5 * 1080 / h, "k2": 0.02 / r ** 4,
            "k3": -0.01 / r ** 6, "p1": 0.001 / r, "p2": -0.0015 / r}
    return cc.Calibration(model, m.pack({s_: vals[s_] for s_ in m.slots}), (w, h))


#: calls of a timed sample (``--calls``): 1 adds the host's time to issue each call to the row
CALLS = [1]


def gpu_time(fn, wp, device, reps=30, warm=5):
    """Median seconds per call of fn() on the device (CUDA events on Warp's stream around
    ``--calls`` back-to-back calls; the CPU device, for a dry run: wall clock):
    :func:`compcal_gpu.tune.median_seconds`."""
    return median_seconds(fn, device, reps, warm, CALLS[0])


def row(label, frames, seconds, nbytes, copy_gbs=None):
    gbs = nbytes / seconds / 1e9
    frac = f"{100 * gbs / copy_gbs:6.1f} %" if copy_gbs else "      -"
    print(f"{label:<58} {frames / seconds:>12,.0f} fr/s {gbs:>9.1f} GB/s {frac}", flush=True)
    return gbs


# -- NPP through ctypes ------------------------------------------------------------------------
class NppiSize(ctypes.Structure):
    _fields_ = [("width", ctypes.c_int), ("height", ctypes.c_int)]


class NppiRect(ctypes.Structure):
    _fields_ = [("x", ctypes.c_int), ("y", ctypes.c_int), ("width", ctypes.c_int), ("height", ctypes.c_int)]


class NppStreamContext(ctypes.Structure):
    _fields_ = [("hStream", ctypes.c_void_p), ("nCudaDeviceId", ctypes.c_int),
                ("nMultiProcessorCount", ctypes.c_int), ("nMaxThreadsPerMultiProcessor", ctypes.c_int),
                ("nMaxThreadsPerBlock", ctypes.c_int), ("nSharedMemPerBlock", ctypes.c_size_t),
                ("nCudaDevAttrComputeCapabilityMajor", ctypes.c_int),
                ("nCudaDevAttrComputeCapabilityMinor", ctypes.c_int), ("nStreamFlags", ctypes.c_uint),
                ("nReserved0", ctypes.c_int)]


def load_npp():
    roots = ["/usr/local/cuda/lib64", "/usr/local/cuda/targets/x86_64-linux/lib", "/usr/lib/x86_64-linux-gnu"]
    roots += glob.glob("/opt/**/nvidia/npp/lib", recursive=True) + glob.glob("/usr/local/lib/python3*/dist-packages/nvidia/npp/lib")
    for root in roots:
        c = sorted(glob.glob(os.path.join(root, "libnppc.so*")))
        g = sorted(glob.glob(os.path.join(root, "libnppig.so*")))
        if c and g:
            return ctypes.CDLL(c[0], mode=ctypes.RTLD_GLOBAL), ctypes.CDLL(g[0])
    return None, None


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sections", default="check,resident,baselines,formats,host")
    ap.add_argument("--frames", type=int, default=8, help="4K frames per GPU batch")
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--quick", action="store_true",
                    help="only the rows that decide the frames-a-thread and words defaults, beside the copy and NPP")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="frame sides times this (a dry run of every row on a machine without a GPU, e.g. "
                         "--scale 0.1 --reps 1; the labels keep the full sizes)")
    ap.add_argument("--calls", type=int, default=1,
                    help="back-to-back calls a timed sample (1: each sample also holds the host's time to issue "
                         "the call; 10: the throughput of a fed device)")
    a = ap.parse_args()
    sections = set(a.sections.split(","))
    CALLS[0] = max(1, a.calls)

    import warp as wp

    wp.config.quiet = True
    wp.init()
    device = wp.get_device("cuda:0") if wp.is_cuda_available() else wp.get_device("cpu")
    print(f"device: {device.name}; warp {wp.__version__}; host cores {os.cpu_count()}; calls a timed sample {CALLS[0]}")
    import torch

    print(f"torch {torch.__version__}, card {torch.cuda.get_device_name(0) if torch.cuda.is_available() else '-'}")
    stream = wp.get_stream(device) if device.is_cuda else None
    tstream = torch.cuda.ExternalStream(stream.cuda_stream) if device.is_cuda else None

    def side(v):  # a frame side at --scale (even: the YUV planes)
        return max(2, 2 * round(v * a.scale / 2))

    w, h, n = side(3840), side(2160), a.frames
    cal = demo_calibration(w, h)
    tdev = "cuda" if device.is_cuda else "cpu"
    g = torch.Generator(device=tdev).manual_seed(0)

    def rgb_batch(n_, h_, w_, c=3, dtype=torch.uint8):
        if dtype == torch.uint8:
            return torch.randint(0, 256, (n_, h_, w_, c), dtype=torch.uint8, device=tdev, generator=g)
        if dtype == torch.uint16:
            return torch.randint(0, 65536, (n_, h_, w_, c), dtype=torch.int32, device=tdev, generator=g).to(torch.uint16)
        return torch.rand((n_, h_, w_, c), dtype=dtype, device=tdev, generator=g)

    results = {}
    if "check" in sections:
        # GPU output against the float64 reference on a small image (same kernels as CI's CPU run)
        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
        from reference import reference_correct, to_dtype

        rng = np.random.default_rng(1)
        small = rng.integers(0, 256, (97, 131, 3), dtype=np.uint8)
        for model in ("projective", "projective+k2"):
            scal = demo_calibration(131, 97, model)
            for interp in ("bilinear", "bicubic"):
                out = cc.correct(small, scal, device=device, interp=interp)
                ref = to_dtype(reference_correct(small, scal.model, scal.params, interp=interp), np.uint8)
                print(f"check {model} {interp}: max |gpu - float64 ref| = "
                      f"{np.abs(out.astype(int) - ref.astype(int)).max()} code values")
        # frames a thread (session 18): the same bytes as one frame a thread, on a batch of 5
        batch = rng.integers(0, 256, (5, 97, 131, 3), dtype=np.uint8)
        scal = demo_calibration(131, 97, "projective+k2")
        one = cc.Corrector(scal, batch.shape, np.uint8, device=device, frames_per_thread=1)(batch)
        for fpt in (2, 4, 8):
            many = cc.Corrector(scal, batch.shape, np.uint8, device=device, frames_per_thread=fpt)(batch)
            print(f"check {fpt} frames/thread: max |out - 1 frame/thread| = {np.abs(many.astype(int) - one).max()}")
        wbatch = np.ascontiguousarray(batch[:, :, :128])  # the words build: rows of 384 bytes (multiples of 4)
        wcal = demo_calibration(128, 97, "projective+k2")
        wone = cc.Corrector(wcal, wbatch.shape, np.uint8, device=device)(wbatch)
        for fpt in (1, 4):
            cw_ = cc.Corrector(wcal, wbatch.shape, np.uint8, device=device, frames_per_thread=fpt)
            cw_._pick_fast(words=True)
            print(f"check words build, {fpt} frames/thread: max |out - default| = "
                  f"{np.abs(cw_(wbatch).astype(int) - wone).max()}")
        # the word stores (session 19): rows of 140 pixels (420 bytes), so the last warp of a row
        # is partly outside it and takes the byte stores; and an output 1 byte past an aligned
        # address, which takes the byte build
        sbatch = np.ascontiguousarray(batch[:, :, :140])
        scal = demo_calibration(140, 97, "projective+k2")
        sone = cc.Corrector(scal, sbatch.shape, np.uint8, device=device)(sbatch)
        for fpt in (1, 4):
            for wl, ws in ((False, True), (True, True)):
                cs_ = cc.Corrector(scal, sbatch.shape, np.uint8, device=device)
                cs_.configure(cs_.strip, fpt, wl, ws)
                print(f"check wstore build, words {wl}, {fpt} frames/thread: max |out - default| = "
                      f"{np.abs(cs_(sbatch).astype(int) - sone).max()}")
                raw = wp.zeros(sbatch.size + 4, dtype=wp.uint8, device=device)
                off = wp.array(ptr=raw.ptr + 1, shape=sbatch.shape, dtype=wp.uint8, device=device)
                cs_.launch(wp.array(sbatch, dtype=wp.uint8, device=device), off)
                print(f"check wstore build, output 1 byte past alignment: max |out - default| = "
                      f"{np.abs(raw.numpy()[1:1 + sbatch.size].reshape(sbatch.shape).astype(int) - sone).max()}")
        # the band builds (session 20): 97 rows, no multiple of a band; the same bytes as band 1
        for bcal, bb in ((wcal, wbatch), (scal, sbatch)):
            b1 = cc.Corrector(bcal, bb.shape, np.uint8, device=device)
            b1.configure(b1.strip, b1.frames_per_thread, band=1)
            ref1 = b1(bb)
            for band in (2, 8, 32):
                cb_ = cc.Corrector(bcal, bb.shape, np.uint8, device=device)
                cb_.configure(cb_.strip, cb_.frames_per_thread, band=band)
                print(f"check band {band}, {bb.shape[2]} px rows: max |out - band 1| = "
                      f"{np.abs(cb_(bb).astype(int) - ref1).max()}")
        ct_ = cc.Corrector(wcal, wbatch.shape, np.uint8, device=device)
        tres = ct_.tune(wbatch, reps=3, cache=False)
        print(f"check tuned ({tune_label(tres.choice)}): max |out - default| = {np.abs(ct_(wbatch).astype(int) - wone).max()}")

    nbytes_4k = 2 * n * h * w * 3
    copy_gbs = None
    if "resident" in sections or "baselines" in sections:
        src_t = rgb_batch(n, h, w)
        dst_t = torch.empty_like(src_t)
        src = wp.from_torch(src_t, dtype=wp.uint8)
        dst = wp.from_torch(dst_t, dtype=wp.uint8)
        t = gpu_time(lambda: wp.copy(dst, src), wp, device, a.reps)
        copy_gbs = row(f"device-to-device copy, {n}x 3840x2160x3 u8", n, t, nbytes_4k)
        if not a.quick:
            plain = cc.Corrector(cal, (n, h, w, 3), np.uint8, device=device, vectorize=False)
            t = gpu_time(lambda: plain.launch(src, dst), wp, device, a.reps)
            row("compcal bilinear 4K RGB u8, 1 px/thread", n, t, nbytes_4k, copy_gbs)
        corr = cc.Corrector(cal, (n, h, w, 3), np.uint8, device=device)
        t = gpu_time(lambda: corr.launch(src, dst), wp, device, a.reps)
        results["ours_4k"] = t
        row(f"compcal bilinear 4K RGB u8, strip kernel, {corr.strip} px/thread, {corr.kernel_frames} frames, "
            f"band {corr.band}, {corr.block_dim} threads/block (default)", n, t, nbytes_4k, copy_gbs)
        if not a.quick:
            for strip, bd in ((2, 128), (8, 128), (16, 128), (2, 64), (4, 64), (4, 256), (2, 256)):
                cg = cc.Corrector(cal, (n, h, w, 3), np.uint8, device=device, strip=strip, block_dim=bd)
                t = gpu_time(lambda: cg.launch(src, dst), wp, device, a.reps)
                row(f"compcal bilinear 4K RGB u8, strip kernel, {strip} px/thread, {bd} threads/block", n, t, nbytes_4k,
                    copy_gbs)
        # session 19: Corrector.tune times strips 2 / 4 / 8 x 1 / 2 / 4 / 8 frames a thread and the
        # words build, and keeps the fastest (every candidate's row printed)
        tuned = cc.Corrector(cal, (n, h, w, 3), np.uint8, device=device)
        res = tuned.tune(src, reps=a.reps, cache=False)
        for lab, t_ in sorted(res.seconds.items(), key=lambda kv: kv[1]):
            row(f"tune candidate: 4K RGB u8, {lab}/thread", n, t_, nbytes_4k, copy_gbs)
        print(f"tune: {res.message}" + (f"; failed: {res.failed}" if res.failed else ""))
        t = gpu_time(lambda: tuned.launch(src, dst), wp, device, a.reps)
        results["tuned_4k"] = t
        row(f"compcal bilinear 4K RGB u8, tuned ({tune_label(res.choice)}/thread)", n, t, nbytes_4k, copy_gbs)
        # session 18's A/B: the map evaluated once for several frames of the batch (CPU device:
        # 1.9x at 8 frames a thread); px a thread x frames a thread
        for strip, fpt in () if a.quick else ((4, 2), (4, 4), (4, 8), (2, 4), (2, 8), (1, 8), (8, 4)):
            cf_ = cc.Corrector(cal, (n, h, w, 3), np.uint8, device=device, strip=strip, frames_per_thread=fpt)
            t = gpu_time(lambda: cf_.launch(src, dst), wp, device, a.reps)
            results[f"fpt_{strip}_{fpt}"] = t
            row(f"compcal bilinear 4K RGB u8, strip kernel, {strip} px/thread, {cf_.kernel_frames} frames/thread", n, t,
                nbytes_4k, copy_gbs)
        # and the words build (an RGB row's two taps from 3 aligned word loads: half the L1 load
        # requests, about 18 SASS instructions a pixel-frame more), at 1, 4 and 8 frames a thread
        for fpt in () if a.quick else (1, 4, 8):
            cw_ = cc.Corrector(cal, (n, h, w, 3), np.uint8, device=device, frames_per_thread=fpt)
            cw_._pick_fast(words=True)
            t = gpu_time(lambda: cw_.launch(src, dst), wp, device, a.reps)
            results[f"fpt_words_4_{fpt}"] = t
            row(f"compcal bilinear 4K RGB u8, strip kernel, 4 px/thread, {cw_.kernel_frames} frames/thread, words", n, t,
                nbytes_4k, copy_gbs)
        if not a.quick:
            ck2 = cc.Corrector(demo_calibration(w, h, "projective+k2"), (n, h, w, 3), np.uint8, device=device)
            t = gpu_time(lambda: ck2.launch(src, dst), wp, device, a.reps)
            row("compcal bilinear 4K RGB u8, strip kernel, projective+k2 model", n, t, nbytes_4k, copy_gbs)
            # session 16: OpenCV's five-coefficient lens (k2, k3, p1, p2; SASS: 12 instructions a pixel more)
            ck5 = cc.Corrector(demo_calibration(w, h, "projective+k2+k3+p"), (n, h, w, 3), np.uint8, device=device)
            t = gpu_time(lambda: ck5.launch(src, dst), wp, device, a.reps)
            row("compcal bilinear 4K RGB u8, strip kernel, projective+k2+k3+p model", n, t, nbytes_4k, copy_gbs)
            # the guard variant (built where a pixel may reach the radial fold or the horizon), forced
            # on the same calibration: what the no-image test costs a pixel
            cgd = cc.Corrector(cal, (n, h, w, 3), np.uint8, device=device)
            cgd._pick_fast(guard=True)
            t = gpu_time(lambda: cgd.launch(src, dst), wp, device, a.reps)
            row("compcal bilinear 4K RGB u8, strip kernel, guard variant (fold / horizon test)", n, t, nbytes_4k,
                copy_gbs)
            # session 16's A/B candidate: q k formed once a thread (3 SASS instructions a pixel fewer,
            # 40 registers against 32), on the default model and on projective+k2
            for label, cal_ in (("projective", cal), ("projective+k2", demo_calibration(w, h, "projective+k2"))):
                chs = cc.Corrector(cal_, (n, h, w, 3), np.uint8, device=device)
                chs._pick_fast(hoist=True)
                t = gpu_time(lambda: chs.launch(src, dst), wp, device, a.reps)
                row(f"compcal bilinear 4K RGB u8, strip kernel, {label}, q k once a thread (hoist variant)", n, t,
                    nbytes_4k, copy_gbs)
            cpf = cc.Corrector([cal] * n, (n, h, w, 3), np.uint8, device=device)
            t = gpu_time(lambda: cpf.launch(src, dst), wp, device, a.reps)
            row("compcal bilinear 4K RGB u8, strip kernel, per-frame coefficient rows", n, t, nbytes_4k, copy_gbs)
            for border in ("replicate", "reflect"):
                cb = cc.Corrector(cal, (n, h, w, 3), np.uint8, device=device, border=border)
                t = gpu_time(lambda: cb.launch(src, dst), wp, device, a.reps)
                row(f"compcal bilinear 4K RGB u8, strip kernel, {border} border", n, t, nbytes_4k, copy_gbs)
            pm = cc.Calibration("paper", MODELS["paper"].pack(dict(zip(MODELS["projective"].slots, cal.params))), (w, h))
            cpm = cc.Corrector(pm, (n, h, w, 3), np.uint8, device=device)
            t = gpu_time(lambda: cpm.launch(src, dst), wp, device, a.reps)
            row("compcal bilinear 4K RGB u8, paper model (alpha terms)", n, t, nbytes_4k, copy_gbs)
            hom = cc.Calibration("perspective", MODELS["perspective"].pack(
                {s_: v for s_, v in zip(MODELS["projective"].slots, cal.params) if s_ in MODELS["perspective"].slots}),
                (w, h))
            for strip in (4, 8):
                ch_ = cc.Corrector(hom, (n, h, w, 3), np.uint8, device=device, strip=strip)
                t = gpu_time(lambda: ch_.launch(src, dst), wp, device, a.reps)
                row(f"compcal bilinear 4K RGB u8, homography only (no radial term), {strip} px/thread", n, t, nbytes_4k,
                    copy_gbs)

    if "baselines" in sections:
        mx, my = cc.remap_maps(cal, (w, h))
        # NPP nppiRemap_8u_C3R_Ctx with the precomputed float maps, frame by frame
        nppc, nppig = load_npp()
        if nppig is None:
            print("NPP: libnppig not found on this machine: not measured")
        else:
            ctx = NppStreamContext()
            nppc.nppGetStreamContext(ctypes.byref(ctx))
            ctx.hStream = ctypes.c_void_p(stream.cuda_stream)
            mxt = torch.from_numpy(mx).to(tdev)
            myt = torch.from_numpy(my).to(tdev)
            fn = nppig.nppiRemap_8u_C3R_Ctx
            fn.restype = ctypes.c_int
            size, roi = NppiSize(w, h), NppiRect(0, 0, w, h)
            frame = h * w * 3

            def npp_batch():
                for i in range(n):
                    st = fn(ctypes.c_void_p(src_t.data_ptr() + i * frame), size, ctypes.c_int(w * 3), roi,
                            ctypes.c_void_p(mxt.data_ptr()), ctypes.c_int(w * 4), ctypes.c_void_p(myt.data_ptr()),
                            ctypes.c_int(w * 4), ctypes.c_void_p(dst_t.data_ptr() + i * frame), ctypes.c_int(w * 3),
                            size, ctypes.c_int(2), ctx)
                    if st != 0:
                        raise RuntimeError(f"nppiRemap_8u_C3R_Ctx returned {st}")

            t = gpu_time(npp_batch, wp, device, a.reps)
            results["npp_4k"] = t
            row("NPP nppiRemap 8u C3 bilinear, float maps", n, t, nbytes_4k, copy_gbs)
            print(f"ratio compcal / NPP: {t / results['ours_4k']:.2f}")
            print(f"ratio compcal tuned / NPP: {t / results['tuned_4k']:.2f}")
            fpts = {k_: v for k_, v in results.items() if k_.startswith("fpt_")}
            if fpts:
                best = min(fpts, key=fpts.get)
                print(f"ratio compcal / NPP, best frames-a-thread row ({best}): {t / fpts[best]:.2f}")
        if not a.quick:
            # torch grid_sample, uint8 -> float -> uint8, NHWC in and out
            gx = torch.from_numpy(2 * (mx + 0.5) / w - 1).to(tdev)
            gy = torch.from_numpy(2 * (my + 0.5) / h - 1).to(tdev)
            grid = torch.stack([gx, gy], -1)[None].expand(n, h, w, 2)

            def torch_gs():
                with torch.cuda.stream(tstream) if tstream is not None else contextlib.nullcontext():
                    x = src_t.permute(0, 3, 1, 2).float()
                    y = torch.nn.functional.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
                    dst_t.copy_(y.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1))

            t = gpu_time(torch_gs, wp, device, max(5, a.reps // 3))
            row("torch grid_sample u8->f32->u8 (bilinear)", n, t, nbytes_4k, copy_gbs)
            del grid, gx, gy
            if device.is_cuda:
                torch.cuda.empty_cache()
            # cv2.remap on all host cores
            import cv2

            cv2.setNumThreads(os.cpu_count())
            img = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
            m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
            for label, args in (("cv2.remap fixed-point maps (CV_16SC2)", (m1, m2)), ("cv2.remap float maps", (mx, my))):
                cv2.remap(img, *args, cv2.INTER_LINEAR)
                ts = []
                for _ in range(10):
                    t0 = time.perf_counter()
                    cv2.remap(img, *args, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                    ts.append(time.perf_counter() - t0)
                row(f"{label}, {os.cpu_count()} host threads", 1, statistics.median(ts), 2 * h * w * 3, copy_gbs)

    if "host" in sections:
        from compcal_gpu.stream import HostPipeline

        nb = max(1, n // 2)
        shape = (nb, h, w, 3)
        nbytes = nb * h * w * 3
        hin = wp.empty(shape, dtype=wp.uint8, device="cpu", pinned=True)
        hout = wp.empty(shape, dtype=wp.uint8, device="cpu", pinned=True)
        hin.numpy()[...] = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
        d_in = wp.empty(shape, dtype=wp.uint8, device=device)
        d_out = wp.empty(shape, dtype=wp.uint8, device=device)
        s1, s2 = wp.Stream(device), wp.Stream(device)

        def wall(fn, reps=10):
            fn()
            wp.synchronize_device(device)
            ts = []
            for _ in range(reps):
                t0 = time.perf_counter()
                fn()
                wp.synchronize_device(device)
                ts.append(time.perf_counter() - t0)
            return statistics.median(ts)

        t_up = wall(lambda: wp.copy(d_in, hin, stream=s1))
        t_dn = wall(lambda: wp.copy(hout, d_out, stream=s2))

        def both():
            wp.copy(d_in, hin, stream=s1)
            wp.copy(hout, d_out, stream=s2)

        t_both = wall(both)
        print(f"PCIe pinned: upload {nbytes / t_up / 1e9:.1f} GB/s, download {nbytes / t_dn / 1e9:.1f} GB/s, "
              f"both at once {nbytes / t_both / 1e9:.1f} GB/s each way -> round trip {nb / t_both:,.0f} 4K frames/s")
        pipe = HostPipeline(cc.Corrector(cal, shape, np.uint8, device=device), depth=3)
        ring = [wp.empty(shape, dtype=wp.uint8, device="cpu", pinned=True) for _ in range(3)]
        for r_ in ring:
            r_.numpy()[...] = hin.numpy()
        m = 24
        for _ in pipe.run([ring[i % 3] for i in range(6)]):
            pass
        t0 = time.perf_counter()
        for _ in pipe.run([ring[i % 3] for i in range(m)]):
            pass
        t = time.perf_counter() - t0
        print(f"host-fed pipeline, pinned in/out, 3 streams: {m * nb / t:,.0f} 4K RGB u8 frames/s "
              f"= {100 * (m * nb / t) / (nb / t_both):.1f} % of the measured PCIe round trip")

    if "bands" in sections:
        # session 20: bands of output rows a block (the strip kernel's ``band`` build) at the
        # default build, for threads a block 128 and 256, beside the copy and (with baselines) NPP
        b_src = rgb_batch(n, h, w)
        b_dst = torch.empty_like(b_src)
        bs_w, bd_w = wp.from_torch(b_src, dtype=wp.uint8), wp.from_torch(b_dst, dtype=wp.uint8)
        if copy_gbs is None:
            t = gpu_time(lambda: wp.copy(bd_w, bs_w), wp, device, a.reps)
            copy_gbs = row(f"device-to-device copy, {n}x 3840x2160x3 u8", n, t, nbytes_4k)
        ref_out = None
        for bd in (128, 256):
            for band in (1, 2, 4, 8, 16):
                cb_ = cc.Corrector(cal, (n, h, w, 3), np.uint8, device=device, block_dim=bd)
                cb_.configure(cb_.strip, cb_.frames_per_thread, band=band)
                t = gpu_time(lambda: cb_.launch(bs_w, bd_w), wp, device, a.reps)
                results[f"band_{bd}_{band}"] = t
                if ref_out is None:
                    ref_out = b_dst.cpu().numpy().astype(np.int16)
                diff = int(np.abs(b_dst.cpu().numpy().astype(np.int16) - ref_out).max())
                row(f"compcal bilinear 4K RGB u8, {tune_label(dict(strip=cb_.strip, frames_per_thread=cb_.kernel_frames, words=cb_.fast_words, wstore=False))}, "
                    f"band {band}, {bd} threads/block (max |d| vs band 1: {diff})", n, t, nbytes_4k, copy_gbs)
        del b_src, b_dst, bs_w, bd_w
        if "npp_4k" in results:
            bands = {k_: v for k_, v in results.items() if k_.startswith("band_")}
            best = min(bands, key=bands.get)
            print(f"ratio compcal / NPP, best band row ({best}): {results['npp_4k'] / bands[best]:.2f}")
        for layout in ("i420", "nv12"):
            fn_ = 2 * n
            s_t = torch.randint(0, 256, (fn_, h * 3 // 2, w), dtype=torch.uint8, device=tdev, generator=g)
            d_t = torch.empty_like(s_t)
            s_w, d_w = wp.from_torch(s_t, dtype=wp.uint8), wp.from_torch(d_t, dtype=wp.uint8)
            ref_out = None
            for bd in (128, 256):
                for band in (1, 2, 4, 8, 16):
                    yc = cc.Yuv420Corrector(demo_calibration(w, h), fn_, h, w, layout, device=device)
                    for plane in (yc.luma, yc.chroma):
                        plane.block_dim = bd
                        plane.configure(plane.strip, plane.frames_per_thread, band=band)
                    t = gpu_time(lambda: yc.launch(s_w, d_w), wp, device, a.reps)
                    if ref_out is None:
                        ref_out = d_t.cpu().numpy().astype(np.int16)
                    diff = int(np.abs(d_t.cpu().numpy().astype(np.int16) - ref_out).max())
                    row(f"compcal 3840x2160 YUV 4:2:0 {layout} u8 bilinear, band {band}, {bd} threads/block "
                        f"(max |d| vs band 1: {diff})", fn_, t, 2 * s_t.numel(), copy_gbs)
            del s_t, d_t, s_w, d_w

    if "formats" in sections:
        if copy_gbs is None:  # the copy baseline in this run
            c_src = rgb_batch(n, h, w)
            c_dst = torch.empty_like(c_src)
            cs_w, cd_w = wp.from_torch(c_src, dtype=wp.uint8), wp.from_torch(c_dst, dtype=wp.uint8)
            t = gpu_time(lambda: wp.copy(cd_w, cs_w), wp, device, a.reps)
            copy_gbs = row(f"device-to-device copy, {n}x 3840x2160x3 u8", n, t, nbytes_4k)
            del c_src, c_dst, cs_w, cd_w
        for label, (fw, fh, fn_, c, tdt, npdt, interp) in {} if a.quick else {
            "1920x1080 RGB u8 bilinear": (side(1920), side(1080), 4 * n, 3, torch.uint8, np.uint8, "bilinear"),
            "3840x2160 RGB u8 bicubic": (w, h, n, 3, torch.uint8, np.uint8, "bicubic"),
            "3840x2160 RGB u16 bilinear": (w, h, n // 2, 3, torch.uint16, np.uint16, "bilinear"),
            "3840x2160 RGB f32 bilinear": (w, h, n // 4, 3, torch.float32, np.float32, "bilinear"),
            "3840x2160 RGBA u8 bilinear": (w, h, n, 4, torch.uint8, np.uint8, "bilinear"),
        }.items():
            s_t = rgb_batch(fn_, fh, fw, c, tdt)
            d_t = torch.empty_like(s_t)
            wdt = {torch.uint8: wp.uint8, torch.uint16: wp.uint16, torch.float32: wp.float32}[tdt]
            s_w = wp.array(ptr=s_t.data_ptr(), shape=tuple(s_t.shape), dtype=wdt, device=device)
            d_w = wp.array(ptr=d_t.data_ptr(), shape=tuple(d_t.shape), dtype=wdt, device=device)
            for fpt in (None, 4, 8):  # None: the default; then the map once for 4 or 8 frames (session 18)
                corr = cc.Corrector(demo_calibration(fw, fh), tuple(s_t.shape), npdt, device=device, interp=interp,
                                    frames_per_thread=fpt)
                if fpt is not None and corr.kernel_frames < fpt:
                    continue  # a batch smaller than that
                t = gpu_time(lambda: corr.launch(s_w, d_w), wp, device, a.reps)
                extra = "" if fpt is None else f", {fpt} frames/thread"
                row(f"compcal {label}{extra}", fn_, t, 2 * s_t.numel() * s_t.element_size(), copy_gbs)
            del s_t, d_t
        for layout in ("i420", "nv12"):
            fw, fh, fn_ = w, h, 2 * n
            s_t = torch.randint(0, 256, (fn_, fh * 3 // 2, fw), dtype=torch.uint8, device=tdev, generator=g)
            d_t = torch.empty_like(s_t)
            s_w = wp.from_torch(s_t, dtype=wp.uint8)
            d_w = wp.from_torch(d_t, dtype=wp.uint8)
            yc = cc.Yuv420Corrector(demo_calibration(fw, fh), fn_, fh, fw, layout, device=device)
            t = gpu_time(lambda: yc.launch(s_w, d_w), wp, device, a.reps)
            row(f"compcal 3840x2160 YUV 4:2:0 {layout} u8 bilinear", fn_, t, 2 * s_t.numel(), copy_gbs)
            if device.is_cuda:  # session 22's A/B: the chroma launch after the luma launch on one stream
                ys = cc.Yuv420Corrector(demo_calibration(fw, fh), fn_, fh, fw, layout, device=device, overlap=False)
                t = gpu_time(lambda: ys.launch(s_w, d_w), wp, device, a.reps)
                row(f"compcal 3840x2160 YUV 4:2:0 {layout} u8 bilinear, one stream (overlap off)", fn_, t,
                    2 * s_t.numel(), copy_gbs)
            # session 16's A/B, longer strips for the planes, and session 18's frames a thread (SASS,
            # bench/sass_strip.py --channels 1: 84 instructions a luma sample at 4 px a thread, 75 at
            # 8; about 28 at 4 px and 8 frames a thread)
            yt = cc.Yuv420Corrector(demo_calibration(fw, fh), fn_, fh, fw, layout, device=device)
            yres = yt.tune(reps=a.reps, cache=False)
            for plane, res in zip(("luma", "chroma"), yres):
                print(f"tune {layout} {plane}: {res.message}; best candidates: " + ", ".join(
                    f"{k_} {1e3 * v:.3f} ms" for k_, v in sorted(res.seconds.items(), key=lambda kv: kv[1])[:4]))
            t = gpu_time(lambda: yt.launch(s_w, d_w), wp, device, a.reps)
            row(f"compcal 3840x2160 YUV 4:2:0 {layout} u8 bilinear, tuned ({tune_label(yres[0].choice)} luma, "
                f"{tune_label(yres[1].choice)} chroma)", fn_, t, 2 * s_t.numel(), copy_gbs)
            for strip, fpt in ((4, 8), (8, 8)) if a.quick else ((8, 1), (16, 1), (4, 4), (4, 8), (8, 4), (8, 8), (2, 8)):
                yc = cc.Yuv420Corrector(demo_calibration(fw, fh), fn_, fh, fw, layout, device=device,
                                        frames_per_thread=fpt)
                for plane in (yc.luma, yc.chroma):
                    plane.configure(strip, fpt)
                t = gpu_time(lambda: yc.launch(s_w, d_w), wp, device, a.reps)
                row(f"compcal 3840x2160 YUV 4:2:0 {layout} u8 bilinear, {strip} px/thread, {fpt} frames/thread", fn_,
                    t, 2 * s_t.numel(), copy_gbs)
            del s_t, d_t


if __name__ == "__main__":
    main()

"""Probe (issue 5): can nvImageCodec's GPU JPEG decode and encode carry a folder of 1080p JPEGs at
3x the cv2 job? Times batched decode per backend and batched encode on the GPU beside
cv2.imdecode/imencode on one core, and compares the GPU-decoded pixels with libjpeg-turbo's.

Usage: python bench/probe_gpu_jpeg.py [--n 64] [--reps 5]
"""
import argparse
import os
import sys

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_cpu import median_time  # noqa: E402


def jpegs(n, w=1920, h=1080, q=90):
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    out = []
    for i in range(n):
        img = np.stack([128 + 100 * np.sin(xx / (17 + i) + c) * np.cos(yy / (23 + c)) for c in range(3)], -1)
        img += rng.normal(0, 6, img.shape).astype(np.float32)
        out.append(cv2.imencode(".jpg", np.clip(img, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, q])[1].tobytes())
    return out


def probe_args():
    """The probes' options: --n JPEGs, --reps repetitions."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--reps", type=int, default=5)
    return ap.parse_args()


def main():
    a = probe_args()
    from nvidia import nvimgcodec as nv

    data = jpegs(a.n)
    print(f"{a.n} 1920x1080 JPEGs q90, {sum(map(len, data)) / a.n / 1e3:.0f} kB each", flush=True)
    ref = [cv2.cvtColor(cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for d in data[:4]]
    t = median_time(lambda: [cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR) for d in data[:16]], a.reps) / 16
    print(f"  cv2.imdecode one core: {1 / t:8.1f} img/s", flush=True)
    t = median_time(lambda: [cv2.imencode(".jpg", r, [cv2.IMWRITE_JPEG_QUALITY, 95]) for r in ref * 4], a.reps) / 16
    print(f"  cv2.imencode q95 one core: {1 / t:8.1f} img/s", flush=True)
    params = nv.DecodeParams(apply_exif_orientation=False, color_spec=nv.ColorSpec.SRGB)
    imgs = None
    for label, backends in (("default (all backends)", None), ("HW_GPU_ONLY", [nv.Backend(nv.HW_GPU_ONLY)]),
                            ("GPU_ONLY", [nv.Backend(nv.GPU_ONLY)]), ("HYBRID_CPU_GPU", [nv.Backend(nv.HYBRID_CPU_GPU)])):
        try:
            dec = nv.Decoder(backends=backends) if backends else nv.Decoder()
            streams = [nv.CodeStream(d) for d in data]
            out = dec.decode(streams, params=params)
            if out is None or any(o is None for o in out):
                print(f"  decode {label}: failed", flush=True)
                continue
            t = median_time(lambda: dec.decode(streams, params=params), a.reps)
            got = [np.asarray(o.cpu()) for o in out[:4]]
            diff = max(int(np.abs(g.astype(int) - r.astype(int)).max()) for g, r in zip(got, ref))
            mean = np.mean([np.abs(g.astype(int) - r.astype(int)).mean() for g, r in zip(got, ref)])
            print(f"  decode {label}: {a.n / t:8.1f} img/s (batch {a.n}); shape {out[0].shape} {out[0].buffer_kind}; "
                  f"vs libjpeg-turbo max |d| {diff}, mean {mean:.3f}", flush=True)
            imgs = imgs or out
        except Exception as exc:  # noqa: BLE001 - a probe: report and go on
            print(f"  decode {label}: {type(exc).__name__}: {exc}", flush=True)
    if imgs is None:
        return
    for label, backends in (("default", None), ("GPU_ONLY", [nv.Backend(nv.GPU_ONLY)])):
        try:
            enc = nv.Encoder(backends=backends) if backends else nv.Encoder()
            ep = nv.EncodeParams(quality_type=nv.QualityType.QUALITY, quality_value=95,
                                 chroma_subsampling=nv.ChromaSubsampling.CSS_420)
            out = enc.encode(imgs, "jpeg", params=ep)
            t = median_time(lambda: enc.encode(imgs, "jpeg", params=ep), a.reps)
            back = cv2.imdecode(np.frombuffer(bytes(out[0]), np.uint8), cv2.IMREAD_COLOR)
            print(f"  encode {label} q95 4:2:0: {a.n / t:8.1f} img/s; {len(bytes(out[0])) / 1e3:.0f} kB; "
                  f"re-decoded by cv2 {back.shape}", flush=True)
        except Exception as exc:  # noqa: BLE001
            print(f"  encode {label}: {type(exc).__name__}: {exc}", flush=True)


if __name__ == "__main__":
    main()

"""Diagnostic (issue 4, 4K YUV 4:2:0 goal): would the texture units pay for one-channel planes?

Binds each frame's 8-bit plane, where it already lies in device memory, as a pitch-linear CUDA
texture (cuTexObjectCreate through ctypes; no copy) with hardware bilinear filtering and a border
of the fill value, and times a Warp kernel that evaluates the same forward map as the strip
kernel (4 pixels a thread, the map stepped along the row) and takes each sample with one texture
fetch, beside the strip kernel on the same 4K luma plane, the same bytes copied, and the whole
I420 frame through Yuv420Corrector. Also reports the accuracy of the hardware's 8-bit weights
against the float64 reference. Not used by the product.

Usage: python bench/diag_texture.py [--frames 8] [--reps 30]
"""
import argparse
import ctypes
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

import compcal_gpu as cc  # noqa: E402
from bench_correct import demo_calibration, gpu_time  # noqa: E402
from compcal_gpu.correct import kernel_rows  # noqa: E402
from kernels.remap import Coef, coef_struct  # noqa: E402

wp.set_module_options({"enable_backward": False})


class PitchRes(ctypes.Structure):
    _fields_ = [("devPtr", ctypes.c_uint64), ("format", ctypes.c_int), ("numChannels", ctypes.c_uint),
                ("width", ctypes.c_size_t), ("height", ctypes.c_size_t), ("pitchInBytes", ctypes.c_size_t)]


class ResUnion(ctypes.Union):
    _fields_ = [("pitch2D", PitchRes), ("reserved", ctypes.c_int * 32)]


class ResourceDesc(ctypes.Structure):
    _fields_ = [("resType", ctypes.c_int), ("res", ResUnion), ("flags", ctypes.c_uint)]


class TextureDesc(ctypes.Structure):
    _fields_ = [("addressMode", ctypes.c_int * 3), ("filterMode", ctypes.c_int), ("flags", ctypes.c_uint),
                ("maxAnisotropy", ctypes.c_uint), ("mipmapFilterMode", ctypes.c_int),
                ("mipmapLevelBias", ctypes.c_float), ("minMipmapLevelClamp", ctypes.c_float),
                ("maxMipmapLevelClamp", ctypes.c_float), ("borderColor", ctypes.c_float * 4),
                ("reserved", ctypes.c_int * 12)]


CU_RESOURCE_TYPE_PITCH2D, CU_AD_FORMAT_UNSIGNED_INT8 = 3, 0x01
CU_TR_ADDRESS_MODE_CLAMP, CU_TR_ADDRESS_MODE_BORDER, CU_TR_FILTER_MODE_LINEAR = 1, 3, 1


def plane_texture(ptr, w, h, pitch, border="constant", fill=0.0):
    """A texture object over an 8-bit plane at ``ptr`` (bilinear, unnormalised coordinates, reads
    as floats in [0, 1])."""
    rd = ResourceDesc()
    rd.resType = CU_RESOURCE_TYPE_PITCH2D
    rd.res.pitch2D = PitchRes(ptr, CU_AD_FORMAT_UNSIGNED_INT8, 1, w, h, pitch)
    td = TextureDesc()
    mode = CU_TR_ADDRESS_MODE_BORDER if border == "constant" else CU_TR_ADDRESS_MODE_CLAMP
    td.addressMode[0] = td.addressMode[1] = td.addressMode[2] = mode
    td.filterMode = CU_TR_FILTER_MODE_LINEAR
    td.flags = 0  # read as normalised float, unnormalised coordinates
    for i in range(4):
        td.borderColor[i] = fill / 255.0
    tex = ctypes.c_uint64()
    err = ctypes.CDLL("libcuda.so.1").cuTexObjectCreate(ctypes.byref(tex), ctypes.byref(rd), ctypes.byref(td), None)
    if err:
        raise RuntimeError(f"cuTexObjectCreate failed: CUDA error {err}")
    return tex.value


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return tex2D<float>((unsigned long long)t, x, y);
#else
return 0.0f;
#endif
""")
def tex_bilinear(t: wp.uint64, x: float, y: float) -> float: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __frcp_rn(x);
#else
return 1.0f / x;
#endif
""")
def rcp(x: float) -> float: ...


@wp.func_native("dst.data[off] = (unsigned char)v;")
def store_u8(dst: wp.array(dtype=wp.uint8), off: int, v: int): ...


STRIP = 4


@wp.kernel(module="unique", module_options={"enable_backward": False})
def remap_tex(tex: wp.array(dtype=wp.uint64), dst: wp.array(dtype=wp.uint8), c: Coef, wo: int, ho: int,
              threads_row: int):
    i = wp.tid()
    r = i // threads_row
    t = i - r * threads_row
    n = r // ho
    yo = r - n * ho
    x = (t >> 5) * (32 * STRIP) + (t & 31)
    h = tex[n]
    xf = float(x)
    yf = float(yo)
    nu = c.bu[0] * xf + c.bu[1] * yf + c.bu[2]
    nv = c.bv[0] * xf + c.bv[1] * yf + c.bv[2]
    de = c.g[0] * xf + c.g[1] * yf + c.g[2]
    o = (n * ho + yo) * wo + x
    for p in range(STRIP):
        if x < wo:
            inv = rcp(de)
            u = nu * inv
            v = nv * inv
            r2 = u * u + v * v
            tr = c.q + c.q * (c.k + (c.k2 + c.k3 * r2) * r2) * r2
            val = tex_bilinear(h, c.cx + tr * u + 0.5, c.cy + tr * v + 0.5)
            store_u8(dst, o, int(val * 255.0 + 0.5))
        x = x + 32
        o = o + 32
        nu = nu + 32.0 * c.bu[0]
        nv = nv + 32.0 * c.bv[0]
        de = de + 32.0 * c.g[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--reps", type=int, default=30)
    a = ap.parse_args()
    wp.config.quiet = True
    wp.init()
    dev = wp.get_device("cuda:0")
    print(f"device {dev.name}")
    rng = np.random.default_rng(0)
    # accuracy on a small plane against the float64 reference
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
    from reference import reference_correct, to_dtype

    for model in ("projective", "projective+k2"):
        sw, sh = 160, 96  # rows 160 bytes: a multiple of the 32-byte texture pitch alignment
        small = rng.integers(0, 256, (sh, sw), dtype=np.uint8)
        cal = demo_calibration(sw, sh, model)
        src = wp.array(small[None], dtype=wp.uint8, device=dev)
        dst = wp.empty(sh * sw, dtype=wp.uint8, device=dev)
        texs = wp.array([plane_texture(src.ptr, sw, sh, sw)], dtype=wp.uint64, device=dev)
        geom = cc.Corrector(cal, (1, sh, sw, 1), np.uint8, device=dev).geometry
        row = kernel_rows([cal], geom)[0]
        tr = -(-sw // (32 * STRIP)) * 32
        wp.launch(remap_tex, dim=sh * tr, inputs=[texs, dst, coef_struct(row), sw, sh, tr], device=dev)
        ref = to_dtype(reference_correct(small[..., None], cal.model, cal.params), np.uint8)[..., 0]
        d = np.abs(dst.numpy().reshape(sh, sw).astype(int) - ref.astype(int))
        print(f"check {model}: texture kernel vs float64 reference: max {d.max()}, mean {d.mean():.4f}, "
              f"share of pixels off by 1 {np.mean(d == 1):.4f}")

    w, h, n = 3840, 2160, a.frames
    cal = demo_calibration(w, h)
    src = wp.array(rng.integers(0, 256, (n, h, w), dtype=np.uint8), device=dev)
    dst = wp.empty((n, h, w), dtype=wp.uint8, device=dev)
    nbytes = 2 * n * h * w
    t = gpu_time(lambda: wp.copy(dst, src), wp, dev, a.reps)
    copy = nbytes / t
    print(f"copy of {n} 4K luma planes: {n / t:9.0f} planes/s ({copy / 1e9:.0f} GB/s)")
    corr = cc.Corrector(cal, (n, h, w, 1), np.uint8, device=dev)
    s4 = wp.array(ptr=src.ptr, dtype=wp.uint8, shape=(n, h, w, 1), device=dev)
    d4 = wp.array(ptr=dst.ptr, dtype=wp.uint8, shape=(n, h, w, 1), device=dev)
    t = gpu_time(lambda: corr.launch(s4, d4), wp, dev, a.reps)
    print(f"strip kernel, 4K luma: {n / t:9.0f} planes/s ({nbytes / t / copy * 100:.1f} % of copy)")
    strip_out = dst.numpy().copy()
    texs = wp.array([plane_texture(src.ptr + i * h * w, w, h, w) for i in range(n)], dtype=wp.uint64, device=dev)
    row = kernel_rows([cal], corr.geometry)[0]
    c = coef_struct(row)
    tr = -(-w // (32 * STRIP)) * 32
    for bd in (128, 256):
        flat = wp.array(ptr=dst.ptr, dtype=wp.uint8, shape=(n * h * w,), device=dev)
        t = gpu_time(lambda: wp.launch(remap_tex, dim=n * h * tr, inputs=[texs, flat, c, w, h, tr], device=dev,
                                       block_dim=bd), wp, dev, a.reps)
        print(f"texture kernel, 4K luma, {bd} threads/block: {n / t:9.0f} planes/s "
              f"({nbytes / t / copy * 100:.1f} % of copy)")
    d = np.abs(dst.numpy().astype(int) - strip_out.astype(int))
    print(f"texture vs strip kernel on 4K: max {d.max()}, mean {d.mean():.4f}")
    yuv = cc.Yuv420Corrector(cal, n, h, w, device=dev)
    ys = wp.array(rng.integers(0, 256, (n, h * 3 // 2, w), dtype=np.uint8), device=dev)
    yd = wp.empty_like(ys)
    t = gpu_time(lambda: yuv.launch(ys, yd), wp, dev, a.reps)
    tc = gpu_time(lambda: wp.copy(yd, ys), wp, dev, a.reps)
    print(f"Yuv420Corrector I420 4K (strip kernels): {n / t:9.0f} frames/s; copy of the same bytes {n / tc:9.0f} "
          "frames/s")


if __name__ == "__main__":
    main()

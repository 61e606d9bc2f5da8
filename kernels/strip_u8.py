"""The uint8 bilinear fast path: strips of pixels a thread, positions in fixed point by bit tricks.

The same map and area weights as :func:`kernels.remap.get_kernel`, arranged for throughput:

* A thread corrects ``STRIP`` pixels of one output row that lie ``LANES`` pixels apart, so the
  32 lanes of a warp read and write 32 neighbouring pixels per instruction (coalesced), while the
  coefficient row, the thread index arithmetic and the first map evaluation are paid once per
  strip: the numerators and the denominator of the map are linear along a row, so each further
  pixel adds a constant to them, and its reciprocal is the hardware approximation (within 1 ulp;
  the position error it adds, about 1e-7 of the distance from the centre, is far below the
  1/2^F rounding).
* The sample position is clamped to [-1, n] (NaN to -1: outside), which changes nothing for the
  constant and replicate borders (for reflect-101 it is first folded into [0, n - 1]: bilinear
  sampling commutes with that reflection about the edge pixels' centres), and rounded to 1/2^F
  pixel with one float addition of a magic constant, whose bits then hold the fixed-point
  position (no float-to-int conversions, which run at a quarter of the arithmetic rate). F = :func:`frac_bits` of the plane size: 11 (1/2048 px)
  up to 4093 pixels, one less for each doubling.
* The four area weights are the products of 1-D weights in 1/2^F units; under the constant border
  a 1-D weight of a tap outside the image is 0 and the missing weight goes to the fill value, so
  each channel costs four integer multiply-adds and a shift, with no per-channel selects.
* A pixel whose four taps are all inside the image (nearly all of them) takes a short path: no
  border handling, and the twelve byte addresses of an RGB pixel are two row pointers plus
  constant offsets (pixels are ``channels`` bytes apart, a build-time constant).
* The coefficient row shared by a batch is a kernel argument (the constant bank), not twenty
  global loads a thread, and the thread index is unravelled by multiply-high "magic number"
  division (:func:`divisor_magic`) instead of integer division.

Bytes are read and written through small native helpers (no wrap-around of negative indices or
64-bit stride products per access; read-only loads on CUDA).
"""

import functools
import inspect

import warp as wp

from .remap import LEAN, Coef, Plane, load_coef

wp.set_module_options({"enable_backward": False})

#: A cap on the strip kernel's registers a thread (CUDA ``__maxnreg__``; None: the compiler's
#: choice, 40 for the RGB default, so 75 % occupancy), read when a build is made: an experiment's
#: knob (bench/diag_regs.py), not a default.
MAX_REGISTERS = None
#: Knobs of the RGB ``pairs`` / ``stage`` builds, read when a build is made (session 23,
#: bench/diag_pairs.py --knobs): ``L2_FETCH`` 0, 64, 128 or 256: the L2 prefetch size hint of the
#: pairs form's word loads (PTX ``ld.global.nc.L2::<n>B``; 0: none); ``STREAM_STORES``: the stage
#: build's word stores as streaming (``st.global.cs``: evict first), so that the output's lines do
#: not push the input's out of the L2.
L2_FETCH = 256
STREAM_STORES = False
#: More knobs (session 23): ``QUAD_L2_FETCH``: L2_FETCH for the quad build's word loads;
#: ``PREFETCH_NEXT``: the pairs form prefetches into the L1 the lines of the strip's next pixel
#: (32 pixels on: ``3 * LANES`` bytes further in both rows of each frame) while it reads this one.
#: H100, 10 launches a sample (bench/h100_s23_run6_diag_pairs_knobs.log, run7): the hint of
#: 256 bytes took 4K RGB u8 (pairs + stage) from 41,212-41,306 to 43,680-43,840 frames/s (64: no
#: change, 128: 43,418-43,470), 1080p from 164,785-165,448 to 173,327-174,825, the quad build's
#: 4K I420 from 81,333-81,658 to 84,051-84,319, NV12 from 82,688-82,936 to 84,510-84,903 and RGBA
#: from 37,697-37,756 to 39,301-39,454 (88 % of copy): the gather's L2 misses wait on the DRAM,
#: and the 256-byte fetch brings the lines that the strip's next pixels and the neighbouring warps
#: read next. Streaming stores: no change (43,525-43,822); the L1 prefetch of the next pixel: on
#: its own 42,604-42,800, with the hint 43,346-43,548: the defaults stay off.
QUAD_L2_FETCH = 256
PREFETCH_NEXT = False
_REGS_OPTION = "cuda_max_registers" in inspect.signature(wp.kernel).parameters

#: Pixels a thread, and their spacing along the row (the warp width).
STRIP = 4
LANES = 32
#: Warps a block of the ``stage`` build (its shared buffer holds this many warps' outputs): the
#: launch's threads a block must be at most ``STAGE_WARPS * LANES``.
STAGE_WARPS = 4
BORDERS = ("constant", "replicate", "reflect")


def frac_bits(width: int, height: int) -> int | None:
    """Fixed-point bits for a plane of this size, or None when it is too large for this path.

    The magic-constant rounding needs ``|v - r0| < 2^(22-F)`` for every clamped position
    ``v`` in [-1, n] with ``r0 = n // 2``, and the integer sums need ``F <= 11``."""
    n = max(int(width), int(height))
    for f in range(11, 5, -1):
        if n // 2 + 2 < 2 ** (22 - f):
            return f
    return None


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)__ldg(src.data + off);
#else
return (int)src.data[off];
#endif
""")
def load_u8(src: wp.array(dtype=wp.uint8), off: int) -> int: ...


@wp.func_native("dst.data[off] = (unsigned char)v;")
def store_u8(dst: wp.array(dtype=wp.uint8), off: int, v: int): ...


# The ``words`` build reads an RGB row's two taps, 6 bytes at any alignment, as 3 aligned 32-bit
# words: word_start gives the byte offset of the word holding the first byte (so that src.data +
# it is 4-aligned) and the first byte's place in it; with row and frame strides that are multiples
# of 4 (the launch checks), the same place holds in every frame and in the lower row. Each word
# read holds at least one of the 6 bytes, which the caller guarantees inside the array, so no read
# leaves their pages; the bytes above the 6th are never used.
@wp.func_native("return off - (int)((size_t)(src.data + off) & 3);")
def word_start(src: wp.array(dtype=wp.uint8), off: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)__ldg((const unsigned*)(src.data + off));
#else
unsigned w;
memcpy(&w, src.data + off, 4);
return (int)w;
#endif
""")
def load_word(src: wp.array(dtype=wp.uint8), off: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)__funnelshift_r((unsigned)lo, (unsigned)hi, (unsigned)s);
#else
return (int)(s ? ((unsigned)lo >> s) | ((unsigned)hi << (32 - s)) : (unsigned)lo);
#endif
""")
def funnel(lo: int, hi: int, s: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)__byte_perm((unsigned)x, 0u, 0x4440u | (unsigned)k);
#else
return (int)(((unsigned)x >> (8 * k)) & 255u);
#endif
""")
def byte_of(x: int, k: int) -> int: ...


# The ``wstore`` build writes a warp's 32 RGB pixels (96 bytes, 4-aligned: the warp's first pixel
# is a multiple of 32, and the launch checks the output's pointer and strides) as 24 aligned
# 32-bit words instead of 96 byte stores: word j (lane j < 24) holds bytes 4j..4j+3, which start
# at byte s = 4j - 3 p of pixel p = 4j / 3 and end in pixel p + 1, so two shuffles of the lanes'
# packed pixels and a funnel shift form it. Every lane of the warp must call it (the caller's
# test is the same for the whole warp). Warp's CPU device runs a thread at a time, with no lanes
# to exchange with: there each lane stores its own 3 bytes.
@wp.func_native("""
#if defined(__CUDA_ARCH__)
unsigned packed = (unsigned)r | ((unsigned)g << 8) | ((unsigned)b << 16);
int p = (4 * lane) / 3;
unsigned v0 = __shfl_sync(0xffffffffu, packed, p & 31);
unsigned v1 = __shfl_sync(0xffffffffu, packed, (p + 1) & 31);
unsigned word = __funnelshift_r(v0 | (v1 << 24), v1 >> 8, 8 * (4 * lane - 3 * p));
if (lane < 24) *((unsigned*)(dst.data + off0) + lane) = word;
#else
unsigned char* q = dst.data + off0 + 3 * lane;
q[0] = (unsigned char)r; q[1] = (unsigned char)g; q[2] = (unsigned char)b;
#endif
""")
def store_rgb_warp(dst: wp.array(dtype=wp.uint8), off0: int, lane: int, r: int, g: int, b: int): ...


# The ``quad`` build corrects 4 consecutive output bytes a thread (a unit: 4 pixels of one
# channel, 2 of two, 1 of four), so that a warp reads and writes 128 consecutive bytes an
# instruction. Where the unit's pixels have all their taps inside, within 2 input rows of each
# other and within 8 bytes of a row from one aligned word (nearly everywhere for a correction,
# whose scale is near 1), it reads those rows as aligned words once for the unit: row_dot picks
# a channel's two taps of a row out of the word pair
# (``sel``: their byte places, as __byte_perm's selector) and weighs them with the packed 1-D
# weights ``wx`` = (1 - ex) | ex << 16 by one 2-way dot product (__dp2a_lo); mix3 adds the rows
# with their weights scaled by 2^(24 - 2F) and the rounding half 2^23, so that the rounded result
# lands in the top byte (at most 255 * 2^24 + 2^23 < 2^32, unsigned), which pack_top gathers for
# four sums into the output word. Integer sums as the byte path's, to the bit.
@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)__dp2a_lo((unsigned)wx, __byte_perm((unsigned)lo, (unsigned)hi, (unsigned)sel), 0u);
#else
unsigned long long v = (unsigned long long)(unsigned)lo | ((unsigned long long)(unsigned)hi << 32);
unsigned p0 = (unsigned)(v >> (8 * (sel & 7))) & 255u, p1 = (unsigned)(v >> (8 * ((sel >> 4) & 7))) & 255u;
return (int)(p0 * ((unsigned)wx & 0xffffu) + p1 * ((unsigned)wx >> 16));
#endif
""")
def row_dot(lo: int, hi: int, sel: int, wx: int) -> int: ...


@wp.func_native("return (int)(8388608u + (unsigned)r0 * (unsigned)w0 + (unsigned)r1 * (unsigned)w1 "
                "+ (unsigned)r2 * (unsigned)w2);")
def mix3(r0: int, r1: int, r2: int, w0: int, w1: int, w2: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)__byte_perm(__byte_perm((unsigned)a, (unsigned)b, 0x73u), __byte_perm((unsigned)c, (unsigned)d, 0x73u),
                        0x5410u);
#else
return (int)(((unsigned)a >> 24) | (((unsigned)b >> 24) << 8) | (((unsigned)c >> 24) << 16)
             | ((unsigned)d & 0xff000000u));
#endif
""")
def pack_top(a: int, b: int, c: int, d: int) -> int: ...


@wp.func_native("return (unsigned long long)(a.data + off);")
def address(a: wp.array(dtype=wp.uint8), off: int) -> wp.uint64: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)__ldg((const unsigned*)(p + k));
#else
unsigned w;
memcpy(&w, (const void*)(p + k), 4);
return (int)w;
#endif
""")
def load_word_at(p: wp.uint64, k: int) -> int: ...


@wp.func_native("""
unsigned w = 0u;
#if defined(__CUDA_ARCH__)
if (q) w = __ldg((const unsigned*)(p + k));
#else
if (q) memcpy(&w, (const void*)(p + k), 4);
#endif
return (int)w;
""")
def load_word_at_if(p: wp.uint64, k: int, q: bool) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
*(unsigned*)p = (unsigned)v;
#else
unsigned w = (unsigned)v;
memcpy((void*)p, &w, 4);
#endif
""")
def store_word_at(p: wp.uint64, v: int): ...


@wp.func_native("((unsigned char*)p)[k] = (unsigned char)v;")
def store_byte_at(p: wp.uint64, k: int, v: int): ...


# The ``stage`` build stores an RGB warp's 32 x strip pixels of a frame (96 x strip bytes, a whole
# run of the output row) through a shared buffer: each lane puts each of its pixels there as one
# word (bytes R, G, B and one unused: a shared word store, which costs the L2 nothing), then the
# warp writes the run as aligned words, 32 consecutive words an instruction, so that every 32-byte
# sector of the output reaches the L2 once and whole (a lane's byte stores, 3 bytes apart, send
# each sector three partial writes). Output word m of the run holds bytes 4m..4m+3: bytes c..2 of
# pixel q = m + m // 3 and bytes 0..c of pixel q + 1, c = m % 3, which one byte permutation of the
# two pixels' words picks. Every lane of the warp must call stage_flush (the caller's test is the
# same for the whole warp). Warp's CPU device runs a thread at a time: there stage_put stores the
# pixel's 3 bytes at their place in the output, and stage_flush does nothing.
@wp.func_native("""
#if defined(__CUDA_ARCH__)
((unsigned*)sb)[k] = (unsigned)v;
#else
unsigned char* q = (unsigned char*)po;
q[0] = (unsigned char)v; q[1] = (unsigned char)(v >> 8); q[2] = (unsigned char)(v >> 16);
#endif
""")
def stage_put(sb: wp.uint64, k: int, po: wp.uint64, v: int): ...


def _flush_src(stream: bool) -> str:
    """stage_flush's code (``k0``: the frame's first pixel word in the buffer, ``words``: the run's
    output words): plain or streaming word stores."""
    put = "__stcs(d + m, w);" if stream else "d[m] = w;"
    return ("#if defined(__CUDA_ARCH__)\n__syncwarp();\n"
            "const unsigned* q = (const unsigned*)sb + k0;\nunsigned* d = (unsigned*)pw;\n"
            "for (int j = 0; j < words; j += 32) {\n  int m = lane + j;\n  if (m < words) {\n"
            "    int t = m / 3, c = m - 3 * t;\n"
            "    unsigned sel = (unsigned)(0x654254214210ull >> (16 * c)) & 0xffffu;\n"
            f"    unsigned w = __byte_perm(q[m + t], q[m + t + 1], sel);\n    {put}\n  }}\n}}\n#endif\n")


# A pixel's 3 channel values as one word (bytes R, G, B): from values in the low byte (the byte
# path) or in the top byte (the pairs form's stage sums, see mix2_top).
@wp.func_native("return (int)((unsigned)r | ((unsigned)g << 8) | ((unsigned)b << 16));")
def pack3_low(r: int, g: int, b: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)__byte_perm(__byte_perm((unsigned)r, (unsigned)g, 0x73u), (unsigned)b, 0x0710u);
#else
return (int)(((unsigned)r >> 24) | (((unsigned)g >> 24) << 8) | (((unsigned)b >> 24) << 16));
#endif
""")
def pack3_top(r: int, g: int, b: int) -> int: ...


# Two rows' sums weighed by iy, ey scaled by 2^(24 - 2F), with the rounding half 2^23: the rounded
# value lands in the top byte (as mix3; unsigned, at most 255 * 2^24 + 2^23 < 2^32).
@wp.func_native("return (int)(8388608u + (unsigned)r0 * (unsigned)w0 + (unsigned)r1 * (unsigned)w1);")
def mix2_top(r0: int, r1: int, w0: int, w1: int) -> int: ...


@wp.func_native(_flush_src(False))
def stage_flush(sb: wp.uint64, k0: int, pw: wp.uint64, lane: int, words: int): ...


@wp.func_native(_flush_src(True))
def stage_flush_cs(sb: wp.uint64, k0: int, pw: wp.uint64, lane: int, words: int): ...


def _load_src(fetch: int, predicated: bool, zero: bool = False) -> str:
    """A word load's code with an L2 prefetch size hint of ``fetch`` bytes (the CPU: memcpy); a
    predicated one's word is 0 where not read if ``zero``, else (CUDA) left unset: no zeroing move,
    for callers that never use its bytes then."""
    cond = "if (q) " if predicated else ""
    return (f"#if defined(__CUDA_ARCH__)\nunsigned w{' = 0u' if zero else ''};\n"
            f"{cond}asm(\"ld.global.nc.L2::{int(fetch)}B.u32 %0, [%1];\" : \"=r\"(w) : \"l\"(p + k));\n"
            f"#else\nunsigned w = 0u;\n{cond}memcpy(&w, (const void*)(p + k), 4);\n#endif\nreturn (int)w;\n")


@wp.func_native(_load_src(64, False))
def load_word_l2_64(p: wp.uint64, k: int) -> int: ...


@wp.func_native(_load_src(64, True))
def load_word_l2_64_if(p: wp.uint64, k: int, q: bool) -> int: ...


@wp.func_native(_load_src(128, False))
def load_word_l2_128(p: wp.uint64, k: int) -> int: ...


@wp.func_native(_load_src(128, True))
def load_word_l2_128_if(p: wp.uint64, k: int, q: bool) -> int: ...


@wp.func_native(_load_src(256, False))
def load_word_l2_256(p: wp.uint64, k: int) -> int: ...


@wp.func_native(_load_src(256, True))
def load_word_l2_256_if(p: wp.uint64, k: int, q: bool) -> int: ...


@wp.func_native(_load_src(128, True, zero=True))
def load_word_l2_128_if0(p: wp.uint64, k: int, q: bool) -> int: ...


@wp.func_native(_load_src(256, True, zero=True))
def load_word_l2_256_if0(p: wp.uint64, k: int, q: bool) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
asm volatile("prefetch.global.L1 [%0];" :: "l"(p));
#endif
""")
def prefetch_l1(p: wp.uint64): ...


#: (load, predicated load) of the pairs form by L2_FETCH, and of the quad build by QUAD_L2_FETCH
#: (its predicated words zeroed where not read, as measured: session 23, run 7)
_PAIR_LOADS = {0: (load_word_at, load_word_at_if), 64: (load_word_l2_64, load_word_l2_64_if),
               128: (load_word_l2_128, load_word_l2_128_if), 256: (load_word_l2_256, load_word_l2_256_if)}
_QUAD_LOADS = {0: (load_word_at, load_word_at_if), 128: (load_word_l2_128, load_word_l2_128_if0),
               256: (load_word_l2_256, load_word_l2_256_if0)}


@wp.func_native("""
#if defined(__CUDA_ARCH__)
float r;
asm("rcp.approx.ftz.f32 %0, %1;" : "=f"(r) : "f"(x));
return r;
#else
return 1.0f / x;
#endif
""")
def reciprocal(x: float) -> float: ...


# The map's arithmetic in explicitly rounded operations: CUDA's compiler may otherwise fuse a
# multiply and an add into one multiply-add (one rounding instead of two) where it likes, and it
# did so differently in builds that differ only in their thread-to-pixel order (the band builds on
# an H100 gave 0.4 % of the bytes one code value apart, at positions within 0.02 of a half). With
# every product that feeds a sum written as fma_rn or mul_rn, each build rounds the same way.
# Warp's CPU device evaluates the plain expression.
@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __fmaf_rn(a, b, c);
#else
return a * b + c;
#endif
""")
def fma_rn(a: float, b: float, c: float) -> float: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __fmul_rn(a, b);
#else
return a * b;
#endif
""")
def mul_rn(a: float, b: float) -> float: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
float c = fminf(fmaxf(v, -1.0f), hi);
return __float_as_int(c + magic) - bias;
#else
float c = v > -1.0f ? v : -1.0f;
c = c < hi ? c : hi;
union { float f; int i; } u;
u.f = c + magic;
return u.i - bias;
#endif
""")
def fixed_position(v: float, hi: float, magic: float, bias: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)((unsigned)__float_as_int(v + magic) - (unsigned)bias);
#else
union { float f; unsigned i; } u;
u.f = v + magic;
return (int)(u.i - (unsigned)bias);
#endif
""")
def fixed_unclamped(v: float, magic: float, bias: int) -> int: ...


# fixed_position: ``round(clamp(v, -1, hi) * 2^F)`` for ``magic = 1.5 * 2^(23-F) - r0`` and ``bias`` =
# the bits of 2^(23-F), plus 2^22, minus r0 * 2^F (see fixed_constants); NaN clamps to -1. The
# addition rounds ``v - r0`` to 1/2^F (|v - r0| < 2^(22-F)); r0 * 2^F is added back exactly.
# fixed_unclamped is the same without the clamp. Its integer part ``>> F`` lies in [0, n - 1) only
# when ``v + magic`` landed in the binade [2^(23-F), 2^(24-F)), where both give the same bits: a
# sum above that binade (also +inf and NaN) gives an integer part above r0 + 2^(22-F) > n, one
# below it a negative one, and a negative sum (sign bit set) a negative one or, where the 32-bit
# subtraction wraps, one above 2^29 >> F > n. So the interior test runs on unclamped positions
# and only the border path clamps (tests: far, infinite and NaN positions give the fill value).


def fixed_constants(n: int, f: int):
    """Kernel arguments of one input axis of n pixels for F bits: (magic, bias) of
    :func:`fixed_position`, then the reflect-101 period 2 (n - 1) and its inverse (0 for n = 1)."""
    r0 = int(n) // 2
    period = 2.0 * (int(n) - 1)
    return (float(1.5 * 2.0 ** (23 - f) - r0), int(((150 - f) << 23) + (1 << 22) - (r0 << f)), period,
            1.0 / period if period else 0.0)


@wp.func_native("return (unsigned)i < (unsigned)n ? v : 0;")
def inside_or_zero(v: int, i: int, n: int) -> int: ...


@wp.func_native("return ((unsigned)x < (unsigned)w) & ((unsigned)y < (unsigned)h);")
def both_below(x: int, w: int, y: int, h: int) -> bool: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
unsigned t = __umulhi(m, (unsigned)i);
return (int)((t + (((unsigned)i - t) >> s1)) >> s2);
#else
return i / d;
#endif
""")
def divide(i: int, d: int, m: wp.uint32, s1: int, s2: int) -> int: ...


def divisor_magic(d: int):
    """(d, m, s1, s2) for :func:`divide`: ``i // d`` for 0 <= i < 2^32 as
    ``(t + ((i - t) >> s1)) >> s2`` with ``t = mulhi32(m, i)`` (Granlund and Montgomery's
    round-up method, branch-free form)."""
    d = int(d)
    if d < 1:
        raise ValueError(f"divisor must be positive, got {d}")
    ln = (d - 1).bit_length()  # ceil(log2 d)
    m = ((1 << 32) * ((1 << ln) - d)) // d + 1
    return d, m & 0xFFFFFFFF, min(ln, 1), max(ln - 1, 0)


@wp.struct
class Axes:
    """Per-launch constants of the strip kernel: the thread-index divisors and, for each input axis,
    :func:`fixed_constants`."""

    wd: int  # threads a row and its magic-division constants
    wm: wp.uint32
    ws1: int
    ws2: int
    rd: int  # rows a launch and theirs
    rm: wp.uint32
    rs1: int
    rs2: int
    wl: int  # input width and height less one, and as floats (constant-bank operands)
    hl: int
    fw: float
    fh: float
    fwl: float
    fhl: float
    mx: float
    bx: int
    px: float
    ipx: float
    my: float
    by: int
    py: float
    ipy: float
    nf: int  # frames of the batch (a thread of a ``frames`` > 1 kernel skips those beyond)
    gd: int  # warps a frame group (rows x warps a row) and its magic-division constants (band builds)
    gm: wp.uint32
    gs1: int
    gs2: int
    bd: int  # warps a band (band x warps a row) and theirs
    bm: wp.uint32
    bs1: int
    bs2: int
    pps: int  # a ``planes`` = 2 build's second plane: its offset in a frame of the input and output
    ppd: int


def make_axes(width_threads: int, rows: int, in_w: int, in_h: int, frac: int, n_frames: int = 1,
              band: int = 1, pitch: tuple = (0, 0)) -> Axes:
    """The :class:`Axes` argument of one launch (``rows`` output rows a frame group, ``n_frames``
    frames in the batch, ``band`` rows a band of a ``band`` build, ``pitch`` the offsets of a
    ``planes`` = 2 build's second plane in the input and the output)."""
    a = Axes()
    a.pps, a.ppd = int(pitch[0]), int(pitch[1])
    a.nf = int(n_frames)
    warps_row = int(width_threads) // LANES
    a.gd, a.gm, a.gs1, a.gs2 = divisor_magic(int(rows) * warps_row)
    a.bd, a.bm, a.bs1, a.bs2 = divisor_magic(int(band) * warps_row)
    a.wd, a.wm, a.ws1, a.ws2 = divisor_magic(width_threads)
    a.rd, a.rm, a.rs1, a.rs2 = divisor_magic(rows)
    a.wl, a.hl = int(in_w) - 1, int(in_h) - 1
    a.fw, a.fh, a.fwl, a.fhl = float(in_w), float(in_h), float(in_w - 1), float(in_h - 1)
    a.mx, a.bx, a.px, a.ipx = fixed_constants(in_w, frac)
    a.my, a.by, a.py, a.ipy = fixed_constants(in_h, frac)
    return a


@functools.lru_cache(maxsize=None)
def get_kernel_strip(channels: int, border: str, frac: int, alpha: bool = True, strip: int = STRIP,
                     per_frame: bool = False, radial: bool = True, extended: bool = False, guard: bool = False,
                     hoist: bool = False, tangential: bool = False, frames: int = 1, whole: bool = False,
                     words: bool = False, wstore: bool = False, band: int = 1, quad: bool = False,
                     planes: int = 1, pairs: bool = False, stage: bool = False, row_bytes: int = 0):
    """Bilinear uint8 kernel, ``strip`` pixels a thread (see the module text).

    Build-time options: ``channels`` 1..4, ``border`` in :data:`BORDERS`, ``frac`` = F from
    :func:`frac_bits` for the *input* plane, ``alpha`` False for coefficient rows whose alpha
    terms are zero (the projective model: two additions a pixel fewer), ``radial`` False for rows
    whose k, k2 and k3 are zero (no radial factor: the centre and q are folded into the numerators
    once a thread, five operations a pixel fewer), ``extended`` True for rows with a k2 or k3 term
    (two multiply-adds a pixel more), ``tangential`` True for rows with a p1 or p2 term (about ten
    operations a pixel more), ``guard`` True where some pixel may reach where the model
    has no image (:func:`compcal_gpu.correct.reaches_no_image`: a pixel on or behind the horizon,
    ``de <= 0``, or beyond the radial fold, ``r2 >= fold2``, is then outside, as in
    :func:`kernels.remap.map_position`; three operations a pixel more), ``strip`` pixels a thread
    (tuning), ``hoist`` True to form ``q k`` (and ``q k2``, ``q k3``) once a thread instead of
    once a pixel (4 SASS instructions a pixel fewer, 40 registers against 32; slower on an H100:
    20,983 against 23,161 frames/s, session 19, so not the default), ``per_frame`` True to read row n of ``cf`` for frame n (else the ``co`` argument
    serves every frame), ``frames`` the frames a thread (``frames`` > 1 needs rows shared by the
    batch: a thread evaluates the map of its pixels once and samples that position in ``frames``
    consecutive frames, which divides the map's cost, about a quarter of a pixel's instructions on
    an H100 (bench/RESULTS.md, session 15), by ``frames``), ``whole`` True for launches whose frame
    count is a multiple of ``frames`` (no test a frame: about 9 SASS instructions a pixel fewer at 4
    frames a thread; a whole build on another count would write beyond the batch), ``words`` True
    (RGB only; the launch's row and frame strides must be multiples of 4) to read an interior
    pixel's two taps of a row, 6 bytes, with 3 aligned 32-bit loads and byte extraction instead of
    6 byte loads (:func:`word_start`: half the L1 load requests for more instructions; 1.23x the
    default on an H100 at 4 frames a thread, session 19), ``pairs`` True (with ``words``) for its
    form that reads a row's words by address (a frame further: one 64-bit addition, stores too) and
    weighs each channel's two taps of a row by one byte permutation and one 2-way dot product
    (:func:`row_dot`) instead of two byte extractions and two multiply-adds (the same bytes; SASS,
    sm_90, 4 frames a thread: 155 instructions for an interior pixel's frames against 200),
    ``row_bytes`` (the pairs form; 0: read at run time) the input's row stride as a build constant,
    so that the lower row's words are loads at constant offsets from the upper row's address (2 SASS
    instructions a pixel-frame fewer; a launch whose rows are another stride takes a build without
    it), ``wstore`` True (RGB only; the output's
    pointer and strides must be multiples of 4) to store the pixels of a warp wholly inside its
    row as 24 aligned words, exchanged by shuffles (:func:`store_rgb_warp`: a third of the store
    requests and L2 sectors written, for more instructions: slower on an H100, 23,446 against
    25,625 frames/s with the word loads at 4 frames a thread, session 19; a tune candidate),
    ``band`` (a power of two) output rows a band: 1 puts a launch's consecutive warps along a row,
    then on the next row; a larger band puts them down the ``band`` rows of a column of
    ``LANES * strip`` pixels, then on the next column, and the launch's last band of fewer rows
    takes as many (neighbouring output rows read overlapping input rows, which a block's warps
    then find in one SM's L1: H100, session 20, band 8 gave 1.03x band 1 for 4K RGB, 1.06x for
    YUV 4:2:0; the same bytes as band 1, since the map's arithmetic is explicitly rounded,
    :func:`fma_rn`), ``quad`` True (1, 2 or 4 channels; ``strip`` a multiple of the unit's
    pixels, 4 // channels; the launch's row and frame strides and output pointer must be
    multiples of 4) for units of 4 consecutive output bytes a thread (see :func:`row_dot`): a
    unit's 2 or 3 input rows read as 6 aligned words a frame (1.5 a byte instead of 4 byte
    loads), one word stored a frame; a unit at a border, across more than 2 rows or wider than
    8 bytes a row goes pixel by pixel; the map steps one pixel at a time, so values within one
    code value of the other builds (SASS, sm_90, one channel, 8 frames: about 20 instructions a
    pixel-frame against 25), ``planes`` 2 (quad builds) to correct a second plane of the same
    geometry and coefficients with each map evaluation, ``ax.pps`` / ``ax.ppd`` bytes after the
    first in each frame of the input / output (I420's V plane after its U plane).

    Kernel arguments: ``src``, ``sp``, ``dst``, ``dp`` flat arrays and their
    :class:`~kernels.remap.Plane` (pixels must be ``channels`` elements apart: ``sx`` is not
    read), ``cf`` (rows, 24) coefficient rows and ``co`` one row as a :class:`~kernels.remap.Coef`,
    ``fill`` (the constant border's code value, 0..255), ``row0`` (first output row of the launch), ``wo`` (output pixels a row) and
    ``ax`` = :func:`make_axes` (threads a row = ``LANES * ceil(wo / (LANES * strip))``, rows a
    launch, the input axes, the batch's frames). The launch has ceil(frames of the batch /
    ``frames``) * rows * threads-a-row threads.
    """
    if border not in BORDERS:
        raise ValueError(f"no strip kernel for border={border!r}")
    nfr = int(frames)
    if nfr < 1 or (per_frame and nfr > 1):
        raise ValueError(f"frames must be 1 with per-frame rows, else at least 1, got {frames!r}")
    if words and int(channels) != 3:
        raise ValueError(f"the words build is for 3 channels, got {channels!r}")
    if wstore and int(channels) != 3:
        raise ValueError(f"the wstore build is for 3 channels, got {channels!r}")
    if pairs and not words:
        raise ValueError("the pairs build is a form of the words build: it needs words=True")
    row_bytes = int(row_bytes)
    if row_bytes and (not pairs or row_bytes < 0 or row_bytes % 4 or row_bytes >= 1 << 23):
        raise ValueError(f"row_bytes (the pairs form's input row stride as a build constant) must be 0, or a "
                         f"multiple of 4 below 2^23 with pairs=True, got {row_bytes!r}")
    if stage and (int(channels) != 3 or int(frames) < 2 or wstore):
        raise ValueError(f"the stage build is for 3 channels, 2 or more frames a thread and no word stores, got "
                         f"channels={channels!r}, frames={frames!r}, wstore={wstore!r}")
    qp = 4 // int(channels) if int(channels) in (1, 2, 4) else 0  # pixels a unit of the quad build
    if quad and (not qp or int(strip) % qp or words or wstore):
        raise ValueError(f"the quad build is for 1, 2 or 4 channels, strips of whole 4-byte units and no word "
                         f"builds, got channels={channels!r}, strip={strip!r}")
    planes = int(planes)
    if planes not in (1, 2) or (planes == 2 and not quad):
        raise ValueError(f"planes must be 1, or 2 with the quad build, got {planes!r}")
    band = int(band)
    if band < 1 or band & (band - 1):
        raise ValueError(f"band must be a power of two, got {band!r}")
    band_shift = band.bit_length() - 1
    nch = int(channels)
    b_const = border == "constant"
    b_refl = border == "reflect"
    one = 1 << int(frac)
    mask = one - 1
    shift = 2 * int(frac)
    half = 1 << (shift - 1)
    total = one * one

    @wp.func
    def weights(a: int, i0: int, n: int):
        """1-D weights (tap i0, tap i0 + 1) in 1/2^F units; under the constant border a tap
        outside [0, n) weighs 0."""
        if wp.static(b_const):
            return inside_or_zero(wp.static(one) - a, i0, n), inside_or_zero(a, i0 + 1, n)
        return wp.static(one) - a, a

    @wp.func
    def fold(v: float, period: float, inv_period: float, last: float) -> float:
        """Reflect-101 of a position into [0, last] (identity for the other borders)."""
        if wp.static(b_refl):
            m = fma_rn(-period, wp.floor(mul_rn(v, inv_period)), v)
            return wp.where(m > last, period - m, m)
        return v

    @wp.func
    def linear(a: wp.vec3, x: float, y: float) -> float:
        """a[0] x + a[1] y + a[2] in explicitly rounded operations (see fma_rn)."""
        return fma_rn(a[0], x, fma_rn(a[1], y, a[2]))

    @wp.func
    def scale_add(q: float, a: wp.vec3, s: float, b: wp.vec3) -> wp.vec3:
        """q a + s b, componentwise, in explicitly rounded operations (see fma_rn)."""
        return wp.vec3(fma_rn(q, a[0], mul_rn(s, b[0])), fma_rn(q, a[1], mul_rn(s, b[1])),
                       fma_rn(q, a[2], mul_rn(s, b[2])))

    vec_c = wp.types.vector(length=nch, dtype=wp.int32)
    vec4i = wp.types.vector(length=4, dtype=wp.int32)
    vec_pi = wp.types.vector(length=max(qp, 1), dtype=wp.int32)
    vec_pf = wp.types.vector(length=max(qp, 1), dtype=wp.float32)
    mat_sc = wp.types.matrix(shape=(int(strip), nch), dtype=wp.int32)
    mat_fc = wp.types.matrix(shape=(nfr, nch), dtype=wp.int32)
    run = LANES * int(strip) * nch  # a warp's output bytes of a frame (the stage build)
    slots = LANES * int(strip)  # and its pixels, a shared word each
    per_warp = nfr * slots * 4

    # the stage build's shared buffer (STAGE_WARPS warps' runs of every frame) and this warp's part
    stage_src = ("#if defined(__CUDA_ARCH__)\n"
                 f"__shared__ __align__(16) unsigned char compcal_stage[{STAGE_WARPS * per_warp}];\n"
                 f"return (unsigned long long)(compcal_stage + (threadIdx.x >> 5) * {per_warp});\n"
                 "#else\nreturn 0ull;\n#endif\n")

    @wp.func_native(stage_src)
    def stage_base() -> wp.uint64: ...

    @wp.func
    def blend(src: wp.array(dtype=wp.uint8), a0: int, a1: int, b0: int, b1: int, w00: int, w10: int, w01: int,
              w11: int, rnd: int) -> vec_c:
        """Every channel of one output pixel from taps at a0, a1 (upper row) and b0, b1 (lower)."""
        out = vec_c()
        for ch in range(wp.static(nch)):
            out[ch] = (rnd + load_u8(src, a0 + ch) * w00 + load_u8(src, a1 + ch) * w10
                       + load_u8(src, b0 + ch) * w01 + load_u8(src, b1 + ch) * w11) >> wp.static(shift)
        return out

    @wp.func
    def blend_inner(src: wp.array(dtype=wp.uint8), a0: int, b0: int, w00: int, w10: int, w01: int,
                    w11: int) -> vec_c:
        """:func:`blend` of an interior pixel, taps at a0, a0 + channels (upper row) and b0, b0 +
        channels (lower)."""
        return blend(src, a0, a0 + wp.static(nch), b0, b0 + wp.static(nch), w00, w10, w01, w11, wp.static(half))

    @wp.func
    def blend_words(src: wp.array(dtype=wp.uint8), wa: int, sb: int, s: int, o2: int, w00: int, w10: int,
                    w01: int, w11: int) -> vec_c:
        """The ``words`` build's :func:`blend_inner`: the upper row's 6 bytes start at byte ``s / 8`` of
        the aligned word at ``wa``, the lower row's ``sb`` further; ``o2`` (4 or 8) is the offset of
        the word holding the 6th byte."""
        la = funnel(load_word(src, wa), load_word(src, wa + 4), s)
        ha = funnel(load_word(src, wa + 4), load_word(src, wa + o2), s)
        wb = wa + sb
        lb = funnel(load_word(src, wb), load_word(src, wb + 4), s)
        hb = funnel(load_word(src, wb + 4), load_word(src, wb + o2), s)
        out = vec_c()
        # bytes 0-2 of la: the left tap's channels, byte 3 and bytes 0-1 of ha: the right tap's
        out[0] = (wp.static(half) + byte_of(la, 0) * w00 + byte_of(la, 3) * w10 + byte_of(lb, 0) * w01
                  + byte_of(lb, 3) * w11) >> wp.static(shift)
        out[1] = (wp.static(half) + byte_of(la, 1) * w00 + byte_of(ha, 0) * w10 + byte_of(lb, 1) * w01
                  + byte_of(hb, 0) * w11) >> wp.static(shift)
        out[2] = (wp.static(half) + byte_of(la, 2) * w00 + byte_of(ha, 1) * w10 + byte_of(lb, 2) * w01
                  + byte_of(hb, 1) * w11) >> wp.static(shift)
        return out

    ldw, ldw_if = _PAIR_LOADS[int(L2_FETCH)]
    qldw, qldw_if = _QUAD_LOADS[int(QUAD_L2_FETCH)]
    prefetch_next = bool(PREFETCH_NEXT)
    flush = stage_flush_cs if STREAM_STORES else stage_flush

    @wp.func
    def pair_rows(pa: wp.uint64, sy: wp.uint64, s: int, hi3: bool):
        """The pairs form's two rows: each row's 8 bytes from the pixel's first tap (see blend_pairs)."""
        if wp.static(prefetch_next):
            prefetch_l1(pa + wp.uint64(3 * LANES))
            prefetch_l1(pa + sy + wp.uint64(3 * LANES))
        a1 = ldw(pa, 4)
        if wp.static(row_bytes > 0):  # the lower row at a constant offset (the load's immediate)
            b0 = ldw(pa, wp.static(row_bytes))
            b1 = ldw(pa, wp.static(row_bytes + 4))
            b2 = ldw_if(pa, wp.static(row_bytes + 8), hi3)
        else:
            pb = pa + sy
            b0 = ldw(pb, 0)
            b1 = ldw(pb, 4)
            b2 = ldw_if(pb, 8, hi3)
        return (funnel(ldw(pa, 0), a1, s), funnel(a1, ldw_if(pa, 8, hi3), s), funnel(b0, b1, s), funnel(b1, b2, s))

    @wp.func
    def blend_pairs_packed(pa: wp.uint64, sy: wp.uint64, s: int, hi3: bool, wxp: int, iyw: int, eyw: int) -> int:
        """:func:`blend_pairs` as one word (bytes R, G, B) for the stage build, the rows weighed by
        ``iyw``, ``ewy`` = iy, ey scaled by 2^(24 - 2F) so that each rounded sum lands in its top
        byte (:func:`mix2_top`, :func:`pack3_top`): the same values."""
        la, ha, lb, hb = pair_rows(pa, sy, s, hi3)
        sums = vec_c()
        for ch in range(wp.static(nch)):
            sel = ch | ((ch + wp.static(nch)) << 4)  # as in blend_pairs
            sums[ch] = mix2_top(row_dot(la, ha, sel, wxp), row_dot(lb, hb, sel, wxp), iyw, eyw)
        return pack3_top(sums[0], sums[1], sums[2])

    @wp.func
    def blend_pairs(pa: wp.uint64, sy: wp.uint64, s: int, hi3: bool, wxp: int, iy: int, ey: int) -> vec_c:
        """The ``pairs`` form of :func:`blend_words`: the upper row's 6 bytes start at byte ``s / 8`` of
        the aligned word at address ``pa``, the lower row's ``sy`` bytes on; the third word of a row
        is read only where ``hi3`` (``s`` = 24: the 6th byte lies in it). Each row's 8 bytes from the
        first are funnel-shifted out of its words, a channel's two taps picked by one byte
        permutation and weighed by one 2-way dot product with the packed x weights ``wxp`` =
        (1 - ex) | ex << 16 (:func:`row_dot`), and the rows by ``iy``, ``ey``: the byte path's
        integer sums (sums of the same products), to the bit."""
        la, ha, lb, hb = pair_rows(pa, sy, s, hi3)
        out = vec_c()
        for ch in range(wp.static(nch)):
            # bytes ch and ch + 3 of the row's 8 (la, ha): the left and the right tap's channel ch
            sel = ch | ((ch + wp.static(nch)) << 4)
            out[ch] = (wp.static(half) + row_dot(la, ha, sel, wxp) * iy + row_dot(lb, hb, sel, wxp) * ey) >> wp.static(
                shift)
        return out

    @wp.func
    def frame_value(v: vec_c) -> vec_c:
        """What a pixel-frame keeps until its store: its channels, or for the stage build one word
        of them (bytes R, G, B) in the first."""
        if wp.static(stage):
            return vec_c(pack3_low(v[0], v[1], v[2]), 0, 0)
        return v

    @wp.func
    def position(c: Coef, nu: float, nv: float, de: float, au: float, av: float, qk: float, qk2: float, qk3: float,
                 ax: Axes):
        """The input position (u, v) of the pixel whose map numerators are nu, nv (and au, av: the
        alpha terms) over the denominator de, reflected into the image for the reflect border; NaN
        where the model has no image (``guard``)."""
        inv = reciprocal(de)
        if wp.static(alpha):
            u = fma_rn(nu, inv, au)
            v = fma_rn(nv, inv, av)
        else:
            u = mul_rn(nu, inv)
            v = mul_rn(nv, inv)
        no_image = False
        if wp.static(guard):
            no_image = de <= 0.0
        if wp.static(radial):
            r2 = fma_rn(u, u, mul_rn(v, v))
            if wp.static(guard):
                no_image = no_image or r2 >= c.fold2
            if wp.static(hoist):
                qkr = qk
                if wp.static(extended):
                    qkr = fma_rn(fma_rn(qk3, r2, qk2), r2, qk)
                tr = fma_rn(qkr, r2, c.q)
            else:
                kr = c.k
                if wp.static(extended):
                    kr = fma_rn(fma_rn(c.k3, r2, c.k2), r2, c.k)
                tr = fma_rn(mul_rn(c.q, kr), r2, c.q)
            if wp.static(tangential):
                uv2 = mul_rn(2.0 * u, v)
                tu = fma_rn(c.p1, uv2, mul_rn(c.p2, fma_rn(2.0 * u, u, r2)))
                tv = fma_rn(c.p1, fma_rn(2.0 * v, v, r2), mul_rn(c.p2, uv2))
                u = fma_rn(c.q, tu, fma_rn(tr, u, c.cx))
                v = fma_rn(c.q, tv, fma_rn(tr, v, c.cy))
            else:
                u = fma_rn(tr, u, c.cx)
                v = fma_rn(tr, v, c.cy)
        if wp.static(guard):
            if no_image:
                u = wp.nan
                v = wp.nan
        u = fold(u, ax.px, ax.ipx, ax.fwl)
        v = fold(v, ax.py, ax.ipy, ax.fhl)
        return u, v

    @wp.func
    def border_taps(u: float, v: float, s_base: int, sy: int, w: int, h: int, fill: int, ax: Axes):
        """The taps (upper left, upper right, lower left, lower right byte offsets) and area
        weights of a pixel at (u, v) anywhere, and the rounding term, which under the constant
        border also adds the fill value's share of the weight of taps outside."""
        fx = fixed_position(u, ax.fw, ax.mx, ax.bx)
        fy = fixed_position(v, ax.fh, ax.my, ax.by)
        x0 = fx >> wp.static(frac)
        y0 = fy >> wp.static(frac)
        wx0, wx1 = weights(fx & wp.static(mask), x0, w)
        wy0, wy1 = weights(fy & wp.static(mask), y0, h)
        rnd = wp.static(half)
        if wp.static(b_const):
            rnd = rnd + fill * (wp.static(total) - (wx0 + wx1) * (wy0 + wy1))
        ra = s_base + wp.clamp(y0, 0, ax.hl) * sy
        rb = s_base + wp.min(y0 + 1, ax.hl) * sy
        xa = wp.clamp(x0, 0, ax.wl) * wp.static(nch)
        xb = wp.min(x0 + 1, ax.wl) * wp.static(nch)
        return ra + xa, ra + xb, rb + xa, rb + xb, wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1, rnd

    @wp.func
    def unit_frame(pa: wp.uint64, pb: wp.uint64, pc: wp.uint64, po: wp.uint64, need_hi: bool, sels: vec4i,
                   wxs: vec_pi, w0s: vec_pi, w1s: vec_pi, w2s: vec_pi):
        """One frame of a quad build's unit on its word path: the rows at pa, pb, pc (2 aligned
        words each; the second only where ``need_hi``), the output word at po."""
        a_lo = qldw(pa, 0)
        a_hi = qldw_if(pa, 4, need_hi)
        b_lo = qldw(pb, 0)
        b_hi = qldw_if(pb, 4, need_hi)
        c_lo = qldw(pc, 0)
        c_hi = qldw_if(pc, 4, need_hi)
        sums = vec4i()
        for k in range(4):
            p = k // wp.static(nch)
            sums[k] = mix3(row_dot(a_lo, a_hi, sels[k], wxs[p]), row_dot(b_lo, b_hi, sels[k], wxs[p]),
                           row_dot(c_lo, c_hi, sels[k], wxs[p]), w0s[p], w1s[p], w2s[p])
        store_word_at(po, pack_top(sums[0], sums[1], sums[2], sums[3]))

    regs = {}
    if MAX_REGISTERS and _REGS_OPTION:  # (a name of its own: a cached binary of another cap is not reused)
        regs = {"cuda_max_registers": int(MAX_REGISTERS), "name": f"remap_strip_regs{int(MAX_REGISTERS)}"}

    @wp.kernel(module="unique", module_options={"enable_backward": False}, **LEAN, **regs)
    def remap_strip(src: wp.array(dtype=wp.uint8), sp: Plane, dst: wp.array(dtype=wp.uint8), dp: Plane,
                    cf: wp.array2d(dtype=wp.float32), co: Coef, fill: int, row0: int, wo: int, ax: Axes):
        i = wp.tid()
        lane = i & wp.static(LANES - 1)
        if wp.static(band == 1):
            # row-major: consecutive warps along a row, then the next row
            r = divide(i, ax.wd, ax.wm, ax.ws1, ax.ws2)
            n = divide(r, ax.rd, ax.rm, ax.rs1, ax.rs2)
            t = i - r * ax.wd
            yo = r - n * ax.rd + row0
            x = (t >> 5) * wp.static(LANES * strip) + lane
        else:
            # bands of ``band`` rows: consecutive warps go down a band's rows, then to the next
            # column of warps, so that a block's warps read overlapping input rows (one SM's L1)
            wi = i >> 5
            n = divide(wi, ax.gd, ax.gm, ax.gs1, ax.gs2)
            wg = wi - n * ax.gd
            bi = divide(wg, ax.bd, ax.bm, ax.bs1, ax.bs2)
            wb = wg - bi * ax.bd
            rb = bi * wp.static(band)
            col = wb >> wp.static(band_shift)
            rr = wb & wp.static(band - 1)
            if rb + wp.static(band) > ax.rd:  # the launch's last band, short of rows
                short = ax.rd - rb
                col = wb // short
                rr = wb - col * short
            yo = rb + rr + row0
            x = col * wp.static(LANES * strip) + lane
        if wp.static(quad):
            x = x + wp.static(qp - 1) * lane  # the lane's qp consecutive pixels (4 bytes)
        h = sp.h
        w = sp.w
        c = co
        if wp.static(per_frame):
            c = load_coef(cf, n)
        if wp.static(not radial):
            # position = centre + q u: fold q and the centre into the linear terms, once
            if wp.static(alpha):
                c.au = scale_add(c.q, c.au, c.cx, wp.vec3(0.0, 0.0, 1.0))
                c.av = scale_add(c.q, c.av, c.cy, wp.vec3(0.0, 0.0, 1.0))
                c.bu = c.q * c.bu
                c.bv = c.q * c.bv
            else:
                c.bu = scale_add(c.q, c.bu, c.cx, c.g)
                c.bv = scale_add(c.q, c.bv, c.cy, c.g)
        xf = float(x)
        yf = float(yo)
        # map terms at the strip's first pixel; each later pixel adds LANES * (x coefficient)
        nu = linear(c.bu, xf, yf)
        nv = linear(c.bv, xf, yf)
        de = linear(c.g, xf, yf)
        au = float(0.0)
        av = float(0.0)
        if wp.static(alpha):
            au = linear(c.au, xf, yf)
            av = linear(c.av, xf, yf)
        s_base = n * wp.static(nfr) * sp.sn
        o_first = n * wp.static(nfr) * dp.sn + yo * dp.sy + x * wp.static(nch)
        # frames of this thread's group (a constant, so no test, for a whole build)
        count = int(wp.static(nfr))
        if wp.static(nfr > 1):
            if wp.static(not whole):
                count = wp.min(ax.nf - n * wp.static(nfr), wp.static(nfr))
            fvals = mat_fc()
        x_first = x
        staged = False
        if wp.static(stage):
            # the warp's whole run of 32 x strip pixels lies in the row (the same test for the warp)
            staged = x - lane + wp.static(LANES * strip) <= wo
            sb = stage_base()
        qk = c.k
        qk2 = c.k2
        qk3 = c.k3
        if wp.static(hoist):
            qk = c.q * c.k
            qk2 = c.q * c.k2
            qk3 = c.q * c.k3
        step_nu = wp.static(float(LANES)) * c.bu[0]
        step_nv = wp.static(float(LANES)) * c.bv[0]
        step_de = wp.static(float(LANES)) * c.g[0]
        step_au = wp.static(float(LANES)) * c.au[0]
        step_av = wp.static(float(LANES)) * c.av[0]
        if wp.static(quad):
            for qi in range(wp.static(strip // qp)):
                if x < wo:
                    # the unit's positions (the map's terms step one pixel along the row)
                    pu = vec_pf()
                    pv = vec_pf()
                    x0s = vec_pi()
                    y0s = vec_pi()
                    exs = vec_pi()
                    eys = vec_pi()
                    qnu = nu
                    qnv = nv
                    qde = de
                    qau = au
                    qav = av
                    inside = True
                    for p in range(wp.static(qp)):
                        u, v = position(c, qnu, qnv, qde, qau, qav, qk, qk2, qk3, ax)
                        pu[p] = u
                        pv[p] = v
                        fx = fixed_unclamped(u, ax.mx, ax.bx)
                        fy = fixed_unclamped(v, ax.my, ax.by)
                        x0s[p] = fx >> wp.static(frac)
                        y0s[p] = fy >> wp.static(frac)
                        exs[p] = fx & wp.static(mask)
                        eys[p] = fy & wp.static(mask)
                        inside = inside and both_below(x0s[p], ax.wl, y0s[p], ax.hl)
                        qnu = qnu + c.bu[0]
                        qnv = qnv + c.bv[0]
                        qde = qde + c.g[0]
                        if wp.static(alpha):
                            qau = qau + c.au[0]
                            qav = qav + c.av[0]
                    r_lo = y0s[0]
                    r_hi = y0s[0]
                    x_lo = x0s[0]
                    x_hi = x0s[0]
                    for p in range(1, wp.static(qp)):
                        r_lo = wp.min(r_lo, y0s[p])
                        r_hi = wp.max(r_hi, y0s[p])
                        x_lo = wp.min(x_lo, x0s[p])
                        x_hi = wp.max(x_hi, x0s[p])
                    off0 = s_base + r_lo * sp.sy + x0s[0] * wp.static(nch)
                    wa = word_start(src, off0)
                    lead = off0 - wa - x0s[0] * wp.static(nch)  # a pixel's first tap's byte: nch x0 + lead
                    o_lo = x_lo * wp.static(nch) + lead
                    o_hi = x_hi * wp.static(nch) + lead
                    if (inside and r_hi - r_lo <= 1 and o_lo >= 0 and o_hi <= wp.static(8 - 2 * nch)
                            and x + wp.static(qp - 1) < wo):
                        need_hi = o_hi >= wp.static(5 - 2 * nch)
                        sels = vec4i()
                        wxs = vec_pi()
                        w0s = vec_pi()
                        w1s = vec_pi()
                        w2s = vec_pi()
                        for p in range(wp.static(qp)):
                            o = x0s[p] * wp.static(nch) + lead
                            for ch in range(wp.static(nch)):
                                sels[p * wp.static(nch) + ch] = (o + ch) | ((o + ch + wp.static(nch)) << 4)
                            wxs[p] = (wp.static(one) - exs[p]) | (exs[p] << 16)
                            up = (wp.static(one) - eys[p]) << wp.static(24 - shift)
                            dn = eys[p] << wp.static(24 - shift)
                            if y0s[p] == r_lo:
                                w0s[p] = up
                                w1s[p] = dn
                                w2s[p] = 0
                            else:
                                w0s[p] = 0
                                w1s[p] = up
                                w2s[p] = dn
                        # the unit's rows (a third one, clamped into the image, weighs 0 where unused)
                        pa = address(src, wa)
                        pb = pa + wp.uint64(sp.sy)
                        pc = pa + wp.uint64(wp.min(r_lo + 2, ax.hl) - r_lo) * wp.uint64(sp.sy)
                        po = address(dst, o_first)
                        sn = wp.uint64(sp.sn)
                        dsn = wp.uint64(dp.sn)
                        for f in range(wp.static(nfr)):
                            if f < count:
                                unit_frame(pa, pb, pc, po, need_hi, sels, wxs, w0s, w1s, w2s)
                                if wp.static(planes == 2):
                                    ps = wp.uint64(ax.pps)
                                    unit_frame(pa + ps, pb + ps, pc + ps, po + wp.uint64(ax.ppd), need_hi, sels, wxs,
                                               w0s, w1s, w2s)
                                pa = pa + sn
                                pb = pb + sn
                                pc = pc + sn
                                po = po + dsn
                    else:
                        # a unit at a border, across more rows or wider: pixel by pixel
                        for p in range(wp.static(qp)):
                            if x + p < wo:
                                t00, t10, t01, t11, w00, w10, w01, w11, rnd = border_taps(pu[p], pv[p], s_base, sp.sy,
                                                                                          w, h, fill, ax)
                                for f in range(wp.static(nfr)):
                                    if f < count:
                                        for k in range(wp.static(planes)):
                                            d = f * sp.sn + k * ax.pps
                                            val = blend(src, t00 + d, t10 + d, t01 + d, t11 + d, w00, w10, w01, w11,
                                                        rnd)
                                            for ch in range(wp.static(nch)):
                                                store_u8(dst, o_first + p * wp.static(nch) + ch + f * dp.sn
                                                         + k * ax.ppd, val[ch])
                x = x + wp.static(qp * LANES)
                o_first = o_first + wp.static(4 * LANES)
                nu = nu + wp.static(float(qp)) * step_nu
                nv = nv + wp.static(float(qp)) * step_nv
                de = de + wp.static(float(qp)) * step_de
                if wp.static(alpha):
                    au = au + wp.static(float(qp)) * step_au
                    av = av + wp.static(float(qp)) * step_av
        else:
            # every pixel's loads first, then every store (no load waits behind a store)
            vals = mat_sc()
            for p in range(wp.static(strip)):
                # (an end-of-row test even where the width is whole strips: without it this ran 11 %
                # slower on an H100, bench/h100_run7_ab2.log)
                if x < wo:
                    u, v = position(c, nu, nv, de, au, av, qk, qk2, qk3, ax)
                    # unclamped fixed point serves the interior test (see fixed_unclamped)
                    fx = fixed_unclamped(u, ax.mx, ax.bx)
                    fy = fixed_unclamped(v, ax.my, ax.by)
                    x0 = fx >> wp.static(frac)
                    y0 = fy >> wp.static(frac)
                    if both_below(x0, ax.wl, y0, ax.hl):
                        # all four taps inside: row pointers plus constant offsets, no border
                        ex = fx & wp.static(mask)
                        ey = fy & wp.static(mask)
                        ix = wp.static(one) - ex
                        iy = wp.static(one) - ey
                        a0 = s_base + y0 * sp.sy + x0 * wp.static(nch)
                        b0 = a0 + sp.sy
                        w00 = ix * iy
                        w10 = ex * iy
                        w01 = ix * ey
                        w11 = ex * ey
                        if wp.static(words):
                            wa = word_start(src, a0)
                            ws = (a0 - wa) * 8
                            wo2 = wp.where(ws == 24, 8, 4)
                        if wp.static(pairs):
                            # the row's words by address (a frame further: one 64-bit addition)
                            pw = address(src, wa)
                            wxp = ix | (ex << 16)
                            hi3 = ws == 24
                            syp = wp.uint64(sp.sy)
                            snp = wp.uint64(sp.sn)
                        if wp.static(nfr == 1):
                            if wp.static(pairs):
                                vals[p] = blend_pairs(pw, syp, ws, hi3, wxp, iy, ey)
                            elif wp.static(words):
                                vals[p] = blend_words(src, wa, sp.sy, ws, wo2, w00, w10, w01, w11)
                            else:
                                vals[p] = blend_inner(src, a0, b0, w00, w10, w01, w11)
                        else:
                            # the same taps in each frame of the thread's group
                            for f in range(wp.static(nfr)):
                                if f < count:
                                    d = f * sp.sn
                                    if wp.static(pairs and stage):  # one word (R, G, B) a pixel
                                        fvals[f, 0] = blend_pairs_packed(pw, syp, ws, hi3, wxp,
                                                                         iy << wp.static(24 - shift),
                                                                         ey << wp.static(24 - shift))
                                        pw = pw + snp
                                    elif wp.static(pairs):
                                        fvals[f] = blend_pairs(pw, syp, ws, hi3, wxp, iy, ey)
                                        pw = pw + snp
                                    elif wp.static(words):
                                        fvals[f] = frame_value(blend_words(src, wa + d, sp.sy, ws, wo2, w00, w10,
                                                                           w01, w11))
                                    else:
                                        fvals[f] = frame_value(blend_inner(src, a0 + d, b0 + d, w00, w10, w01, w11))
                    else:
                        t00, t10, t01, t11, w00, w10, w01, w11, rnd = border_taps(u, v, s_base, sp.sy, w, h, fill, ax)
                        if wp.static(nfr == 1):
                            vals[p] = blend(src, t00, t10, t01, t11, w00, w10, w01, w11, rnd)
                        else:
                            for f in range(wp.static(nfr)):
                                if f < count:
                                    d = f * sp.sn
                                    fvals[f] = frame_value(blend(src, t00 + d, t10 + d, t01 + d, t11 + d, w00, w10,
                                                                 w01, w11, rnd))
                    if wp.static(nfr > 1):
                        # this pixel's frames stored at once (each frame's loads came first)
                        o = o_first + p * wp.static(LANES * nch)
                        if wp.static(wstore):
                            if x - lane + wp.static(LANES - 1) < wo:  # the whole warp in the row
                                for f in range(wp.static(nfr)):
                                    if f < count:
                                        store_rgb_warp(dst, o - lane * 3 + f * dp.sn, lane, fvals[f, 0], fvals[f, 1],
                                                       fvals[f, 2])
                            else:
                                for f in range(wp.static(nfr)):
                                    if f < count:
                                        for ch in range(wp.static(nch)):
                                            store_u8(dst, o + f * dp.sn + ch, fvals[f, ch])
                        elif wp.static(pairs or stage):
                            if staged:
                                # into the warp's shared run of each frame, written out after the strip
                                # (the output address only for the CPU device, which stores in place)
                                k = p * wp.static(LANES) + lane
                                for f in range(wp.static(nfr)):
                                    if f < count:
                                        stage_put(sb, k + f * wp.static(slots), address(dst, o + f * dp.sn),
                                                  fvals[f, 0])
                            else:
                                po = address(dst, o)
                                dsn = wp.uint64(dp.sn)
                                for f in range(wp.static(nfr)):
                                    if f < count:
                                        if wp.static(stage):  # the pixel's word: bytes R, G, B
                                            for ch in range(wp.static(nch)):
                                                store_byte_at(po, ch, fvals[f, 0] >> wp.static(8 * ch))
                                        else:
                                            for ch in range(wp.static(nch)):
                                                store_byte_at(po, ch, fvals[f, ch])
                                        po = po + dsn
                        else:
                            for f in range(wp.static(nfr)):
                                if f < count:
                                    for ch in range(wp.static(nch)):
                                        store_u8(dst, o + f * dp.sn + ch, fvals[f, ch])
                x = x + wp.static(LANES)
                nu = nu + step_nu
                nv = nv + step_nv
                de = de + step_de
                if wp.static(alpha):
                    au = au + step_au
                    av = av + step_av
            if wp.static(stage):
                if staged:
                    # each frame's run as aligned words, 32 consecutive ones a store instruction
                    pw = address(dst, o_first - lane * wp.static(nch))
                    for f in range(wp.static(nfr)):
                        if f < count:
                            flush(sb, f * wp.static(slots), pw, lane, wp.static(run // 4))
                            pw = pw + wp.uint64(dp.sn)
            if wp.static(nfr == 1):
                x = x_first
                for p in range(wp.static(strip)):
                    o = o_first + p * wp.static(LANES * nch)
                    if wp.static(wstore):
                        if x - lane + wp.static(LANES - 1) < wo:  # the whole warp in the row
                            store_rgb_warp(dst, o - lane * 3, lane, vals[p, 0], vals[p, 1], vals[p, 2])
                        elif x < wo:
                            for ch in range(wp.static(nch)):
                                store_u8(dst, o + ch, vals[p, ch])
                    elif x < wo:
                        for ch in range(wp.static(nch)):
                            store_u8(dst, o + ch, vals[p, ch])
                    x = x + wp.static(LANES)
    return remap_strip

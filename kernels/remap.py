"""Warp kernels: evaluate the forward compound map per output pixel and sample the input there.

For every output pixel (xo, yo) of every frame n the kernel

1. maps it to an ideal (corrected-image) position ``x = xo * sx + ox``, ``y = yo * sy + oy``
   (plane coordinates are first taken to luma coordinates for subsampled chroma planes),
2. evaluates the model's forward map (:func:`map_position`, one formula for every model of
   :mod:`compcal_gpu.models`, with the model folded into its coefficient row) to get the
   distorted position (xd, yd),
3. samples the input at (xd, yd): bilinear (the paper's four sub-pixel area weights d1..d4) or
   bicubic (Catmull-Rom, Keys a = -0.5), with a constant, replicate or reflect-101 border,
4. rounds and clamps once to the output dtype.

No per-pixel map is stored. Kernels are specialised at build time (dtype, channels,
interpolation, border) by :func:`get_kernel`, so the inner loops carry no run-time branches.

Coefficient rows (``wp.array2d(dtype=float32)``, one row per batch or per frame), 24 floats:
``[alpha_u(3), beta_u(3), alpha_v(3), beta_v(3), gamma(3), k, xc', yc', k2, q, k3, fold2, p1, p2]`` (see
:func:`map_position`).

Where the model has no image, the map gives NaN, which every kernel treats as a position outside
the input (the border policy applies): beyond the radial part's first fold (``r2 >= fold2``,
where the map turns back and would show the photo mirrored) and on or behind the horizon of the
planar part (``gamma.X <= 0``).
"""

import functools
import inspect
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

#: Lean launches (no grid-stride loop: less per-thread overhead) where this Warp has the option;
#: the kernels never cap their block count.
LEAN = {"grid_stride": False} if "grid_stride" in inspect.signature(wp.kernel).parameters else {}

#: Row layout of the coefficient array: its length and the columns the host reads by name (the
#: kernels' :func:`load_coef` is the layout's definition).
COEF_LEN = 24
COLS_ALPHA = (0, 1, 2, 6, 7, 8)  # alpha_u, alpha_v: zero for the projective family
COL_K, COL_CX, COL_CY, COL_K2, COL_Q, COL_K3, COL_FOLD2, COL_P1, COL_P2 = 15, 16, 17, 18, 19, 20, 21, 22, 23
INTERPS = ("bilinear", "bicubic")
BORDERS = ("constant", "replicate", "reflect")


@wp.struct
class Coef:
    """One folded coefficient row in registers (see :func:`map_position`)."""

    au: wp.vec3
    bu: wp.vec3
    av: wp.vec3
    bv: wp.vec3
    g: wp.vec3
    k: float
    cx: float
    cy: float
    k2: float
    q: float
    k3: float
    fold2: float  # squared radius (of u) of the radial part's first fold; inf where it has none
    p1: float  # tangential terms (px^-1 of u)
    p2: float


@wp.func
def load_coef(cf: wp.array2d(dtype=wp.float32), r: int) -> Coef:
    """Read row r of the coefficient array once (the row is reused for every pixel of a thread)."""
    c = Coef()
    c.au = wp.vec3(cf[r, 0], cf[r, 1], cf[r, 2])
    c.bu = wp.vec3(cf[r, 3], cf[r, 4], cf[r, 5])
    c.av = wp.vec3(cf[r, 6], cf[r, 7], cf[r, 8])
    c.bv = wp.vec3(cf[r, 9], cf[r, 10], cf[r, 11])
    c.g = wp.vec3(cf[r, 12], cf[r, 13], cf[r, 14])
    c.k = cf[r, 15]
    c.cx = cf[r, 16]
    c.cy = cf[r, 17]
    c.k2 = cf[r, 18]
    c.q = cf[r, 19]
    c.k3 = cf[r, 20]
    c.fold2 = cf[r, 21]
    c.p1 = cf[r, 22]
    c.p2 = cf[r, 23]
    return c


def coef_struct(row) -> Coef:
    """The :class:`Coef` of one 24-float coefficient row on the host (the layout :func:`load_coef`
    reads), for kernels that take the row as an argument."""
    r = [float(v) for v in row]
    c = Coef()
    c.au, c.bu, c.av = wp.vec3(*r[0:3]), wp.vec3(*r[3:6]), wp.vec3(*r[6:9])
    c.bv, c.g = wp.vec3(*r[9:12]), wp.vec3(*r[12:15])
    c.k, c.cx, c.cy, c.k2, c.q, c.k3 = r[COL_K], r[COL_CX], r[COL_CY], r[COL_K2], r[COL_Q], r[COL_K3]
    c.fold2 = r[COL_FOLD2]
    c.p1, c.p2 = r[COL_P1], r[COL_P2]
    return c


@wp.func
def map_position(c: Coef, xo: float, yo: float) -> wp.vec2:
    """Output plane pixel (xo, yo) -> input plane position, from a folded coefficient row.

    With X = (xo, yo, 1): ``u = alpha_u.X + beta_u.X / gamma.X`` (likewise v) is the planar
    position relative to the distortion centre, then the radial factor and the input
    position is ``centre' + q (u (1 + s) + t)`` with ``s = (k + (k2 + k3 r2) r2) r2``, ``r2 = u^2 + v^2``
    and the tangential terms ``t = (2 p1 u v + p2 (r2 + 2 u^2), p1 (r2 + 2 v^2) + 2 p2 u v)``. :func:`compcal_gpu.correct.kernel_rows` folds each
    model (``projective``: alpha = 0; ``paper``: alpha carries Eq. 1's ``+ x``), the output
    geometry and the chroma-plane subsampling into the row, in float64 on the host.
    NaN (outside) where the model has no image: ``gamma.X <= 0`` or ``r2 >= fold2``.
    """
    x = wp.vec3(xo, yo, 1.0)
    den = wp.dot(c.g, x)
    inv = 1.0 / den
    u = wp.dot(c.au, x) + wp.dot(c.bu, x) * inv
    v = wp.dot(c.av, x) + wp.dot(c.bv, x) * inv
    r2 = u * u + v * v
    f = 1.0 + (c.k + (c.k2 + c.k3 * r2) * r2) * r2
    uv2 = 2.0 * u * v
    tu = c.p1 * uv2 + c.p2 * (r2 + 2.0 * u * u)
    tv = c.p1 * (r2 + 2.0 * v * v) + c.p2 * uv2
    if den <= 0.0 or r2 >= c.fold2:
        return wp.vec2(wp.nan, wp.nan)
    return wp.vec2(c.cx + c.q * (f * u + tu), c.cy + c.q * (f * v + tv))


#: Sample positions are clamped to +-POS_LIMIT pixels (NaN to -POS_LIMIT: outside) before their
#: integer parts are taken, which keeps those in 32 bits.
POS_LIMIT = 16777216.0


@wp.func
def finite_position(v: float) -> float:
    """v clamped to [-POS_LIMIT, POS_LIMIT], NaN to -POS_LIMIT."""
    if wp.isnan(v):
        return -POS_LIMIT
    return wp.clamp(v, -POS_LIMIT, POS_LIMIT)


@wp.func
def floor_frac(v: float):
    """(floor(v) as int, v - floor(v))."""
    f = wp.floor(v)
    return int(f), v - f


@wp.func
def unravel(i: int, rows: int, width: int):
    """1-D thread index -> (frame, row, column) of a launch of ``rows`` rows of ``width``.

    32-bit division: Warp's multi-dimensional ``wp.tid()`` unravels with 64-bit divisions, which
    cost more than the pixel's arithmetic on a GPU."""
    r = i // width
    n = r // rows
    return n, r - n * rows, i - r * width


@wp.func
def reflect101(i: int, n: int) -> int:
    """Reflect-101 index (``dcb|abcd|cba``) into [0, n)."""
    if n == 1:
        return 0
    period = 2 * (n - 1)
    j = wp.abs(i) % period
    if j >= n:
        j = period - j
    return j


@wp.func
def cubic_weight(t: float) -> float:
    """Keys cubic kernel with a = -0.5 (Catmull-Rom) at distance |t|."""
    a = wp.abs(t)
    if a < 1.0:
        return (1.5 * a - 2.5) * a * a + 1.0
    if a < 2.0:
        return ((-0.5 * a + 2.5) * a - 4.0) * a + 2.0
    return 0.0


@wp.struct
class Taps:
    """The four bilinear neighbours of a sample position and their area weights (d1..d4)."""

    xa: int
    xb: int
    ya: int
    yb: int
    w00: float
    w10: float
    w01: float
    w11: float


@wp.struct
class Plane:
    """Geometry of an image plane inside a flat array: size and element strides."""

    h: int
    w: int
    sn: int  # frame stride
    sy: int  # row stride
    sx: int  # pixel stride (channels of a pixel are consecutive)


@functools.lru_cache(maxsize=None)
def border_funcs(border: str):
    """(tap_index, inside, bilinear_taps, bilinear) Warp functions for one border policy.

    ``tap_index(i, n)`` maps a tap index into [0, n); ``inside(i, n)`` is 1 for a tap inside the
    image, 0 outside under the constant border (its weight goes to the fill value);
    ``bilinear_taps(xs, ys, w, h)`` gives the four neighbours of (xs, ys) with their weights, and
    ``bilinear(src, plane, n, taps, c, fill)`` the interpolated value of channel c of frame n."""
    if border not in BORDERS:
        raise ValueError(f"no kernel for border={border!r}")
    b_const = border == "constant"
    b_repl = border == "replicate"

    @wp.func
    def tap_index(i: int, n: int) -> int:
        if wp.static(b_const or b_repl):
            return wp.clamp(i, 0, n - 1)
        return reflect101(i, n)

    @wp.func
    def inside(i: int, n: int) -> float:
        if wp.static(b_const):
            if i < 0 or i >= n:
                return 0.0
        return 1.0

    @wp.func
    def bilinear_taps(xs: float, ys: float, w: int, h: int) -> Taps:
        x0, fx = floor_frac(xs)
        y0, fy = floor_frac(ys)
        t = Taps()
        t.xa = tap_index(x0, w)
        t.xb = tap_index(x0 + 1, w)
        t.ya = tap_index(y0, h)
        t.yb = tap_index(y0 + 1, h)
        t.w00 = (1.0 - fx) * (1.0 - fy) * inside(x0, w) * inside(y0, h)
        t.w10 = fx * (1.0 - fy) * inside(x0 + 1, w) * inside(y0, h)
        t.w01 = (1.0 - fx) * fy * inside(x0, w) * inside(y0 + 1, h)
        t.w11 = fx * fy * inside(x0 + 1, w) * inside(y0 + 1, h)
        return t

    @wp.func
    def bilinear(src: wp.array(dtype=Any), sp: Plane, n: int, t: Taps, c: int, fill: float) -> float:
        base = n * sp.sn + c
        ra = base + t.ya * sp.sy
        rb = base + t.yb * sp.sy
        xa = t.xa * sp.sx
        xb = t.xb * sp.sx
        v = (t.w00 * float(src[ra + xa]) + t.w10 * float(src[ra + xb])
             + t.w01 * float(src[rb + xa]) + t.w11 * float(src[rb + xb]))
        if wp.static(b_const):
            v = v + (1.0 - (t.w00 + t.w10 + t.w01 + t.w11)) * fill
        return v

    return tap_index, inside, bilinear_taps, bilinear


@functools.lru_cache(maxsize=None)
def get_kernel(dtype, channels: int, interp: str, border: str, frames: int = 1):
    """The remap kernel specialised for one combination (cached).

    ``frames`` > 1: a thread samples its pixel's position (the map, the taps and their weights
    evaluated once) in that many consecutive frames, for coefficient rows shared by the batch
    (``per_frame`` must then be 0).

    Kernel arguments:
        src, sp: the flat input array and its :class:`Plane` (N, H, W, C with element strides).
        dst, dp: the flat output array and its plane; every output element is written.
        cf: ``wp.array2d(float32)`` (1 or N, 24) coefficient rows.
        per_frame: 1 to use row n for frame n, 0 to use row 0 for all.
        fill: the constant border value.
        max_val: the largest output value (integer dtypes), unused for floats.
        row0, rows, width: the launch covers output rows row0 .. row0 + rows - 1 of every frame
            (so that CPU launches can be split over threads), ``width`` pixels a row; it is a 1-D
            launch of ceil(N / frames) * rows * width threads (see :func:`unravel`).
        nf: N, the frames of the launch.
    """
    if interp not in INTERPS or border not in BORDERS:
        raise ValueError(f"no kernel for interp={interp!r}, border={border!r}")
    if int(frames) < 1:
        raise ValueError(f"frames must be at least 1, got {frames!r}")
    is_int = dtype in (wp.uint8, wp.uint16)
    bicubic = interp == "bicubic"
    b_const = border == "constant"
    nch = int(channels)
    nfr = int(frames)

    tap_index, inside, bilinear_taps, bilinear = border_funcs(border)

    @wp.func
    def store(dst: wp.array(dtype=dtype), i: int, v: float, max_val: float):
        if wp.static(is_int):
            dst[i] = dtype(wp.clamp(wp.floor(v + 0.5), 0.0, max_val))
        else:
            dst[i] = dtype(v)

    @wp.kernel(module="unique", module_options={"enable_backward": False}, **LEAN)
    def remap(src: wp.array(dtype=dtype), sp: Plane, dst: wp.array(dtype=dtype), dp: Plane,
              cf: wp.array2d(dtype=wp.float32), per_frame: int, fill: float, max_val: float, row0: int,
              rows: int, width: int, nf: int):
        g, yo, xo = unravel(wp.tid(), rows, width)
        yo = yo + row0
        n0 = g * wp.static(nfr)
        count = int(1)  # a constant for one frame a thread: its loops fold away
        if wp.static(nfr > 1):
            count = wp.min(nf - n0, wp.static(nfr))
        h = sp.h
        w = sp.w
        d = map_position(load_coef(cf, n0 * per_frame), float(xo), float(yo))
        xs = finite_position(d[0])
        ys = finite_position(d[1])
        if wp.static(not bicubic):
            # the paper's area weights d1..d4 of the four neighbours
            t = bilinear_taps(xs, ys, w, h)
            for f in range(count):
                n = n0 + f
                out = n * dp.sn + yo * dp.sy + xo * dp.sx
                for c in range(wp.static(nch)):
                    store(dst, out + c, bilinear(src, sp, n, t, c, fill), max_val)
        else:
            x0, fx = floor_frac(xs)
            y0, fy = floor_frac(ys)
            # the 4 x 4 taps' offsets and weights (zero outside under the constant border), once
            wxs = wp.vec4(cubic_weight(fx + 1.0) * inside(x0 - 1, w), cubic_weight(fx) * inside(x0, w),
                          cubic_weight(1.0 - fx) * inside(x0 + 1, w), cubic_weight(2.0 - fx) * inside(x0 + 2, w))
            wys = wp.vec4(cubic_weight(fy + 1.0) * inside(y0 - 1, h), cubic_weight(fy) * inside(y0, h),
                          cubic_weight(1.0 - fy) * inside(y0 + 1, h), cubic_weight(2.0 - fy) * inside(y0 + 2, h))
            xoff = wp.vec4i(tap_index(x0 - 1, w) * sp.sx, tap_index(x0, w) * sp.sx, tap_index(x0 + 1, w) * sp.sx,
                            tap_index(x0 + 2, w) * sp.sx)
            yoff = wp.vec4i(tap_index(y0 - 1, h) * sp.sy, tap_index(y0, h) * sp.sy, tap_index(y0 + 1, h) * sp.sy,
                            tap_index(y0 + 2, h) * sp.sy)
            rest = float(0.0)
            if wp.static(b_const):
                rest = (1.0 - (wxs[0] + wxs[1] + wxs[2] + wxs[3]) * (wys[0] + wys[1] + wys[2] + wys[3])) * fill
            for f in range(count):
                n = n0 + f
                out = n * dp.sn + yo * dp.sy + xo * dp.sx
                for c in range(wp.static(nch)):
                    acc = float(0.0)
                    for j in range(4):
                        row = n * sp.sn + yoff[j] + c
                        racc = float(0.0)
                        for i in range(4):
                            racc += wxs[i] * float(src[row + xoff[i]])
                        acc += wys[j] * racc
                    store(dst, out + c, acc + rest, max_val)

    return remap

"""Image correction on the GPU (or Warp's CPU device): the public entry points.

``correct(frames, calibration)`` corrects one image or a batch; :class:`Corrector` holds a
prepared kernel and coefficient rows for repeated calls on same-shaped batches (video, folders,
benchmarks). Both evaluate the forward compound map per output pixel; no per-pixel map is stored.
"""
from __future__ import annotations

import functools
import os
import threading
from dataclasses import dataclass, field

import numpy as np

from ._kernels import kernels_module
from .calibration import Calibration
from .geometry import MODES, OutputGeometry, output_geometry
from .inverse import lens_fold
from .models import K2, K3, P1, P2

__all__ = ["Corrector", "Yuv420Corrector", "check_options", "correct", "correct_yuv420", "resolve_device", "kernel_rows",
           "INTERPS", "BORDERS", "WHATS"]

INTERPS = ("bilinear", "bicubic")
BORDERS = ("constant", "replicate", "reflect")
WHATS = ("all", "lens")


#: Pixels a thread of the uint8 strip kernel: 4 on a GPU (bench/RESULTS.md), 16 on the CPU
#: device, where each Warp thread is a loop iteration and longer strips amortise its set-up
#: (1920x1080 RGB on the 2-core VM: 1 px 20.9, 4 px 33.2, 16 px 41.8 frames/s).
STRIP_DEFAULT = {"cuda": 4, "cpu": 16}
#: Frames a thread of either kernel samples at each position (batches with shared rows): 4 on a GPU
#: (H100, session 19: 4K RGB u8 with the word loads 22,387 -> 28,095 frames/s, YUV 4:2:0 about
#: 1.7x, RGB u16 1.47x; bench/RESULTS.md); 8 on the CPU device (1080p RGB u8, batch of 8, 2-core
#: VM: 59.9 -> 109.9 frames/s; session 18)
FRAMES_DEFAULT = {"cuda": 4, "cpu": 8}
#: Whether the uint8 RGB strip kernel reads a row's two taps as aligned 32-bit words (``words``):
#: on a GPU, where the L1's load requests bound it (H100, session 19: with 4 frames a thread
#: 1.27x the byte loads); not on the CPU device, where it costs more instructions than it saves
WORDS_DEFAULT = {"cuda": True, "cpu": False}
#: Whether the ``words`` build takes its ``pairs`` form (a row's words by address, a frame further
#: by one 64-bit addition, each channel's two taps of a row weighed by one byte permutation and
#: one 2-way dot product, the loads with the L2 prefetch hint of kernels.strip_u8.L2_FETCH: the
#: same bytes, 155 SASS instructions against 200 for an interior pixel's 4 frames, sm_90). H100,
#: session 23, 10 launches a sample: 4K RGB u8 40,240-40,314 -> 44,654-44,659 frames/s (75.5 % of
#: the copy), 1080p 161,049-161,193 -> 178,452-178,654 (bench/h100_s23_run8_diag_pairs.log; the
#: form with plain loads alone: 40,294-40,388, so the hint is most of it); not on the CPU device,
#: where the words build is off
PAIRS_DEFAULT = {"cuda": True, "cpu": False}
#: Whether the uint8 RGB strip kernel with several frames a thread stores a warp's run of each
#: frame through shared memory as aligned words (``stage``: each 32-byte sector of the output
#: reaches the L2 once and whole instead of in three partial writes), where the output's pointer
#: and strides are multiples of 4 and a block has at most ``STAGE_WARPS`` warps. Off: on an H100
#: (session 23, 10 launches a sample) it took 4K RGB from 40,294-40,388 to 41,175-41,332 frames/s
#: with the pairs form's plain loads (L2 throughput 84 -> 63 % in Nsight Compute), but once those
#: loads carry the L2 prefetch hint (kernels.strip_u8.L2_FETCH) the pairs form alone is faster:
#: 44,654-44,659 against 43,957-43,982 with the stage (bench/h100_s23_run8_diag_pairs.log); and
#: the CPU device has no shared memory (there the build stores its bytes in place)
STAGE_DEFAULT = {"cuda": False, "cpu": False}
#: Whether the ``pairs`` form is built with the input's row stride as a constant (``row_const``:
#: the lower row's words loaded at constant offsets from the upper row's address, 2 SASS
#: instructions a pixel-frame fewer of about 40; launches on rows of another stride take the
#: build without it). Off: not yet timed on a GPU (session 23 had no device time left for it)
ROW_CONST_DEFAULT = {"cuda": False, "cpu": False}
#: Output rows a band of the uint8 strip kernel (``band``, a power of two): a block's warps take
#: the same 128 pixels of ``band`` consecutive rows instead of neighbouring pieces of one row, so
#: the input rows that neighbouring output rows share are read into one SM's L1 once. 8 on a GPU
#: (H100, session 20, 10 launches a sample: 4K RGB 39,047 -> 40,274 frames/s, YUV 4:2:0
#: 54,036 -> 57,339; L2 throughput 83 -> 77 %); 1 on the CPU device, one thread at a time
BAND_DEFAULT = {"cuda": 8, "cpu": 1}
#: Whether uint8 planes of 1, 2 or 4 channels (grey images, the planes of I420 and NV12 video,
#: RGBA) take the strip kernel's ``quad`` build (4 consecutive output bytes a thread, their input
#: rows read as aligned words once for them, the output stored as one word); strips of whole
#: 4-byte units only
#: (H100, session 21, 16-frame batches, 10 launches a sample: 4K luma 89,362 -> 119,607 frames/s at
#: 8 frames a thread, YUV 4:2:0 I420 57,057 -> 75,882, NV12 57,786 -> 79,388, RGBA 23,567 ->
#: 38,087 at 4; bench/h100_s21_run1_diag_quad.log); not on the CPU device (2-core VM: 384x216
#: luma 3,181 -> 2,543 frames/s), where the byte loads cost no more than the word picking
QUAD_DEFAULT = {"cuda": True, "cpu": False}
#: Frames a thread of the quad build (where :data:`QUAD_DEFAULT` picks it and no frames are
#: given; at most the batch's), for 1 and 2 channels (planes below, at or above
#: :data:`QUAD_LARGE_PLANE` pixels) and for 4: on a GPU 8 / 16 and 4 (H100, session 21, 16-frame
#: batches: 4K luma 96,223 frames/s at 4, 119,607-120,307 at 8, 121,677-122,006 at 16; the
#: 1920x1080 chroma planes of 4K YUV 0.045 / 0.046 ms (I420) and 0.075 / 0.078 ms (NV12) a batch
#: at 8 / 16: fewer threads, so fewer waves to hide a launch's tail; 4K RGBA, batch 8: 37,827-38,087
#: at 4, 36,476-36,695 at 8)
QUAD_FRAMES_DEFAULT = {"cuda": ((8, 16), 4), "cpu": ((8, 8), 8)}
QUAD_LARGE_PLANE = 3840 * 2160
#: Buffer pairs whose recorded launches a Corrector keeps (:meth:`Corrector.launch`).
LAUNCH_CACHE = 16
#: Whether a :class:`Yuv420Corrector` runs its chroma launch on a second stream beside the luma
#: launch (forked from and joined back into the caller's stream), so that the chroma blocks fill
#: the SMs the luma launch's last wave leaves idle and no launch waits for the other to drain: on a
#: GPU (H100, session 22, 4K batches of 16: I420 79,099 -> 81,777 frames/s, NV12 80,271 -> 83,022;
#: bench/h100_s22_run3_correct_yuv.log); not on the CPU device, which has no streams
OVERLAP_DEFAULT = {"cuda": True, "cpu": False}


def quad_frames_default(kind: str, shape) -> int:
    """The quad build's frames a thread for batches of ``shape`` (N, H, W, C) on a ``kind``
    ("cuda" or "cpu") device: :data:`QUAD_FRAMES_DEFAULT`."""
    (small, large), four = QUAD_FRAMES_DEFAULT[kind]
    if int(shape[3]) == 4:
        return four
    return large if int(shape[1]) * int(shape[2]) >= QUAD_LARGE_PLANE else small


def _wp():
    import warp as wp

    if hasattr(wp, "LOG_WARNING"):  # Warp >= 1.19: log levels
        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    else:
        wp.config.quiet = True
    wp.init()
    return wp


def resolve_device(device=None):
    """A Warp device: ``None`` means CUDA when present, else the CPU."""
    wp = _wp()
    if device is None:
        return wp.get_device("cuda" if wp.is_cuda_available() else "cpu")
    try:
        return wp.get_device(device)
    except (RuntimeError, ValueError, TypeError) as exc:
        raise ValueError(f"device {device!r} is not available: {exc}") from None


def _dtypes():
    wp = _wp()
    return {np.dtype(np.uint8): (wp.uint8, 255.0), np.dtype(np.uint16): (wp.uint16, 65535.0),
            np.dtype(np.float32): (wp.float32, 0.0), np.dtype(np.float16): (wp.float16, 0.0)}


def kernel_rows(calibrations, geometry: OutputGeometry, sub=1, off=(0.0, 0.0)) -> np.ndarray:
    """Folded coefficient rows (M, 24) float32 for :func:`kernels.remap.map_position`.

    Folds, in float64, the output geometry (output pixel -> ideal point), the plane subsampling
    (plane pixel x -> luma pixel ``x * sub + off``, and back) and each model's planar part into
    ``u = alpha.X + beta.X / gamma.X`` relative to the distortion centre (X = (xo, yo, 1)).

    Args:
        calibrations: M calibrations.
        geometry: the output geometry.
        sub, off: plane subsampling factor and chroma siting offset in luma pixels.
    """
    s = geometry.scale
    ox, oy = geometry.origin
    # plane pixel -> ideal point
    t = np.array([[sub * s, 0.0, off[0] * s + ox], [0.0, sub * s, off[1] * s + oy], [0.0, 0.0, 1.0]])
    rows = []
    for cal in calibrations:
        full = cal.model.expand(cal.params)
        k, xc, yc, k2, k3, p1, p2 = full[0], full[1], full[2], full[K2], full[K3], full[P1], full[P2]
        a1, a2, a3, b1, b2, b3, c1, c2 = full[3:11]
        gamma = np.array([c1, c2, 1.0]) @ t
        if cal.model.family == "projective":
            h = np.array([[1.0 + a1, a2, a3], [b1, 1.0 + b2, b3]]) @ t
            alpha_u = alpha_v = np.zeros(3)
            beta_u = h[0] - xc * gamma
            beta_v = h[1] - yc * gamma
        else:  # paper: p = x + (A x + t) / D
            alpha_u = t[0] - np.array([0.0, 0.0, xc])
            alpha_v = t[1] - np.array([0.0, 0.0, yc])
            beta_u = np.array([a1, a2, a3]) @ t
            beta_v = np.array([b1, b2, b3]) @ t
        fold = lens_fold(full)  # u is in luma pixels from the centre, like the model's radius
        rows.append(np.concatenate([alpha_u, beta_u, alpha_v, beta_v, gamma,
                                    [k, (xc - off[0]) / sub, (yc - off[1]) / sub, k2, 1.0 / sub, k3,
                                     fold * fold, p1, p2]]))  # (inf where it never folds)
    return np.asarray(rows, dtype=np.float32)


def reaches_no_image(rows, size) -> bool:
    """Does any output pixel of a plane of ``size`` (width, height) under these kernel ``rows``
    ((M, 24), :func:`kernel_rows`) reach where the model has no image (the horizon, or within 10 %
    of the lens fold's radius, :func:`~compcal_gpu.inverse.lens_fold`)? Sampled in float64 on a 65 x 65 grid with the corners (where a
    projective row's denominator, linear, and radius, convex, take their extremes)."""
    w, h = (int(v) for v in size)
    gx, gy = np.meshgrid(np.linspace(0.0, w - 1.0, 65), np.linspace(0.0, h - 1.0, 65))
    x = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
    for r in np.asarray(rows, dtype=np.float64):
        den = r[12:15] @ x
        if np.any(den <= 0):
            return True
        u = r[0:3] @ x + (r[3:6] @ x) / den
        v = r[6:9] @ x + (r[9:12] @ x) / den
        if np.any(u * u + v * v >= 0.81 * r[21]):
            return True
    return False


_CHOICES = {"interp": INTERPS, "border": BORDERS, "what": WHATS, "mode": MODES}


def check_options(**values) -> None:
    """Validate the correction options given (``interp``, ``border``, ``what``, ``mode`` against
    their choices, ``fill`` finite): the one check behind :class:`Corrector`, ``BatchOptions`` and
    ``VideoOptions``. Raises ``ValueError`` naming the option and the value."""
    for name, value in values.items():
        if name == "fill":
            if not np.isfinite(float(value)):
                raise ValueError(f"fill must be finite, got {value!r}")
        elif value not in _CHOICES[name]:
            raise ValueError(f"{name} must be one of {_CHOICES[name]}, got {value!r}")


@dataclass
class Corrector:
    """A prepared correction for batches of one shape and dtype.

    Args:
        calibration: a :class:`Calibration`, or a list of N (one per frame).
        input_shape: (N, H, W, C) of the batches to come.
        dtype: numpy dtype of the frames (uint8, uint16, float32, float16).
        device: Warp device or name; None for CUDA when present, else CPU.
        interp: ``"bilinear"`` (the paper's area weights) or ``"bicubic"`` (Catmull-Rom).
        border: ``"constant"`` (``fill``), ``"replicate"`` or ``"reflect"`` (reflect-101).
        fill: the constant border value, in the dtype's units.
        what: ``"all"`` (the paper's full rectification) or ``"lens"`` (remove only the radial part).
        output_size, mode, scale, origin: see :mod:`compcal_gpu.geometry`.
        vectorize: use the uint8 bilinear fast path (:mod:`kernels.strip_u8`) where it applies
            (an integer ``fill``, inputs up to 2^16 pixels a side): the same weights in fixed
            point, several pixels a thread.
        strip: pixels a thread of that kernel (tuning; None: :data:`STRIP_DEFAULT` of the device).
        frames_per_thread: frames a thread of either kernel samples at each of its positions, for
            rows shared by the batch (the map, taps and weights evaluated once for that many
            frames; tuning; None: :data:`FRAMES_DEFAULT` of the device; per-frame rows take 1).
        block_dim: CUDA threads per block (GPU tuning; None: 128 for the strip kernel, which
            measured fastest on an H200, and 256 for the others).
    """

    calibration: object
    input_shape: tuple
    dtype: object = np.uint8
    device: object = None
    interp: str = "bilinear"
    border: str = "constant"
    fill: float = 0.0
    what: str = "all"
    output_size: tuple | None = None
    mode: str = "same"
    scale: float | None = None
    origin: tuple | None = None
    vectorize: bool = True
    strip: int | None = None
    block_dim: int | None = None
    frames_per_thread: int | None = None
    #: fixed-point bits of the strip kernel's input plane, None where the fast path does not apply
    #: (set in __post_init__; set_rows re-picks the strip kernel when it is not None)
    fast_frac: int | None = field(default=None, init=False, repr=False)
    #: the strip kernel's word loads and word stores as built (:meth:`configure`; False without it)
    fast_words: bool = field(default=False, init=False, repr=False)
    fast_wstore: bool = field(default=False, init=False, repr=False)
    fast_quad: bool = field(default=False, init=False, repr=False)
    fast_pairs: bool = field(default=False, init=False, repr=False)
    fast_stage: bool = field(default=False, init=False, repr=False)
    fast_row_const: bool = field(default=False, init=False, repr=False)

    def __post_init__(self):
        _wp()
        check_options(interp=self.interp, border=self.border, what=self.what, mode=self.mode, fill=self.fill)
        shape = tuple(int(v) for v in self.input_shape)
        if len(shape) != 4 or min(shape) < 1 or shape[3] > 4:
            raise ValueError(f"input_shape must be (N, H, W, C) with C in 1..4, got {self.input_shape!r}")
        self.input_shape = shape
        dt = np.dtype(self.dtype)
        table = _dtypes()
        if dt not in table:
            raise ValueError(f"dtype must be one of uint8, uint16, float32, float16, got {dt}")
        self.wp_dtype, self.max_val = table[dt]
        self.np_dtype = dt
        cals = self.calibration if isinstance(self.calibration, (list, tuple)) else [self.calibration]
        for c in cals:
            if not isinstance(c, Calibration):
                raise ValueError(f"calibration must be a Calibration (or a list of them), got {type(c).__name__}")
        n, h, w, ch = shape
        if len(cals) not in (1, n):
            raise ValueError(f"{len(cals)} calibrations for a batch of {n} frames (give 1 or {n})")
        if self.what == "lens":
            cals = [c.lens_only() for c in cals]
        self.calibrations = cals
        self.geometry = output_geometry(cals[0].model, cals[0].params, (w, h), self.output_size, self.mode,
                                        self.scale, self.origin)
        rows = kernel_rows(cals, self.geometry)
        self.device = resolve_device(self.device)
        self.per_frame = 1 if len(cals) > 1 else 0
        self.set_rows(rows)
        wo, ho = self.geometry.size
        self.output_shape = (n, ho, wo, ch)
        # the uint8 bilinear fast path
        self.fast = None
        frac = kernels_module("strip_u8").frac_bits(w, h)
        if (self.vectorize and self.np_dtype == np.uint8 and self.interp == "bilinear" and frac is not None
                and float(self.fill).is_integer()):
            self.fast_frac = frac
            self.fast_fill = int(min(max(float(self.fill), 0.0), 255.0))
            self.block_dim = self.block_dim or 128
        self.block_dim = int(self.block_dim or 256)
        self.configure(self.strip, self.frames_per_thread)

    def configure(self, strip: int | None = None, frames_per_thread: int | None = None, words: bool | None = None,
                  wstore: bool = False, band: int | None = None, quad: bool | None = None,
                  pairs: bool | None = None, stage: bool | None = None, row_const: bool | None = None):
        """Rebuild the kernels for ``strip`` pixels and ``frames_per_thread`` frames a thread (None:
        the device's :data:`STRIP_DEFAULT` / :data:`FRAMES_DEFAULT`) and, for the uint8 strip
        kernel on RGB, the ``words`` build (an interior pixel's taps of a row from aligned 32-bit
        words; None: :data:`WORDS_DEFAULT` where it applies) and the ``wstore`` build (a warp's
        pixels stored as aligned 32-bit words); a launch whose strides (or output pointer) are no
        multiples of 4 takes the byte loads (stores), and ``band`` output rows a band of the strip
        kernel (a power of two; None: :data:`BAND_DEFAULT`), and for 1, 2 or 4 channels the ``quad``
        build (None: :data:`QUAD_DEFAULT` where the strip is whole 4-byte units; strides or an output pointer no
        multiples of 4 take the plain build), and the words build's ``pairs`` form (None:
        :data:`PAIRS_DEFAULT` where the words build is on) and the ``stage`` build (None:
        :data:`STAGE_DEFAULT` where it applies: RGB, several frames a thread, no word stores, at most
        ``STAGE_WARPS`` warps a block) and ``row_const`` (None: :data:`ROW_CONST_DEFAULT` where the
        pairs form is on). What :meth:`tune` sets (but pairs, stage and row_const, which keep
        their defaults there); the output bytes are the same
        for every choice but the strip and the quad build (which evaluate the map incrementally at
        other pixels: within one code value)."""
        self._forget_launches()
        kind = "cuda" if self.device.is_cuda else "cpu"
        strip = STRIP_DEFAULT[kind] if strip is None else strip
        if words is None:
            words = WORDS_DEFAULT[kind] and self.word_builds_apply
        band = BAND_DEFAULT[kind] if band is None else band
        if pairs is None:
            pairs = PAIRS_DEFAULT[kind] and bool(words)
        if pairs and not words:
            raise ValueError("pairs is a form of the words build: it needs words=True")
        if row_const is None:
            row_const = ROW_CONST_DEFAULT[kind] and bool(pairs)
        if row_const and not pairs:
            raise ValueError("row_const is an option of the pairs form: it needs pairs=True")
        if quad is None:
            quad = QUAD_DEFAULT[kind] and self.quad_takes(strip)
        frames = frames_per_thread
        if frames is None:
            frames = quad_frames_default(kind, self.input_shape) if quad else FRAMES_DEFAULT[kind]
        for name, value in (("strip", strip), ("frames_per_thread", frames), ("band", band)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer of at least 1, got {value!r}")
        if band & (band - 1):
            raise ValueError(f"band must be a power of two, got {band!r}")
        for name, value in (("words", words), ("wstore", wstore)):
            if value and not self.word_builds_apply:
                raise ValueError(f"{name} applies to the uint8 bilinear strip kernel on 3 channels only")
        if quad and not self.quad_takes(strip):
            raise ValueError(f"quad applies to the uint8 bilinear strip kernel on 1, 2 or 4 channels with a strip "
                             f"of whole 4-byte units only, got {self.input_shape[3]} channels, strip {strip!r}")
        self.strip, self.frames_per_thread, self.band = int(strip), int(frames), int(band)
        n, ch = self.input_shape[0], self.input_shape[3]
        # frames a thread of either kernel: never more than the batch has, 1 for per-frame rows
        self.kernel_frames = 1 if self.per_frame else min(self.frames_per_thread, n)
        strip_u8 = kernels_module("strip_u8")
        stage_fits = (self.word_builds_apply and self.kernel_frames > 1 and not wstore
                      and self.block_dim <= strip_u8.STAGE_WARPS * strip_u8.LANES)
        if stage is None:
            stage = STAGE_DEFAULT[kind] and stage_fits
        if stage and not stage_fits:
            raise ValueError(f"stage applies to the uint8 bilinear strip kernel on 3 channels with several frames a "
                             f"thread, no word stores and at most {strip_u8.STAGE_WARPS} warps a "
                             f"block, got {ch} channels, {self.kernel_frames} frames a thread, wstore={wstore!r}, "
                             f"block_dim={self.block_dim}")
        self.kernel = kernels_module("remap").get_kernel(self.wp_dtype, ch, self.interp, self.border,
                                                         self.kernel_frames)
        if self.fast_frac is not None:
            self._pick_fast(words=words, wstore=wstore, quad=bool(quad), pairs=bool(pairs), stage=bool(stage),
                            row_const=bool(row_const))

    @property
    def quad_build_applies(self) -> bool:
        """Whether the ``quad`` build applies: the uint8 strip kernel on 1, 2 or 4 channels."""
        return self.fast_frac is not None and self.input_shape[3] in (1, 2, 4)

    def quad_takes(self, strip) -> bool:
        """Whether the ``quad`` build can be built at this ``strip``: it applies, and the strip is
        whole 4-byte units (4 // channels pixels)."""
        return (self.quad_build_applies and isinstance(strip, (int, np.integer)) and not isinstance(strip, bool)
                and strip % (4 // self.input_shape[3]) == 0)

    @property
    def word_builds_apply(self) -> bool:
        """Whether the ``words`` and ``wstore`` builds apply: the uint8 strip kernel on RGB."""
        return self.fast_frac is not None and self.input_shape[3] == 3

    def set_rows(self, rows: np.ndarray):
        """Use these kernel coefficient rows ((1 or N, 24), see :func:`kernel_rows`) from now on."""
        wp = _wp()
        self._forget_launches()
        self.rows = np.asarray(rows, dtype=np.float32)
        self.coef = wp.array(self.rows, dtype=wp.float32, device=self.device)
        if self.device.is_cuda:  # uploaded on the device's current stream; launches may name another
            wp.synchronize_stream(wp.get_stream(self.device))
        self.coef_row0 = kernels_module("remap").coef_struct(self.rows[0])
        if self.fast_frac is not None:
            self._pick_fast(words=self.fast_words, wstore=self.fast_wstore, quad=self.fast_quad,
                            pairs=self.fast_pairs, stage=self.fast_stage, row_const=self.fast_row_const)

    def _pick_fast(self, guard: bool | None = None, hoist: bool = False, words: bool | None = None,
                   wstore: bool | None = None, quad: bool | None = None, pairs: bool | None = None,
                   stage: bool | None = None, row_const: bool | None = None):
        """The strip kernel for the current rows: without the alpha, radial, k2/k3 or p1/p2 terms
        where every row's are zero. ``guard`` (None: where :func:`reaches_no_image`), ``hoist``,
        ``words``, ``wstore``, ``quad``, ``pairs``, ``stage`` and ``row_const`` (None: as built so far) force those build options (benchmark and
        test variants)."""
        self._forget_launches()
        strip_u8, rm = kernels_module("strip_u8"), kernels_module("remap")
        _, h, w, ch = self.input_shape
        wo = self.geometry.size[0]
        alpha = bool(np.any(self.rows[:, list(rm.COLS_ALPHA)] != 0))
        extended = bool(np.any(self.rows[:, [rm.COL_K2, rm.COL_K3]] != 0))
        tangential = bool(np.any(self.rows[:, [rm.COL_P1, rm.COL_P2]] != 0))
        radial = extended or tangential or bool(np.any(self.rows[:, rm.COL_K] != 0))
        lanes, strip, frac = strip_u8.LANES, int(self.strip), self.fast_frac
        guard = reaches_no_image(self.rows, self.geometry.size) if guard is None else bool(guard)
        frames = self.kernel_frames
        band = self.band
        build = functools.partial(strip_u8.get_kernel_strip, ch, self.border, frac, alpha, strip, bool(self.per_frame),
                                  radial, extended, guard, bool(hoist), tangential, frames, band=band)
        self.fast_words = bool(self.fast_words if words is None else words)
        self.fast_wstore = bool(self.fast_wstore if wstore is None else wstore)
        self.fast_quad = bool(self.fast_quad if quad is None else quad)
        self.fast_pairs = bool(self.fast_pairs if pairs is None else pairs) and self.fast_words
        self.fast_stage = bool(self.fast_stage if stage is None else stage)
        row_bytes = w * ch  # the row stride of a contiguous batch, which row_const builds in
        # (rows that are no multiples of 4 bytes never take the words build: nothing to build in)
        self.fast_row_const = (bool(self.fast_row_const if row_const is None else row_const) and self.fast_pairs
                               and row_bytes % 4 == 0)
        # a launch whose frames are whole groups takes the build without a test a frame (with one
        # frame a thread there is none to leave out: one build); strides the words, wstore or quad
        # build cannot take get the byte loads or stores
        self.fast_build = lambda whole, words_=self.fast_words, wstore_=self.fast_wstore, quad_=self.fast_quad, \
            planes=1, pairs_=self.fast_pairs, stage=self.fast_stage, row_=self.fast_row_const: build(
                whole=whole and frames > 1, words=words_, wstore=wstore_, quad=quad_, planes=planes,
                pairs=pairs_ and words_, stage=stage, row_bytes=row_bytes if row_ and pairs_ and words_ else 0)
        self.fast = self.fast_build(self.input_shape[0] % frames == 0)
        self.fast_width = lanes * -(-wo // (lanes * strip))
        self.fast_axes = functools.lru_cache(maxsize=64)(
            lambda rows_, n_, pitch=0: strip_u8.make_axes(self.fast_width, rows_, w, h, frac, n_, band, (pitch, pitch)))

    def tune(self, frames=None, reps: int = 10, choices=None, cache=True):
        """Time the candidate builds on this device and keep the fastest (remembered in a cache
        file for the next process); returns a :class:`compcal_gpu.tune.TuneResult`. See
        :func:`compcal_gpu.tune.tune_corrector` for the arguments."""
        from .tune import tune_corrector

        return tune_corrector(self, frames, reps, choices, cache)

    def empty_output(self):
        wp = _wp()
        return wp.empty(self.output_shape, dtype=self.wp_dtype, device=self.device)

    def launch(self, src, dst, stream=None):
        """Launch on Warp arrays ``src`` (N, H, W, C) and ``dst`` (N, Ho, Wo, C) already on the device
        (any strides whose channels are consecutive).

        On the CPU device the rows are split over the host's cores (Warp runs one CPU launch on
        one thread; the launches release the GIL). A buffer pair's second launch records its
        launch commands (Warp's recorded launches: the arguments packed once) and later ones
        replay them, for the last :data:`LAUNCH_CACHE` pairs, so that a pipeline cycling over a
        few buffers pays the host's set-up of a launch, about 90 us on an H100 host, once a pair
        (session 20: 7 us a replayed call against 92-98 us); a pair seen once is launched
        plainly, so that one-shot buffers do not crowd out the pairs in use; a new build or new
        rows drop them."""
        self._launch_cached(src, dst, stream, 0)

    def launch_pair(self, src, dst, pitch: int, stream=None):
        """:meth:`launch` on two planes of this Corrector's shape in each frame, the second
        ``pitch`` elements after the first in both ``src`` and ``dst`` (I420's V plane after its
        U plane): with the strip kernel's quad build one launch whose map evaluations serve both
        planes (``planes`` 2), else one launch a plane. ``src`` and ``dst`` are views of the first
        planes; the memory ``pitch`` elements on must hold the second ones."""
        if isinstance(pitch, bool) or not isinstance(pitch, (int, np.integer)) or pitch < 1:
            raise ValueError(f"pitch must be a positive integer of elements, got {pitch!r}")
        self._launch_cached(src, dst, stream, int(pitch))

    def _launch_cached(self, src, dst, stream, pitch):
        """Launch through the recorded launches (see :meth:`launch`); ``pitch``: see :meth:`launch_pair`."""
        key = (src.ptr, tuple(src.shape), tuple(src.strides), dst.ptr, tuple(dst.shape), tuple(dst.strides),
               str(src.device), str(dst.device), src.dtype, dst.dtype, self.block_dim, pitch)
        cmds = self._launches.get(key)
        if cmds is None:
            if self._seen.pop(key) is None:
                self._seen.put(key, True)
                self._dispatch(src, dst, stream, pitch=pitch)
                return
            cmds = self._dispatch(src, dst, record=True, pitch=pitch)
            self._launches.put(key, cmds)
        _run_chunks([lambda c=c: c.launch(stream) for c in cmds])

    def _forget_launches(self):
        """Drop the recorded launches and the buffer pairs seen once (a new build or new rows)."""
        self._launches, self._seen = _Recent(LAUNCH_CACHE), _Recent(4 * LAUNCH_CACHE)

    def _dispatch(self, src, dst, stream=None, record=False, pitch=0):
        """This build on these buffers, one launch a row chunk: launched on ``stream``, or, with
        ``record``, the recorded launch commands returned unlaunched; ``pitch``: a second plane
        (:meth:`launch_pair`), in the same launch with the quad build, else in launches of its own."""
        wp = _wp()
        n, ho, wo, ch = dst.shape
        s_flat, sp = flat_plane(src)
        d_flat, dp = flat_plane(dst)
        fast = self.fast is not None and sp.sx == ch and dp.sx == ch
        groups = -(-n // self.kernel_frames)  # the threads' frame groups
        kernel = self.kernel
        quad = False
        if fast:
            words = self.fast_words and sp.sy % 4 == 0 and sp.sn % 4 == 0  # else the byte loads
            aligned = dp.sy % 4 == 0 and dp.sn % 4 == 0 and dst.ptr % 4 == 0
            wstore = self.fast_wstore and aligned  # else bytes
            stage = self.fast_stage and aligned  # else the runs' bytes stored in place
            row = self.fast_row_const and sp.sy == self.input_shape[2] * ch  # else the stride read at run time
            quad = self.fast_quad and aligned and sp.sy % 4 == 0 and sp.sn % 4 == 0  # else the plain build
            quad = quad and (not pitch or pitch % 4 == 0)
            kernel = (self.fast if n == self.input_shape[0] and (words, wstore, quad, stage, row) == (
                self.fast_words, self.fast_wstore, self.fast_quad, self.fast_stage, self.fast_row_const) and not pitch
                else self.fast_build(n % self.kernel_frames == 0, words, wstore, quad, 2 if pitch and quad else 1,
                                     stage=stage, row_=row))
        if pitch and not quad:  # one launch a plane
            es = np.dtype(wp.dtype_to_numpy(src.dtype)).itemsize
            cmds = []
            for k in range(2):
                views = [wp.array(ptr=a.ptr + k * pitch * es, shape=a.shape, strides=a.strides, dtype=a.dtype,
                                  device=a.device) for a in (src, dst)]
                cmds += self._dispatch(*views, stream, record) or []
            return cmds if record else None
        if pitch:  # one launch for both planes: the flat views reach over the second
            (s_flat, _), (d_flat, _) = flat_plane(src, pitch), flat_plane(dst, pitch)

        def one(r0, r1):
            if fast:
                dim = groups * (r1 - r0) * self.fast_width
                inputs = [s_flat, sp, d_flat, dp, self.coef, self.coef_row0, self.fast_fill, r0, wo,
                          self.fast_axes(r1 - r0, n, pitch)]
            else:
                dim = groups * (r1 - r0) * wo
                inputs = [s_flat, sp, d_flat, dp, self.coef, self.per_frame, float(self.fill), float(self.max_val),
                          r0, r1 - r0, wo, n]
            return wp.launch(kernel, dim=dim, inputs=inputs, device=self.device, block_dim=self.block_dim,
                             stream=None if record else stream, record_cmd=record)

        chunks = _row_chunks(ho, self.device)
        if record:
            return [one(r0, r1) for r0, r1 in chunks]
        _run_chunks([functools.partial(one, r0, r1) for r0, r1 in chunks])
        return None

    def device_batch(self, frames):
        """``frames`` (a numpy array, or a Warp array on any device) of this Corrector's input
        shape and dtype as a Warp array on its device (ValueError naming the shape otherwise)."""
        wp = _wp()
        if isinstance(frames, wp.array):
            if tuple(frames.shape) != self.input_shape or frames.dtype != self.wp_dtype:
                raise ValueError(f"frames must be {self.input_shape} {self.np_dtype}, got {tuple(frames.shape)}")
            return frames if frames.device == self.device else frames.to(self.device)
        arr = np.ascontiguousarray(frames)
        if arr.shape != self.input_shape or arr.dtype != self.np_dtype:
            raise ValueError(f"frames must be {self.input_shape} {self.np_dtype}, got {arr.shape} {arr.dtype}")
        return wp.array(arr, dtype=self.wp_dtype, device=self.device)

    def __call__(self, frames):
        """Correct a batch: a numpy array (returned as numpy) or a Warp array (returned on its device)."""
        dst = self.empty_output()
        self.launch(self.device_batch(frames), dst)
        return dst if isinstance(frames, _wp().array) else dst.numpy()


def flat_plane(a, extra: int = 0):
    """A flat 1-D view of a 4-D Warp array (N, H, W, C) and its :class:`kernels.remap.Plane`
    (``extra`` elements more at the end: a second plane's, see :meth:`Corrector.launch_pair`).

    Raises ``ValueError`` for a layout whose channels are not consecutive, or one too large for
    32-bit element offsets (split the batch)."""
    wp = _wp()
    es = np.dtype(wp.dtype_to_numpy(a.dtype)).itemsize
    n, h, w, c = a.shape
    sn, sy, sx, sc = (int(v) // es for v in a.strides)
    if sc != 1 and c > 1:
        raise ValueError(f"the channels of a pixel must be consecutive, got strides {a.strides}")
    span = 1 + (n - 1) * sn + (h - 1) * sy + (w - 1) * sx + (c - 1) + int(extra)
    if span >= 2 ** 31:
        raise ValueError(f"a batch of {span} elements is too large for one launch; split it (< 2**31)")
    plane = kernels_module("remap").Plane()
    plane.h, plane.w, plane.sn, plane.sy, plane.sx = h, w, sn, sy, sx
    return wp.array(ptr=a.ptr, dtype=a.dtype, shape=(span,), device=a.device), plane


@functools.lru_cache(maxsize=1)
def _cpu_pool():
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(max_workers=os.cpu_count() or 1, thread_name_prefix="compcal-cpu")


def _run_chunks(calls):
    """Run the zero-argument ``calls`` (a launch a row chunk): in this thread if one, else on the
    CPU pool."""
    if len(calls) == 1:
        calls[0]()
    else:
        list(_cpu_pool().map(lambda c: c(), calls))


class _Recent:
    """At most ``limit`` entries by key, the oldest put dropped first. A Corrector is shared by
    the worker threads of a device (:class:`~compcal_gpu.multi.CorrectorCache`), so each
    operation holds a lock: an eviction racing another thread's put would otherwise pop a key
    twice or iterate a dict that changes size."""

    def __init__(self, limit: int):
        self.limit, self._items, self._lock = int(limit), {}, threading.Lock()

    def get(self, key):
        with self._lock:
            return self._items.get(key)

    def pop(self, key):
        with self._lock:
            return self._items.pop(key, None)

    def put(self, key, value):
        with self._lock:
            self._items.pop(key, None)
            while len(self._items) >= self.limit:
                self._items.pop(next(iter(self._items)))
            self._items[key] = value

    def __len__(self):
        with self._lock:
            return len(self._items)

    def __iter__(self):
        with self._lock:
            return iter(list(self._items))


def _row_chunks(rows, device):
    """Row ranges for one launch each: one on a GPU, one per core on the CPU device."""
    parts = 1 if device.is_cuda or rows < 64 else min(os.cpu_count() or 1, rows // 32)
    edges = np.linspace(0, rows, parts + 1).astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _as_batch(frames):
    """(batch (N, H, W, C), restore callable) for a numpy image or batch. Big-endian arrays (FITS,
    some TIFF readers) are taken in native order; float64 (scikit-image's default) is corrected in
    the kernels' float32 and given back as float64."""
    a = np.asarray(frames)
    if not a.dtype.isnative:
        a = a.astype(a.dtype.newbyteorder("="))
    if a.dtype == np.float64:
        batch, restore = _as_batch(a.astype(np.float32))
        return batch, lambda o: restore(o).astype(np.float64)
    if a.ndim == 2:
        return a[None, :, :, None], lambda o: o[0, :, :, 0]
    if a.ndim == 3:
        if a.shape[2] > 4:
            raise ValueError(f"a 3-D array is one (H, W, C) image with C <= 4, got shape {a.shape}; "
                             "give a grey batch as (N, H, W, 1)")
        return a[None], lambda o: o[0]
    if a.ndim == 4:
        return a, lambda o: o
    raise ValueError(f"frames must be (H, W), (H, W, C) or (N, H, W, C), got shape {a.shape}")


def correct(frames, calibration, device=None, **options):
    """Correct an image or a batch of frames.

    Args:
        frames: (H, W), (H, W, C) or (N, H, W, C) numpy array (uint8, uint16, float32 or float16,
            in either byte order; float64 goes through float32; C in 1..4), or a Warp array
            (N, H, W, C) already on a device. Any size: the model's
            pixel coordinates are used as they are, so frames of another size than the
            calibration's (``calibration.size``) are not rejected here (``compcal correct`` and
            ``compcal video`` refuse such files, and crops or tiles are the caller's to offset).
        calibration: a :class:`Calibration`, or a list of N for per-frame coefficients.
        device: Warp device or name; None: the Warp array's own device, else CUDA when present,
            else CPU.
        **options: ``interp``, ``border``, ``fill``, ``what``, ``output_size``, ``mode``,
            ``scale``, ``origin`` (see :class:`Corrector`).

    Returns:
        The corrected frames, same batch layout and dtype (size per the output geometry): numpy
        for numpy input, a Warp array on the device for Warp input.
    """
    wp = _wp()
    if isinstance(frames, wp.array):
        if frames.ndim != 4:
            raise ValueError(f"a Warp array must be (N, H, W, C), got shape {frames.shape}")
        dt = np.dtype(wp.dtype_to_numpy(frames.dtype))
        corr = Corrector(calibration, tuple(frames.shape), dt, device or frames.device, **options)
        return corr(frames)
    batch, restore = _as_batch(frames)
    corr = Corrector(calibration, batch.shape, batch.dtype, device, **options)
    return restore(corr(batch))


#: Chroma siting of 4:2:0 as (x, y) offsets of chroma sample (0, 0) in luma pixels.
SITINGS = {"left": (0.0, 0.5), "center": (0.5, 0.5), "topleft": (0.0, 0.0)}
LAYOUTS = ("i420", "nv12")


class Yuv420Corrector:
    """Correct planar YUV 4:2:0 frames without an RGB round trip; each plane is sampled at its own
    sites (chroma at the siting's positions, mapped through the same distortion).

    Frames are packed as FFmpeg lays them out, (N, H * 3 / 2, W): the Y plane, then for ``"i420"``
    the U and V planes (each (H/2, W/2)), for ``"nv12"`` one interleaved UV plane (H/2, W/2, 2).

    Args:
        calibration: a :class:`Calibration` or a list of N.
        n, height, width: batch size and luma size (both even).
        layout: ``"i420"`` or ``"nv12"``.
        dtype: uint8, or uint16 for 9..16-bit video (``bit_depth`` sets the clamp).
        siting: ``"left"`` (MPEG-2, H.264, HEVC default), ``"center"`` (JPEG, MPEG-1) or ``"topleft"``.
        full_range: the constant border is black in full range (Y = 0) instead of limited (Y = 16).
        device, interp, border, what, scale, origin, frames_per_thread: as for :class:`Corrector`
            (the output has the input's size; every plane takes the frames a thread).
        overlap: run the chroma launch on a stream of its own beside the luma launch (CUDA
            devices only; None: :data:`OVERLAP_DEFAULT`).
    """

    def __init__(self, calibration, n, height, width, layout="i420", dtype=np.uint8, bit_depth=None, device=None,
                 interp="bilinear", border="constant", siting="left", full_range=False, what="all",
                 scale=None, origin=None, frames_per_thread=None, overlap=None):
        _wp()
        if overlap is not None and not isinstance(overlap, (bool, np.bool_)):
            raise ValueError(f"overlap must be True, False or None, got {overlap!r}")
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        if siting not in SITINGS:
            raise ValueError(f"siting must be one of {sorted(SITINGS)}, got {siting!r}")
        if height % 2 or width % 2 or height < 2 or width < 2:
            raise ValueError(f"4:2:0 frames need an even width and height, got {width}x{height}")
        dt = np.dtype(dtype)
        if dt not in (np.dtype(np.uint8), np.dtype(np.uint16)):
            raise ValueError(f"dtype must be uint8 or uint16 for YUV, got {dt}")
        bits = bit_depth or (8 if dt == np.uint8 else 16)
        if not (8 <= bits <= dt.itemsize * 8):
            raise ValueError(f"bit_depth must be 8..{dt.itemsize * 8} for {dt}, got {bit_depth!r}")
        black = 0.0 if full_range else float(16 << (bits - 8))
        mid = float(128 << (bits - 8))
        self.luma = Corrector(calibration, (n, height, width, 1), dt, device, interp, border, black, what,
                              None, "same", scale, origin, frames_per_thread=frames_per_thread)
        self.luma.max_val = float((1 << bits) - 1)
        self.device = self.luma.device
        self.layout, self.n, self.height, self.width, self.np_dtype = layout, n, height, width, dt
        off = SITINGS[siting]
        # the chroma planes: the same kernels with rows folded for their own sample sites
        self.chroma = Corrector(self.luma.calibrations, (n, height // 2, width // 2, 1 if layout == "i420" else 2),
                                dt, self.device, interp, border, mid, "all", None, "same", 1.0, (0.0, 0.0),
                                frames_per_thread=frames_per_thread)
        self.chroma.set_rows(kernel_rows(self.luma.calibrations, self.luma.geometry, sub=2, off=off))
        self.chroma.max_val = self.luma.max_val
        self.shape = (n, height * 3 // 2, width)
        self._plane_views = _Recent(2 * LAUNCH_CACHE)
        kind = "cuda" if self.device.is_cuda else "cpu"
        if overlap and not self.device.is_cuda:
            raise ValueError(f"overlap needs a CUDA device (streams), got device {self.device}")
        self.overlap = OVERLAP_DEFAULT[kind] if overlap is None else bool(overlap)
        self._sides = {}  # the caller's stream handle -> (side stream, fork event, join event)

    def tune(self, reps: int = 10, choices=None, cache=True):
        """Tune both planes' kernels (:meth:`Corrector.tune`, each plane on a batch of its own
        shape); returns the (luma, chroma) :class:`compcal_gpu.tune.TuneResult`."""
        return (self.luma.tune(reps=reps, choices=choices, cache=cache),
                self.chroma.tune(reps=reps, choices=choices, cache=cache))

    def _views(self, buf):
        key = (buf.ptr, tuple(buf.shape), tuple(buf.strides), str(buf.device), buf.dtype)
        views = self._plane_views.get(key)
        if views is None:
            views = self.planes(buf)
            self._plane_views.put(key, views)
        return views

    def planes(self, buf):
        """Warp views (Y, [U, V] or [UV]) of a packed (N, H*3/2, W) Warp array."""
        wp = _wp()
        n, h, w = self.n, self.height, self.width
        es = np.dtype(self.np_dtype).itemsize
        frame = buf.strides[0]
        mk = functools.partial(wp.array, dtype=buf.dtype, device=buf.device)
        y = mk(ptr=buf.ptr, shape=(n, h, w, 1), strides=(frame, w * es, es, es))
        ch, cw = h // 2, w // 2
        if self.layout == "i420":
            u = mk(ptr=buf.ptr + h * w * es, shape=(n, ch, cw, 1), strides=(frame, cw * es, es, es))
            v = mk(ptr=buf.ptr + (h * w + ch * cw) * es, shape=(n, ch, cw, 1), strides=(frame, cw * es, es, es))
            return y, [u, v]
        uv = mk(ptr=buf.ptr + h * w * es, shape=(n, ch, cw, 2), strides=(frame, w * es, 2 * es, es))
        return y, [uv]

    def launch(self, src, dst, stream=None):
        """Correct packed Warp arrays ``src`` -> ``dst`` (both (N, H*3/2, W), contiguous, on the device).
        The plane views of the last :data:`LAUNCH_CACHE` buffers are kept (with the planes'
        recorded launches, :meth:`Corrector.launch`). With ``overlap`` the chroma launch runs on a
        stream of its own, forked from ``stream`` (else the device's current stream) before the
        luma launch and joined back into it after, so the work is ordered on ``stream`` as without."""
        ys, cs = self._views(src)
        yd, cd = self._views(dst)
        main = side = None
        if self.overlap:  # fork: the chroma stream waits for the caller's stream
            main = stream if stream is not None else _wp().get_stream(self.device)
            side, fork, join = self._side(main)
            side.wait_event(main.record_event(fork))
        self.luma.launch(ys, yd, stream=stream)
        cstream = side if side is not None else stream
        if self.layout == "i420":  # U and V: one launch where the quad build serves both
            self.chroma.launch_pair(cs[0], cd[0], (self.height // 2) * (self.width // 2), stream=cstream)
        else:
            self.chroma.launch(cs[0], cd[0], stream=cstream)
        if side is not None:  # join: the caller's stream waits for the chroma launch
            main.wait_event(side.record_event(join))

    def _side(self, main):
        """The chroma stream and the fork and join events that serve the caller's stream ``main``
        (one set a caller's stream, so that threads on streams of their own never share an event)."""
        wp = _wp()
        key = main.cuda_stream
        got = self._sides.get(key)
        if got is None:
            got = self._sides.setdefault(key, (wp.Stream(self.device), wp.Event(self.device), wp.Event(self.device)))
        return got

    def __call__(self, frames):
        """Correct a packed numpy batch (N, H*3/2, W); returns numpy of the same shape and dtype."""
        wp = _wp()
        arr = np.ascontiguousarray(frames)
        if arr.shape != self.shape or arr.dtype != self.np_dtype:
            raise ValueError(f"frames must be {self.shape} {self.np_dtype}, got {arr.shape} {arr.dtype}")
        src = wp.array(arr, dtype=self.luma.wp_dtype, device=self.device)
        dst = wp.empty(self.shape, dtype=self.luma.wp_dtype, device=self.device)
        self.launch(src, dst)
        return dst.numpy()


def correct_yuv420(frames, calibration, layout="i420", device=None, **options):
    """Correct packed YUV 4:2:0 frames (N, H*3/2, W) or one frame (H*3/2, W); see :class:`Yuv420Corrector`."""
    a = np.asarray(frames)
    single = a.ndim == 2
    if single:
        a = a[None]
    if a.ndim != 3 or a.shape[1] % 3:
        raise ValueError(f"4:2:0 frames must be (N, H*3/2, W) or (H*3/2, W), got shape {np.shape(frames)}")
    h = a.shape[1] * 2 // 3
    corr = Yuv420Corrector(calibration, a.shape[0], h, a.shape[2], layout, a.dtype, device=device, **options)
    out = corr(a)
    return out[0] if single else out

"""Correct video files: PyAV (FFmpeg's libraries) decodes and encodes, the Warp kernels correct
batches of frames in between, and decoding, correction and encoding run in three threads.

4:2:0 input (yuv420p, yuvj420p, nv12, yuv420p10le) goes through the kernels as planes, with no
RGB round trip; other pixel formats go through RGB (rgb24, or rgb48 above 8 bits; RGBA, its
alpha resampled with the colour, for formats with alpha) and back to the input's format when the
encoder takes it, else the nearest it takes (:func:`_output_format`). The encoder is the input
codec's (:func:`_encoder_name`: libx264 for H.264, prores_ks for ProRes, FFmpeg's PNG encoder for
PNG-in-MOV, ...), so a lossless or intra-frame master stays one. Frame rate, time stamps, colour range, matrix,
primaries and transfer tags and the display rotation are kept; audio, subtitle and data streams
are copied packet for packet. The output is written under a temporary name and renamed at the
end; a truncated or corrupt input ends with an error and (unless ``strict``) a valid output of
the frames done.

Decoding: with ``decoder="gpu"`` 8-bit 4:2:0 input is decoded by the card's video decoder
(NVDEC, through FFmpeg's CUDA hwaccel: the same frames bit for bit, with their time stamps and
side data) and arrives as NV12 planes, which leaves the host's cores to the encoder; where the
hwaccel cannot open, FFmpeg's software decoder takes over. ``"auto"`` is the CPU decoder for now
(:data:`AUTO_GPU_DECODE`: NVDEC measured slower in the whole pipeline).
"""
from __future__ import annotations

import collections
import os
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ._io import check_input_file, partial_path, publish
from .calibration import Calibration
from .multi import BuiltOnce, DevicePool, fast_switching
from .progress import Progress

__all__ = ["VideoError", "VideoOptions", "VideoSummary", "correct_video", "probe_frames", "ENCODERS"]

#: Encoder for each input codec when ``codec`` is not given.
ENCODERS = {"h264": "libx264", "hevc": "libx265", "vp9": "libvpx-vp9", "av1": "libsvtav1", "mpeg4": "mpeg4",
            "ffv1": "ffv1", "prores": "prores_ks"}
#: Planar 4:2:0 pixel formats -> (layout, dtype, bits).
YUV420 = {"yuv420p": ("i420", np.uint8, 8), "yuvj420p": ("i420", np.uint8, 8), "nv12": ("nv12", np.uint8, 8),
          "yuv420p10le": ("i420", np.uint16, 10)}
_X26X = ("libx264", "libx264rgb", "libx265")  # x264's and x265's CRF range (0..51) and presets
_CRF_CODECS = _X26X + ("libvpx-vp9", "libsvtav1")
#: ``--preset`` (x264's and x265's names)
PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow", "placebo")
#: ``VideoOptions.decoder``: "auto" (the GPU's decoder for 8-bit 4:2:0 input when the devices are
#: CUDA and :data:`AUTO_GPU_DECODE`, else the CPU's), "gpu" (whenever FFmpeg has the CUDA
#: hwaccel), "cpu" (FFmpeg's software decoder)
DECODERS = ("auto", "gpu", "cpu")
#: whether "auto" decodes on the GPU. Off: on H100 hosts compcal video ran 239.5 fps with NVDEC
#: (FFmpeg's hwaccel in a CUDA context of its own) against 285.0 with the CPU decoder (session 8),
#: and in Warp's own context 246.2-314.3 against 373.8-554.1 (session 19)
AUTO_GPU_DECODE = False


class VideoError(ValueError):
    """A video that cannot be processed; the message names the file and the problem."""


@dataclass
class VideoOptions:
    codec: str | None = None  # encoder name; None: the input's codec family (ENCODERS), else libx264
    crf: float | None = None  # constant-rate factor for x264/x265/vp9/svtav1
    preset: str | None = None  # encoder preset (x264/x265)
    batch: int = 8
    device: object = None  # a device, a list, "a,b" or "all": batches dealt over them, order kept
    interp: str = "bilinear"
    border: str = "constant"
    what: str = "all"
    strict: bool = False  # no output at all when the input is truncated or corrupt
    decoder: str = "auto"  # DECODERS

    def __post_init__(self):
        if int(self.batch) < 1:
            raise ValueError(f"batch must be at least 1, got {self.batch!r}")
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {', '.join(DECODERS)}, got {self.decoder!r}")
        from .correct import check_options

        check_options(interp=self.interp, border=self.border, what=self.what)
        if self.crf is not None and not 0 <= float(self.crf) <= 63:  # (NaN fails too)
            raise ValueError(f"crf must be 0..63 (x264 and x265: 0..51), got {self.crf!r}")
        if self.preset is not None and self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")


@dataclass
class VideoSummary:
    src: str
    dst: str
    frames: int = 0
    expected: int | None = None
    path: str = ""  # "yuv420" or "rgb"
    decoder: str = "cpu"  # "gpu": NVDEC through FFmpeg's CUDA hwaccel
    pix_fmt: str = ""
    codec: str = ""
    wall_s: float = 0.0
    kernel_s: float = 0.0
    error: str | None = None  # truncated / corrupt input
    written: bool = False
    dropped: list = field(default_factory=list)  # streams the output container cannot hold, with why
    warnings: list = field(default_factory=list)  # what the user should know about the result (interlacing)
    encode_failed: bool = False  # the encoder or muxer failed: no output is kept
    decode_errors: int = 0  # errors the decoder or demuxer reported (and concealed)
    decode_first: str = ""  # the first of them
    first_s: float | None = None  # time stamps of the earliest and latest frame decoded (s)
    last_s: float | None = None

    @property
    def fps(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0


def _av():
    import av

    av.logging.set_level(av.logging.ERROR)
    return av


def _expected_frames(container, v):
    """Frames the container declares (count, or duration x rate), None when it does not say."""
    if v.frames:
        return int(v.frames)
    rate = v.average_rate or v.guessed_rate
    seconds = _declared_seconds(container, v)
    if not rate or seconds is None:
        return None
    return int(round(seconds * float(rate)))


def _declared_seconds(container, v):
    """The video stream's declared duration (s): its own, Matroska's per-stream DURATION tag, or
    the container's (the longest stream's: audio or subtitles may run longer); None if unknown."""
    if v.duration:
        return float(v.duration * v.time_base)
    own = _tag_seconds(v.metadata.get("DURATION"))
    if own is not None:
        return own
    return container.duration / 1e6 if container.duration else None


def _truncation(container, v, summary):
    """Why the decoded frames fall short of what the file declares, or None. A declared frame count
    is exact; otherwise the decoded frames' time span (first to last time stamp, plus one frame)
    is compared with the declared duration, which holds for variable frame rates too, where
    duration x nominal rate is no count (a frame rate's 2 frames or 1 % of slack)."""
    if v.frames:
        if summary.frames < v.frames:
            return f"truncated: {summary.frames} of {int(v.frames)} frames decoded"
        return None
    declared = _declared_seconds(container, v)
    rate = float(v.average_rate or v.guessed_rate or 0) or None
    if declared is None or summary.first_s is None:
        return None
    frame = 1.0 / rate if rate else 0.0
    span = summary.last_s - summary.first_s + frame
    if span < declared - max(2 * frame, 0.01 * declared):
        return f"truncated: {summary.frames} frames decoded, covering {span:.2f} s of {declared:.2f} s"
    return None


def _tag_seconds(text):
    """Seconds of a duration tag "HH:MM:SS.fraction" (as Matroska muxers write it), else None."""
    try:
        h, m, sec = str(text).split(":")
        out = int(h) * 3600 + int(m) * 60 + float(sec)
    except (TypeError, ValueError):
        return None
    return out if out > 0 else None


def probe_frames(path):
    """The frame count a file declares for its first video stream (None if unknown or unreadable)."""
    av = _av()
    try:
        with av.open(os.fspath(path)) as c:
            return _expected_frames(c, c.streams.video[0]) if c.streams.video else None
    except (av.error.FFmpegError, OSError):
        return None


class _FrameCorrector:
    """Batches of decoded frames -> corrected frames, through the kernels as planes (4:2:0) or RGB
    (then converted to the encoder's ``out_fmt``); one prepared corrector per batch length."""

    def __init__(self, cal, pix_fmt, w, h, opts: VideoOptions, full_range, out_fmt):
        self.cal, self.pix_fmt, self.w, self.h, self.opts = cal, pix_fmt, w, h, opts
        self.out_fmt = out_fmt
        self.full_range = full_range
        self.cache = BuiltOnce()
        self._local = threading.local()
        if pix_fmt in YUV420 and w % 2 == 0 and h % 2 == 0:  # (odd sizes: FFV1 and cropped H.264 have them)
            self.layout, self.dtype, self.bits = YUV420[pix_fmt]
            self.path, self.array_format = "yuv420", pix_fmt
        else:  # RGB(A) of the input's depth; alpha is resampled with the colour
            alpha, _, bits, _ = _describe(pix_fmt)
            self.channels = 4 if alpha else 3
            self.path = "rgb"
            self.array_format = ("rgba64le" if alpha else "rgb48le") if bits > 8 else ("rgba" if alpha else "rgb24")
            self.dtype = np.uint16 if bits > 8 else np.uint8

    def _corrector(self, device, n):
        from .correct import Corrector, Yuv420Corrector

        o = self.opts
        if self.path == "yuv420":
            def build():
                return Yuv420Corrector(self.cal, n, self.h, self.w, self.layout, self.dtype, self.bits, device,
                                       o.interp, o.border, full_range=self.full_range, what=o.what)
        else:
            def build():
                return Corrector(self.cal, (n, self.h, self.w, self.channels), self.dtype, device, o.interp, o.border,
                                 0.0, o.what)
        return self.cache.get((str(device), n), build)

    def run(self, device, frames):
        """Decoded frames -> corrected frames ready for the encoder (without time stamps), on
        ``device`` (called by a device pool worker) through the worker's own staging buffers
        (pinned, and a stream, on CUDA). 4:2:0 frames in the corrector's layout are copied plane
        by plane straight into them and the results straight out of them into new frames, all by
        numpy copies in this worker thread, which leave the GIL to the decoder and the encoder."""
        from .multi import staged_call

        corr = self._corrector(device, len(frames))
        if self.path == "yuv420":
            parts = (lambda: (corr.launch, corr.shape, corr.shape, corr.luma.wp_dtype))
        else:
            parts = (lambda: (corr.launch, corr.input_shape, corr.output_shape, corr.wp_dtype))
        stager = staged_call(self._local, (str(device), len(frames)), corr.device, parts, None)
        if self.path == "yuv420":
            def drain(view):
                return [frame_from(a, self.pix_fmt, self.layout) for a in view]
            if all(f.format.name == self.pix_fmt for f in frames):
                def fill(view):
                    for i, f in enumerate(frames):
                        frame_into(f, view[i], self.layout)
                return stager(fill, drain)
            return stager([f.to_ndarray(format=self.array_format) for f in frames], drain)
        av = _av()
        out = stager([f.to_ndarray(format=self.array_format) for f in frames])
        return [av.VideoFrame.from_ndarray(a, format=self.array_format).reformat(format=self.out_fmt) for a in out]


def _plane_pairs(frame, arr: np.ndarray, layout: str):
    """(frame plane view, packed array view) pairs of a 4:2:0 frame and its packed (H * 3 / 2, W)
    array (Y, then U and V for ``"i420"`` or interleaved UV for ``"nv12"``), the frame's views
    without the planes' row padding."""
    h, w = frame.height, frame.width
    if not arr.flags.c_contiguous or arr.shape != (h * 3 // 2, w):
        raise ValueError(f"the packed array must be a contiguous ({h * 3 // 2}, {w}) array, got {arr.shape}")
    es = arr.dtype.itemsize

    def plane(k, rows, cols):
        p = frame.planes[k]
        return np.frombuffer(p, dtype=arr.dtype).reshape(rows, p.line_size // es)[:, :cols]

    if layout == "nv12":
        return [(plane(0, h, w), arr[:h]), (plane(1, h // 2, w), arr[h:])]
    q = (h // 2) * (w // 2)
    flat = arr[h:].reshape(-1)
    return [(plane(0, h, w), arr[:h]), (plane(1, h // 2, w // 2), flat[:q].reshape(h // 2, w // 2)),
            (plane(2, h // 2, w // 2), flat[q:].reshape(h // 2, w // 2))]


def frame_into(frame, out: np.ndarray, layout: str) -> None:
    """Copy a decoded 4:2:0 frame's planes into ``out`` (H * 3 / 2, W) as FFmpeg packs them
    (Y, then U and V for ``"i420"`` or interleaved UV for ``"nv12"``), skipping the planes' row
    padding; ``out.dtype`` is the sample type (uint8, or uint16 for 10-bit). (numpy copies, which
    leave the GIL to the pipeline's other threads, unlike ``to_ndarray``.)"""
    for fp, ap in _plane_pairs(frame, out, layout):
        ap[...] = fp


def frame_from(arr: np.ndarray, pix_fmt: str, layout: str):
    """A new 4:2:0 ``pix_fmt`` VideoFrame holding ``arr`` (H * 3 / 2, W), packed as for
    :func:`frame_into` (its inverse; like ``VideoFrame.from_ndarray`` but by numpy copies)."""
    g = _av().VideoFrame(arr.shape[1], arr.shape[0] * 2 // 3, pix_fmt)
    for fp, ap in _plane_pairs(g, arr, layout):
        fp[...] = ap
    return g


def _hwaccel(opts, src, pix_fmt):
    """(the CUDA hwaccel to decode ``src`` with, the pixel format of its frames, the Warp device
    whose context must be current where a container is opened with it, or None), or (None, None,
    None) (see ``VideoOptions.decoder``); checked by decoding the first frame, which must come
    back as 4:2:0 planes the kernels take."""
    from .multi import resolve_devices

    av = _av()
    if opts.decoder == "cpu" or (opts.decoder == "auto" and not AUTO_GPU_DECODE):
        return None, None, None
    devices = resolve_devices(opts.device)
    if opts.decoder == "auto" and not (all(d.is_cuda for d in devices) and pix_fmt in ("yuv420p", "yuvj420p")):
        return None, None, None
    try:
        from av.codec.hwaccel import HWAccel, hwdevices_available

        if "cuda" not in hwdevices_available():
            return None, None, None
        ordinal = str(devices[0].ordinal) if devices[0].is_cuda else None
    except Exception:  # noqa: BLE001 - an old PyAV: software
        return None, None, None
    # Warp's own CUDA context, made current here ("current_ctx", FFmpeg >= 7), else the device's
    # primary context (refused by FFmpeg where Warp made it with other scheduling flags: H100,
    # session 19), else a context of FFmpeg's own (session 8: 240 against 285 fps from the CPU
    # decoder, FFmpeg's copies and our kernels time-slicing the card)
    for options in ({"current_ctx": "1"}, {"primary_ctx": "1"}, {}):
        try:
            hw = HWAccel("cuda", device=ordinal, allow_software_fallback=False, options=options)
            with _current_context(devices[0] if options.get("current_ctx") else None):
                with av.open(src, hwaccel=hw) as c:
                    frame = next(c.decode(c.streams.video[0]), None)
        except Exception:  # noqa: BLE001 - no driver, no NVDEC for this stream: the next, or software
            continue
        if frame is not None and frame.format.name in YUV420:
            return hw, frame.format.name, devices[0] if options.get("current_ctx") else None
    return None, None, None


def _current_context(device):
    """A context manager making the Warp CUDA ``device``'s context current in this thread (None:
    nothing)."""
    import contextlib

    if device is None or not device.is_cuda:
        return contextlib.nullcontext()
    import warp as wp

    return wp.ScopedDevice(device)


#: VP8/VP9 with alpha (WebM's ``alpha_mode``): FFmpeg's own decoders drop the alpha plane, which
#: travels beside the colour in each block's side data; libvpx's decoders keep it.
_ALPHA_DECODERS = {"vp9": "libvpx-vp9", "vp8": "libvpx"}


def _alpha_decoder(src, vin):
    """(a libvpx decoder for ``vin``, the pixel format of its frames, a note) where ``vin`` is
    VP8/VP9 declaring alpha; (None, None, note or None) otherwise. Checked on the first frame,
    which must come back with alpha; the note says why alpha is dropped where it is."""
    av = _av()
    tags = {k.lower(): v for k, v in (vin.metadata or {}).items()}
    name = _ALPHA_DECODERS.get(vin.codec_context.name)
    if name is None or tags.get("alpha_mode") != "1":
        return None, None, None
    lost = f"the alpha channel of stream {vin.index}: "

    def make():
        dec = av.CodecContext.create(name, "r")
        if vin.codec_context.extradata:
            dec.extradata = vin.codec_context.extradata
        dec.thread_count = 0
        return dec

    try:
        probe = make()
        with av.open(src) as c:
            frame = next((f for p in c.demux(c.streams.video[0]) for f in probe.decode(p)), None)
    except (av.error.FFmpegError, ValueError) as exc:  # (UnknownCodecError is a ValueError)
        return None, None, lost + f"FFmpeg's {name} decoder, which keeps it, is not available ({exc})"
    if frame is None or not _describe(frame.format.name)[0]:
        return None, None, lost + f"{name} decoded no frame with alpha"
    return make(), frame.format.name, None


def _hdr_x265_params(frame) -> str:
    """x265's ``master-display`` and ``max-cll`` settings from a decoded frame's HDR10 static
    metadata (FFmpeg's AVMasteringDisplayMetadata: primaries R, G, B then the white point as
    rationals, min and max luminance, two has-flags; AVContentLightMetadata: MaxCLL, MaxFALL);
    '' where the frame carries none. x265's units: chromaticity 1/50000, luminance 1/10000 cd/m^2."""
    import struct

    from av.sidedata.sidedata import Type

    side = frame.side_data
    parts = []
    md = side.get(Type.MASTERING_DISPLAY_METADATA)
    if md is not None and len(bytes(md)) >= 88:
        v = struct.unpack("=22i", bytes(md)[:88])  # (side data: the machine's own int layout)
        q = [v[i] / v[i + 1] if v[i + 1] else 0.0 for i in range(0, 20, 2)]  # R G B WP (x, y), min, max
        has_prim, has_lum = v[20], v[21]
        if has_prim and has_lum:
            c = [round(x * 50000) for x in q[:8]]
            parts.append(f"master-display=G({c[2]},{c[3]})B({c[4]},{c[5]})R({c[0]},{c[1]})WP({c[6]},{c[7]})"
                         f"L({round(q[9] * 10000)},{round(q[8] * 10000)})")
    cll = side.get(Type.CONTENT_LIGHT_LEVEL)
    if cll is not None and len(bytes(cll)) >= 8:
        max_cll, max_fall = struct.unpack("=2I", bytes(cll)[:8])
        parts.append(f"max-cll={max_cll},{max_fall}")
    return ":".join(parts)


#: H.264 input in RGB (libx264rgb's output) stays RGB: libx264 itself takes only YUV.
_RGB_FORMATS = ("rgb24", "bgr24", "bgr0", "gbrp")


def _encoder_name(opts, in_codec, pix_fmt=None):
    """``--codec``, else the input codec's encoder: :data:`ENCODERS` where we prefer one (libx264
    for H.264, prores_ks for ProRes, ...), else FFmpeg's own encoder for that codec (PNG, QuickTime
    RLE, DNxHD, MJPEG, ...: a lossless or intra-frame master stays one), else libx264."""
    av = _av()
    name = opts.codec or ENCODERS.get(in_codec)
    if name is None:
        try:
            name = av.codec.Codec(in_codec, "w").name
        except Exception:  # noqa: BLE001 - no encoder for this codec in FFmpeg: H.264
            name = "libx264"
    if not opts.codec and name == "libx264" and pix_fmt in _RGB_FORMATS:
        name = "libx264rgb"
    try:
        av.codec.Codec(name, "w")
    except Exception:  # noqa: BLE001 - PyAV raises several types for unknown codecs
        raise VideoError(f"encoder {name!r} is not available in this FFmpeg build") from None
    return name


def _describe(pix_fmt):
    """(has alpha, is RGB, bits of the colour components, chroma subsampling (x, y) or None)."""
    f = _av().VideoFormat(pix_fmt, 16, 16)
    comps = f.components
    colour = [c for c in comps if not c.is_alpha]
    if not colour:  # a hardware surface (cuda, vaapi): frames come down in a software format
        return False, False, 8, None
    sub = None if f.is_rgb or len(colour) < 3 else (16 // colour[1].width, 16 // colour[1].height)
    return any(c.is_alpha for c in comps), bool(f.is_rgb), max(c.bits for c in colour), sub


def _output_format(pix_fmt, supported):
    """The input's pixel format where the encoder takes it, else the nearest it takes, judged in
    this order: alpha kept (or not made up), RGB for RGB and YUV for YUV, no fewer bits, the same
    chroma subsampling, the nearest depth (ties: the encoder's own order). So libx264rgb's planar
    gbrp comes out RGB, 10-bit 4:2:2 into an encoder of 4:2:0 stays 10-bit, and 12-bit ProRes
    4444 with alpha becomes prores_ks's 10-bit 4:4:4 with alpha."""
    if not supported or pix_fmt in supported:
        return pix_fmt
    alpha, rgb, bits, sub = _describe(pix_fmt)

    def score(name):
        a, r, b, s = _describe(name)
        return a == alpha, r == rgb, b >= bits, s == sub, -abs(b - bits)

    return max(supported, key=score)


#: FFmpeg's AVDISCARD_ALL: a stream its demuxer reads no packets of (MP4's chapter text track,
#: whose template made the MP4 muxer fail the whole output)
_DISCARD_ALL = 48

#: tags the muxer or encoder writes itself for the new file (copied, they would misstate it)
_OWN_TAGS = {"encoder", "duration", "alpha_mode", "creation_time_utc", "major_brand", "minor_version",
             "compatible_brands", "handler_name_encoder"}


def _copy_tags(dst, src) -> None:
    """The metadata tags of a container or stream ``src`` onto ``dst`` (title, comment, language,
    dates, handler name, ...), less those the new file's muxer and encoder write (:data:`_OWN_TAGS`);
    for a stream, its disposition too (default, forced, commentary, ...)."""
    tags = {k: v for k, v in (src.metadata or {}).items() if k.lower() not in _OWN_TAGS}
    if tags:
        dst.metadata.update(tags)
    if hasattr(src, "disposition") and hasattr(dst, "disposition"):
        dst.disposition = src.disposition


def _copy_color_tags(dst, src):
    for attr in ("color_range", "colorspace", "color_primaries", "color_trc"):
        try:
            setattr(dst, attr, getattr(src, attr))
        except (AttributeError, TypeError, ValueError):
            pass


def correct_video(src, dst, calibration: Calibration, opts: VideoOptions | None = None,
                  progress: Progress | None = None) -> VideoSummary:
    """Correct the first video stream of ``src`` into ``dst`` (container from its extension).

    Returns a :class:`VideoSummary`; ``summary.error`` is set for a truncated or corrupt input
    (then ``summary.written`` tells whether the frames done were kept).

    Raises:
        VideoError: ``src`` cannot be opened or has no video stream, its size does not match the
            calibration, or the encoder is unknown.
    """
    av = _av()
    opts = opts or VideoOptions()
    src, dst = os.fspath(src), os.fspath(dst)
    if os.path.realpath(src) == os.path.realpath(dst):
        raise VideoError(f"{dst}: the output would overwrite its input")
    check_input_file(src, VideoError)
    try:
        inp = av.open(src)
    except av.error.FFmpegError as exc:
        raise VideoError(f"{src}: not a readable video ({exc.strerror or exc})") from None
    alpha_dec, alpha_fmt, alpha_note = _alpha_decoder(src, inp.streams.video[0]) if inp.streams.video else (None,) * 3
    hw, hw_fmt, hw_dev = (_hwaccel(opts, src, inp.streams.video[0].codec_context.pix_fmt)
                          if inp.streams.video and alpha_dec is None else (None,) * 3)  # (NVDEC drops alpha too)
    if hw is not None:
        inp.close()
        with _current_context(hw_dev):
            inp = av.open(src, hwaccel=hw)
            _ = inp.streams.video[0].codec_context
    t_start = time.perf_counter()
    summary = VideoSummary(src, dst)
    out = tmp = None
    try:
        if not inp.streams.video:
            raise VideoError(f"{src}: no video stream")
        if inp.format.name == "image2" or inp.format.name.endswith("_pipe"):  # FFmpeg's still-image readers
            raise VideoError(f"{src}: a still image ({inp.format.name}), not a video: correct it with `compcal correct`")
        vin = inp.streams.video[0]
        vin.thread_type = "AUTO"
        cc_in = vin.codec_context
        w, h = cc_in.width, cc_in.height
        if (w, h) != tuple(calibration.size):
            raise VideoError(f"{src}: video is {w}x{h}, the calibration is for "
                             f"{calibration.size[0]}x{calibration.size[1]}")
        summary.expected = _expected_frames(inp, vin)
        enc = _encoder_name(opts, cc_in.name, cc_in.pix_fmt)
        pix_fmt = cc_in.pix_fmt
        if not pix_fmt:  # FFmpeg found no frame to learn it from
            raise VideoError(f"{src}: corrupt or truncated video (no decodable frame: its pixel format is unknown)")
        if hw is not None:
            summary.decoder, pix_fmt = "gpu", hw_fmt  # NVDEC's frames come down as NV12
        if alpha_dec is not None:
            summary.decoder, pix_fmt = alpha_dec.name, alpha_fmt
        elif alpha_note:
            summary.dropped.append(alpha_note)
        tmp = partial_path(dst)  # renamed at the end, kept or removed by the rules above
        rate = vin.average_rate or vin.guessed_rate or 25
        try:
            out = av.open(tmp, "w", format=inp.format.name.split(",")[0] if not os.path.splitext(dst)[1] else None)
        except (ValueError, av.error.FFmpegError) as exc:
            raise VideoError(f"{dst}: cannot write video to this kind of file ({exc})") from None
        if out.format.name in ("image2", "image2pipe", "apng"):  # (one still image a file: not a video)
            raise VideoError(f"{dst}: an image file, not a video container (.mp4, .mkv, .mov, ...); to write "
                             f"frames as images, correct them as a folder with `compcal correct`")
        try:
            vout = out.add_stream(enc, rate=rate)
        except (ValueError, av.error.FFmpegError) as exc:
            if opts.codec:  # (asked for by name: said as it is)
                raise VideoError(f"{dst}: cannot write {enc} video to this kind of file ({exc})") from None
            # the input's codec does not go in this container (H.264 in WebM): the container's own
            fallback = _encoder_name(VideoOptions(codec=None), out.default_video_codec)
            try:
                vout = out.add_stream(fallback, rate=rate)
            except (ValueError, av.error.FFmpegError):
                raise VideoError(f"{dst}: cannot write {enc} video to this kind of file ({exc})") from None
            summary.warnings.append(f"{enc} video does not go in a {os.path.splitext(dst)[1] or out.format.name} "
                                    f"file: encoded with {fallback}, the container's own codec")
            enc = fallback
        vout.width, vout.height = w, h
        supported = [f.name for f in (av.codec.Codec(enc, "w").video_formats or [])]
        vout.pix_fmt = _output_format(pix_fmt, supported)
        if _describe(pix_fmt)[0] and not _describe(vout.pix_fmt)[0]:
            summary.dropped.append(f"the alpha channel of stream {vin.index}: {enc} takes no pixel format with alpha")
        vout.time_base = vin.time_base
        vout.codec_context.time_base = vin.time_base
        _copy_color_tags(vout.codec_context, cc_in)
        options = {}
        if opts.crf is not None and enc in _CRF_CODECS:
            if enc in _X26X and opts.crf > 51:
                raise VideoError(f"{dst}: --crf {opts.crf:g} is beyond {enc}'s 0..51")
            options["crf"] = str(opts.crf)
        if opts.preset and enc in _X26X:
            options["preset"] = opts.preset
        if enc == "libx265":
            options["x265-params"] = "log-level=error"  # x265 prints its banner itself, not through FFmpeg's log
        vout.codec_context.options = options
        # frame and slice threads on every core, as the ffmpeg tool sets them (PyAV's default is
        # slice threads only: about 2x slower for libx264 on 16 cores)
        vout.codec_context.thread_count = 0
        vout.codec_context.thread_type = "AUTO"
        if vin.sample_aspect_ratio:
            vout.codec_context.sample_aspect_ratio = vin.sample_aspect_ratio
        copies = {}
        chapters = inp.chapters()
        timecode = (vin.metadata or {}).get("timecode")
        for s in inp.streams:
            if s.index == vin.index:
                continue
            name = getattr(s.codec_context, "name", None) if s.type != "attachment" else "attachment"
            if s.type not in ("audio", "subtitle", "data"):  # more video, cover art, fonts
                summary.dropped.append(f"stream {s.index} ({s.type}, {name}): only the first video stream "
                                       f"is corrected and kept")
                continue
            if s.type == "data" and "timecode" in (s.metadata or {}):  # a QuickTime timecode (tmcd) track:
                timecode = timecode or s.metadata["timecode"]  # the muxer writes its own from the video's tag
                continue
            if int(s.discard) >= _DISCARD_ALL:  # the demuxer's own (MP4's chapter text track): no packets
                if not chapters:  # (the chapters are carried as chapters, below)
                    summary.dropped.append(f"stream {s.index} ({s.type}, {name}): the demuxer gives no packets for it")
                continue
            try:
                copies[s.index] = out.add_stream_from_template(s)
            except (ValueError, av.error.FFmpegError) as exc:  # the output container cannot hold it
                summary.dropped.append(f"stream {s.index} ({s.type}, {name}): {exc}")
                continue
            _copy_tags(copies[s.index], s)
        _copy_tags(vout, vin)
        if timecode:  # (from the video stream's tags or the timecode track's)
            vout.metadata["timecode"] = timecode
        _copy_tags(out, inp)  # the file's title, comment, dates, ...
        try:
            if chapters:
                out.set_chapters(chapters)
        except (AttributeError, ValueError, av.error.FFmpegError) as exc:  # (an old PyAV, a container without)
            summary.dropped.append(f"the chapters: {exc}")
        full_range = cc_in.color_range == 2 or cc_in.pix_fmt == "yuvj420p"
        corrector = _FrameCorrector(calibration, pix_fmt, w, h, opts, full_range, vout.pix_fmt)
        summary.path, summary.pix_fmt, summary.codec = corrector.path, vout.pix_fmt, enc
        progress = progress or Progress(summary.expected, "frames", quiet=True)
        _run_pipeline(inp, vin, out, vout, copies, corrector, opts, summary, progress, alpha_dec or cc_in)
        short = _truncation(inp, vin, summary)
        if short and summary.error is None:
            summary.error = f"{src}: {short}"
        if summary.decode_errors and summary.error is None:  # damaged data the decoder concealed
            summary.error = (f"{src}: corrupt input: FFmpeg reported {summary.decode_errors} decoding error(s) and "
                             f"concealed them (first: {summary.decode_first}); the frames were corrected as decoded")
        try:
            out.close()  # (the trailer: MP4's index of every packet is written here)
        except av.error.FFmpegError as exc:
            log = getattr(exc, "log", None)
            raise _write_failed(dst, exc, log[2] if isinstance(log, tuple) and len(log) > 2 else "") from None
        finally:
            out = None
        if (summary.error and opts.strict) or summary.encode_failed:  # (no valid file to keep)
            os.unlink(tmp)
        elif summary.frames == 0:
            os.unlink(tmp)
            summary.error = summary.error or f"{src}: no frames decoded"
        else:
            publish(tmp, dst)
            summary.written = True
        tmp = None
    except OSError as exc:  # writing the output failed (a full disk): the message names it, not the temporary file
        if tmp is None:  # (before the output existed: the error is about something else)
            raise
        raise _write_failed(dst, exc) from None
    finally:
        if out is not None:
            try:
                out.close()
            except Exception:  # noqa: BLE001 - already failing; the temporary file goes below
                pass
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        inp.close()
        summary.wall_s = time.perf_counter() - t_start
    progress.close()
    return summary


_END = object()


def _write_failed(dst, exc, log="") -> VideoError:
    """The one line for an output that could not be written (a full disk, a muxer's refusal),
    naming ``dst`` rather than its temporary file, with FFmpeg's last log line where there is one."""
    log = f"; FFmpeg: {log.strip()}" if log and log.strip() else ""
    return VideoError(f"{dst}: cannot write it ({exc.strerror or exc}{log}); nothing was kept")


def _run_pipeline(inp, vin, out, vout, copies, corrector, opts, summary, progress, decoder):
    """Decode with ``decoder`` (thread; the stream's own codec context or :func:`_alpha_decoder`'s)
    -> correct in batches (this thread) -> encode and mux (thread), with the interpreter's thread
    switch interval lowered meanwhile (:func:`~compcal_gpu.multi.fast_switching`)."""
    av = _av()
    with fast_switching(), av.logging.Capture(local=False) as logs:  # (FFmpeg's lines are ours to report)
        _pipeline(inp, vin, out, vout, copies, corrector, opts, summary, progress, decoder)
    # a decoder conceals damaged data and goes on: count what it and the demuxer reported
    errs = [m.strip() for level, name, m in logs
            if level <= av.logging.ERROR and name in (decoder.name, vin.codec_context.name, inp.format.name)]
    summary.decode_errors, summary.decode_first = len(errs), (errs[0] if errs else "")


def _pipeline(inp, vin, out, vout, copies, corrector, opts, summary, progress, decoder):
    av = _av()
    decoded = queue.Queue(maxsize=4 * opts.batch)
    encoded = queue.Queue(maxsize=4)
    errors = []
    stop = threading.Event()

    def corrupt(exc):
        errors.append(f"{summary.src}: corrupt input after {summary.frames} frames ({exc})")

    def items(packets):
        for packet in packets:
            if packet.stream.index == vin.index:
                for frame in decoder.decode(packet):
                    if frame.time_base is None:  # (a decoder of our own leaves the stream's time base unset)
                        frame.time_base = vin.time_base
                    yield "frame", frame
            elif packet.dts is not None:
                yield "packet", packet

    # the first frame before anything is muxed: its display rotation goes into the header
    source = items(inp.demux([vin] + [s for s in inp.streams if s.index in copies]))
    head = []
    try:
        for kind, item in source:
            head.append((kind, item))
            if kind == "frame":
                angle = getattr(item, "rotation", 0) or 0
                if angle and hasattr(vout, "set_display_rotation"):
                    vout.set_display_rotation(angle)
                if getattr(item, "interlaced_frame", False):
                    summary.warnings.append(
                        "the video is interlaced: each frame is corrected whole, so its two fields, taken half a "
                        "frame apart, are resampled together (moving edges smear); deinterlace it first (FFmpeg's "
                        "bwdif or yadif filter) for a clean correction")
                hdr = _hdr_x265_params(item)  # HDR10 static metadata, before the encoder opens
                if hdr and vout.codec_context.name == "libx265":
                    params = dict(vout.codec_context.options)
                    params["x265-params"] = ":".join(filter(None, [params.get("x265-params"), hdr]))
                    vout.codec_context.options = params
                elif hdr:
                    summary.dropped.append(f"the HDR10 mastering-display / content-light metadata of stream "
                                           f"{vin.index}: only libx265 is given it")
                break
    except (av.error.FFmpegError, ValueError) as exc:
        corrupt(exc)
        source = iter(())

    def reader():
        try:
            for it in head:
                decoded.put(it)
            for it in source:
                if stop.is_set():
                    break
                decoded.put(it)
        except (av.error.FFmpegError, ValueError) as exc:
            corrupt(exc)
        finally:
            decoded.put((_END, None))

    def writer():
        ended = False  # (the end mark taken: a failure after it, in the encoder's flush, must not wait for another)
        try:
            while True:
                kind, item = encoded.get()
                if kind is _END:
                    ended = True
                    break
                if stop.is_set():  # interrupted: the output goes, so drain without encoding
                    continue
                if kind == "packet":
                    item.stream = copies[item.stream.index]
                    out.mux(item)
                    continue
                for frame in item:
                    for p in vout.encode(frame):
                        out.mux(p)
                progress.update(len(item))
            if not stop.is_set():
                for p in vout.encode():
                    out.mux(p)
        except Exception as exc:  # noqa: BLE001 - reported; the queue is drained so the others finish
            errors.insert(0, f"{summary.dst}: encoding failed ({str(exc).replace(out.name, summary.dst)})")
            summary.encode_failed = True
            stop.set()
            while not ended and encoded.get()[0] is not _END:
                pass

    pool = DevicePool(opts.device, cuda_workers=2)
    in_flight = collections.deque()  # (batch, future, t0), in frame order

    def flush(batch):
        in_flight.append((batch, pool.submit(corrector.run, batch), time.perf_counter()))
        complete(pool.slots)

    def complete(limit):
        while len(in_flight) > limit:
            batch, fut, t0 = in_flight.popleft()
            emit(batch, fut.result())
            summary.kernel_s += time.perf_counter() - t0

    def emit(batch, corrected):
        frames = []
        for f, g in zip(batch, corrected):
            g.pts, g.time_base = f.pts, f.time_base
            if f.pts is not None and f.time_base:
                t = float(f.pts * f.time_base)
                summary.first_s = t if summary.first_s is None else min(summary.first_s, t)
                summary.last_s = t if summary.last_s is None else max(summary.last_s, t)
            _copy_color_tags(g, f)
            frames.append(g)
        summary.frames += len(frames)
        encoded.put(("frames", frames))

    threads = [threading.Thread(target=reader, name="video-decode", daemon=True),
               threading.Thread(target=writer, name="video-encode", daemon=True)]
    for t in threads:
        t.start()
    batch = []
    finished = False
    try:
        while True:
            kind, item = decoded.get()
            if kind is _END:
                finished = True
                break
            if stop.is_set():
                continue
            if kind == "packet":
                encoded.put(("packet", item))
                continue
            batch.append(item)
            if len(batch) == opts.batch:
                flush(batch)
                batch = []
        if batch and not stop.is_set():
            flush(batch)
        complete(0)
    finally:
        if not finished:  # an exception here (Ctrl-C, SIGTERM): the reader and the writer stop short
            stop.set()
        pool.close()
        encoded.put((_END, None))
        if not finished:
            while decoded.get()[0] is not _END:
                pass
        for t in threads:
            t.join()
    if errors:
        summary.error = errors[0]

"""JPEG in, JPEG out on the GPU: nvImageCodec decodes a batch (the hardware JPEG decoder where the
card has one), the kernels correct it in device memory and our Warp JPEG encoder (or
nvImageCodec's) encodes it, so the pixels never cross PCIe and the host cores only read and write
bytes.

Optional: ``pip install compcal-gpu[nvimgcodec]`` (NVIDIA's nvImageCodec with nvJPEG). Without it,
or for any file this path does not take (not a 3-channel 8-bit JPEG, or another output format),
``compcal correct`` uses OpenImageIO on the host cores as before. On Warp's CPU device the same
steps run with nvImageCodec's CPU codecs (how CI tests this path).

Metadata: the output keeps every application and comment segment of the input (APP0 JFIF
density, APP1 EXIF and XMP, APP2 ICC profile, APP13 IPTC, COM, ...) byte for byte, in their
order, in place of the encoder's own; the pixels are not rotated, so the EXIF orientation stays
true. Chroma subsampling is the input's (as OpenImageIO's writer keeps it), quality the batch's.

The JPEG stream's markers (segments, frame header) are read by :mod:`compcal_gpu.jpeg_markers`;
the encoder on CUDA devices is our own (:mod:`compcal_gpu.jpeg_encode`) unless asked otherwise.

Split encoding (``--host-encode``, off by default: it measured slower): nvImageCodec's GPU
encoder serialises at about 1,000 1080p images/s, while the host's cores sit nearly idle on this
path. So a batch may hand some of its corrected images back
as host arrays (downloaded from the card) instead of encoding them on the GPU: the host's write
threads encode those with libjpeg-turbo through :func:`encode_on_host` (same quality and chroma
subsampling, the same metadata segments), while the GPU encodes the rest. :class:`HostShare`
decides how many images of each batch go to the host: as many as keep the host encoders busy.
"""
from __future__ import annotations

import os
import threading
import time

import numpy as np

from .jpeg_markers import JPEG_EXTENSIONS, SUBSAMPLINGS, subsampling_suffix
from .multi import IdlePool

__all__ = ["available", "codecs_set_up", "encode_on_host", "HostShare", "JpegCodec", "take_codec", "give_codec",
           "JPEG_EXTENSIONS", "ENCODERS"]

_module = {}
_import_lock = threading.Lock()


def _nv():
    """nvImageCodec's module, or None when it is not installed. Its import reports codec libraries
    it cannot load (JPEG 2000, TIFF) on the C-level stderr; that noise is kept off the terminal."""
    with _import_lock:
        if "nv" not in _module:
            saved = os.dup(2)
            try:
                with open(os.devnull, "w") as null:
                    os.dup2(null.fileno(), 2)
                    try:
                        from nvidia import nvimgcodec as nv
                    except ImportError:
                        nv = None
            finally:
                os.dup2(saved, 2)
                os.close(saved)
            _module["nv"] = nv
        return _module["nv"]


def available() -> bool:
    """Whether nvImageCodec is installed."""
    return _nv() is not None




def encode_on_host(rgb: np.ndarray, quality: int, subsampling=None) -> bytes:
    """One (H, W, 3) uint8 RGB image as a baseline JPEG by libjpeg-turbo (OpenCV), with
    ``quality`` and ``subsampling`` (OpenImageIO's ``jpeg:subsampling`` string, None for 4:2:0).
    The stream carries OpenCV's JFIF segment: :func:`~compcal_gpu.jpeg_markers.with_segments`
    replaces it."""
    import cv2

    factor = getattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR_" + subsampling_suffix(subsampling))
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality), cv2.IMWRITE_JPEG_SAMPLING_FACTOR, factor])
    if not ok:
        raise RuntimeError("libjpeg-turbo could not encode the corrected image")
    return buf.tobytes()


class HostShare:
    """How many images of a batch the host encodes (see the module text): enough to keep
    ``target`` host encodes queued or running. Thread-safe; the batch calls :meth:`take` as a
    batch is encoded and :meth:`done` as each host encode ends.

    Args:
        target: host encodes to keep in flight (0: every image is encoded on the GPU).
    """

    def __init__(self, target: int):
        self.target = max(0, int(target))
        self.pending = 0
        self.taken = 0
        self._lock = threading.Lock()

    def take(self, n: int) -> int:
        with self._lock:
            k = max(0, min(int(n), self.target - self.pending))
            self.pending += k
            self.taken += k
            return k

    def done(self) -> None:
        with self._lock:
            self.pending -= 1


_pool = IdlePool()  # idle JpegCodec objects by (device, encoder)


#: what encodes on the GPU codec path: nvImageCodec's encoder, or our Warp kernels
#: (:mod:`compcal_gpu.jpeg_encode`)
ENCODERS = ("nvimgcodec", "warp")


def take_codec(device, encoder: str = "nvimgcodec") -> "JpegCodec":
    """An idle :class:`JpegCodec` for ``device`` and ``encoder`` from the process-wide pool (a new
    one if none is idle); give it back with :func:`give_codec`."""
    return _pool.take((str(device), encoder), lambda: JpegCodec(device, encoder))


def give_codec(codec: "JpegCodec") -> None:
    _pool.give((str(codec.device), codec.encoder_name), codec)


def codecs_set_up() -> bool:
    """Whether this process has set up a GPU (CUDA) codec already (its nvImageCodec initialised)."""
    return any(c.device.is_cuda for c in _pool.idle())


class JpegCodec:
    """Batched decode -> correct -> encode of same-sized JPEGs on one device, for one thread at a
    time (its own decoder, encoder and, on CUDA, stream; see :func:`take_codec`).

    Args:
        device: the Warp device (CUDA: nvImageCodec on that card; CPU: its CPU codecs).
        encoder: one of :data:`ENCODERS`: ``"warp"`` encodes with
            :class:`~compcal_gpu.jpeg_encode.WarpJpegEncoder` on the device (nvImageCodec's
            encoder then only takes the images that outgrow its slots).
    """

    def __init__(self, device, encoder: str = "nvimgcodec"):
        from .correct import _wp

        if encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {', '.join(ENCODERS)}, got {encoder!r}")
        self.encoder_name = encoder
        nv = _nv()
        if nv is None:
            raise RuntimeError("nvImageCodec is not installed (pip install compcal-gpu[nvimgcodec])")
        self.nv, self.wp, self.device = nv, _wp(), device
        if device.is_cuda:
            dev_id = int(device.ordinal)
            self.decoder = nv.Decoder(device_id=dev_id)
            self.encoder = nv.Encoder(device_id=dev_id)
            self.stream = self.wp.Stream(device)
        else:
            cpu = [nv.Backend(nv.CPU_ONLY)]
            self.decoder = nv.Decoder(device_id=nv.NVIMGCODEC_DEVICE_CPU_ONLY, backends=cpu)
            self.encoder = nv.Encoder(device_id=nv.NVIMGCODEC_DEVICE_CPU_ONLY, backends=cpu)
            self.stream = None
        self.dparams = nv.DecodeParams(apply_exif_orientation=False, color_spec=nv.ColorSpec.SRGB)
        self.warp_encoder = None
        if encoder == "warp":
            from .jpeg_encode import WarpJpegEncoder

            self.warp_encoder = WarpJpegEncoder(device)
        self._out = {}
        # seconds in each stage of run (download: images handed to the host's encoder)
        self.stage_s = {"decode": 0.0, "correct": 0.0, "download": 0.0, "encode": 0.0}

    def _eparams(self, quality, subsampling):
        nv = self.nv
        css = getattr(nv.ChromaSubsampling, "CSS_" + subsampling_suffix(subsampling))
        return nv.EncodeParams(quality_type=nv.QualityType.QUALITY, quality_value=float(quality),
                               chroma_subsampling=css)

    def _src(self, im):
        """A decoded image as a (1, H, W, C) Warp array on the device (in place on CUDA)."""
        wp = self.wp
        h, w, c = im.shape
        if not self.device.is_cuda:
            return wp.array(np.ascontiguousarray(np.asarray(im))[None], dtype=wp.uint8, device=self.device)
        cai = im.__cuda_array_interface__
        strides = cai.get("strides") or (w * c, c, 1)
        return wp.array(ptr=int(cai["data"][0]), dtype=wp.uint8, shape=(1, h, w, c),
                        strides=(h * strides[0],) + tuple(strides), device=self.device)

    def _run_warp(self, correctors, done, out, quality, subsampling):
        """The rest of :meth:`run` with the Warp encoder: each chroma subsampling's images corrected
        into one (n, H, W, 3) batch, encoded in one call; nvImageCodec encodes the few that
        outgrow the encoder's slots."""
        nv, wp = self.nv, self.wp
        cs = self.stream.cuda_stream if self.stream is not None else 0
        by_sub = {}
        for i, im in done:
            by_sub.setdefault(subsampling[i] if subsampling[i] in SUBSAMPLINGS else "4:2:0", []).append((i, im))
        for sub, group in by_sub.items():
            t2 = time.perf_counter()
            h, w, c = group[0][1].shape
            corr = correctors.get(self.device, (1, h, w, c), np.uint8)
            key = ("batch", len(group), corr.output_shape)
            dst = self._out.get(key)
            if dst is None:
                dst = self._out[key] = wp.empty((len(group),) + tuple(corr.output_shape[1:]), dtype=wp.uint8,
                                                device=self.device)
            for k, (_, im) in enumerate(group):
                corr.launch(self._src(im), dst[k:k + 1], stream=self.stream)
            t3 = time.perf_counter()
            self.stage_s["correct"] += t3 - t2
            enc = self.warp_encoder.encode(dst, quality, sub, stream=self.stream, as_parts=True)
            rest = [k for k, e in enumerate(enc) if e is None]
            if rest:  # outgrew the slots: nvImageCodec's encoder
                again = self.encoder.encode([nv.as_image(dst[k], cuda_stream=cs) if self.device.is_cuda
                                             else dst[k].numpy() for k in rest], "jpeg",
                                            params=self._eparams(quality, sub), cuda_stream=cs)
                for k, e in zip(rest, again):
                    enc[k] = bytes(e) if e is not None else None
            for (i, _), e in zip(group, enc):
                out[i] = e
            self.stage_s["encode"] += time.perf_counter() - t3
        return out

    def run(self, correctors, data: list, quality: int, subsampling: list, shape: tuple, share=None) -> list:
        """Correct a batch of JPEG streams of one size with ``correctors`` (a
        :class:`~compcal_gpu.multi.CorrectorCache`; its Correctors for (1, H, W, 3) uint8):
        ``data`` (N,) bytes, ``subsampling`` (N,) OpenImageIO's ``jpeg:subsampling`` of each (or
        None), ``shape`` the (H, W, 3) their headers declare, ``share`` a :class:`HostShare` (None:
        the GPU encodes all). Returns (N,) items: encoded JPEG bytes (without the input's
        metadata: see :func:`~compcal_gpu.jpeg_markers.with_segments`), an (H, W, 3) uint8 RGB
        array for an image left to the host's encoder (:func:`encode_on_host`; ``share.done()`` is the caller's once it is
        encoded), or None where a stream could not be decoded to that shape."""
        nv, wp = self.nv, self.wp
        cs = self.stream.cuda_stream if self.stream is not None else 0
        t0 = time.perf_counter()
        imgs = self.decoder.decode([nv.CodeStream(d) for d in data], params=self.dparams, cuda_stream=cs)
        t1 = time.perf_counter()
        self.stage_s["decode"] += t1 - t0
        out = [None] * len(data)
        done = [(i, im) for i, im in enumerate(imgs) if im is not None and tuple(im.shape) == tuple(shape)]
        if not done:
            return out
        if self.warp_encoder is not None:
            return self._run_warp(correctors, done, out, quality, subsampling)
        corrected, hosted = [], []  # per image: what the GPU encoder takes, and its host copy's source
        for i, im in done:
            h, w, c = im.shape
            corr = correctors.get(self.device, (1, h, w, c), np.uint8)
            if self.device.is_cuda:
                key = (i, corr.output_shape)
                dst = self._out.get(key)
                if dst is None:
                    dst = self._out[key] = corr.empty_output()
                corr.launch(self._src(im), dst, stream=self.stream)
                corrected.append(nv.as_image(dst[0], cuda_stream=cs))
                hosted.append(dst)
            else:
                corrected.append(corr(np.ascontiguousarray(np.asarray(im))[None])[0])
                hosted.append(corrected[-1])
        t2 = time.perf_counter()
        self.stage_s["correct"] += t2 - t1
        n_host = share.take(len(done)) if share is not None else 0
        try:
            gpu_part = len(done) - n_host
            if n_host and self.device.is_cuda:
                wp.synchronize_stream(self.stream)
            for (i, _), src in zip(done[gpu_part:], hosted[gpu_part:]):  # the host encodes these
                out[i] = src.numpy()[0] if self.device.is_cuda else src
            t3 = time.perf_counter()
            self.stage_s["download"] += t3 - t2
            by_sub = {}  # one encode call for each chroma subsampling in the batch
            for (i, _), img in zip(done[:gpu_part], corrected[:gpu_part]):
                by_sub.setdefault(subsampling[i], []).append((i, img))
            for sub, group in by_sub.items():
                enc = self.encoder.encode([img for _, img in group], "jpeg", params=self._eparams(quality, sub),
                                          cuda_stream=cs)
                for (i, _), e in zip(group, enc):
                    out[i] = bytes(e) if e is not None else None
            self.stage_s["encode"] += time.perf_counter() - t3
        except BaseException:
            for _ in range(n_host):  # the caller gets none of them
                share.done()
            raise
        return out

"""A baseline JPEG encoder in Warp kernels, for batches of corrected images on the device.

nvImageCodec's GPU encoder serialises at about 900-1,000 1080p images/s on an H100 (session 7),
which caps the folder pipeline. This encoder runs the whole encode as three kernel launches a
batch (:mod:`kernels.jpeg_enc`): DCT and quantisation one thread a block, Huffman coding one
thread a restart segment (:data:`RESTART_MCUS` MCUs; the stream carries a DRI marker, so the
segments are independent), and packing. The host only downloads the packed bytes and writes the
headers. On an H100 it encodes 2,900 1080p images/s, 3.4x nvImageCodec's encoder (session 7).

Tables: libjpeg's, taken from a tiny image libjpeg-turbo (OpenCV) encodes at the same quality
and subsampling: the quantisation tables of that quality and the standard Huffman tables
(T.81 Annex K), so the output decodes like libjpeg-turbo's own at that quality (the DCT is
float32 here, libjpeg's is integer: a code value apart at most in nearly all pixels).
"""
from __future__ import annotations

import functools

import numpy as np

from ._kernels import kernels_module
from .buffers import DeviceBuffers, host_pool
from .jpeg_markers import SUBSAMPLINGS, JpegStream, _segments, subsampling_suffix

__all__ = ["JpegStream", "JpegTables", "WarpJpegEncoder", "jpeg_tables", "SUBSAMPLINGS"]

#: bytes a block may take in a segment's slot on average before the segment goes to another
#: encoder (photos at quality 95 take about 12; pure noise about 60)
SLOT_BYTES_PER_BLOCK = 96
#: MCUs a restart segment (one GPU thread codes one; the stream carries a marker a segment, 2 bytes
#: and at most 7 padding bits: 0.3 % of a 1080p photo at quality 95 for 8)
RESTART_MCUS = 8
#: the largest buffer a launch indexes (Warp's array offsets are 32-bit): larger batches are
#: encoded in parts, and an image too large on its own comes back None
MAX_BUFFER_BYTES = 2 ** 31 - 1


def _zigzag() -> np.ndarray:
    """(64,) the natural (row * 8 + column) index of each zigzag position (the kernels' table
    inverted)."""
    return np.argsort(np.array(kernels_module("jpeg_enc")._zigzag_positions())).astype(np.int32)


ZIGZAG = _zigzag()


def _huffman_codes(counts, symbols, size):
    """(codes, lengths) (size,) of a canonical Huffman table (T.81 Annex C)."""
    codes = np.zeros(size, np.int32)
    lengths = np.zeros(size, np.int32)
    code, k = 0, 0
    for length in range(1, 17):
        for _ in range(counts[length - 1]):
            codes[symbols[k]] = code
            lengths[symbols[k]] = length
            code += 1
            k += 1
        code <<= 1
    return codes, lengths


class JpegTables:
    """Header segments and kernel tables of one quality and subsampling (see :func:`jpeg_tables`).

    Attributes:
        factors: (h, v) luma blocks an MCU.
        qt: (2, 64) float32 quantisation tables (luma, chroma), natural order.
        dc_code, dc_len: (2, 16) int32; ac_code, ac_len: (2, 256) int32.
        dqt, dht: the template's DQT and DHT segments (bytes, with markers).
        sof: the template's SOF0 segment (its size bytes are replaced per image).
        sos: the template's SOS segment.
    """

    def __init__(self, template: bytes, factors):
        self.factors = tuple(factors)
        segs, sos_at = _segments(template)
        qt = {}
        dc, ac = {}, {}
        self.dqt, self.dht, self.sof = b"", b"", None
        for m, s, e in segs:
            body = template[s + 4:e]
            if m == 0xDB:
                self.dqt += template[s:e]
                i = 0
                while i < len(body):
                    pq, tq = body[i] >> 4, body[i] & 15
                    if pq:
                        raise ValueError("16-bit quantisation tables are not supported")
                    vals = np.frombuffer(body[i + 1:i + 65], np.uint8).astype(np.float32)
                    table = np.empty(64, np.float32)
                    table[ZIGZAG] = vals
                    qt[tq] = table
                    i += 65
            elif m == 0xC4:
                self.dht += template[s:e]
                i = 0
                while i < len(body):
                    tc, th = body[i] >> 4, body[i] & 15
                    counts = list(body[i + 1:i + 17])
                    n = sum(counts)
                    symbols = list(body[i + 17:i + 17 + n])
                    (dc if tc == 0 else ac)[th] = _huffman_codes(counts, symbols, 16 if tc == 0 else 256)
                    i += 17 + n
            elif m == 0xC0:
                self.sof = template[s:e]
        end = sos_at + 2 + int.from_bytes(template[sos_at + 2:sos_at + 4], "big")
        self.sos = template[sos_at:end]
        comps = self.sof[10:10 + 9]  # (id, factors, table) x 3
        qsel = [comps[2], comps[5], comps[8]]
        hsel = [self.sos[6], self.sos[8], self.sos[10]]  # (Td << 4 | Ta) of each component
        if qsel[1] != qsel[2] or hsel[1] != hsel[2]:
            raise ValueError("the template's chroma components use different tables")
        self.qt = np.stack([qt[qsel[0]], qt[qsel[1]]])
        self.dc_code = np.stack([dc[hsel[0] >> 4][0], dc[hsel[1] >> 4][0]])
        self.dc_len = np.stack([dc[hsel[0] >> 4][1], dc[hsel[1] >> 4][1]])
        self.ac_code = np.stack([ac[hsel[0] & 15][0], ac[hsel[1] & 15][0]])
        self.ac_len = np.stack([ac[hsel[0] & 15][1], ac[hsel[1] & 15][1]])

    def header(self, width: int, height: int, restart: int) -> bytes:
        """SOI, DQT, SOF0 (this size), DHT, DRI (``restart`` MCUs) and SOS."""
        sof = self.sof[:5] + int(height).to_bytes(2, "big") + int(width).to_bytes(2, "big") + self.sof[9:]
        dri = b"\xff\xdd\x00\x04" + int(restart).to_bytes(2, "big")
        return b"\xff\xd8" + self.dqt + sof + self.dht + dri + self.sos


@functools.lru_cache(maxsize=32)
def jpeg_tables(quality: int, subsampling: str = "4:2:0") -> JpegTables:
    """The tables libjpeg-turbo uses at ``quality`` (1-100) and ``subsampling`` (a key of
    :data:`SUBSAMPLINGS`), read from a 16 x 16 image it encodes (cached)."""
    import cv2

    if subsampling not in SUBSAMPLINGS:
        raise ValueError(f"subsampling must be one of {sorted(SUBSAMPLINGS)}, got {subsampling!r}")
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"quality must be 1..100, got {quality!r}")
    factor = getattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR_" + subsampling_suffix(subsampling))
    ok, buf = cv2.imencode(".jpg", np.full((16, 16, 3), 128, np.uint8),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality), cv2.IMWRITE_JPEG_SAMPLING_FACTOR, factor,
                            cv2.IMWRITE_JPEG_OPTIMIZE, 0, cv2.IMWRITE_JPEG_PROGRESSIVE, 0])
    if not ok:
        raise RuntimeError("libjpeg-turbo could not encode the table template")
    return JpegTables(buf.tobytes(), SUBSAMPLINGS[subsampling])


class WarpJpegEncoder:
    """Baseline JPEG encoding of batches of same-sized RGB uint8 images on one Warp device.

    Args:
        device: the Warp device (CUDA, or the CPU device for tests).
    """

    def __init__(self, device):
        import warp as wp

        self.wp, self.device = wp, device
        self.k = kernels_module("jpeg_enc")
        self._const = {}
        self.buf = DeviceBuffers(wp, device)
        self.stage_s = None  # a dict to collect seconds a stage (synchronising between them)
        self._t = 0.0

    def _tables(self, quality, subsampling):
        key = (int(quality), subsampling)
        if key not in self._const:
            t = jpeg_tables(*key)
            wp, d = self.wp, self.device
            self._const[key] = (t, wp.array(t.qt, dtype=wp.float32, device=d),
                                *(wp.array(a, dtype=int, device=d) for a in (t.dc_code, t.dc_len, t.ac_code, t.ac_len)))
            if d.is_cuda:  # uploaded on the device's current stream; the launches may run on another
                wp.synchronize_stream(wp.get_stream(d))
        return self._const[key]

    @staticmethod
    def _bytes_per_image(h, w, hm, vm):
        """The largest of an image's shares of the launches' buffers (pixels, coefficients, slots)."""
        mcus = -(-w // (8 * hm)) * -(-h // (8 * vm))
        blocks = mcus * (hm * vm + 2)
        r = max(1, min(int(RESTART_MCUS), mcus))
        return max(h * w * 3, blocks * 128, -(-mcus // r) * SLOT_BYTES_PER_BLOCK * r * (hm * vm + 2))

    def _tick(self, name):
        import time

        if self.device.is_cuda:
            self.wp.synchronize_device(self.device)
        now = time.perf_counter()
        if name is not None:
            self.stage_s[name] = self.stage_s.get(name, 0.0) + now - self._t
        self._t = now

    def _check(self, images):
        wp = self.wp
        if not isinstance(images, wp.array) or images.ndim != 4 or images.shape[3] != 3 or images.dtype != wp.uint8:
            raise ValueError(f"images must be a (N, H, W, 3) uint8 Warp array, got "
                             f"{getattr(images, 'shape', None)} {getattr(images, 'dtype', type(images))}")
        if not images.is_contiguous:
            raise ValueError("images must be contiguous")
        if images.device != self.device:
            raise ValueError(f"images are on {images.device}, the encoder on {self.device}")

    def _coefficients(self, images, t, qt, stream=None):
        """(coef (N * B, 64) int16 Warp array, MCUs across, MCUs down, blocks an image), the DCT
        launched on ``stream`` (None: the device's current one)."""
        wp = self.wp
        n, h, w, _ = images.shape
        hm, vm = t.factors
        mx, my = -(-w // (8 * hm)), -(-h // (8 * vm))
        bpi = mx * my * (hm * vm + 2)
        flat = wp.array(ptr=images.ptr, dtype=wp.uint8, shape=(n * h * w * 3,), device=self.device)
        coef = self.buf.get("coef", (n * bpi, 64), wp.int16)
        wp.launch(self.k.fdct_quant, dim=n * bpi, device=self.device, stream=stream,
                  inputs=[flat, h, w, mx, hm, vm, bpi, qt], outputs=[coef])
        return coef, mx, my, bpi

    def quantised(self, images, quality: int = 95, subsampling: str = "4:2:0"):
        """The quantised DCT coefficients the encoder codes: (N, MCUs, blocks an MCU, 64) int16 in
        zigzag order, MCUs row by row, an MCU's luma blocks row by row, then Cb, Cr."""
        self._check(images)
        t, qt = self._tables(quality, subsampling)[:2]
        coef, mx, my, bpi = self._coefficients(images, t, qt)
        return self.buf.download(coef).reshape(images.shape[0], mx * my, -1, 64).copy()

    def encode(self, images, quality: int = 95, subsampling: str = "4:2:0", stream=None, as_parts=False) -> list:
        """Encode ``images``, a Warp array (N, H, W, 3) uint8 RGB, contiguous, on this device.

        ``stream``: a Warp stream of the device to run on (None: its current stream). Every copy
        and launch names it: a device's current stream is one for every thread, so encoders in
        threads of their own pass theirs.
        ``as_parts``: return :class:`JpegStream` objects instead of bytes (no joining on the host).

        Returns (N,) JPEG streams (bytes; a JFIF-free header: add metadata with
        :func:`compcal_gpu.jpeg_markers.with_segments`), None for an image whose entropy-coded data
        outgrew its slots (pure noise, say: encode that one elsewhere).
        """
        wp, k = self.wp, self.k
        if stream is None and self.device.is_cuda:
            stream = wp.get_stream(self.device)
        self._check(images)
        n, h, w, _ = images.shape
        t, qt, dcc, dcl, acc, acl = self._tables(quality, subsampling)
        hm, vm = t.factors
        per_image = self._bytes_per_image(h, w, hm, vm)
        if per_image > MAX_BUFFER_BYTES:
            return [None] * n
        part = max(1, MAX_BUFFER_BYTES // per_image)
        if n > part:
            out = []
            for i in range(0, n, part):
                out += self.encode(images[i:min(i + part, n)], quality, subsampling, stream, as_parts)
            return out
        prof = self.stage_s is not None
        tick = self._tick if prof else (lambda name: None)
        tick(None)
        coef, mx, my, bpi = self._coefficients(images, t, qt, stream)
        tick("dct")
        mcus = mx * my
        r = max(1, min(int(RESTART_MCUS), mcus))
        n_seg = -(-mcus // r)
        cap = SLOT_BYTES_PER_BLOCK * r * (hm * vm + 2)
        seg = self.buf.get("seg", (n * n_seg * cap,), wp.uint8)
        seg_len = self.buf.get("seg_len", (n * n_seg,), int)
        wp.launch(k.huffman, dim=n * n_seg, device=self.device, stream=stream,
                  inputs=[coef, mcus, r, n_seg, hm, vm, bpi, dcc, dcl, acc, acl, cap], outputs=[seg, seg_len])
        tick("huffman")
        lengths = self.buf.download(seg_len, stream).reshape(n, n_seg).astype(np.int64)
        bad = (lengths < 0).any(axis=1)
        sizes = np.where(lengths < 0, 0, lengths)
        sizes[:, :-1] += 2  # the RST markers
        sizes[bad] = 0
        offsets = np.concatenate([[0], np.cumsum(sizes.ravel())])
        total = int(offsets[-1])
        out = [None] * n
        if total:
            good_len = np.where(bad[:, None], 0, lengths).ravel().astype(np.int32)
            packed = self.buf.get("packed", (total,), wp.uint8)
            wp.launch(k.pack, dim=n * n_seg, device=self.device, stream=stream,
                      inputs=[seg, self.buf.upload("good_len", good_len, int, stream), cap, n_seg,
                              self.buf.upload("offsets", offsets[:-1].astype(np.int32), int, stream)],
                      outputs=[packed])
            tick("pack")
            block = None
            if self.device.is_cuda:  # into a pinned host block, for full-speed downloads
                block = host_pool(True).take(total, users=max(1, int((~bad).sum())) if as_parts else 1)
                wp.copy(block.array, packed, count=total, stream=stream)
                wp.synchronize_stream(stream)
                data = memoryview(block.view)
            else:
                data = memoryview(packed.numpy()[:total].copy())
            tick("download")
            head = t.header(w, h, r)
            for i in range(n):
                if not bad[i]:
                    a, b = offsets[i * n_seg], offsets[(i + 1) * n_seg]
                    # as parts, each stream holds the block until it is written (JpegStream.release)
                    out[i] = JpegStream(head, data[a:b], block) if as_parts else b"".join((head, data[a:b], JpegStream.EOI))
            if block is not None and not as_parts:
                block.release()
            tick("assemble")
        return out

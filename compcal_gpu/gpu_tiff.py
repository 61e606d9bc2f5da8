"""TIFF in, TIFF out on the GPU: the strips of a batch of files are decoded, corrected and
encoded again in device memory (:mod:`kernels.tiff_lzw`), so the host only reads and writes
bytes. OpenImageIO's LZW encoder costs a host core about 130-160 ms a 1080p 16-bit RGB file
(session 5), as much as OpenCV's whole read + remap + write; here one thread codes one strip.

What it takes: see :func:`compcal_gpu.tiff_file.read_layout` (uncompressed or LZW, 8/16-bit,
1-4 samples, contiguous strips, no sub-IFDs); other TIFFs take the host path. The output keeps
the input's byte order, compression, predictor and every tag (see
:func:`~compcal_gpu.tiff_file.tiff_parts`); its strips hold as many rows as the input's where
those hold at most :data:`KEEP_STRIP_BYTES`, else about :data:`STRIP_BYTES` (libtiff's
default size), since a strip is a GPU thread's work. The pixels are not rotated: the
Orientation tag stays true.

On Warp's CPU device the same kernels run (how CI tests this path).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from ._kernels import kernels_module
from .buffers import DeviceBuffers, host_pool
from .multi import IdlePool
from .tiff_file import TiffLayout, read_layout, strip_bytes, tiff_parts

__all__ = ["TiffCodec", "TiffItem", "TiffOutput", "read_tiff", "take_tiff_codec", "give_tiff_codec",
           "KEEP_STRIP_BYTES", "STRIP_BYTES"]

#: the output keeps the input's rows a strip where its strips hold at most this many bytes
KEEP_STRIP_BYTES = 1 << 16
#: else strips of about this many bytes (libtiff's TIFFDefaultStripSize aims at 8 KiB)
STRIP_BYTES = 8192
#: the largest buffer a launch indexes (Warp's array offsets are 32-bit): larger batches run in parts
MAX_BUFFER_BYTES = 2 ** 31 - 1


@dataclass
class TiffItem:
    """A TIFF read for the GPU path: its bytes in a lent host block, and its layout."""

    block: object  # buffers.HostBlock holding the file
    layout: TiffLayout

    @property
    def key(self) -> tuple:
        """What a batch's files share: size, samples, sample size, coding and byte order."""
        L = self.layout
        return L.shape + (L.bps, L.compression, L.predictor, L.big, L.rows_per_strip)


@dataclass
class TiffOutput:
    """A corrected TIFF: its file parts (header, strips, IFD) and the host block the strips lie in
    (``block.release()`` once written)."""

    parts: list
    block: object

    @property
    def nbytes(self) -> int:
        return sum(len(p) for p in self.parts)


def read_tiff(path, pinned: bool) -> TiffItem:
    """Read ``path`` into a host block (pinned for uploads where ``pinned``) and parse its layout.

    Raises:
        NotForGpu: a TIFF the GPU path does not take (the block is given back).
        OSError: the file cannot be read."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        block = host_pool(pinned).take(size)
        try:
            got = f.readinto(memoryview(block.view))
            if got != size:
                raise OSError(f"{path}: read {got} of {size} bytes")
            layout = read_layout(block.view, kernels_module("tiff_lzw").MAX_STRIP_BYTES)
        except BaseException:
            block.release()
            raise
    return TiffItem(block, layout)


def output_rows_per_strip(layout: TiffLayout, row_bytes: int) -> int:
    """Rows a strip of the output whose rows hold ``row_bytes`` bytes (see the module text)."""
    if layout.rows_per_strip * row_bytes <= KEEP_STRIP_BYTES:
        return layout.rows_per_strip
    return max(1, STRIP_BYTES // row_bytes)


_pool = IdlePool()  # idle TiffCodec objects by device


def take_tiff_codec(device) -> "TiffCodec":
    """An idle :class:`TiffCodec` for ``device`` from the process-wide pool (give it back with
    :func:`give_tiff_codec`)."""
    return _pool.take(str(device), lambda: TiffCodec(device))


def give_tiff_codec(codec: "TiffCodec") -> None:
    _pool.give(str(codec.device), codec)


class TiffCodec:
    """Batched decode -> correct -> encode of same-layout TIFFs on one device, for one thread at a
    time (its own scratch buffers and, on CUDA, stream; see :func:`take_tiff_codec`).

    Args:
        device: the Warp device.
    """

    def __init__(self, device):
        from .correct import _wp

        self.wp, self.device = _wp(), device
        self.k = kernels_module("tiff_lzw")
        self.buf = DeviceBuffers(self.wp, device)
        self.stream = self.wp.Stream(device) if device.is_cuda else None
        self.pool = host_pool(bool(device.is_cuda))
        # seconds in each stage of run (decode: upload and decoding kernels; encode: the encoding
        # kernels, download and the files' parts)
        self.stage_s = {"decode": 0.0, "correct": 0.0, "encode": 0.0}

    def _sync(self):
        if self.device.is_cuda:
            self.wp.synchronize_stream(self.stream)

    @staticmethod
    def _bytes_per_image(layout: TiffLayout, out_shape) -> int:
        """The largest of an image's shares of the launches' buffers (file, samples, tables, slots)."""
        h = layout.height
        row_out = out_shape[2] * layout.channels * layout.bps
        rps = output_rows_per_strip(layout, row_out)
        strips_in, strips_out = -(-h // layout.rows_per_strip), -(-out_shape[1] // rps)
        return max(2 * h * layout.row_bytes + (1 << 16), 4 * 4096 * strips_in,
                   4 * kernels_module("tiff_lzw").HASH_SLOTS * strips_out, strips_out * _slot_bytes(rps * row_out))

    def run(self, correctors, items: list, keep_tags: bool = True) -> list:
        """Correct ``items`` (:class:`TiffItem` of one :attr:`TiffItem.key`) with ``correctors`` (a
        :class:`~compcal_gpu.multi.CorrectorCache`); ``keep_tags``: keep every tag of the input
        (False: only those that describe the pixels). Returns (N,) :class:`TiffOutput`, None
        where a file's strips could not be decoded (the host path then reads it and words the
        error). The items' blocks are released."""
        try:
            layout = items[0].layout
            corr = correctors.get(self.device, (1,) + layout.shape, layout.dtype)
            part = max(1, MAX_BUFFER_BYTES // self._bytes_per_image(layout, corr.output_shape))
            out = []
            for i in range(0, len(items), part):
                out += self._run(correctors, items[i:i + part], keep_tags)
            return out
        finally:
            self._sync()  # the uploads from the items' blocks are over
            for it in items:
                it.block.release()

    def _run(self, correctors, items, keep_tags):
        # every copy and launch names the codec's stream: Warp's current stream of a device (what
        # wp.ScopedStream sets, and what a launch without one takes) is one for all threads, so
        # two workers on a device would run parts of their batches on each other's streams,
        # unordered (H100, session 19: LZW streams libtiff could not read)
        wp, d = self.wp, self.device
        t0 = time.perf_counter()
        src, status = self._decode(items)
        t1 = time.perf_counter()
        self.stage_s["decode"] += t1 - t0
        layout = items[0].layout
        n, (h, w, c) = len(items), layout.shape
        corr = correctors.get(d, (n, h, w, c), layout.dtype)
        img = wp.array(ptr=src.ptr, dtype=corr.wp_dtype, shape=(n, h, w, c), device=d)
        _, ho, wo, _ = corr.output_shape
        dst = self.buf.get("dst", (n, ho, wo, c), corr.wp_dtype)
        corr.launch(img, dst, stream=self.stream)
        t2 = time.perf_counter()
        self.stage_s["correct"] += t2 - t1
        out = self._encode(items, dst, status, keep_tags)
        self.stage_s["encode"] += time.perf_counter() - t2
        return out

    def _decode(self, items):
        """Upload the files and decode their strips into (N * H * row bytes,) native samples; returns
        (that array, the per-strip status array or None)."""
        wp, k = self.wp, self.k
        layout = items[0].layout
        n, h, row = len(items), layout.height, layout.row_bytes
        sizes = np.array([it.block.view.size for it in items], np.int64)
        bases = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        up = self.buf.get("up", (int(sizes.sum()),), wp.uint8)
        for it, b, s in zip(items, bases, sizes):
            wp.copy(up, it.block.array, dest_offset=int(b), count=int(s), stream=self.stream)
        src = self.buf.get("src", (n * h * row,), wp.uint8)
        rps = layout.rows_per_strip
        strips = -(-h // rps)
        r = np.arange(h)
        if layout.compression == 5:
            first = np.arange(strips) * rps
            s_src = np.concatenate([b + it.layout.offsets for it, b in zip(items, bases)])
            s_len = np.concatenate([it.layout.counts for it in items])
            s_dst = (np.arange(n)[:, None] * (h * row) + first[None] * row).ravel()
            s_size = np.tile(strip_bytes(h, rps, row), n)
            S = n * strips
            raw = self.buf.get("raw", (n * h * row,), wp.uint8)
            status = self.buf.get("status", (S,), int)
            wp.launch(k.lzw_decode, dim=S, device=self.device, stream=self.stream,
                      inputs=[up, *(self.buf.upload(name, a.astype(np.int32), int, self.stream) for name, a in
                                    (("s_src", s_src), ("s_len", s_len), ("s_dst", s_dst), ("s_size", s_size))),
                              self.buf.get("dtable", (4096 * S,), wp.uint32)],
                      outputs=[raw, status])
            row_src = (np.arange(n * h) * row).astype(np.int32)
            data, predictor = raw, layout.predictor
        else:
            row_src = np.concatenate([b + it.layout.offsets[r // rps] + (r % rps) * row
                                      for it, b in zip(items, bases)]).astype(np.int32)
            data, predictor, status = up, 1, None
        wp.launch(k.rows_in, dim=n * h, device=self.device, stream=self.stream,
                  inputs=[data, self.buf.upload("row_src", row_src, int, self.stream), layout.width * layout.channels,
                          layout.channels, layout.bps, predictor, int(layout.big)], outputs=[src])
        return src, status

    def _encode(self, items, dst, status, keep_tags):
        """Encode the corrected (N, Ho, Wo, C) batch ``dst`` as each input is coded; the files' parts."""
        wp, k = self.wp, self.k
        layout = items[0].layout
        n, ho, wo, c = dst.shape
        bps = layout.bps
        row = wo * c * bps
        rps = output_rows_per_strip(layout, row)
        strips = -(-ho // rps)
        S = n * strips
        flat = wp.array(ptr=dst.ptr, dtype=wp.uint8, shape=(n * ho * row,), device=self.device)
        if layout.compression == 5:
            cap = _slot_bytes(rps * row)
            table = self.buf.get("etable", (k.HASH_SLOTS * S,), wp.uint32)
            wp.launch(k.zero_words, dim=table.size, device=self.device, stream=self.stream, inputs=[table])
            slots = self.buf.get("slots", (S * cap,), wp.uint8)
            slot_len = self.buf.get("slot_len", (S,), int)
            wp.launch(k.lzw_encode, dim=S, device=self.device, stream=self.stream,
                      inputs=[flat, ho, wo * c, c, bps, layout.predictor, int(layout.big), rps, strips, table, cap],
                      outputs=[slots, slot_len])
            lengths = self.buf.download(slot_len, self.stream).reshape(n, strips).astype(np.int64)
        else:
            lengths = np.tile(strip_bytes(ho, rps, row), (n, 1))
        bad = (lengths < 0).any(axis=1)
        if status is not None:
            bad |= (self.buf.download(status, self.stream).reshape(n, -1) != 0).any(axis=1)
        lengths[bad] = 0
        offsets = np.concatenate([[0], np.cumsum(lengths.ravel())])
        total = int(offsets[-1])
        packed = self.buf.get("packed", (max(total, 1),), wp.uint8)
        if total and layout.compression == 5:
            wp.launch(k.pack, dim=S * k.LANES, device=self.device, stream=self.stream,
                      inputs=[slots, self.buf.upload("lens", lengths.ravel().astype(np.int32), int, self.stream), cap,
                              self.buf.upload("offs", offsets[:-1].astype(np.int32), int, self.stream)],
                      outputs=[packed])
        elif total:  # uncompressed: no image is bad
            row_dst = (np.arange(n * ho) * row).astype(np.int32)
            wp.launch(k.rows_out, dim=n * ho, device=self.device, stream=self.stream,
                      inputs=[flat, wo * c, bps, int(layout.big), self.buf.upload("row_dst", row_dst, int, self.stream)],
                      outputs=[packed])
        good = int((~bad).sum())
        out = [None] * n
        if not good:
            return out
        block = self.pool.take(total, users=good)
        wp.copy(block.array, packed, count=total, stream=self.stream)
        self._sync()
        for i, it in enumerate(items):
            if not bad[i]:
                a, b = offsets[i * strips], offsets[(i + 1) * strips]
                out[i] = TiffOutput(tiff_parts(it.layout, wo, ho, rps, lengths[i], memoryview(block.view[a:b]),
                                               keep_tags), block)
        return out


def _slot_bytes(strip_bytes: int) -> int:
    """A strip's LZW slot: at most one 12-bit code a byte, a Clear code every 3,836 codes, the
    first Clear and the end code, padding."""
    return strip_bytes + strip_bytes // 2 + strip_bytes // 1024 + 16

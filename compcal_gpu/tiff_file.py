"""The TIFF container for the GPU TIFF path: read a file's strip layout and tags, write a file of
new strips with the input's tags.

:func:`read_layout` takes what the GPU codec (:mod:`compcal_gpu.gpu_tiff`) decodes: a classic
TIFF (not BigTIFF) of one image, strips of contiguous samples (not tiles, not planar), 8 or 16
unsigned bits a sample, 1-4 samples a pixel, grey or RGB, uncompressed or LZW (new style) with
or without the horizontal predictor, and no sub-IFDs (EXIF, GPS, SubIFDs: their inner offsets
would have to be moved). Anything else raises :class:`NotForGpu`, and the file goes to the
host's OpenImageIO path, which reads it or words the error.

:func:`tiff_parts` writes header, strips and IFD in the input's byte order, keeping every tag of
the input byte for byte (description, resolution, orientation, ICC profile, XMP, software, ...)
except the ones that describe the new strips and size.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

__all__ = ["NotForGpu", "TiffLayout", "read_layout", "strip_bytes", "tiff_parts", "TIFF_EXTENSIONS"]

TIFF_EXTENSIONS = (".tif", ".tiff")
#: bytes of a value of each TIFF field type (BYTE, ASCII, SHORT, LONG, RATIONAL, SBYTE, UNDEFINED,
#: SSHORT, SLONG, SRATIONAL, FLOAT, DOUBLE)
TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8}
WIDTH, HEIGHT, BITS, COMPRESSION, PHOTOMETRIC, FILL_ORDER = 256, 257, 258, 259, 262, 266
STRIP_OFFSETS, SAMPLES, ROWS_PER_STRIP, STRIP_COUNTS, PLANAR, PREDICTOR = 273, 277, 278, 279, 284, 317
SAMPLE_FORMAT = 339
#: tags whose values point into the file (or describe a layout we replace): never copied
LAYOUT_TAGS = {WIDTH, HEIGHT, STRIP_OFFSETS, ROWS_PER_STRIP, STRIP_COUNTS, 288, 289}
#: tags the GPU path does not take (tiles, sub-IFDs, JPEG tables, ...)
#: tags kept without metadata (they describe the pixels)
PIXEL_TAGS = {BITS, PHOTOMETRIC, SAMPLES, PLANAR, 338, SAMPLE_FORMAT}
NOT_TAKEN = {322: "tiled", 323: "tiled", 324: "tiled", 325: "tiled", 330: "SubIFDs", 34665: "an EXIF IFD",
             34853: "a GPS IFD", 40965: "an interoperability IFD", 347: "JPEG tables", 530: "YCbCr subsampling"}


class NotForGpu(ValueError):
    """A TIFF the GPU path does not decode (the message says why); the host path takes it."""


@dataclass
class TiffLayout:
    """A TIFF's first image as the GPU path sees it.

    Attributes:
        big: most significant byte first ("MM").
        width, height, channels: the image's size and samples a pixel.
        bps: bytes a sample (1 or 2).
        compression: 1 (none) or 5 (LZW); predictor: 1 (none) or 2 (horizontal differencing).
        rows_per_strip: rows a strip (the last may hold fewer).
        offsets, counts: (strips,) int64 each strip's byte offset and coded length in the file.
        entries: [(tag, type, count, value bytes in the file's order)] every other tag.
    """

    big: bool
    width: int
    height: int
    channels: int
    bps: int
    compression: int
    predictor: int
    rows_per_strip: int
    offsets: np.ndarray
    counts: np.ndarray
    entries: list

    @property
    def row_bytes(self) -> int:
        return self.width * self.channels * self.bps

    @property
    def dtype(self):
        return np.dtype(np.uint8 if self.bps == 1 else np.uint16)

    @property
    def shape(self) -> tuple:
        return (self.height, self.width, self.channels)


def strip_bytes(height: int, rows_per_strip: int, row_bytes: int) -> np.ndarray:
    """(strips,) int64 the uncoded bytes of each strip of an image (the last may hold fewer rows)."""
    first = np.arange(-(-height // rows_per_strip), dtype=np.int64) * rows_per_strip
    return np.minimum(rows_per_strip, height - first) * row_bytes


def _values(order, typ, count, raw):
    """A field's values as ints (integer types only)."""
    codes = {1: "B", 3: "H", 4: "I", 6: "b", 8: "h", 9: "i"}
    if typ not in codes:
        raise NotForGpu(f"field type {typ} where integers were expected")
    return list(struct.unpack(order + codes[typ] * count, raw))


def read_layout(data, max_strip_bytes=None) -> TiffLayout:
    """The layout of the TIFF in ``data`` (bytes-like).

    ``max_strip_bytes``: the largest decoded strip the decoder takes (None: no limit).

    Raises:
        NotForGpu: not a TIFF, or one the GPU path does not take (see the module text).
    """
    mv = memoryview(data)
    if len(mv) < 8 or bytes(mv[:2]) not in (b"II", b"MM"):
        raise NotForGpu("not a TIFF file")
    order = "<" if bytes(mv[:2]) == b"II" else ">"
    magic, ifd = struct.unpack(order + "HI", mv[2:8])
    if magic != 42:
        raise NotForGpu("BigTIFF or not a TIFF file" if magic == 43 else "not a TIFF file")
    if ifd + 2 > len(mv):
        raise NotForGpu("the first IFD lies beyond the end of the file")
    (n,) = struct.unpack(order + "H", mv[ifd:ifd + 2])
    end = ifd + 2 + 12 * n
    if end + 4 > len(mv):
        raise NotForGpu("the IFD runs past the end of the file")
    (next_ifd,) = struct.unpack(order + "I", mv[end:end + 4])
    if next_ifd:
        raise NotForGpu("more than one image in the file")
    fields, entries = {}, []
    for k in range(n):
        tag, typ, count = struct.unpack(order + "HHI", mv[ifd + 2 + 12 * k:ifd + 10 + 12 * k])
        if tag in NOT_TAKEN:
            raise NotForGpu(NOT_TAKEN[tag])
        if typ not in TYPE_SIZES:
            raise NotForGpu(f"tag {tag} has field type {typ}")
        size = TYPE_SIZES[typ] * count
        at = ifd + 10 + 12 * k
        if size > 4:
            (at,) = struct.unpack(order + "I", mv[at:at + 4])
            if at + size > len(mv):
                raise NotForGpu(f"tag {tag}'s values lie beyond the end of the file")
        raw = bytes(mv[at:at + size])
        fields[tag] = (typ, count, raw)
        if tag not in LAYOUT_TAGS:
            entries.append((tag, typ, count, raw))

    def ints(tag, default=None):
        if tag not in fields:
            if default is None:
                raise NotForGpu(f"tag {tag} is missing")
            return default
        return _values(order, *fields[tag])

    width, height = ints(WIDTH)[0], ints(HEIGHT)[0]
    channels = ints(SAMPLES, [1])[0]
    bits = ints(BITS, [1])
    compression = ints(COMPRESSION, [1])[0]
    predictor = ints(PREDICTOR, [1])[0]
    photometric = ints(PHOTOMETRIC)[0]
    if width < 1 or height < 1:
        raise NotForGpu(f"the image is {width}x{height}")
    if not 1 <= channels <= 4:
        raise NotForGpu(f"{channels} samples a pixel")
    if len(set(bits)) != 1 or bits[0] not in (8, 16):
        raise NotForGpu(f"{bits} bits a sample")
    if set(ints(SAMPLE_FORMAT, [1])) != {1}:
        raise NotForGpu("samples that are not unsigned integers")
    if ints(PLANAR, [1])[0] != 1:
        raise NotForGpu("planar samples")
    if ints(FILL_ORDER, [1])[0] != 1:
        raise NotForGpu("bits in reverse order (FillOrder 2)")
    if photometric not in (0, 1, 2):
        raise NotForGpu(f"photometric interpretation {photometric} (not grey or RGB)")
    if compression not in (1, 5):
        raise NotForGpu(f"compression {compression} (the GPU path codes none and LZW)")
    if compression == 5 and predictor not in (1, 2):
        raise NotForGpu(f"predictor {predictor}")
    rps = min(ints(ROWS_PER_STRIP, [height])[0], height)
    offsets = np.array(ints(STRIP_OFFSETS), np.int64)
    counts = np.array(ints(STRIP_COUNTS), np.int64)
    strips = -(-height // max(rps, 1))
    if rps < 1 or len(offsets) != strips or len(counts) != strips:
        raise NotForGpu(f"{len(offsets)} strip offsets and {len(counts)} lengths for {strips} strips")
    if np.any(offsets < 0) or np.any(counts < 0) or np.any(offsets + counts > len(mv)):
        raise NotForGpu("strips lie beyond the end of the file")
    layout = TiffLayout(order == ">", width, height, channels, bits[0] // 8, compression,
                        predictor if compression == 5 else 1, rps, offsets, counts, entries)
    if max_strip_bytes is not None and rps * layout.row_bytes > max_strip_bytes:
        raise NotForGpu(f"strips of {rps * layout.row_bytes} bytes (the decoder takes {max_strip_bytes})")
    if compression == 1 and np.any(counts < strip_bytes(height, rps, layout.row_bytes)):
        raise NotForGpu("uncompressed strips shorter than their rows")
    if compression == 5 and counts[0] >= 2 and mv[offsets[0]] == 0 and mv[offsets[0] + 1] & 1:
        raise NotForGpu("old-style LZW (libtiff before 5.0)")
    return layout


def tiff_parts(layout: TiffLayout, width: int, height: int, rows_per_strip: int, counts, data,
               keep_tags: bool = True) -> list:
    """The parts of a TIFF file (written one after another): header, ``data`` (the strips end to
    end, any bytes-like), IFD.

    Args:
        layout: the input's layout: byte order, channels, sample size, compression, predictor
            and every other tag come from it.
        width, height, rows_per_strip: the new image's.
        counts: (strips,) each new strip's length in ``data``.
        keep_tags: False keeps only the tags that describe the pixels (no metadata).
    """
    order = ">" if layout.big else "<"
    counts = np.asarray(counts, np.int64)
    offsets = 8 + np.concatenate([[0], np.cumsum(counts)[:-1]])
    data_len = int(counts.sum())
    if 8 + data_len + 2 ** 20 > 2 ** 32:
        raise ValueError(f"{data_len} bytes of strips do not fit a classic TIFF")
    entries = [e for e in layout.entries if e[0] not in (COMPRESSION, PREDICTOR)
               and (keep_tags or e[0] in PIXEL_TAGS)]
    entries += [(COMPRESSION, 3, 1, struct.pack(order + "H", layout.compression))]
    if layout.compression == 5:
        entries += [(PREDICTOR, 3, 1, struct.pack(order + "H", layout.predictor))]
    entries += [(WIDTH, 4, 1, struct.pack(order + "I", width)), (HEIGHT, 4, 1, struct.pack(order + "I", height)),
                (ROWS_PER_STRIP, 4, 1, struct.pack(order + "I", rows_per_strip)),
                (STRIP_OFFSETS, 4, len(offsets), offsets.astype(order + "u4").tobytes()),
                (STRIP_COUNTS, 4, len(counts), counts.astype(order + "u4").tobytes())]
    entries.sort(key=lambda e: e[0])
    ifd_at = 8 + data_len + (data_len & 1)
    blobs_at = ifd_at + 2 + 12 * len(entries) + 4
    ifd, blobs = [struct.pack(order + "H", len(entries))], []
    at = blobs_at
    for tag, typ, count, raw in entries:
        if len(raw) <= 4:
            ifd.append(struct.pack(order + "HHI", tag, typ, count) + raw.ljust(4, b"\0"))
        else:
            ifd.append(struct.pack(order + "HHII", tag, typ, count, at))
            blobs.append(raw + b"\0" * (len(raw) & 1))
            at += len(raw) + (len(raw) & 1)
    ifd.append(b"\0\0\0\0")
    head = (b"MM" if layout.big else b"II") + struct.pack(order + "HI", 42, ifd_at)
    tail = b"\0" * (data_len & 1) + b"".join(ifd) + b"".join(blobs)
    return [head, data, tail]

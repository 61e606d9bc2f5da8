"""JPEG streams as marker segments: the header's segments up to the scan, the application and
comment segments (metadata), the frame header (size, components, precision, coding, chroma
subsampling), and re-assembly with another stream's metadata. Pure Python on bytes: no decoder.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from .tiff_file import int_values, read_ifd, read_tiff_header

__all__ = ["FrameHeader", "JPEG_EXTENSIONS", "JpegStream", "SUBSAMPLINGS", "app_segments", "frame_header", "read_header",
           "scan_damage", "subsampling_suffix", "with_segments", "without_exif_thumbnail"]

#: file name extensions of JPEG (JFIF/EXIF) files, lower case
JPEG_EXTENSIONS = (".jpg", ".jpeg", ".jpe", ".jfif", ".jif", ".jfi")
_SOI, _SOS, _EOI = 0xD8, 0xDA, 0xD9
_STANDALONE = {0x01} | set(range(0xD0, 0xD8))  # TEM, RSTn: no length field
#: segments that may stand between the scans of a stream (progressive JPEG: tables, restart
#: interval, comments; DNL after the first scan)
_BETWEEN_SCANS = {0xC4, 0xCC, 0xDB, 0xDC, 0xDD, 0xFE} | set(range(0xE0, 0xF0))


def _segments(data: bytes):
    """(marker, start, end) of each marker segment from SOI up to (not including) SOS.

    Raises ``ValueError`` for data that is not a JPEG stream or whose header is cut short."""
    if len(data) < 4 or data[0] != 0xFF or data[1] != _SOI:
        raise ValueError("not a JPEG stream (no SOI marker)")
    out, i, n = [], 2, len(data)
    while True:
        while i < n and data[i] == 0xFF and i + 1 < n and data[i + 1] == 0xFF:
            i += 1  # fill bytes
        if i + 1 >= n or data[i] != 0xFF:
            raise ValueError(f"JPEG header is corrupt at byte {i}")
        m = data[i + 1]
        if m == _SOS or m == _EOI:
            return out, i
        if m in _STANDALONE:
            out.append((m, i, i + 2))
            i += 2
            continue
        if i + 4 > n:
            raise ValueError("JPEG header is cut short")
        end = i + 2 + int.from_bytes(data[i + 2:i + 4], "big")
        if end > n or end < i + 4:
            raise ValueError(f"JPEG segment at byte {i} runs past the end")
        out.append((m, i, end))
        i = end


def _is_meta(marker: int) -> bool:
    return 0xE0 <= marker <= 0xEF or marker == 0xFE  # APP0..APP15, COM


def app_segments(data: bytes) -> list[bytes]:
    """The application (APP0..APP15) and comment segments of a JPEG stream's header, each with its
    marker and length, in file order.

    Raises:
        ValueError: ``data`` is not a JPEG stream or its header is corrupt."""
    return _meta(data, _segments(data)[0])


def _meta(data, segs):
    return [bytes(data[s:e]) for m, s, e in segs if _is_meta(m)]


#: OpenImageIO's ``jpeg:subsampling`` names -> luma blocks an MCU (across, down), chroma 1 x 1
SUBSAMPLINGS = {"4:4:4": (1, 1), "4:2:2": (2, 1), "4:2:0": (2, 2), "4:4:0": (1, 2), "4:1:1": (4, 1)}
_FACTORS = {v: k for k, v in SUBSAMPLINGS.items()}


def subsampling_suffix(name) -> str:
    """The suffix of OpenCV's sampling-factor and nvImageCodec's chroma-subsampling constants for
    a subsampling name (``"4:2:2"`` -> ``"422"``); 4:2:0's for None or a name not in
    :data:`SUBSAMPLINGS`."""
    return (name if name in SUBSAMPLINGS else "4:2:0").replace(":", "")


@dataclass
class FrameHeader:
    """What a JPEG's frame header (SOF) says: size, components, sample precision, whether it is
    baseline / extended / progressive Huffman coding (SOF0-2, what nvImageCodec decodes), and the
    chroma subsampling as OpenImageIO names it (None when it has no such name), and what is wrong
    in the scans' marker structure, a stream cut short included (:func:`scan_damage`)."""

    width: int
    height: int
    components: int
    precision: int
    huffman_dct: bool
    subsampling: str | None
    damage: str | None = None  # what :func:`scan_damage` found wrong in the scans, if anything


def frame_header(data: bytes) -> FrameHeader:
    """The frame header of a JPEG stream (read from the bytes, no decoder).

    Raises:
        ValueError: not a JPEG stream, a corrupt header, or no frame header before the scan."""
    return _frame(data, *_segments(data))


def read_header(data: bytes):
    """(:func:`frame_header`, :func:`app_segments`) of a JPEG stream, from one pass over its header.

    Raises:
        ValueError: as :func:`frame_header`."""
    segs, sos = _segments(data)
    return _frame(data, segs, sos), _meta(data, segs)


def _frame(data, segs, sos) -> FrameHeader:
    for m, s, e in segs:
        if 0xC0 <= m <= 0xCF and m not in (0xC4, 0xC8, 0xCC):  # SOFn (not DHT, JPG, DAC)
            if e - s < 10:
                raise ValueError(f"JPEG frame header at byte {s} is cut short")
            precision, height, width, nc = data[s + 4], int.from_bytes(data[s + 5:s + 7], "big"), \
                int.from_bytes(data[s + 7:s + 9], "big"), data[s + 9]
            if e - s < 10 + 3 * nc:
                raise ValueError(f"JPEG frame header at byte {s} is cut short")
            factors = [(data[s + 11 + 3 * c] >> 4, data[s + 11 + 3 * c] & 15) for c in range(nc)]
            sub = _FACTORS.get(factors[0]) if nc == 3 and factors[1] == factors[2] == (1, 1) else None
            return FrameHeader(width, height, nc, precision, m in (0xC0, 0xC1, 0xC2), sub, scan_damage(data, sos))
    raise ValueError("JPEG stream has no frame header before its scan")


def scan_damage(data: bytes, sos: int) -> str | None:
    """What is wrong with the marker structure of a JPEG stream from its first scan (SOS at byte
    ``sos``) on, or None: each scan's entropy-coded data may hold only stuffed bytes (FF 00), fill
    bytes and restart markers in order (RST0..RST7, cycling); it ends at a marker that may follow
    a scan (another SOS, tables, restart interval, comments, applications: progressive streams)
    or at EOI. A reason starting with ``"cut short"`` means no EOI was reached.

    Catches damage that hits the markers (bit errors that make or break an FF byte, lost restart
    markers, a stream cut short), not errors inside Huffman codes, which only a decoder sees.
    Vectorised over the FF bytes (numpy), about a millisecond a megabyte."""
    a = np.frombuffer(data, np.uint8)
    n = a.size
    ff = np.flatnonzero(a[sos:n - 1] == 0xFF) + sos  # every FF byte with one after it
    nxt = a[ff + 1]
    rst = (nxt >= 0xD0) & (nxt <= 0xD7)
    stops = ff[(nxt != 0x00) & (nxt != 0xFF) & ~rst]  # markers that end a scan (or a fill run)
    rst_at, rst_k = ff[rst], nxt[rst].astype(np.int64) - 0xD0
    i = sos
    while True:  # at a marker that is not in entropy-coded data
        while i + 1 < n and a[i] == 0xFF and a[i + 1] == 0xFF:
            i += 1  # fill bytes
        if i + 1 >= n:
            return "cut short: no end-of-image marker after the scans"
        if a[i] != 0xFF:
            return f"a marker was expected at byte {i}"
        m = int(a[i + 1])
        if m == _EOI:
            return None
        if m != _SOS and m not in _BETWEEN_SCANS:
            return f"invalid marker FF{m:02X} at byte {i}"
        if i + 4 > n:
            return "cut short inside a segment"
        end = i + 2 + (int(a[i + 2]) << 8 | int(a[i + 3]))
        if end > n:
            return "cut short inside a segment"
        if m != _SOS:
            i = end
            continue
        k = np.searchsorted(stops, end)
        if k == stops.size:
            return "cut short: no end-of-image marker after the scans"
        j = int(stops[k])  # the scan's data is end..j
        lo, hi = np.searchsorted(rst_at, [end, j])
        if hi > lo and np.any(rst_k[lo:hi] != np.arange(hi - lo) % 8):
            return f"restart markers out of order in the scan at byte {i}"
        i = j


def without_exif_thumbnail(segment: bytes) -> bytes:
    """``segment`` (a marker segment, as :func:`app_segments` gives them) without its EXIF
    thumbnail, which is the uncorrected picture and what file browsers show for the corrected one.

    An EXIF APP1 segment holds a TIFF structure whose IFD0 links the thumbnail's IFD1 by its
    next-IFD offset (EXIF 2.3, 4.5.2), and IFD1 locates the thumbnail's JPEG stream
    (JPEGInterchangeFormat, ...Length); read with :mod:`compcal_gpu.tiff_file`'s IFD reader. The
    stream's bytes are zeroed and the link set to 0, in place: no offset moves, so every other tag
    stays valid. Any other segment, or EXIF too short to parse, is returned as it is."""
    if len(segment) < 4 + 6 + 8 or segment[1] != 0xE1 or segment[4:10] != b"Exif\0\0":
        return segment
    tiff = 10  # the TIFF header's start in the segment: offsets count from there
    body = bytes(segment[tiff:])

    def read(at, n):
        return body[at:at + n]

    try:
        order, ifd0 = read_tiff_header(read)
        link = ifd0 + 2 + 12 * struct.unpack(order + "H", read(ifd0, 2))[0]
        (ifd1,) = struct.unpack(order + "I", read(link, 4))
    except (ValueError, struct.error):
        return segment
    if not ifd1:
        return segment
    try:
        thumb, _ = read_ifd(read, order, ifd1, len(body))
        tags = {t: int_values(order, y, c, v)[0] for t, y, c, v in thumb if t in (0x0201, 0x0202) and c == 1}
    except (ValueError, struct.error):  # (IFD1 unreadable: the link goes all the same)
        tags = {}
    out = bytearray(segment)
    at, n = tags.get(0x0201), tags.get(0x0202)
    if at is not None and n and tiff + at + n <= len(out):
        out[tiff + at:tiff + at + n] = bytes(n)
    out[tiff + link:tiff + link + 4] = bytes(4)
    return bytes(out)


def with_segments(encoded: bytes, segments) -> bytes:
    """``encoded`` (a JPEG stream) with its own application and comment segments replaced by
    ``segments`` (as :func:`app_segments` returns them), placed right after SOI.

    Raises:
        ValueError: ``encoded`` is not a JPEG stream."""
    segs, sos = _segments(encoded)
    keep = [bytes(encoded[s:e]) for m, s, e in segs if not _is_meta(m)]
    return b"".join([b"\xff\xd8", *segments, *keep, bytes(encoded[sos:])])


class JpegStream:
    """One encoded image as its header (SOI to SOS, bytes) and entropy-coded data (a view into
    its batch's host copy, EOI excluded), so that writers need not join them.

    ``bytes(stream)`` is the whole JPEG stream; :meth:`parts` the pieces to write in order.
    ``block``: the lent host block (:class:`~compcal_gpu.buffers.HostBlock`) the data lies in, if
    any; :meth:`release` gives it back once the stream is written."""

    EOI = b"\xff\xd9"

    def __init__(self, head: bytes, body, block=None):
        self.head, self.body, self.block = head, body, block

    def release(self):
        if self.block is not None:
            self.block.release()
            self.block = None

    def parts(self, head=None) -> list:
        """[header, data, EOI], with ``head`` in place of the header if given."""
        return [self.head if head is None else head, self.body, self.EOI]

    def __bytes__(self):
        return b"".join(self.parts())

    def __len__(self):
        return len(self.head) + len(self.body) + 2

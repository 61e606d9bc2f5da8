"""The TIFF container for the GPU TIFF path: read a file's strip layout and tags, write a file of
new strips with the input's tags.

:func:`read_layout` takes what the GPU codec (:mod:`compcal_gpu.gpu_tiff`) decodes: a classic
TIFF (not BigTIFF) of one image, strips of contiguous samples (not tiles, not planar), 8 or 16
unsigned bits a sample, 1-4 samples a pixel, grey or RGB, uncompressed or LZW (new style) with
or without the horizontal predictor, and no sub-IFDs but the EXIF IFD (GPS, SubIFDs: their inner
offsets would have to be moved; the EXIF IFD's values are read and written anew). Anything else
raises :class:`NotForGpu`, and the file goes to the host's OpenImageIO path, which reads it or
words the error.

:func:`tiff_parts` writes header, strips and IFD in the input's byte order, keeping every tag of
the input byte for byte (description, resolution, orientation, ICC profile, XMP, software, ...)
except the ones that describe the new strips and size, and the EXIF IFD after it.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

__all__ = ["NotForGpu", "TiffLayout", "add_exif", "exif_entries", "int_values", "read_ifd", "read_layout",
           "read_tiff_header", "strip_bytes", "tiff_parts", "TIFF_EXTENSIONS"]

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
NOT_TAKEN = {322: "tiled", 323: "tiled", 324: "tiled", 325: "tiled", 330: "SubIFDs", 34853: "a GPS IFD",
             40965: "an interoperability IFD", 347: "JPEG tables", 530: "YCbCr subsampling"}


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
        exif: the EXIF IFD's entries (the same form, pointers to further IFDs left out), or None.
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
    exif: list | None = None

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


def int_values(order, typ, count, raw):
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

    def read(at, n):
        return bytes(mv[at:at + n])
    try:
        order, ifd = read_tiff_header(read)
        items, next_ifd = read_ifd(read, order, ifd, len(mv), strict=True)
    except (ValueError, struct.error) as exc:
        raise NotForGpu(str(exc)) from None
    if next_ifd:
        raise NotForGpu("more than one image in the file")
    fields, entries, exif = {}, [], None
    for tag, typ, count, raw in items:
        if tag in NOT_TAKEN:
            raise NotForGpu(NOT_TAKEN[tag])
        if tag == EXIF_IFD:  # a pointer: the IFD's entries are kept, to be written anew
            if typ not in (4, 13) or count != 1:
                raise NotForGpu(f"an EXIF IFD pointer of type {typ} and count {count}")
            try:
                exif = _exif_of(read, order, (tag, typ, count, raw), len(mv))
            except (ValueError, struct.error) as exc:
                raise NotForGpu(f"the EXIF IFD: {exc}") from None
        elif typ not in TYPE_SIZES:  # (an offset to an IFD this path would not move)
            raise NotForGpu(f"tag {tag} has field type {typ}")
        else:
            fields[tag] = (typ, count, raw)
            if tag not in LAYOUT_TAGS:
                entries.append((tag, typ, count, raw))

    def ints(tag, default=None):
        if tag not in fields:
            if default is None:
                raise NotForGpu(f"tag {tag} is missing")
            return default
        return int_values(order, *fields[tag])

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
                        predictor if compression == 5 else 1, rps, offsets, counts, entries, exif or None)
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
    ifd_at = 8 + data_len + (data_len & 1)
    head = (b"MM" if layout.big else b"II") + struct.pack(order + "HI", 42, ifd_at)
    if keep_tags and layout.exif:  # IFD0 with the pointer, then the EXIF IFD after it (even offset)
        size0 = len(_ifd_bytes(order, entries + [(EXIF_IFD, 4, 1, b"\0\0\0\0")], ifd_at))
        exif_at = ifd_at + size0 + (size0 & 1)
        block = _ifd_bytes(order, entries + [(EXIF_IFD, 4, 1, struct.pack(order + "I", exif_at))], ifd_at)
        block += b"\0" * (size0 & 1) + _ifd_bytes(order, layout.exif, exif_at)
    else:
        block = _ifd_bytes(order, entries, ifd_at)
    tail = b"\0" * (data_len & 1) + block
    return [head, data, tail]


def _ifd_bytes(order, entries, ifd_at, next_ifd=0) -> bytes:
    """An IFD of ``entries`` ([(tag, type, count, value bytes)], sorted here) placed at file offset
    ``ifd_at``, its out-of-line values right after it (each at an even offset)."""
    entries = sorted(entries, key=lambda e: e[0])
    at = ifd_at + 2 + 12 * len(entries) + 4
    ifd, blobs = [struct.pack(order + "H", len(entries))], []
    for tag, typ, count, raw in entries:
        if len(raw) <= 4:
            ifd.append(struct.pack(order + "HHI", tag, typ, count) + raw.ljust(4, b"\0"))
        else:
            ifd.append(struct.pack(order + "HHII", tag, typ, count, at))
            blobs.append(raw + b"\0" * (len(raw) & 1))
            at += len(raw) + (len(raw) & 1)
    ifd.append(struct.pack(order + "I", next_ifd))
    return b"".join(ifd) + b"".join(blobs)


#: the EXIF IFD's tag in IFD0 (TIFF/EP, EXIF 2.3 4.6.3), and the pointers inside it that name
#: further IFDs (interoperability): not carried, their inner offsets would have to move too
EXIF_IFD, _EXIF_POINTERS = 34665, {40965}
#: bytes of one byte-ordered unit of each field type (RATIONALs are two LONGs); 1: no order
_UNITS = {1: 1, 2: 1, 3: 2, 4: 4, 5: 4, 6: 1, 7: 1, 8: 2, 9: 4, 10: 4, 11: 4, 12: 8, 13: 4}
_SIZES = {**TYPE_SIZES, 13: 4}  # (13: IFD, an offset, TIFF tech note 1)


def read_ifd(read, order, at, size, strict=False):
    """([(tag, type, count, value bytes)], next IFD offset) of the IFD at ``at`` of a file of
    ``size`` bytes that ``read(offset, n)`` reads; ``ValueError`` where it runs past the end.
    An entry of a field type this module does not know is left out, or with ``strict`` a
    ``ValueError``."""
    head = read(at, 2)
    if len(head) < 2:
        raise ValueError("an IFD lies beyond the end of the file")
    (n,) = struct.unpack(order + "H", head)
    body = read(at + 2, 12 * n + 4)
    if len(body) < 12 * n + 4:
        raise ValueError("an IFD runs past the end of the file")
    out = []
    for k in range(n):
        tag, typ, count = struct.unpack(order + "HHI", body[12 * k:12 * k + 8])
        if typ not in _SIZES:
            if strict:
                raise ValueError(f"tag {tag} has field type {typ}")
            continue  # (a type of a later TIFF version: not carried)
        size_v = _SIZES[typ] * count
        raw = body[12 * k + 8:12 * k + 8 + min(size_v, 4)]
        if size_v > 4:
            (off,) = struct.unpack(order + "I", raw)
            if off + size_v > size:
                raise ValueError(f"tag {tag}'s values lie beyond the end of the file")
            raw = read(off, size_v)
        out.append((tag, typ, count, bytes(raw)))
    return out, struct.unpack(order + "I", body[12 * n:])[0]


def _exif_of(read, order, pointer, size) -> list:
    """The EXIF IFD that the IFD0 entry ``pointer`` (34665) points to, less pointers to further IFDs."""
    exif, _ = read_ifd(read, order, struct.unpack(order + "I", pointer[3])[0], size)
    return [e for e in exif if e[0] not in _EXIF_POINTERS]


def read_tiff_header(read):
    """(byte order "<" or ">", IFD0's offset) of a classic TIFF that ``read(offset, n)`` reads;
    ``ValueError`` for anything else."""
    head = read(0, 8)
    if len(head) < 8 or head[:2] not in (b"II", b"MM"):
        raise ValueError("not a TIFF file")
    order = "<" if head[:2] == b"II" else ">"
    magic, ifd0 = struct.unpack(order + "HI", head[2:])
    if magic != 42:
        raise ValueError("BigTIFF or not a TIFF file")
    return order, ifd0


def _file_reader(f):
    """``read(offset, n)`` over the open binary file ``f`` (for :func:`read_ifd`)."""
    def read(at, n):
        f.seek(at)
        return f.read(n)
    return read


def exif_entries(path):
    """(byte order, [(tag, type, count, value bytes)]) of the EXIF IFD of the classic TIFF at
    ``path``, less pointers to further IFDs; None where it has none or is not such a TIFF."""
    try:
        with open(path, "rb") as f:
            size = f.seek(0, 2)
            read = _file_reader(f)
            order, ifd0 = read_tiff_header(read)
            entries, _ = read_ifd(read, order, ifd0, size)
            ptr = [e for e in entries if e[0] == EXIF_IFD and e[1] in (4, 13) and e[2] == 1]
            exif = _exif_of(read, order, ptr[0], size) if ptr else None
    except (OSError, ValueError, struct.error):
        return None
    return (order, exif) if exif else None


def _reorder(raw, typ, src, dst) -> bytes:
    """A field's value bytes from byte order ``src`` into ``dst`` ("<" or ">")."""
    unit = _UNITS[typ]
    if src == dst or unit == 1:
        return raw
    return np.frombuffer(raw, np.dtype(f"u{unit}")).byteswap().tobytes()


def add_exif(path, exif) -> bool:
    """Give the classic TIFF at ``path`` the EXIF IFD ``exif`` (as :func:`exif_entries` reads it
    from the input), in place of the one it has, if any: OpenImageIO's TIFF writer writes a part
    of the ``Exif:`` tags it was given (ExposureTime and FNumber, not ISOSpeedRatings or
    UserComment) and reports "failed TIFFWriteCustomDirectory() of the Exif data". The IFD goes
    at the end of the file, followed by a copy of IFD0 pointing to it, and the header points to
    that copy; nothing already in the file moves, so every offset stays valid. False (nothing
    done) where the file is not a classic TIFF."""
    src_order, entries = exif
    with open(path, "r+b") as f:
        size = f.seek(0, 2)
        read = _file_reader(f)
        try:
            order, ifd0 = read_tiff_header(read)
        except ValueError:
            return False
        (n,) = struct.unpack(order + "H", read(ifd0, 2))
        raw0 = read(ifd0 + 2, 12 * n + 4)
        records = [raw0[12 * k:12 * k + 12] for k in range(n)]
        records = [r for r in records if struct.unpack(order + "H", r[:2])[0] != EXIF_IFD]  # (the writer's own)
        exif_at = size + (size & 1)
        block = _ifd_bytes(order, [(t, y, c, _reorder(v, y, src_order, order)) for t, y, c, v in entries], exif_at)
        new0_at = exif_at + len(block) + (len(block) & 1)
        records.append(struct.pack(order + "HHII", EXIF_IFD, 4, 1, exif_at))
        records.sort(key=lambda r: struct.unpack(order + "H", r[:2])[0])
        new0 = struct.pack(order + "H", len(records)) + b"".join(records) + raw0[12 * n:12 * n + 4]
        f.seek(size)
        f.write(b"\0" * (size & 1) + block + b"\0" * (len(block) & 1) + new0)
        f.seek(4)
        f.write(struct.pack(order + "I", new0_at))
    return True

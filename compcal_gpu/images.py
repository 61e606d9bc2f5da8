"""Image files through OpenImageIO: read in the file's own pixel type, write the same format, bit
depth and channel count with the input's metadata, atomically.

Orientation: a calibration describes the camera's stored pixel grid, so pixels are corrected as
stored and the ``Orientation`` tag (EXIF) is copied unchanged; viewers then turn the corrected
image exactly as they turned the original. (``compcal calibrate`` also reads stored pixels.)

Alpha: values are read and resampled as stored. Formats that store colour unassociated with alpha
(PNG, TGA, WebP, TIFF with unassociated extra samples) are read without OpenImageIO's
premultiplication, and the spec that comes with them says so, so that the writer does not divide
again: otherwise a semi-transparent pixel's colour would change (by up to 124 code values in
8-bit PNG, measured) even where the map moves nothing. Formats that store it premultiplied (EXR)
are resampled premultiplied, as stored. (So is ``cv2.remap`` on the arrays ``cv2.imread`` gives.)
"""
from __future__ import annotations

import contextlib
import functools
import os
import tempfile
from dataclasses import dataclass

import numpy as np

from ._io import atomic_output, check_input_file, reserve_space, worst_case_bytes
from .jpeg_markers import JPEG_EXTENSIONS
from .tiff_file import TIFF_EXTENSIONS, add_exif

__all__ = ["ImageError", "ImageData", "read_image", "write_image", "image_extensions", "PIXEL_TYPES"]

#: Pixel types the kernels take (OpenImageIO type name -> numpy dtype).
PIXEL_TYPES = {"uint8": np.uint8, "uint16": np.uint16, "half": np.float16, "float": np.float32}


class ImageError(ValueError):
    """An image file that cannot be read or written; the message names the file and the problem."""


@dataclass
class ImageData:
    """Pixels (H, W, C) in the file's own type plus the OpenImageIO spec they came with."""

    pixels: np.ndarray
    spec: object
    path: str


def _reason(text, default):
    """OpenImageIO's error text on one line (it may hold several)."""
    lines = [ln.strip() for ln in str(text or "").splitlines() if ln.strip()]
    return "; ".join(dict.fromkeys(lines)) or default


def _oiio():
    import OpenImageIO as oiio

    return oiio


@functools.lru_cache(maxsize=1)
def image_extensions() -> frozenset:
    """Lower-case file extensions (with the dot) that this OpenImageIO build reads."""
    oiio = _oiio()
    exts = set()
    for entry in oiio.get_string_attribute("extension_list").split(";"):
        _, _, names = entry.partition(":")
        exts.update("." + e.lower() for e in names.split(",") if e)
    exts -= {".null", ".nul"}
    return frozenset(exts)


@contextlib.contextmanager
def _utf8_name(path):
    """A name of ``path`` OpenImageIO can take: ``path`` itself, or where it is not UTF-8 (a name
    in Latin-1 from an old file system: Python holds its bytes as surrogates, which OpenImageIO's
    bindings refuse) a symbolic link of an ASCII name to it, removed once the file is open (the
    readers keep their own descriptor)."""
    path = os.fspath(path)
    try:
        path.encode("utf-8")
    except UnicodeEncodeError:
        folder = tempfile.mkdtemp(prefix="compcal-name-")
        ext = os.path.splitext(path)[1].encode("utf-8", "surrogateescape").decode("ascii", "ignore")
        link = os.path.join(folder, "input" + ext)
        os.symlink(os.path.abspath(path), link)
        try:
            yield link
        finally:
            os.unlink(link)
            os.rmdir(folder)
        return
    yield path


def open_image(path):
    """An OpenImageIO ImageInput on ``path`` (its header read; close it when done).

    Raises:
        ImageError: missing file, or not an image OpenImageIO can read."""
    oiio = _oiio()
    check_input_file(path, ImageError)
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # alpha as stored: see the module's docstring
    with _utf8_name(path) as name:
        inp = oiio.ImageInput.open(name, config)
    if inp is None:
        raise ImageError(f"{path}: not a readable image ({_reason(oiio.geterror(), 'unknown format')})")
    return inp


def read_image(path, pages: bool = False):
    """Read an image file in its own pixel type (uint8, uint16, half or float).

    Returns its :class:`ImageData`; with ``pages``, a list of them, one a subimage (the pages of a
    multi-page TIFF, the parts of a multi-part EXR), for files of one image too.

    Raises:
        ImageError: missing, unreadable or corrupt file, a pixel type the kernels do not take, or
            (without ``pages``) a file of several images, which could not be written back whole.
    """
    path = os.fspath(path)
    inp = open_image(path)
    out = []
    try:
        while True:
            out.append(_read_subimage(inp, path, len(out)))
            if not inp.seek_subimage(len(out), 0):  # probed only after reading: see _read_subimage
                break
            if not pages:
                n = len(out) + 1
                while n < 10000 and inp.seek_subimage(n, 0):
                    n += 1
                raise ImageError(f"{path}: holds {n} images (pages, parts or frames); only single-image files "
                                 f"are corrected (writing the first alone would lose the others)")
    finally:
        inp.close()
    return out if pages else out[0]


def _read_subimage(inp, path, index) -> ImageData:
    """The subimage ``inp`` stands at. (Seeking to another subimage before reading swallows
    libjpeg's premature-end error for a cut JPEG, so the probe for more comes after.)"""
    oiio = _oiio()
    spec = inp.spec()
    where = f"{path}: page {index + 1}" if index else path
    if (spec.x, spec.y, spec.width, spec.height) != (spec.full_x, spec.full_y, spec.full_width, spec.full_height):
        raise ImageError(f"{where}: its data window ({spec.width}x{spec.height} at {spec.x},{spec.y}) is not its "
                         f"display window ({spec.full_width}x{spec.full_height} at {spec.full_x},{spec.full_y}); "
                         f"only whole-frame images are corrected (the model's pixels are the frame's)")
    fmt = str(spec.format)
    kinds = sorted({str(t) for t in spec.channelformats} | {fmt})
    if any(k not in PIXEL_TYPES for k in kinds):
        bad = [k for k in kinds if k not in PIXEL_TYPES]
        raise ImageError(f"{where}: pixel type {bad[0]} is not supported (uint8, uint16, half or float)")
    if len(kinds) > 1:  # channels of several types (EXR: half RGBA, float Z): read all as float,
        fmt = "float"   # written back each in its own type (see _page)
    pixels = inp.read_image(index, 0, 0, spec.nchannels, oiio.UNKNOWN if len(kinds) == 1 else oiio.FLOAT)
    if pixels is None or inp.has_error:
        raise ImageError(f"{where}: corrupt image data ({_reason(inp.geterror(), 'read failed')})")
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.shape != (spec.height, spec.width, spec.nchannels) or pixels.dtype != PIXEL_TYPES[fmt]:
        raise ImageError(f"{where}: decoded {pixels.shape} {pixels.dtype}, expected "
                         f"{(spec.height, spec.width, spec.nchannels)} {fmt}")
    return ImageData(pixels, spec, path)


#: zlib levels at which PNG rows are written with the Sub filter alone (one pass a row) rather than
#: libpng's adaptive choice among five (dev VM, 1080p RGB 8-bit: level 1 + Sub 33-65 ms, about
#: cv2.imwrite's speed with files 16-34 % smaller than its; libpng's default, level 6 adaptive,
#: 83-352 ms; see bench/RESULTS.md, session 13)
PNG_SUB_LEVELS = range(0, 4)


def check_png_level(value) -> None:
    """``ValueError`` naming ``png_level`` unless ``value`` is an integer zlib level 0..9."""
    if not (isinstance(value, (int, np.integer)) and 0 <= value <= 9):
        raise ValueError(f"png_level must be an integer 0..9, got {value!r}")


def write_image(path, pixels, like=None, quality: int = 95, sync: bool = True, png_level: int = 1,
                tiff_exif=None) -> None:
    """Write ``pixels`` (H, W, C) to ``path`` atomically (temporary name, then rename).

    Args:
        path: the output file; its extension picks the format.
        pixels: (H, W, C) or (H, W) array of uint8, uint16, float16 or float32; or a list of
            them, written as the pages (subimages) of one file.
        like: the input's OpenImageIO spec (a list of them for pages): its metadata (EXIF, ICC
            profile, orientation, colour space, compression, ...) is copied; None writes plain pixels.
        quality: JPEG/WebP quality 1..100, used when the input spec names none.
        sync: flush the file to the disk before the rename (see :mod:`compcal_gpu._io`).
        png_level: PNG outputs' zlib level 0..9 (lossless whatever it is; 1: fast, 9: smallest);
            levels in :data:`PNG_SUB_LEVELS` filter every row with Sub, the others let libpng choose.
        tiff_exif: a TIFF output's EXIF IFD, as :func:`compcal_gpu.tiff_file.exif_entries` reads
            it from the input (OpenImageIO's TIFF writer fails to write one: the ``Exif:`` tags
            of ``like`` would be lost), added to the file before its rename.
    """
    path = os.fspath(path)
    check_png_level(png_level)
    many = isinstance(pixels, (list, tuple))
    arrays = list(pixels) if many else [pixels]
    likes = list(like) if many and like is not None else [like] * len(arrays)
    pairs = [_page(path, a, lk, quality, png_level) for a, lk in zip(arrays, likes)]
    oiio = _oiio()
    # (libjpeg exits and libtiff crashes on a full disk, and the PNG writer reports success: space
    # for the worst case is reserved first, and the errors the writer records while writing count)
    meta = sum(_attribute_bytes(a) for _, spec in pairs for a in spec.extra_attribs)  # (ICC, EXIF, XMP, ...)
    with reserve_space(path, worst_case_bytes(sum(a.nbytes for a, _ in pairs), meta)), \
            atomic_output(path, sync=sync) as tmp:
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise ImageError(f"{path}: no writer for this format ({_reason(oiio.geterror(), 'unknown format')})")
        closed = False
        try:
            if len(pairs) > 1 and not out.supports("multiimage"):
                raise ImageError(f"{path}: this format cannot hold {len(pairs)} images")
            for k, (a, spec) in enumerate(pairs):
                if k:
                    opened = out.open(tmp, spec, "AppendSubimage")
                else:  # the first open declares every page
                    opened = out.open(tmp, [p[1] for p in pairs]) if len(pairs) > 1 else out.open(tmp, spec)
                if not opened:
                    raise ImageError(f"{path}: cannot open for writing ({_reason(out.geterror(), 'unknown error')})")
                out.geterror()  # (clears what opening recorded: see close below)
                if not out.write_image(a) or out.has_error:  # (PNG: success returned over a write error)
                    raise ImageError(f"{path}: write failed ({_reason(out.geterror(), 'unknown error')})")
            closed = True
            # (close's result only: the TIFF writer records "failed TIFFWriteCustomDirectory() of the
            # Exif data" on every close and on opening a next page, for a file that is whole)
            if not out.close():
                raise ImageError(f"{path}: write failed ({_reason(out.geterror(), 'unknown error')})")
            if tiff_exif and os.path.splitext(path)[1].lower() in TIFF_EXTENSIONS:
                add_exif(tmp, tiff_exif)
        finally:
            if not closed:
                out.close()


def _attribute_bytes(attr) -> int:
    """Bytes a metadata attribute of an OpenImageIO spec takes (a string's length, not its pointer's)."""
    oiio = _oiio()
    if attr.type.basetype == oiio.STRING:
        v = attr.value
        return sum(len(str(x)) for x in v) if isinstance(v, (tuple, list)) else len(str(v))
    return attr.type.size()


def _page(path, pixels, like, quality, png_level=1):
    """(the (H, W, C) array, the OpenImageIO spec to write it with)."""
    oiio = _oiio()
    a = np.ascontiguousarray(pixels)
    if a.ndim == 2:
        a = a[:, :, None]
    fmt = {np.dtype(v): k for k, v in PIXEL_TYPES.items()}.get(a.dtype)
    if a.ndim != 3 or fmt is None:
        raise ImageError(f"{path}: cannot write an array of shape {a.shape} and dtype {a.dtype}")
    h, w, c = a.shape
    if like is not None:
        spec = oiio.ImageSpec(like)
        spec.width, spec.height, spec.nchannels = w, h, c
        spec.full_width, spec.full_height = w, h
        spec.x = spec.y = spec.full_x = spec.full_y = 0
        spec.tile_width = spec.tile_height = 0
        mixed = tuple(like.channelformats)
        spec.set_format(oiio.TypeDesc(fmt))
        if len(mixed) == c and fmt == "float" and len({str(t) for t in mixed}) > 1:
            spec.channelformats = mixed  # (read as float: each channel back in its own type)
    else:
        spec = oiio.ImageSpec(w, h, c, fmt)
    if os.path.splitext(path)[1].lower() in JPEG_EXTENSIONS + (".webp",):
        if not str(spec.get_string_attribute("compression", "")).lower().startswith(("jpeg:", "webp:")):
            spec.attribute("compression", f"jpeg:{int(quality)}")
    elif os.path.splitext(path)[1].lower() == ".png":
        spec.attribute("png:compressionLevel", int(png_level))
        if png_level in PNG_SUB_LEVELS:
            spec.attribute("png:filter", 0x10)  # libpng's PNG_FILTER_SUB
    return a, spec

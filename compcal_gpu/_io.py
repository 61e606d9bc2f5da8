"""Atomic file output: nothing appears under a final name until it is complete.

Durability: with ``sync`` (the default) the temporary file is flushed to the disk (fsync) before
its rename, so that after a power cut or kernel crash a final name holds the whole file or
nothing; without it a killed process still leaves no partial file (the kernel's page cache
outlives the process), but a machine crash may (``compcal correct --no-sync``: faster where the
disk is slower than the pipeline).

Disk space: the C libraries behind some writers do not survive a full disk (libjpeg calls
``exit()``, libtiff crashes, OpenImageIO's PNG writer reports success over a truncated file), so
writes through them first reserve their worst-case size (:func:`reserve_space`): where the free
space, less what this process's other writes hold, is short, the file fails with a one-line
``OSError`` (ENOSPC) naming it and the run goes on.

Permissions: a temporary file is created private (0600, ``tempfile.mkstemp``); before its rename it
gets the mode a plain ``open()`` would have given it (0666 less the process's umask), so that
outputs are as readable as any other file the user writes.
"""
from __future__ import annotations

import collections
import contextlib
import errno
import os
import tempfile
import threading

__all__ = ["atomic_write_bytes", "atomic_output", "atomic_imwrite", "check_input_file", "check_output_folder",
           "partial_path", "is_partial_of", "publish", "reserve_space", "worst_case_bytes"]

# The umask, read once at import (os.umask can only be read by setting it, which would race with
# threads creating files later).
_UMASK = os.umask(0o022)
os.umask(_UMASK)


_RESERVED = collections.Counter()  # st_dev -> bytes held by writes in progress
_RESERVED_LOCK = threading.Lock()


def worst_case_bytes(raw: int, meta: int = 0) -> int:
    """The most bytes an image of ``raw`` bytes of pixels (and ``meta`` bytes of metadata) may take in
    any format we write: LZW and deflate of noise expand it (LZW's 9-12 bit codes for 8-bit bytes:
    up to 1.5x), plus 64 KiB for headers."""
    return int(raw * 1.5) + int(meta) + (64 << 10)


@contextlib.contextmanager
def reserve_space(path, nbytes: int):
    """Hold ``nbytes`` of the free space of the file system ``path`` will be written to while the
    block runs; ``OSError`` (ENOSPC) naming ``path`` where the free space, less what the process's
    other writes hold, is short."""
    folder = os.path.dirname(os.path.abspath(os.fspath(path)))
    st = os.statvfs(folder)
    dev = os.stat(folder).st_dev
    with _RESERVED_LOCK:
        free = st.f_bavail * st.f_frsize - _RESERVED[dev]
        if free < nbytes:
            exc = OSError(f"{path}: no space left on the device to write it: {_mb(free)} free, up to "
                          f"{_mb(nbytes)} needed; nothing was written")
            exc.errno = errno.ENOSPC
            raise exc
        _RESERVED[dev] += nbytes
    try:
        yield
    finally:
        with _RESERVED_LOCK:
            _RESERVED[dev] -= nbytes


def _mb(n) -> str:
    return f"{max(n, 0) / 1e6:.1f} MB"


def check_input_file(path, error=ValueError) -> None:
    """An input that is not a regular file is refused by name (``error``: the exception type): a
    missing one, a folder, or a FIFO or device, which a reader would block on or read forever."""
    if not os.path.isfile(path):
        if not os.path.exists(path):
            raise error(f"{path}: no such file")
        kind = "a folder" if os.path.isdir(path) else "not a regular file (a FIFO, socket or device)"
        raise error(f"{path}: is {kind}, not an image or video file")


def check_output_folder(path, error=ValueError) -> None:
    """An output folder that names an existing file is refused before the work (``error``: the
    exception type to raise)."""
    if path and os.path.exists(path) and not os.path.isdir(path):
        raise error(f"{path}: exists and is not a folder; choose another output folder")


#: the longest file name most file systems take (ext4, XFS, APFS, NTFS: 255)
NAME_MAX = 255


def _partial_prefix(name: str, ext: str) -> str:
    """``.NAME.`` for the temporary files of output ``name``, NAME cut short where the whole
    temporary name (prefix, mkstemp's 8 characters, ``.part`` and ``ext``) would pass
    :data:`NAME_MAX` bytes (an output of a 249-character name failed: its temporary name was too long)."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:  # (not UTF-8: OpenImageIO's bindings take no such name; its bytes as ASCII)
        name = os.fsencode(name).decode("ascii", "replace").replace("\ufffd", "_")
    room = NAME_MAX - 2 - 8 - len(".part") - len(os.fsencode(ext))
    raw = name.encode()
    if len(raw) > room:
        name = raw[:room].decode(errors="ignore")
    return "." + name + "."


def partial_path(path, suffix=None) -> str:
    """Create and return an empty temporary file beside ``path``, named ``.NAME.XXXX.partEXT``
    (hidden, and keeping the extension, which picks the format of image and video writers)."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1] if suffix is None else suffix
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"{path}: its folder {folder} does not exist")
    prefix = _partial_prefix(os.path.basename(path), ext)
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".part" + ext, dir=folder)
    os.close(fd)
    return tmp


def is_partial_of(entry: str, name: str | None = None) -> bool:
    """Is the folder entry ``entry`` a :func:`partial_path` temporary file (of output ``name``)?"""
    if name is None:
        return entry.startswith(".") and ".part" in entry
    return entry.startswith(_partial_prefix(name, os.path.splitext(name)[1])) and ".part" in entry


def atomic_output(path, suffix="", sync=True):
    """A context manager giving a temporary path in the folder of ``path``; on success the file is
    flushed to the disk (``sync``) and renamed onto ``path`` (``os.replace``), on error removed."""
    return _AtomicOutput(os.fspath(path), suffix, sync)


def publish(tmp, path, sync=True) -> None:
    """Give the finished temporary file ``tmp`` a plain file's mode, flush it to the disk
    (``sync``) and rename it onto ``path``."""
    os.chmod(tmp, 0o666 & ~_UMASK)
    if sync:
        _fsync_path(tmp)
    os.replace(tmp, path)


def _fsync_path(path):
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _AtomicOutput:
    def __init__(self, path, suffix, sync):
        self.path = path
        self.suffix = suffix or os.path.splitext(path)[1]
        self.sync = sync

    def __enter__(self):
        self.tmp = partial_path(self.path, self.suffix)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                publish(self.tmp, self.path, self.sync)
            except BaseException:
                _remove(self.tmp)
                raise
            return False
        _remove(self.tmp)
        return False


def _remove(path):
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def atomic_write_bytes(path, data, sync=True) -> None:
    """Write ``data`` (bytes, or a list or tuple of bytes-like parts, written one after another
    without joining them) to ``path`` atomically (fsync where ``sync``, then rename)."""
    with atomic_output(path, sync=False) as tmp:
        try:
            with open(tmp, "wb") as f:
                if isinstance(data, (list, tuple)):
                    f.writelines(data)
                else:
                    f.write(data)
                f.flush()
                if sync:
                    os.fsync(f.fileno())
        except OSError as exc:  # (a full disk: the message names the output, not a temporary file)
            err = OSError(f"{path}: {exc.strerror or exc}; nothing was written")
            err.errno = exc.errno
            raise err from None


def atomic_imwrite(path, image) -> None:
    """``cv2.imwrite`` to ``path`` atomically; ``OSError`` naming the file if OpenCV cannot."""
    import cv2

    with reserve_space(path, worst_case_bytes(image.nbytes)), atomic_output(path) as tmp:
        if not cv2.imwrite(tmp, image):
            raise OSError(f"{path}: could not write the image")

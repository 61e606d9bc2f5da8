"""Atomic file output: nothing appears under a final name until it is complete.

Durability: with ``sync`` (the default) the temporary file is flushed to the disk (fsync) before
its rename, so that after a power cut or kernel crash a final name holds the whole file or
nothing; without it a killed process still leaves no partial file (the kernel's page cache
outlives the process), but a machine crash may (``compcal correct --no-sync``: faster where the
disk is slower than the pipeline).

Permissions: a temporary file is created private (0600, ``tempfile.mkstemp``); before its rename it
gets the mode a plain ``open()`` would have given it (0666 less the process's umask), so that
outputs are as readable as any other file the user writes.
"""
from __future__ import annotations

import os
import tempfile

__all__ = ["atomic_write_bytes", "atomic_output", "atomic_imwrite", "check_output_folder", "partial_path",
           "is_partial_of", "publish"]

# The umask, read once at import (os.umask can only be read by setting it, which would race with
# threads creating files later).
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def check_output_folder(path, error=ValueError) -> None:
    """An output folder that names an existing file is refused before the work (``error``: the
    exception type to raise)."""
    if path and os.path.exists(path) and not os.path.isdir(path):
        raise error(f"{path}: exists and is not a folder; choose another output folder")


def partial_path(path, suffix=None) -> str:
    """Create and return an empty temporary file beside ``path``, named ``.NAME.XXXX.partEXT``
    (hidden, and keeping the extension, which picks the format of image and video writers)."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1] if suffix is None else suffix
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"{path}: its folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".part" + ext, dir=folder)
    os.close(fd)
    return tmp


def is_partial_of(entry: str, name: str | None = None) -> bool:
    """Is the folder entry ``entry`` a :func:`partial_path` temporary file (of output ``name``)?"""
    return entry.startswith("." + name + "." if name is not None else ".") and ".part" in entry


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
        with open(tmp, "wb") as f:
            if isinstance(data, (list, tuple)):
                f.writelines(data)
            else:
                f.write(data)
            f.flush()
            if sync:
                os.fsync(f.fileno())


def atomic_imwrite(path, image) -> None:
    """``cv2.imwrite`` to ``path`` atomically; ``OSError`` naming the file if OpenCV cannot."""
    import cv2

    with atomic_output(path) as tmp:
        if not cv2.imwrite(tmp, image):
            raise OSError(f"{path}: could not write the image")

"""Atomic file output: nothing appears under a final name until it is complete."""
from __future__ import annotations

import os
import tempfile

__all__ = ["atomic_write_bytes", "atomic_output"]


def atomic_output(path, suffix=""):
    """A context manager giving a temporary path in the folder of ``path``; on success the file is
    renamed onto ``path`` (``os.replace``), on error it is removed."""
    return _AtomicOutput(os.fspath(path), suffix)


class _AtomicOutput:
    def __init__(self, path, suffix):
        self.path = path
        self.suffix = suffix or os.path.splitext(path)[1]

    def __enter__(self):
        folder = os.path.dirname(os.path.abspath(self.path))
        fd, self.tmp = tempfile.mkstemp(prefix="." + os.path.basename(self.path) + ".", suffix=".part" + self.suffix,
                                        dir=folder)
        os.close(fd)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            os.replace(self.tmp, self.path)
        else:
            try:
                os.unlink(self.tmp)
            except FileNotFoundError:
                pass
        return False


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (fsync, then rename)."""
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())

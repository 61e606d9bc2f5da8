"""The command's stderr without the C libraries' own copies of errors it reports itself.

libpng writes ``libpng error: <text>`` to the process's stderr (file descriptor 2, from C) before
it hands the same text to OpenImageIO, whose message the command then prints in its one line
``compcal: error: FILE: corrupt image data (PNG read error: <text>; ...)``. So a bad file gave
two lines or more. :class:`LibraryLines` puts a pipe on descriptor 2 for the command's run; a
thread passes on every line written to it except those (:data:`DROPPED`), and Python's own
``sys.stderr`` (progress, warnings, errors) writes to the terminal or file stderr was, directly.

It acts only where ``sys.stderr`` is the process's own (``sys.__stderr__`` on descriptor 2), so a
caller that captured ``sys.stderr`` (pytest's capsys, an embedding program) keeps what it set up.
"""
from __future__ import annotations

import contextlib
import faulthandler
import io
import os
import sys
import threading

_active = []  # the open LibraryLines (at most one in practice)
_active_lock = threading.Lock()

#: Starts of the lines the relay drops: each is a C library's copy of an error the command
#: reports in its own line (OpenImageIO passes libpng's error text on).
DROPPED = (b"libpng error: ",)


class LibraryLines:
    """Context manager: while open, descriptor 2 is a pipe whose lines, less :data:`DROPPED`,
    go to the stderr the process had; ``sys.stderr`` writes to that stderr directly."""

    def __init__(self, dropped=DROPPED):
        self.dropped = tuple(dropped)
        self.active = False
        self._broken = False

    def __enter__(self):
        if sys.stderr is not sys.__stderr__ or sys.stderr is None:
            return self
        try:
            if sys.stderr.fileno() != 2:
                return self
            sys.stderr.flush()
            self._saved = os.dup(2)
        except (OSError, ValueError, io.UnsupportedOperation):
            return self
        r, w = os.pipe()
        os.dup2(w, 2)
        os.close(w)
        self._old = sys.stderr
        sys.stderr = io.TextIOWrapper(io.FileIO(self._saved, "w", closefd=False), encoding=self._old.encoding,
                                      errors=self._old.errors, line_buffering=True)
        self._faults = faulthandler.is_enabled()
        if self._faults:  # a crash's traceback must not go into the pipe that dies with the process
            faulthandler.enable(file=self._saved)
        self._thread = threading.Thread(target=self._relay, args=(r,), name="compcal-stderr", daemon=True)
        self._thread.start()
        self.active = True
        with _active_lock:
            _active.append(self)
        return self

    def _relay(self, r):
        with open(r, "rb", buffering=0) as pipe:
            pending = b""
            while True:
                chunk = pipe.read(65536)
                if not chunk:
                    break
                pending += chunk
                *lines, pending = pending.split(b"\n")
                for line in lines:
                    self._pass(line + b"\n")
            if pending:
                self._pass(pending)

    def _pass(self, line):
        if self._broken or line.startswith(self.dropped):
            return
        view = memoryview(line)
        try:
            while view:
                view = view[os.write(self._saved, view):]
        except OSError:  # stderr went away (`2>&1 | head`): read on regardless, so that C writers never block
            self._broken = True

    def __exit__(self, *exc):
        if not self.active:
            return False
        self.active = False
        with _active_lock:
            _active.remove(self)
        sys.stderr.flush()
        os.dup2(self._saved, 2)  # closes the pipe's writing end: the relay reads to its end and stops
        self._thread.join(timeout=5.0)
        if self._faults:
            faulthandler.enable(file=self._old)
        sys.stderr = self._old
        os.close(self._saved)
        return False


@contextlib.contextmanager
def direct_stderr():
    """Descriptor 2 the process's own stderr again for the duration, where a :class:`LibraryLines`
    is open: for starting child processes (worker processes, multiprocessing's resource tracker),
    which would otherwise hold the relay's pipe open after the command ends, so that its relay
    never saw the pipe's end (each worker opens its own :class:`LibraryLines`)."""
    with _active_lock:
        lines = _active[-1] if _active else None
    if lines is None:
        yield
        return
    pipe = os.dup(2)
    os.dup2(lines._saved, 2)
    try:
        yield
    finally:
        os.dup2(pipe, 2)
        os.close(pipe)

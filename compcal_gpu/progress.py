"""Progress for long jobs: a one-line bar on a terminal, plain periodic lines otherwise.

Shows items done of the total (files or frames), the rate and the ETA. ``quiet`` shows nothing.
"""
from __future__ import annotations

import sys
import threading
import time

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``1:02:03`` / ``2:03`` / ``3.4s``."""
    if seconds != seconds or seconds == float("inf"):
        return "?"
    if seconds < 60:
        return f"{seconds:.1f}s"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """Thread-safe progress display.

    Args:
        total: items expected (None when unknown: no ETA).
        unit: ``"files"``, ``"frames"``, ...
        stream: where to write (default stderr).
        quiet: show nothing.
        interval: seconds between plain lines when the stream is not a terminal.
    """

    def __init__(self, total, unit="files", stream=None, quiet=False, interval=5.0, label=""):
        self.total = total
        self.unit = unit
        self.stream = stream or sys.stderr
        self.quiet = quiet
        self.interval = interval
        self.label = label
        self.done = 0
        self.failed = 0
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._lock = threading.Lock()
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def rate(self) -> float:
        dt = time.perf_counter() - self.t0
        return self.done / dt if dt > 0 else 0.0

    def line(self) -> str:
        rate = self.rate()
        parts = [f"{self.label}{self.done}" + (f"/{self.total}" if self.total else "") + f" {self.unit}"]
        if self.total:
            frac = min(1.0, self.done / self.total) if self.total else 0.0
            if self.tty:
                width = 24
                fill = int(round(frac * width))
                parts.insert(0, "[" + "#" * fill + "." * (width - fill) + "]")
            parts.append(f"{100 * frac:5.1f}%")
        parts.append(f"{rate:,.1f} {self.unit}/s")
        if self.total and rate > 0:
            parts.append(f"ETA {format_duration((self.total - self.done) / rate)}")
        if self.failed:
            parts.append(f"{self.failed} failed")
        return "  ".join(parts)

    def update(self, n=1, failed=0):
        with self._lock:
            self.done += n
            self.failed += failed
            now = time.perf_counter()
            due = (now - self._last) >= (0.2 if self.tty else self.interval)
            if not self.quiet and due:
                self._last = now
                self._emit()

    def _emit(self):
        self._shown = (self.done, self.failed)
        if self.tty:
            self.stream.write("\r" + self.line() + "\033[K")
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self):
        """Print the final state (and end the terminal line)."""
        if self.quiet:
            return
        with self._lock:
            if getattr(self, "_shown", None) != (self.done, self.failed):
                self._emit()
            if self.tty:
                self.stream.write("\n")
                self.stream.flush()

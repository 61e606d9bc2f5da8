"""Several devices: batches dealt round-robin over them, one worker thread per device, results
taken back in submission order.

``devices`` anywhere in the package accepts ``None`` (CUDA when present, else the CPU), a Warp
device or name (``"cuda:1"``, ``"cpu"``), ``"all"`` (every CUDA device, or the CPU when there is
none), a comma-separated string (``"cuda:0,cuda:1"``) or a list of any of these. The same device
may appear twice (two workers share it; this is how one GPU, or the CPU in CI, runs the
multi-device code path).
"""
from __future__ import annotations

import collections
import contextlib
import itertools
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = ["resolve_devices", "DevicePool", "CorrectorCache", "correct_batches"]

#: The interpreter's thread switch interval while a pipeline runs (seconds; Python's default is
#: 0.005). The pipelines' threads spend most of their time in codec and copy calls that release
#: the GIL; a thread back from one waits for the GIL until the holder yields it, at the latest
#: after the switch interval. At 0.5 ms the video pipeline ran 3-7 % faster on a 16-core H100
#: host (bench/h100_run8_video_ab.log).
SWITCH_INTERVAL = 5e-4
_switch = {"users": 0, "saved": None}
_switch_lock = threading.Lock()


@contextlib.contextmanager
def fast_switching(interval: float = SWITCH_INTERVAL):
    """Lower ``sys.setswitchinterval`` to ``interval`` for the duration (never raising it); nested
    and concurrent uses share one saved value, restored when the last one ends."""
    with _switch_lock:
        if _switch["users"] == 0:
            _switch["saved"] = sys.getswitchinterval()
            sys.setswitchinterval(min(interval, _switch["saved"]))
        _switch["users"] += 1
    try:
        yield
    finally:
        with _switch_lock:
            _switch["users"] -= 1
            if _switch["users"] == 0:
                sys.setswitchinterval(_switch["saved"])


def resolve_devices(spec=None) -> list:
    """A list of Warp devices from a device spec (see the module docstring)."""
    from .correct import _wp, resolve_device

    wp = _wp()
    if spec is None or not isinstance(spec, (str, list, tuple)):
        return [resolve_device(spec)]
    if isinstance(spec, str):
        if spec.strip() == "all":
            cuda = [d for d in wp.get_devices() if d.is_cuda]
            return cuda or [resolve_device("cpu")]
        spec = [s.strip() for s in spec.split(",")]
    if not spec or any(s in ("", None) for s in spec):
        raise ValueError(f"devices must name at least one device, got {spec!r}")
    out = []
    for s in spec:
        out += resolve_devices(s) if s == "all" else [resolve_device(s)]
    return out


class DevicePool:
    """Worker threads for the device entries; ``submit(fn, *args)`` runs ``fn(device, *args)`` on
    the next worker in turn and returns a future. Use as a context manager.

    ``cuda_workers`` threads serve each CUDA entry (each with its own :class:`Stager` and stream
    when used through :meth:`CorrectorCache.staged`, so that one batch's copies overlap another's);
    the CPU device gets one. ``slots`` is the number of workers."""

    def __init__(self, devices=None, cuda_workers=1):
        self.devices = resolve_devices(devices)
        if int(cuda_workers) < 1:
            raise ValueError(f"cuda_workers must be at least 1, got {cuda_workers!r}")
        counts = [int(cuda_workers) if d.is_cuda else 1 for d in self.devices]
        # round by round over the entries, so that consecutive batches go to different devices
        self._slot_devices = [d for r in range(max(counts)) for d, k in zip(self.devices, counts) if r < k]
        self._workers = [ThreadPoolExecutor(1, thread_name_prefix=f"compcal-{d}") for d in self._slot_devices]
        self._turn = itertools.cycle(range(len(self._workers)))

    @property
    def slots(self) -> int:
        return len(self._workers)

    def submit(self, fn, *args):
        k = next(self._turn)
        return self._workers[k].submit(fn, self._slot_devices[k], *args)

    def close(self):
        for w in self._workers:
            w.shutdown(wait=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class BuiltOnce:
    """Objects built on first use, one per key, shared by worker threads (the build runs under a
    lock, so two threads asking for the same key get the same object)."""

    def __init__(self):
        self.items = {}
        self._lock = threading.Lock()

    def get(self, key, build):
        """The object for ``key``, from ``build()`` the first time."""
        with self._lock:
            if key not in self.items:
                self.items[key] = build()
            return self.items[key]


class IdlePool:
    """Idle objects by key (codecs whose set-up costs tens of ms to seconds), lent to one thread at
    a time: :meth:`take` one (built if none is idle), :meth:`give` it back. Thread-safe."""

    def __init__(self):
        self._idle = {}
        self._lock = threading.Lock()

    def take(self, key, build):
        with self._lock:
            idle = self._idle.setdefault(key, [])
            if idle:
                return idle.pop()
        return build()

    def give(self, key, obj):
        with self._lock:
            self._idle.setdefault(key, []).append(obj)

    def idle(self) -> list:
        """Every idle object (for reports such as their stage times)."""
        with self._lock:
            return [o for objs in self._idle.values() for o in objs]


class CorrectorCache:
    """Prepared :class:`~compcal_gpu.correct.Corrector` objects by (device, batch shape, dtype),
    built on first use, for the pool's workers. ``options`` as for the Corrector."""

    def __init__(self, calibration, **options):
        self.calibration, self.options = calibration, options
        self.cache = BuiltOnce()
        self._local = threading.local()

    def get(self, device, shape, dtype):
        from .correct import Corrector

        key = (str(device), tuple(shape), np.dtype(dtype))
        return self.cache.get(key, lambda: Corrector(self.calibration, tuple(shape), dtype, device, **self.options))

    def staged(self, device, shape, dtype):
        """A callable correcting a numpy batch (or a list of its frames) of this shape: on CUDA the
        calling thread's own :class:`~compcal_gpu.stream.Stager`, on the CPU the corrector."""
        corr = self.get(device, shape, dtype)
        return staged_call(self._local, (str(device), tuple(shape), np.dtype(dtype)), corr.device,
                           lambda: (corr.launch, corr.input_shape, corr.output_shape, corr.wp_dtype),
                           lambda b: corr(np.stack(b) if isinstance(b, list) else b))


def staged_call(local, key, device, parts, cpu_call):
    """The calling thread's :class:`~compcal_gpu.stream.Stager` for ``key`` (kept in the
    ``threading.local`` ``local``), built from ``parts() = (launch, in_shape, out_shape, wp_dtype)``
    on CUDA; ``cpu_call`` on the CPU device (None: a Stager there too)."""
    if not device.is_cuda and cpu_call is not None:
        return cpu_call
    from .stream import Stager

    stagers = local.__dict__.setdefault("stagers", {})
    if key not in stagers:
        stagers[key] = Stager(*parts(), device)
    return stagers[key]


def correct_batches(batches, calibration, devices=None, **options):
    """Correct an iterable of numpy batches (N, H, W, C) over several devices; yields the
    corrected batches in input order. ``options`` as for :class:`~compcal_gpu.correct.Corrector`;
    at most two batches per device are in flight."""
    cache = CorrectorCache(calibration, **options)

    def run(device, batch):
        return cache.get(device, batch.shape, batch.dtype)(batch)

    with DevicePool(devices) as pool:
        pending = collections.deque()
        for b in batches:
            pending.append(pool.submit(run, b))
            if len(pending) > 2 * len(pool.devices):
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()

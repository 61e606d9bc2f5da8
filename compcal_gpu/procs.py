"""A folder job over several worker processes (``compcal correct --procs N``).

One interpreter cannot keep the GPU codec path busy: on an H100 host the JPEG folder job ran 607-673
files/s in one process with 1.6 of its 16 cores busy on average, the rest of its threads waiting
for the interpreter's lock; the same files dealt over 2 and 3 processes on the one GPU ran 1,097-1,215
and 1,319-1,371 files/s (session 22, ``bench/h100_s22_run1_procs.log``). So :func:`correct_files`
(:mod:`compcal_gpu.batch`) deals its jobs over :class:`Workers`: spawned processes that each run
the same thread pipeline on their share, every one on all of the job's devices.

Rules kept from the one-process job: every output is written by a worker under a temporary name
and renamed (a worker killed mid-file leaves no partial file under a final name); a bad file is
reported by name and the others go on; a worker that ends before its share is done (killed,
crashed) fails exactly the files it had not reported, naming its exit code, and the rest of the
job goes on in the other workers. Progress counts every worker's files as they finish.

Protocol: the parent puts one task (a list of jobs, or None to stop) on each worker's own queue;
the workers put ``("ready", k, error)`` once set up, ``("file", k, src, error)`` for each file
finished (error None when written) and ``("done", k, summary)`` at the end of a task on one shared
queue.
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import multiprocessing.connection  # noqa: F401 - mp.connection.wait
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import replace

from .calibration import Calibration

__all__ = ["Workers", "PROCS_GPU_JPEG", "PROCS_MIN_FILES"]

#: Worker processes of ``procs=0`` (auto) where the job's files take the GPU JPEG path on CUDA
#: devices (H100, session 22: 1 / 2 / 3 processes 607-612 / 1,097-1,215 / 1,319-1,371 files/s).
PROCS_GPU_JPEG = 3
#: The fewest GPU-path JPEGs for which auto takes several processes (each worker pays its own
#: start: the interpreter, Warp, a CUDA context, the kernels and codecs, about a second or two,
#: in parallel with the others).
PROCS_MIN_FILES = 256
#: Seconds between liveness checks of the workers while waiting for their messages.
POLL_S = 0.5


class _Stopped(KeyboardInterrupt):
    """SIGTERM in a worker (the parent ending it, or its watchdog on the parent's death): unwound
    like Ctrl-C, so that the temporary files of the outputs being written go."""


def _on_sigterm(signum, frame):
    raise _Stopped()


def _watch_parent():
    """End this worker (SIGTERM to itself) when its parent process dies, even by ``kill -9``: a
    job that was killed must not go on writing outputs."""
    parent = mp.parent_process()
    if parent is not None:
        mp.connection.wait([parent.sentinel])
        os.kill(os.getpid(), signal.SIGTERM)


def _worker(k, cal_dict, opts, tasks, results):
    """A worker process: set up, then run each task's jobs through the one-process pipeline."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles an interrupt and ends the workers
    signal.signal(signal.SIGTERM, _on_sigterm)
    threading.Thread(target=_watch_parent, daemon=True, name="compcal-watch-parent").start()
    from ._stderr import LibraryLines

    try:
        with LibraryLines():  # this worker's C libraries' copies of errors it reports: dropped, as in the command
            _serve(k, cal_dict, opts, tasks, results)
    except _Stopped:
        pass


def _serve(k, cal_dict, opts, tasks, results):
    try:
        from .batch import correct_files

        cal = Calibration.from_dict(cal_dict)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which fails the share
        results.put(("ready", k, f"{type(exc).__name__}: {exc}"))
        return
    results.put(("ready", k, None))
    while True:
        task = tasks.get()
        if task is None:
            return
        try:
            s = correct_files(cal, task, opts, on_file=lambda src, err: results.put(("file", k, src, err)))
        except Exception as exc:  # noqa: BLE001 - the share's unreported files fail with it
            results.put(("done", k, f"{type(exc).__name__}: {exc}"))
            continue
        results.put(("done", k, s))


@contextlib.contextmanager
def _main_not_imported():
    """Start spawned workers without running the caller's main module in them (multiprocessing
    runs it again in each child unless it sits under ``if __name__ == "__main__"``; the workers
    need only this package), by hiding its spec and file while the children start."""
    main = sys.modules.get("__main__")
    saved = {k: getattr(main, k) for k in ("__spec__", "__file__") if main is not None and hasattr(main, k)}
    try:
        if main is not None:
            main.__spec__ = None
            if "__file__" in saved:
                del main.__file__
        yield
    finally:
        for k, v in saved.items():
            setattr(main, k, v)


def _device_spec(device):
    """``BatchOptions.device`` as something a spawned process can take: Warp devices by alias."""
    if isinstance(device, (list, tuple)):
        return [_device_spec(d) for d in device]
    alias = getattr(device, "alias", None)
    return alias if alias is not None else device


class Workers:
    """``n`` spawned worker processes for :func:`compcal_gpu.batch.correct_files` jobs with one
    calibration and one set of options. Use as a context manager; :meth:`run` may be called
    several times (a benchmark warms the workers up once, then times a run).

    Args:
        calibration: the :class:`Calibration`.
        opts: the :class:`~compcal_gpu.batch.BatchOptions` every worker runs with (their
            ``procs`` is set to 1 and ``memory`` divided among them).
        n: worker processes, at least 1.
    """

    def __init__(self, calibration: Calibration, opts, n: int):
        from .batch import memory_budget

        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be an integer of at least 1, got {n!r}")
        self.n = n
        from ._stderr import direct_stderr

        memory = max(1, (opts.memory or memory_budget()) // n)
        self.opts = replace(opts, procs=1, memory=memory, device=_device_spec(opts.device))
        ctx = mp.get_context("spawn")  # CUDA state cannot be forked
        with direct_stderr(), _main_not_imported():  # (the queues' locks start multiprocessing's resource tracker)
            self._results = ctx.Queue()
            self._tasks = [ctx.Queue() for _ in range(n)]
            self._procs = [ctx.Process(target=_worker, args=(k, calibration.to_dict(), self.opts, self._tasks[k],
                                                              self._results), daemon=True,
                                       name=f"compcal-worker-{k}") for k in range(n)]
            for p in self._procs:
                p.start()
        self._ready = [False] * n
        self._setup_error = [None] * n

    @property
    def pids(self) -> list:
        """The worker processes' ids."""
        return [p.pid for p in self._procs]

    def _ended(self, k) -> str | None:
        """Why worker ``k`` can take no more work (None while it is alive and set up)."""
        if self._setup_error[k]:
            return f"could not start: {self._setup_error[k]}"
        p = self._procs[k]
        if not p.is_alive():
            return f"ended with exit code {p.exitcode}"
        return None

    def run(self, jobs, progress=None):
        """Run ``jobs`` (the ``"correct"`` ones; see :func:`~compcal_gpu.batch.plan_jobs`) dealt in
        turn over the workers; returns the merged :class:`~compcal_gpu.batch.BatchSummary`."""
        from .batch import BatchSummary

        t0 = time.perf_counter()
        todo = [j for j in jobs if j.action == "correct"]
        summary = BatchSummary(total=len(jobs), skipped=len(jobs) - len(todo))
        shares = [todo[k::self.n] for k in range(self.n)]
        open_files = [{j.src for j in s} for s in shares]
        failed = {}
        waiting = set()
        for k, share in enumerate(shares):
            if not share:
                continue
            why = self._ended(k)
            if why:
                for j in share:
                    failed[j.src] = f"{j.src}: not corrected: worker process {k} {why}"
                open_files[k] = set()
                continue
            self._tasks[k].put(share)
            waiting.add(k)
        devices = []
        try:
            while waiting:
                try:
                    msg = self._results.get(timeout=POLL_S)
                except queue.Empty:
                    for k in list(waiting):
                        # (nothing came for POLL_S: whatever a dead worker had sent has been read)
                        why = self._ended(k)
                        if why:
                            for src in sorted(open_files[k]):
                                failed[src] = f"{src}: not corrected: worker process {k} {why} before this file"
                                if progress:
                                    progress.update(1, failed=1)
                            open_files[k] = set()
                            waiting.discard(k)
                    continue
                self._handle(msg, open_files, failed, waiting, summary, devices, progress)
        except BaseException:
            self.close(terminate=True)
            raise
        summary.failed = [{"file": j.src, "error": failed[j.src]} for j in todo if j.src in failed]
        summary.done = len(todo) - len(summary.failed)
        summary.device = f"{','.join(sorted(set(devices))) or '-'} ({self.n} processes)"
        summary.wall_s = time.perf_counter() - t0
        return summary

    def _handle(self, msg, open_files, failed, waiting, summary, devices, progress):
        kind, k = msg[0], msg[1]
        if kind == "ready":
            self._ready[k] = True
            self._setup_error[k] = msg[2]
        elif kind == "file":
            src, err = msg[2], msg[3]
            open_files[k].discard(src)
            if err is not None:
                failed[src] = err
            if progress:
                progress.update(1, failed=int(err is not None))
        elif kind == "done":
            s = msg[2]
            # files the worker did not report (its pipeline raised) fail with its reason
            why = f"worker process {k}: {s}" if isinstance(s, str) else f"worker process {k} did not report it"
            for src in sorted(open_files[k]):
                failed[src] = f"{src}: not corrected: {why}"
                if progress:
                    progress.update(1, failed=1)
            if not isinstance(s, str):
                summary.decode_s += s.decode_s
                summary.kernel_s += s.kernel_s
                summary.encode_s += s.encode_s
                summary.host_encoded += s.host_encoded
                devices.extend(d for d in s.device.split(",") if d)
            open_files[k] = set()
            waiting.discard(k)
        if kind == "ready" and msg[2] is not None and k in waiting:
            for src in sorted(open_files[k]):
                failed[src] = f"{src}: not corrected: worker process {k} could not start: {msg[2]}"
                if progress:
                    progress.update(1, failed=1)
            open_files[k] = set()
            waiting.discard(k)

    def close(self, terminate: bool = False):
        """Stop the workers (``terminate``: at once, else after their current task)."""
        for k, p in enumerate(self._procs):
            if p.is_alive() and not terminate:
                try:
                    self._tasks[k].put(None)
                except (OSError, ValueError):
                    pass
        for p in self._procs:
            if terminate and p.is_alive():
                p.terminate()
            p.join(timeout=None if not terminate else 10)
            if p.is_alive():
                os.kill(p.pid, signal.SIGKILL)
                p.join()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        self.close(terminate=exc_type is not None)
        return False

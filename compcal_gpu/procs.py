"""A folder job over several worker processes (``compcal correct --procs N``).

One interpreter cannot keep the GPU codec path busy: on an H100 host the JPEG folder job ran 607-673
files/s in one process with 1.6 of its 16 cores busy on average, the rest of its threads waiting
for the interpreter's lock; the same files dealt over 2 and 3 processes on the one GPU ran 1,097-1,215
and 1,319-1,371 files/s (session 22, ``bench/h100_s22_run1_procs.log``). So :func:`correct_files`
(:mod:`compcal_gpu.batch`) with ``procs`` N runs its own thread pipeline at once and starts N - 1
:class:`Workers`, spawned processes that run the same pipeline, every one on all of the job's
devices; each process takes the files in chunks as it is ready for them (a worker's first chunk
when it has started, some seconds in), so a job over processes is never held up by their start.

Rules kept from the one-process job: every output is written by a worker under a temporary name
and renamed (a worker killed mid-file leaves no partial file under a final name); a bad file is
reported by name and the others go on; a worker that ends before its run is done (killed,
crashed) fails exactly the files it had been given and not reported, naming its exit code, and
the rest of the job goes on in the other processes; a killed job's workers stop (they watch the
parent's life). Progress counts every process's files as they finish.

Protocol: the parent puts ``("run", id, jobs)`` on each worker's own queue (all the run's jobs,
which set up its pipeline's threads), answers each ``("want", k, id)`` with ``("jobs", id, chunk)``
(an empty chunk: no more) and puts None to stop it; the workers put ``("ready", k, error)`` once
set up, ``("want", k, id)``, ``("file", k, src, error)`` for each file finished (error None when
written) and ``("done", k, id, summary)`` at the end of a run on one shared queue. Once this
process's own pipeline has finished and no files are left, a worker that has not asked for any
in this run (still starting, on a small job) is not waited for: its ask is answered at once, an
empty chunk put on its queue ahead of it, and its later messages of that run are ignored (each
message names its run), so a small job ends when its files are done, not when its workers are
ready; the worker reads that answer, ends its run and takes the next.
"""
from __future__ import annotations

import collections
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

#: Processes (the job's own and its workers) of ``procs=0`` (auto) where the job's files take the
#: GPU JPEG path on CUDA devices (H100, session 22, 500 1080p JPEGs, workers warmed up beforehand,
#: bench/h100_s22_run5_pipeline_jpeg.log: 1 process 453-543 files/s; 3 / 4 / 5 processes 908 /
#: 1,086-1,176 / 273: five time-slice the GPU badly).
PROCS_GPU_JPEG = 4
#: The fewest GPU-path JPEGs for which auto takes several processes. A worker is ready about 5 s
#: after it is started (H100 host: the interpreter, Warp, a CUDA context, nvImageCodec and its
#: first batch; bench/probe_startup.py), and while the workers start, this process's own pipeline
#: runs at a third of its speed (500 JPEGs: 3.2 s against 1.1 s alone), the GPU time-sliced with
#: their set-up. Whole `compcal correct` commands on an H100 host (session 22, 1080p JPEGs):
#: 3,000 files 10.1 s with one process, 11.4-11.5 s with 4; 10,000 files 21.7-21.9 s against
#: 15.8-16.0 s; the two cross near 4,700 files.
PROCS_MIN_FILES = 5000
#: The most files a worker is given at a time (fewer towards the end, so that the workers finish together).
CHUNK = 32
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
    except Exception as exc:  # noqa: BLE001 - reported to the parent
        results.put(("ready", k, f"{type(exc).__name__}: {exc}"))
        return
    results.put(("ready", k, None))
    while True:
        task = tasks.get()
        if task is None:
            return
        _, run_id, todo = task

        def feed():  # the parent's chunks of jobs, asked for as the pipeline takes them
            while True:
                results.put(("want", k, run_id))
                msg = tasks.get()
                if msg is None:
                    raise _Stopped()
                if not msg[2]:
                    return
                yield from msg[2]

        try:
            s = correct_files(cal, todo, opts, on_file=lambda src, err: results.put(("file", k, src, err)),
                              feed=feed())
        except Exception as exc:  # noqa: BLE001 - the files it was given and did not report fail with it
            results.put(("done", k, run_id, f"{type(exc).__name__}: {exc}"))
            continue
        results.put(("done", k, run_id, s))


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


class _Shared:
    """The run's progress as the parent's own pipeline sees it: updates pass, its close does not
    (the workers' files are still coming)."""

    def __init__(self, progress):
        self.progress = progress

    def update(self, n=1, failed=0):
        if self.progress:
            self.progress.update(n, failed=failed)

    def close(self):
        pass


class _RunState:
    """One run's bookkeeping, shared by the parent's pipeline and its dispatcher thread."""

    def __init__(self, todo, run_id, progress):
        self.left = collections.deque(todo)
        self.run_id, self.progress = run_id, progress
        self.lock = threading.Lock()
        self.given = collections.defaultdict(set)  # worker -> files given and not reported
        self.failed = {}
        self.summaries = []
        self.waiting = set()  # workers whose end of this run is waited for
        self.asked = set()  # workers that have asked for files in this run
        self.local_done = False  # this process's own pipeline has finished

    def chunk_size(self, takers: int) -> int:
        """Guided: half an even share of what is left, at most :data:`CHUNK` files."""
        return max(1, min(CHUNK, len(self.left) // (2 * max(1, takers))))

    def take(self, n: int) -> list:
        with self.lock:
            return [self.left.popleft() for _ in range(min(n, len(self.left)))]

    def local_feed(self):
        while True:
            got = self.take(1)
            if not got:
                return
            yield got[0]

    def local_file(self, src, err):
        if err is not None:
            self.failed[src] = err

    def fail(self, src, msg):
        self.failed[src] = msg
        if self.progress:
            self.progress.update(1, failed=1)

    def report(self, k, src, err):
        self.given[k].discard(src)
        if err is not None:
            self.failed[src] = err
        if self.progress:
            self.progress.update(1, failed=int(err is not None))

    def fail_given(self, k, why):
        for src in sorted(self.given.pop(k, ())):
            self.fail(src, f"{src}: not corrected: {why}")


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
        opts: the :class:`~compcal_gpu.batch.BatchOptions` every worker (and the parent's own
            pipeline) runs with (``procs`` set to 1 and ``memory`` divided among the n + 1).
        n: worker processes, at least 1.
    """

    def __init__(self, calibration: Calibration, opts, n: int):
        from .batch import memory_budget

        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be an integer of at least 1, got {n!r}")
        self.n = n
        from ._stderr import direct_stderr

        memory = max(1, (opts.memory or memory_budget()) // (n + 1))  # (the parent's own pipeline too)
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
        self._setup_error = [None] * n
        self._run_id = 0
        self.calibration = calibration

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

    def run(self, jobs, progress=None, local: bool = True):
        """Run ``jobs`` (the ``"correct"`` ones; see :func:`~compcal_gpu.batch.plan_jobs`) over the
        workers and, with ``local``, this process's own pipeline, which starts on them at once while
        the workers start up; each takes chunks of the files as it is ready for them. Returns the
        merged :class:`~compcal_gpu.batch.BatchSummary`."""
        from .batch import BatchSummary, correct_files

        t0 = time.perf_counter()
        todo = [j for j in jobs if j.action == "correct"]
        summary = BatchSummary(total=len(jobs), skipped=len(jobs) - len(todo))
        self._run_id += 1
        st = _RunState(todo, self._run_id, progress)
        for k in range(self.n):
            if self._ended(k) is None:
                self._tasks[k].put(("run", st.run_id, todo))
                st.waiting.add(k)
        dispatcher = threading.Thread(target=self._dispatch, args=(st, local), daemon=True,
                                      name="compcal-dispatch")
        dispatcher.start()
        try:
            if local:
                s = correct_files(self.calibration, todo, self.opts, _Shared(progress), on_file=st.local_file,
                                  feed=st.local_feed())
                st.summaries.append(s)
                st.local_done = True
            while dispatcher.is_alive():
                dispatcher.join(POLL_S)
        except BaseException:
            self.close(terminate=True)
            raise
        for s in st.summaries:
            summary.decode_s += s.decode_s
            summary.kernel_s += s.kernel_s
            summary.encode_s += s.encode_s
            summary.host_encoded += s.host_encoded
        summary.failed = [{"file": j.src, "error": st.failed[j.src]} for j in todo if j.src in st.failed]
        summary.done = len(todo) - len(summary.failed)
        devices = sorted({d for s in st.summaries for d in s.device.split(",") if d})
        summary.device = f"{','.join(devices) or '-'} ({len(st.summaries)} processes)"
        summary.wall_s = time.perf_counter() - t0
        return summary

    def _dispatch(self, st, local):
        """The parent's thread for a run: answers the workers' asks for jobs, counts their files,
        and fails the files a worker that ended had been given and not reported."""
        while st.waiting:
            if st.local_done and not st.left:
                for k in list(st.waiting - st.asked):  # never asked: answered ahead, not waited for
                    self._tasks[k].put(("jobs", st.run_id, []))
                    st.waiting.discard(k)
                if not st.waiting:
                    break
            try:
                msg = self._results.get(timeout=POLL_S)
            except queue.Empty:
                # nothing came for POLL_S: whatever a dead worker had sent has been read
                for k in list(st.waiting):
                    why = self._ended(k)
                    if why:
                        st.fail_given(k, f"worker process {k} {why} before this file")
                        st.waiting.discard(k)
                continue
            kind, k = msg[0], msg[1]
            if kind == "ready":
                self._setup_error[k] = msg[2]
                if msg[2] is not None:
                    st.waiting.discard(k)
            elif kind == "want" and msg[2] == st.run_id and k in st.waiting:
                st.asked.add(k)
                chunk = st.take(st.chunk_size(len(st.waiting) + int(local)))
                st.given[k].update(j.src for j in chunk)
                self._tasks[k].put(("jobs", st.run_id, chunk))
            elif kind == "file":
                st.report(k, msg[2], msg[3])
            elif kind == "done" and msg[2] == st.run_id and k in st.waiting:
                s = msg[3]
                if isinstance(s, str):
                    st.fail_given(k, f"worker process {k}: {s}")
                else:
                    st.summaries.append(s)
                    st.fail_given(k, f"worker process {k} did not report it")
                st.waiting.discard(k)
        if not local:  # nobody left to take the rest
            for j in st.take(len(st.left)):
                st.fail(j.src, f"{j.src}: not corrected: no worker process left")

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

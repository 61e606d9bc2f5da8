"""Choosing a :class:`~compcal_gpu.correct.Corrector`'s kernel build by timing it on this device.

Which build is fastest depends on the card (issue-bound or L1-bound, session 15), the frame size
and the batch: pixels a thread (``strip``), frames a thread that share each map evaluation
(``frames_per_thread``), output rows a band of the uint8 strip kernel (``band``) and, for RGB
uint8, the aligned-word loads (``words``) and stores (``wstore``), for uint8 of 1, 2 or 4
channels the ``quad`` build (4 consecutive output bytes a thread). For a given strip all but the quad build write
the same bytes (tests; on an H100 too, bench/RESULTS.md session 20); another strip
evaluates the map incrementally at other pixels, within one code value of the float64 reference
like every build. So :func:`tune_corrector` times each candidate on a batch of the
Corrector's own shape on its device, keeps the fastest, and remembers the choice in a small JSON
cache (:func:`cache_path`), so that the next process on the same machine, card, Warp version and
job skips the timing.

Cache: ``$COMPCAL_TUNE_CACHE`` if set, else ``$XDG_CACHE_HOME/compcal-gpu/tune.json`` (default
``~/.cache``). One entry a key (device, Warp and compcal versions, batch shape, dtype, options,
model); an unreadable or foreign file is ignored and replaced whole (written atomically).
"""
from __future__ import annotations

import json
import os
import statistics
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["TuneResult", "cache_path", "candidates", "median_seconds", "tune_corrector"]

#: the cache file's format; entries of another version are ignored
CACHE_VERSION = 3  # 2: choices hold "band"; 3: and "quad"


@dataclass
class TuneResult:
    """What :func:`tune_corrector` chose.

    Attributes:
        success: whether a candidate could be timed (else the Corrector keeps its build).
        message: one line: the choice and its gain over the defaults, or why none was made.
        choice: the adopted ``{"strip", "frames_per_thread", "words", "wstore", "band", "quad"}``.
        default: the device's default choice (the first candidate).
        seconds: median seconds a launch of the whole batch, for each candidate timed
            (keyed by :func:`label`); empty where the choice came from the cache.
        speedup: the default's seconds over the choice's (1.0 where not timed now).
        from_cache: the choice was read from the cache, nothing timed.
        key: the cache key of this job.
        failed: candidates whose build or launch failed, with the error.
    """

    success: bool
    message: str
    choice: dict
    default: dict
    seconds: dict = field(default_factory=dict)
    speedup: float = 1.0
    from_cache: bool = False
    key: str = ""
    failed: dict = field(default_factory=dict)


def label(choice: dict) -> str:
    """``"4 px, 8 frames, words, word stores, band 8"``: a candidate in words (no band: band 1)."""
    text = f"{choice['strip']} px, {choice['frames_per_thread']} frames"
    text += (", words" if choice.get("words") else "") + (", word stores" if choice.get("wstore") else "")
    text += ", quad" if choice.get("quad") else ""
    return text + (f", band {choice['band']}" if choice.get("band", 1) != 1 else "")


def cache_path() -> str:
    """The tune cache's path (see the module's docstring)."""
    if os.environ.get("COMPCAL_TUNE_CACHE"):
        return os.environ["COMPCAL_TUNE_CACHE"]
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "compcal-gpu", "tune.json")


def candidates(corr) -> list:
    """The builds worth timing for ``corr``, its device's defaults first: strips of half, one and
    two times the default (uint8 strip kernel only) at 1, 2, 4 and 8 frames a thread (those the
    batch has; 1 for per-frame rows), the words and word-store builds (each, and both) at the
    default strip for RGB, the quad build at strips of 4 and 8 at 1 to 16 frames for 1, 2 or 4
    channels, each at the device's default band, and the default build at bands of 1, 2, 4, 8 and
    16 rows (strip kernel only)."""
    from .correct import BAND_DEFAULT, FRAMES_DEFAULT, QUAD_DEFAULT, STRIP_DEFAULT, WORDS_DEFAULT, quad_frames_default

    kind = "cuda" if corr.device.is_cuda else "cpu"
    n = corr.input_shape[0]
    frames = [1] if corr.per_frame else [f for f in (1, 2, 4, 8) if f <= n] or [1]
    rgb = corr.word_builds_apply
    quad = bool(QUAD_DEFAULT[kind] and corr.quad_takes(STRIP_DEFAULT[kind]))
    frames_default = quad_frames_default(kind, corr.input_shape) if quad else FRAMES_DEFAULT[kind]
    default = {"strip": STRIP_DEFAULT[kind], "frames_per_thread": frames_default,
               "words": WORDS_DEFAULT[kind] and rgb, "wstore": False, "band": BAND_DEFAULT[kind], "quad": quad}
    out = [default]
    strips = [default["strip"]]
    if corr.fast_frac is not None:
        strips = [max(1, default["strip"] // 2), default["strip"], 2 * default["strip"]]
    for s in strips:
        for f in frames:
            out.append(dict(default, strip=s, frames_per_thread=f, words=False, quad=False))
    if rgb:
        out += [dict(default, frames_per_thread=f, words=wl, wstore=ws)
                for wl, ws in ((True, False), (False, True), (True, True)) for f in frames]
    if corr.quad_build_applies:
        more = [16] if n >= 16 and not corr.per_frame else []
        out += [dict(default, strip=s, frames_per_thread=f, quad=True) for s in (4, 8) for f in frames + more]
    if corr.fast_frac is not None:
        out += [dict(default, band=b) for b in (1, 2, 4, 8, 16)]
    return _effective(corr, out)


def _effective(corr, choices) -> list:
    """The choices as the Corrector would build them (frames a thread at most the batch, 1 for
    per-frame rows; a missing band the device's default, band 1 where the strip kernel does not
    apply; a missing quad the device's default where it applies), each once, in their order."""
    from .correct import BAND_DEFAULT, QUAD_DEFAULT

    n = corr.input_shape[0]
    kind = "cuda" if corr.device.is_cuda else "cpu"
    band = BAND_DEFAULT[kind]
    unique = []
    for c in choices:
        quad = c.get("quad", QUAD_DEFAULT[kind] and corr.quad_takes(int(c["strip"])))
        c = dict(c, frames_per_thread=1 if corr.per_frame else min(int(c["frames_per_thread"]), n),
                 band=int(c.get("band", band)) if corr.fast_frac is not None else 1, quad=bool(quad))
        if c not in unique:
            unique.append(c)
    return unique


def cache_key(corr) -> str:
    """The job a choice holds for: device and versions, batch, options and model."""
    import warp as wp

    from . import __version__

    d = corr.device
    dev = f"{d.name} sm_{d.arch}" if d.is_cuda else f"cpu x{os.cpu_count()}"
    cal = corr.calibrations[0]
    return "|".join(str(v) for v in (
        dev, f"warp {wp.__version__}", f"compcal {__version__}", "x".join(map(str, corr.input_shape)),
        corr.np_dtype.name, corr.interp, corr.border, corr.what, cal.model, "per-frame" if corr.per_frame else "shared",
        "x".join(map(str, corr.output_shape[1:3])), f"block {corr.block_dim}", f"fast {corr.fast_frac is not None}"))


def _read_cache(path) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("version") != CACHE_VERSION or not isinstance(data.get("entries"), dict):
        return {}
    return data["entries"]


def _write_cache(path, entries) -> None:
    from ._io import atomic_write_bytes

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    text = json.dumps({"version": CACHE_VERSION, "entries": entries}, indent=1, sort_keys=True)
    atomic_write_bytes(path, text.encode("utf-8"), sync=False)


def median_seconds(fn, device, reps: int, warm: int = 2, calls: int = 1) -> float:
    """Median seconds a call of ``fn()`` over ``reps`` samples after ``warm`` untimed calls, on the
    Warp ``device``: CUDA events on its current stream around each sample of ``calls``
    back-to-back calls (divided by ``calls``), the wall clock on the CPU device (whose launches
    are synchronous). With ``calls`` 1 a sample holds the host's time to issue the call before
    the device starts on it; with more, that time overlaps the previous call's device work, as in
    a pipeline that keeps the device fed (the throughput)."""
    import warp as wp

    for name, value, least in (("reps", reps, 1), ("warm", warm, 0), ("calls", calls, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
            raise ValueError(f"{name} must be an integer of at least {least}, got {value!r}")
    for _ in range(warm):
        fn()
    wp.synchronize_device(device)
    times = []
    for _ in range(reps):
        if device.is_cuda:
            e0, e1 = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
            wp.record_event(e0)
            for _ in range(calls):
                fn()
            wp.record_event(e1)
            wp.synchronize_event(e1)
            times.append(wp.get_event_elapsed_time(e0, e1) / 1e3 / calls)
        else:
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            times.append((time.perf_counter() - t0) / calls)
    return statistics.median(times)


def tune_corrector(corr, frames=None, reps: int = 10, choices=None, cache: bool | str = True) -> TuneResult:
    """Time ``corr``'s candidate builds on its device and adopt the fastest (:meth:`Corrector.configure`).

    Args:
        corr: the :class:`~compcal_gpu.correct.Corrector` (changed in place).
        frames: a batch to time on: a Warp array of ``corr.input_shape`` on its device, or a numpy
            array of that shape (uploaded); None: random frames of the dtype (the kernels' cost
            does not depend on the values).
        reps: timed launches a candidate (median), at least 1.
        choices: the candidates (dicts of ``strip``, ``frames_per_thread``, ``words``, ``wstore`` and,
            optionally, ``band`` and ``quad``); None: :func:`candidates`.
        cache: True for :func:`cache_path`, a path, or False: no cache read or written.
    """
    import warp as wp

    if isinstance(reps, bool) or not isinstance(reps, (int, np.integer)) or reps < 1:
        raise ValueError(f"reps must be an integer of at least 1, got {reps!r}")
    if choices is not None:
        choices = list(choices)
        if not choices:
            raise ValueError("choices must hold at least one candidate, got none")
        for c in choices:
            keys = {"strip", "frames_per_thread", "words", "wstore"}
            if not isinstance(c, dict) or not keys <= set(c) <= keys | {"band", "quad"}:
                raise ValueError("a choice must be a dict of strip, frames_per_thread, words, wstore and "
                                 f"optionally band and quad, got {c!r}")
            for name in ("frames_per_thread", "band"):
                if name in c and (isinstance(c[name], bool) or not isinstance(c[name], (int, np.integer))):
                    raise ValueError(f"a choice's {name} must be an integer, got {c!r}")
    listed = candidates(corr)
    allowed = listed if choices is None else _effective(corr, choices)
    default = listed[0]
    key = cache_key(corr) + "|" + ";".join(label(c) for c in allowed)
    path = (cache_path() if cache is True else os.fspath(cache)) if cache else None
    entries = _read_cache(path) if path else {}
    hit = entries.get(key)
    if isinstance(hit, dict) and isinstance(hit.get("choice"), dict) and hit["choice"] in allowed:
        corr.configure(**hit["choice"])
        return TuneResult(True, f"{label(hit['choice'])} a thread (from the tune cache {path})", dict(hit["choice"]),
                          default, from_cache=True, key=key)
    src = _tune_input(corr, frames)
    dst = corr.empty_output()
    before = {"strip": corr.strip, "frames_per_thread": corr.frames_per_thread,
              "words": corr.fast_words, "wstore": corr.fast_wstore,
              "band": corr.band, "quad": corr.fast_quad}
    seconds, failed = {}, {}
    for c in allowed:
        try:
            corr.configure(**c)
            seconds[label(c)] = median_seconds(lambda: corr.launch(src, dst), corr.device, int(reps))
        except (ValueError, RuntimeError) as exc:
            failed[label(c)] = f"{type(exc).__name__}: {exc}"
    if not seconds:
        corr.configure(**before)
        return TuneResult(False, f"no candidate could be timed ({len(failed)} failed)", before, default,
                          key=key, failed=failed)
    best = min((c for c in allowed if label(c) in seconds), key=lambda c: seconds[label(c)])
    corr.configure(**best)
    base = seconds.get(label(default))
    speedup = base / seconds[label(best)] if base else 1.0
    gain = f", {speedup:.2f}x the defaults ({label(default)})" if base else ""
    if path:
        entries[key] = {"choice": best, "seconds": seconds, "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        try:
            _write_cache(path, entries)
        except OSError as exc:  # a read-only home, say: the choice holds for this Corrector still
            gain += f" (tune cache not written: {exc})"
    wp.synchronize_device(corr.device)
    return TuneResult(True, f"{label(best)} a thread: {seconds[label(best)] * 1e3:.3f} ms a batch{gain}", dict(best),
                      default, seconds, speedup, False, key, failed)


def _tune_input(corr, frames):
    import warp as wp

    if frames is None:
        rng = np.random.default_rng(0)
        if corr.np_dtype.kind == "f":
            data = rng.random(corr.input_shape, dtype=np.float32).astype(corr.np_dtype)
        else:
            data = rng.integers(0, int(corr.max_val) + 1, corr.input_shape, dtype=np.int64).astype(corr.np_dtype)
        return wp.array(data, dtype=corr.wp_dtype, device=corr.device)
    if isinstance(frames, wp.array) and frames.device != corr.device:
        raise ValueError(f"frames must be {corr.input_shape} {corr.np_dtype} on {corr.device}, got "
                         f"{tuple(frames.shape)} on {frames.device}")
    return corr.device_batch(frames)

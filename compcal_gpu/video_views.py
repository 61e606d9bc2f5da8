"""Calibrating from a video of a grid: a webcam filming a printed chessboard waved in front of it
(``planes="rigid"`` or ``"each"``), or a fixed camera filming a grid moved about its plane
(``"same"``).

The clip is decoded once (PyAV); every ``step``-th frame (about ``max_detect`` of them) is searched
for the grid; of the frames where it is found whole enough (at least half the most points any frame
gave) and sharp enough (the grey level's Laplacian variance over the grid's box at least half the
median's: motion blur moves a detector's points), ``max_frames`` are picked by farthest-point
sampling over where the grid lies and how it is turned (its centre, size and the two perspective
terms of its homography, each scaled to about one over the frame), starting from the frame with
the most points; those go to :func:`compcal_gpu.calibrate.calibrate_views`.
"""
from __future__ import annotations

import math
import os

import numpy as np

__all__ = ["VIDEO_EXTENSIONS", "calibrate_video", "is_video", "pick_frames", "search_frames"]

#: File name endings ``compcal calibrate`` reads as a video.
VIDEO_EXTENSIONS = (".mp4", ".m4v", ".mov", ".mkv", ".avi", ".webm", ".mpg", ".mpeg", ".ts", ".mts", ".wmv")


def is_video(path) -> bool:
    """Is ``path`` named as a video (:data:`VIDEO_EXTENSIONS`)?"""
    return str(path).lower().endswith(VIDEO_EXTENSIONS)


def _features(det, size) -> np.ndarray:
    """(5,) where the grid lies and how it is turned: centre and size over the frame, and its
    lattice -> photo homography's perspective terms times the lattice's extent."""
    from .homography import dlt_homography

    w, h = size
    p, q = det.points, det.indices.astype(np.float64)
    hom = dlt_homography(q, p)
    span = max(float(np.ptp(q[:, 0])), float(np.ptp(q[:, 1])), 1.0)
    c = p.mean(axis=0)
    area = math.sqrt(max(float(np.ptp(p[:, 0]) * np.ptp(p[:, 1])), 1.0)) / math.hypot(w, h)
    return np.array([c[0] / w, c[1] / h, area, hom[2, 0] * span, hom[2, 1] * span])


def _sharpness(grey, det) -> float:
    import cv2

    x0, y0 = np.floor(det.points.min(axis=0)).astype(int)
    x1, y1 = np.ceil(det.points.max(axis=0)).astype(int) + 1
    box = grey[max(y0, 0):y1, max(x0, 0):x1]
    return float(cv2.Laplacian(box.astype(np.float32), cv2.CV_32F).var()) if box.size else 0.0


def pick_frames(found, size, max_frames) -> list:
    """Indices into ``found`` (a list of (frame number, Detection, sharpness)) of at most
    ``max_frames`` frames to calibrate from (see the module text), in frame order."""
    most = max(len(d.points) for _, d, _ in found)
    sharp = np.median([s for _, _, s in found])
    ok = [k for k, (_, d, s) in enumerate(found) if len(d.points) >= max(8, 0.5 * most) and s >= 0.5 * sharp]
    if len(ok) < 2:
        ok = list(range(len(found)))
    feats = np.array([_features(found[k][1], size) for k in ok])
    first = max(range(len(ok)), key=lambda i: len(found[ok[i]][1].points))
    chosen = [first]
    dist = np.linalg.norm(feats - feats[first], axis=1)
    while len(chosen) < min(max_frames, len(ok)):
        nxt = int(np.argmax(dist))
        if dist[nxt] <= 0:
            break  # the rest repeat frames chosen already
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(feats - feats[nxt], axis=1))
    return sorted(ok[i] for i in chosen)


def calibrate_video(path, target="chessboard", grid=None, spacing=None, model="projective", planes="rigid",
                    max_frames: int = 20, max_detect: int = 150, progress=None, focal=None):
    """Calibrate from the frames of the video at ``path`` (see the module text): ``target``,
    ``grid``, ``spacing``, ``model`` and ``planes`` as for
    :func:`~compcal_gpu.calibrate.calibrate_images` (and ``focal``); at most ``max_frames`` frames are fitted, of
    about ``max_detect`` searched. ``progress``: called with (frames searched, frames to search).

    Returns ``(run, preview)``: the :class:`~compcal_gpu.calibrate.CalibrationRun` (its views
    named ``"NAME frame N"``, N counted from 0 in decoding order) and the first fitted frame (H, W)
    uint8, for the report.

    Raises:
        ValueError: not a readable video (named), the grid found in fewer than two frames, bad
            ``max_frames`` or ``max_detect``, or no fit.
    """
    from .calibrate import calibrate_views
    from .calibration import file_sha256
    from .detect import TARGETS

    if target not in TARGETS:
        raise ValueError(f"target must be one of {', '.join(TARGETS)} for a video (not {target!r}: name the grid "
                         "it shows)")
    for name, v, least in (("max_frames", max_frames, 2), ("max_detect", max_detect, 2)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
            raise ValueError(f"{name} must be an integer of at least {least}, got {v!r}")
    base = os.path.basename(str(path))
    found, kept, searched = [], None, 0  # kept: (number, grey) of the first frame with the grid
    for n, grey, det in search_frames(path, target, grid, max_detect, progress):
        searched += 1
        if det is not None:
            found.append((n, det, _sharpness(grey, det)))
            kept = kept or (n, grey)
    if len(found) < 2:
        raise ValueError(f"{path}: the grid ({target}) was found in {len(found)} of the {searched} frames searched; "
                         "at least two are needed")
    picked = [found[k] for k in pick_frames(found, found[0][1].image_size, int(max_frames))]
    names = [f"{base} frame {n}" for n, _, _ in picked]
    digest = file_sha256(path)
    run = calibrate_views([d for _, d, _ in picked], names, [digest] * len(picked), spacing, model, planes,
                          source_path=path, focal=focal)
    n0 = picked[0][0]
    # the first fitted frame, decoded again unless it is the first where the grid was found
    return run, (kept[1] if kept[0] == n0 else _frame(path, n0))


def search_frames(path, target, grid=None, max_detect: int = 150, progress=None):
    """Yield ``(frame number, grey (H, W) uint8, Detection or None)`` for each of about
    ``max_detect`` evenly spaced frames of the video at ``path``: the grid (``target``, ``grid`` as
    for :func:`compcal_gpu.detect.detect`) where found with at least 8 points, else None;
    ``progress(searched, to_search)`` after each frame searched (``to_search`` None where the
    clip does not say its length). A clip cut short yields what it decoded.

    Raises ``ValueError``: not a readable video, or no frame decodes (named)."""
    from .detect import DetectionError, detect
    from .video import _av, _expected_frames

    av = _av()
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as exc:
        raise ValueError(f"{path}: not a readable video ({exc})") from None
    searched = 0
    try:
        if not container.streams.video:
            raise ValueError(f"{path}: has no video stream")
        stream = container.streams.video[0]
        total = _expected_frames(container, stream) or 0  # (what compcal video counts on too)
        step = max(1, math.ceil(total / max_detect)) if total else 5
        to_search = math.ceil(total / step) if total else None
        if progress is not None:
            progress(0, to_search)
        try:
            for n, frame in enumerate(container.decode(stream)):
                if n % step:
                    continue
                grey = frame.to_ndarray(format="gray")
                searched += 1
                try:
                    det = detect(grey, target, grid=grid)
                except DetectionError:
                    det = None
                if progress is not None:
                    progress(searched, to_search)
                yield n, grey, (det if det is not None and len(det.points) >= 8 else None)
        except av.error.FFmpegError as exc:
            if searched == 0:
                raise ValueError(f"{path}: cannot decode its video ({exc})") from None
            # a cut file: the frames decoded so far serve
    finally:
        container.close()


def frames_at(path, numbers) -> dict:
    """``{n: grey (H, W) uint8}`` of the frames ``numbers`` (decoding order) of the video at
    ``path``, in one pass; ``ValueError`` where one is missing."""
    from .video import _av

    want, got = set(int(n) for n in numbers), {}
    with _av().open(str(path)) as container:
        for n, frame in enumerate(container.decode(container.streams.video[0])):
            if n in want:
                got[n] = frame.to_ndarray(format="gray")
                if len(got) == len(want):
                    break
    missing = sorted(want - set(got))
    if missing:
        raise ValueError(f"{path}: has no frame {missing[0]}")
    return got


def _frame(path, number) -> np.ndarray:
    """Frame ``number`` (decoding order) of the video at ``path``, grey (H, W) uint8."""
    return frames_at(path, [number])[number]

"""Chessboard targets: OpenCV's detectors for a whole board of a given count, and our own for
any count, boards larger than the photo and boards among clutter; every corner refined to its
centre of point symmetry (:mod:`compcal_gpu.corners`). Used through :func:`compcal_gpu.detect.detect`.

Our own detector: saddle points of the smoothed image (the response f_xy^2 - f_xx f_yy is large at
an X-junction, zero along an edge or a line and negative at a blob), refined to their centres of
point symmetry and kept where nearly point-symmetric (texture is not; nor are the board's outer
L-shaped corners, which sit on the lattice too), lattice-labelled from the strongest corners
(clutter sets neither the seed nor the spacing), and completed by prediction where the labelling
stopped short.
"""
from __future__ import annotations

import numpy as np

from .detect import (COMPLETE_MARGIN, COMPLETE_ROUNDS, Detection, DetectionError, _open_neighbours,
                     _oriented_grid)
from .lattice import SpatialHash, label_lattice, nearest_neighbour_spacing, nearest_other_sq
from .models import MODELS

__all__ = ["detect_chessboard"]

#: Gaussian scales (px) of the saddle response of the count-free chessboard detector; the one
#: whose candidates label the most corners is kept
SADDLE_SIGMAS = (2.0, 4.0)
#: a candidate's response must reach this share of the typical strong response (inner corners
#: of a board: about 1; its outer, L-shaped corners: 1/4; noise of 10 grey levels: under 0.05)
SADDLE_REL = 0.1
#: candidates less point-symmetric than this are dropped before labelling (0 at an inner
#: corner, 2/3 at an L-junction: the board's outer corners, which sit on the lattice too; about
#: 0.5 for texture), and labelled corners, refined in discs scaled to the lattice, less than
#: ASYMMETRY_FINAL (OpenCV's 26 sample views: inner corners at most 0.014; junctions of the
#: board's edge with its frame 0.11-0.21)
ASYMMETRY_MAX = 0.25
ASYMMETRY_FINAL = 0.05
#: lattice labelling is seeded at each of this many of the strongest symmetric candidates
SADDLE_SEEDS = 5
#: a corner added by prediction must respond at least this share of the labelled ones' median
COMPLETE_REL = 0.5


def _saddles(g, sigma):
    """Local maxima of the saddle response max(0, f_xy^2 - f_xx f_yy) (sigma^4, scale-normalised)
    of ``g`` (H, W) smoothed by a Gaussian of ``sigma`` px: (points (K, 2) float64 at pixel
    centres, responses (K,)), strongest first, at least SADDLE_REL of the typical strong one,
    and the response image (H, W) float32."""
    import cv2

    f = cv2.GaussianBlur(np.asarray(g, np.float32), (0, 0), sigma)
    fxx = cv2.Sobel(f, cv2.CV_32F, 2, 0, ksize=3)
    fyy = cv2.Sobel(f, cv2.CV_32F, 0, 2, ksize=3)
    fxy = cv2.Sobel(f, cv2.CV_32F, 1, 1, ksize=3)
    resp = np.maximum(fxy * fxy - fxx * fyy, 0.0) * np.float32(sigma ** 4)
    k = 2 * int(sigma) + 1
    peak = (resp == cv2.dilate(resp, np.ones((k, k), np.uint8))) & (resp > 0)
    ys, xs = np.nonzero(peak)
    r = resp[ys, xs]
    order = np.argsort(r)[::-1]
    xs, ys, r = xs[order], ys[order], r[order]
    if len(r) < 5:
        return np.empty((0, 2)), r[:0], resp
    # the typical strong response: the median of those within 4x of the fifth strongest (a few
    # stray peaks above the board's corners do not set the scale)
    level = float(np.median(r[r >= 0.25 * r[4]]))
    keep = r >= SADDLE_REL * level
    return np.column_stack([xs[keep], ys[keep]]).astype(np.float64), r[keep], resp


def _distinct(pts, radius):
    """Indices of ``pts`` (K, 2) in order, less each point within ``radius`` of an earlier kept
    one (candidates whose refinements converged on the same corner)."""
    hash_ = SpatialHash(pts, max(radius, 1e-6))
    kept = np.zeros(len(pts), bool)
    for k in range(len(pts)):
        near, _ = hash_.near(pts[k], radius)
        kept[k] = not kept[near].any()
    return np.flatnonzero(kept)


def _chessboard_free(g):
    """A chessboard of any count, whole or running off the photo's edges, anywhere in a photo of
    other things. At each of SADDLE_SIGMAS: saddle-point candidates (:func:`_saddles`), each
    refined to its centre of point symmetry (:func:`compcal_gpu.corners.refine_corners`) and
    kept where nearly point-symmetric (an X-junction: not an edge, a blob or the board's outer
    L-shaped corners); lattice labelling seeded at each of the strongest few, with the spacing of
    the strongest quarter (clutter sets neither); the labelled corners refined again with discs
    scaled to the lattice and the asymmetric ones dropped. The scale that labels the most wins."""
    from .corners import lattice_near, refine_corners

    h, w = g.shape
    best = None
    for sigma in SADDLE_SIGMAS:
        cand, _, resp = _saddles(g, sigma)
        if len(cand) < 5:
            continue
        near = np.sqrt(nearest_other_sq(cand))
        pts, ok, asym = refine_corners(g, cand, np.maximum(near, 3.0 * sigma))
        pts = pts[ok & (asym <= ASYMMETRY_MAX)]
        pts = pts[_distinct(pts, 1.0)]
        if len(pts) < 5:
            continue
        spacing = nearest_neighbour_spacing(pts[:max(9, len(pts) // 4)])
        found = None
        for seed in pts[:SADDLE_SEEDS]:
            try:
                keep, idx = label_lattice(pts, seed_point=seed, spacing=spacing)
            except ValueError:
                continue
            if found is None or len(keep) > len(found[0]):
                found = (keep, idx)
        if found is None or len(found[0]) < 5:
            continue
        keep, idx = found
        lat, ok, asym = refine_corners(g, pts[keep], np.sqrt(nearest_other_sq(pts[keep])))
        good = ok & (asym <= ASYMMETRY_FINAL)
        lat, idx = _complete_corners(g, lat[good], idx[good], resp)
        # the last word: discs of the grid path's size (RADIUS_FRAC of the nearest of the eight
        # lattice neighbours): the two paths' corners agree to 0.02 px on OpenCV's sample views
        lat, ok, asym = refine_corners(g, lat, lattice_near(lat, idx))
        good = ok & (asym <= ASYMMETRY_FINAL)
        lat, idx = lat[good], idx[good]
        if best is None or len(lat) > len(best[0]):
            best = (lat, idx, cand)
    if best is None or len(best[0]) < 5:
        raise DetectionError("no chessboard found (no lattice of point-symmetric corners)")
    pts, idx, cand = best
    idx = idx - idx[np.argmin(np.hypot(pts[:, 0] - (w - 1) / 2, pts[:, 1] - (h - 1) / 2))]
    return Detection(pts, idx, "chessboard", (w, h), np.full(pts.shape, np.nan), cand,
                     nearest_neighbour_spacing(pts), "dark", labeller="compcal+symmetry")


def _peak_response(resp, pts):
    """(K,) the largest of ``resp`` (H, W) within 2 px of each of ``pts`` (K, 2)."""
    h, w = resp.shape
    x = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
    best = np.zeros(len(pts), np.float32)
    for dy in range(-2, 3):
        for dx in range(-2, 3):
            best = np.maximum(best, resp[np.clip(y + dy, 0, h - 1), np.clip(x + dx, 0, w - 1)])
    return best


def _complete_corners(g, pts, idx, resp):
    """Corners the labelling stopped short of (strong perspective, clutter beside a corner):
    rounds of predicting each unlabelled 4-neighbour of the labelled corners from the projective
    model fitted to them, refining it to its centre of point symmetry, and keeping it where it
    is point-symmetric (ASYMMETRY_FINAL), within 1 px of the prediction, COMPLETE_MARGIN px
    inside the image and with a saddle response (``resp``, (H, W)) of at least COMPLETE_REL of
    the labelled corners' median (junctions of the board's edge with its frame, which can be
    nearly point-symmetric, respond at a quarter). Returns the extended (points, indices)."""
    from .corners import refine_corners
    from .fitting import fit

    h, w = g.shape
    level = float(np.median(_peak_response(resp, pts))) if len(pts) else 0.0
    for _ in range(COMPLETE_ROUNDS * 4):
        if len(pts) < 12:
            break
        new, _, _ = _open_neighbours(idx)
        if not len(new):
            break
        try:
            res = fit(idx.astype(np.float64), pts, "projective", multistart=False)
        except ValueError:
            break
        if not res.success:
            break
        pred = MODELS["projective"].forward(res.params, new.astype(np.float64))
        m = COMPLETE_MARGIN
        inside = (pred[:, 0] >= m) & (pred[:, 0] <= w - 1 - m) & (pred[:, 1] >= m) & (pred[:, 1] <= h - 1 - m)
        if not inside.any():
            break
        pred, new = pred[inside], new[inside]
        near = np.sqrt(((pred[:, None, :] - pts[None, :, :]) ** 2).sum(-1).min(1))
        got, ok, asym = refine_corners(g, pred, near)
        good = ok & (asym <= ASYMMETRY_FINAL) & (np.hypot(*(got - pred).T) <= 1.0)
        good &= _peak_response(resp, got) >= COMPLETE_REL * level
        if not good.any():
            break
        pts, idx = np.vstack([pts, got[good]]), np.vstack([idx, new[good]])
    return pts, idx


def detect_chessboard(g, grid=None) -> Detection:
    """The chessboard in the grey image ``g`` (H, W) float32 (as :func:`compcal_gpu.detect.detect`
    prepares it): with ``grid`` (cols, rows) of inner corners OpenCV's detectors, else (or where
    they find no whole board) :func:`_chessboard_free`; every corner refined by point symmetry."""
    import cv2

    if grid is None:
        return _chessboard_free(g)
    if len(grid) != 2 or min(grid) < 3:  # OpenCV's chessboard detectors take 3x3 inner corners and more
        raise ValueError(f"grid must be (cols, rows) of a chessboard's inner corners, each at least 3, or None; "
                         f"got {tuple(grid)!r}")
    cols, rows = int(grid[0]), int(grid[1])
    img = np.clip(g, 0, 255).astype(np.uint8)
    found, corners = cv2.findChessboardCornersSB(img, (cols, rows), flags=cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_EXHAUSTIVE)
    labeller = "cv2.findChessboardCornersSB"
    if not found:
        labeller = "cv2.findChessboardCorners"
        found, corners = cv2.findChessboardCorners(img, (cols, rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                                   | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:  # not whole in the photo, say: the corners that are
            try:
                return _chessboard_free(g)
            except DetectionError:
                raise DetectionError(f"no {cols}x{rows} chessboard found, nor a lattice of chessboard "
                                     f"corners") from None
    # OpenCV's corners, to well under a pixel, start the point-symmetry refinement (more accurate
    # than either detector's own sub-pixel step: see compcal_gpu.corners)
    from .corners import symmetric_corners

    refined, _ = symmetric_corners(g, corners.reshape(rows, cols, 2).astype(np.float64))
    labeller += "+symmetry"
    pts, idx = _oriented_grid(refined.reshape(rows, cols, 2), g.shape)
    h, w = g.shape
    return Detection(pts, idx, "chessboard", (w, h), np.full(pts.shape, np.nan), pts, float("nan"), "dark",
                     labeller=labeller)

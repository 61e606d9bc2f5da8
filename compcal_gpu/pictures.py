"""Pictures for people: side-by-side before/after images and marks drawn on images (OpenCV)."""
from __future__ import annotations

import numpy as np

__all__ = ["as_8bit", "as_bgr", "draw_crosses", "residual_picture", "heat_picture", "side_by_side", "uncertainty_picture"]


def as_8bit(image) -> np.ndarray:
    """An 8-bit image to draw on: ``image`` as it is where uint8, else its grey levels
    (:func:`compcal_gpu.detect.grey_levels`) rounded and clamped to 0..255."""
    if image.dtype == np.uint8:
        return image
    from .detect import grey_levels

    return np.clip(grey_levels(image) + 0.5, 0, 255).astype(np.uint8)


def as_bgr(image) -> np.ndarray:
    """A 3-channel copy of an 8-bit image: (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) -> (H, W, 3)."""
    import cv2

    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    return cv2.cvtColor(a, cv2.COLOR_GRAY2BGR) if a.ndim == 2 else np.ascontiguousarray(a[:, :, :3]).copy()


def draw_crosses(image, points, size=4, colour=(0, 200, 0)) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with a cross at each of ``points`` (N, 2) px, drawn in place."""
    import cv2

    for x, y in np.asarray(points, dtype=np.float64):
        if np.isfinite(x) and np.isfinite(y):
            cv2.drawMarker(image, (int(round(x)), int(round(y))), colour, cv2.MARKER_CROSS, 2 * size + 1, 1,
                           cv2.LINE_AA)
    return image


def residual_picture(image, points, residuals, spacing, text) -> np.ndarray:
    """A copy of the 8-bit ``image`` with each residual (N, 2) drawn as an arrow from its point
    (N, 2), magnified so that the longest is a quarter of the grid ``spacing`` (px), and a title:
    the magnification and ``text``."""
    import cv2

    out = as_bgr(image)
    longest = float(np.max(np.hypot(*np.asarray(residuals).T))) if len(residuals) else 0.0
    mag = 0.25 * spacing / max(longest, 1e-9) if np.isfinite(spacing) else 50.0
    for p, r in zip(np.asarray(points), np.asarray(residuals)):
        a = tuple(int(round(v)) for v in p)
        b = tuple(int(round(v)) for v in p + r * mag)
        cv2.arrowedLine(out, a, b, (0, 0, 255), 1, cv2.LINE_AA, tipLength=0.3)
    cv2.putText(out, f"residuals x{mag:.0f}, {text}", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 255), 1,
                cv2.LINE_AA)
    return out


def side_by_side(a, b, labels, half=True) -> np.ndarray:
    """Two 8-bit images of one size next to each other (each at half size if ``half``), labelled."""
    import cv2

    pics = []
    for img, label in zip((as_bgr(a), as_bgr(b)), labels):
        if half:
            img = cv2.resize(img, (max(1, img.shape[1] // 2), max(1, img.shape[0] // 2)), interpolation=cv2.INTER_AREA)
        cv2.putText(img, label, (12, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (0, 0, 255), 2, cv2.LINE_AA)
        pics.append(img)
    return np.concatenate(pics, axis=1)


def _levels(lo: float, hi: float) -> list:
    """The 1-2-5 series of values from ``lo`` to ``hi`` (px)."""
    out = []
    for e in range(int(np.floor(np.log10(lo))), int(np.ceil(np.log10(hi))) + 1):
        out += [m * 10.0 ** e for m in (1, 2, 5) if lo <= m * 10.0 ** e <= hi]
    return out


def uncertainty_picture(background, umap, points=None, what="correction") -> np.ndarray:
    """A heat map of ``umap`` (:class:`~compcal_gpu.uncertainty.UncertaintyMap`) over the 8-bit
    ``background`` (:func:`heat_picture`), titled with ``what`` the map is of."""
    return heat_picture(background, umap.sigma, points,
                        f"1-sigma {what} uncertainty (px): median {umap.median:.3g}, centre {umap.centre:.3g}, "
                        f"max {umap.max:.3g}")


def heat_picture(background, values, points=None, title="") -> np.ndarray:
    """A heat map of ``values`` (Hs, Ws) (px, sampled on an even grid over the frame, edges
    included; NaN: nothing there) over the 8-bit ``background`` (H, W) or (H, W, C) of the frame's
    size: colour on a log scale over the whole decades the values span (at least one, at most the
    top three), contour lines labelled at 1-2-5 values, grey where NaN, ``points`` (N, 2) as
    crosses, the ``title`` and a colour bar."""
    import cv2

    base = as_bgr(background)
    h, w = base.shape[:2]
    values = np.asarray(values, dtype=np.float64)
    sig = cv2.resize(values.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    known = np.isfinite(sig)
    fin = values[np.isfinite(values)]
    top = np.ceil(np.log10(max(float(fin.max()), 1e-12)))
    lo = max(np.floor(np.log10(max(float(fin.min()), 1e-12))), top - 3)  # at most 3 decades: no rings of nothing
    hi = max(top, lo + 1)

    def colour(values):
        t = (np.log10(np.clip(values, 10 ** lo, 10 ** hi)) - lo) / (hi - lo)
        return cv2.applyColorMap(np.round(255 * t).astype(np.uint8), cv2.COLORMAP_VIRIDIS)

    heat = colour(np.where(known, sig, 10 ** lo))
    grey = cv2.cvtColor(cv2.cvtColor(base, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    out = np.where(known[..., None], (0.45 * grey + 0.55 * heat).astype(np.uint8), (0.5 * grey + 64).astype(np.uint8))
    for n, level in enumerate(_levels(10 ** lo, 10 ** hi)):
        mask = (known & (sig >= level)).astype(np.uint8)
        if not mask.any() or mask.all():
            continue
        contours, _ = cv2.findContours(mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, (255, 255, 255), 1, cv2.LINE_AA)
        # the label on the contour in a direction from its middle that turns with each level (so that the
        # labels of nested rings do not pile up), where the frame leaves room (clear of the title and the
        # colour bar), else at its point farthest inside the frame
        c = max(contours, key=len)[:, 0, :]
        if np.ptp(c[:, 0]) < 60 and np.ptp(c[:, 1]) < 60:
            continue  # a small ring: its label would cover the next ones
        room = np.min([c[:, 0], w - 90 - c[:, 0], c[:, 1] - 40, h - 10 - c[:, 1]], axis=0)
        d = c - c.mean(axis=0)
        turn = np.cos(np.arctan2(d[:, 1], d[:, 0]) - (np.pi / 2 + 0.6 * n))
        x, y = c[int(np.argmax(np.where(room > 0, turn, turn - 10.0 + 1e-3 * room)))]
        cv2.putText(out, f"{level:g}", (int(x) + 3, int(y) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                    cv2.LINE_AA)
    if points is not None:
        draw_crosses(out, points, size=3, colour=(0, 0, 255))
    cv2.putText(out, title, (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    # the colour bar on the right edge, its top the map's top decade
    bh, bw = max(40, h // 3), 14
    y0, x0 = 30, w - bw - 48
    if x0 > 0 and y0 + bh < h:
        out[y0:y0 + bh, x0:x0 + bw] = colour(np.repeat(10 ** np.linspace(hi, lo, bh)[:, None], bw, axis=1))
        for e in range(int(lo), int(hi) + 1):
            ty = int(y0 + (hi - e) / (hi - lo) * (bh - 1))
            cv2.putText(out, f"{10.0 ** e:g}", (x0 + bw + 3, ty + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        (255, 255, 255), 1, cv2.LINE_AA)
    return out

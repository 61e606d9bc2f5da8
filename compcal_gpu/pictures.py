"""Pictures for people: side-by-side before/after images and marks drawn on images (OpenCV)."""
from __future__ import annotations

import numpy as np

__all__ = ["as_bgr", "draw_crosses", "side_by_side"]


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

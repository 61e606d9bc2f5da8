"""OpenCV's sample chessboards, one view at a time: our projective fit beside OpenCV's own one-view
calibration of the same corners (pinhole pose + focal length + k1, k2; principal point at the
image centre), to show how much of the residual the photos and a one-term radial model leave.

Usage: python bench/opencv_one_view.py   (needs ../shared/data/opencv-samples)
"""
import glob
import os
import sys

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from compcal_gpu.calibrate import calibrate_image  # noqa: E402

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "opencv-samples")


def main():
    names = sorted(glob.glob(os.path.join(DATA, "left*.jpg"))) + sorted(glob.glob(os.path.join(DATA, "right*.jpg")))
    if not names:
        sys.exit(f"no samples in {DATA}")
    print(f"{'view':<12} {'ours, projective (11 coef.)':>28} {'cv2 one view (f, k1, k2 + pose)':>33}")
    for f in names:
        run = calibrate_image(f, "chessboard", (9, 6), None, "projective")
        pts = run.detection.points.astype(np.float32)
        idx = run.detection.indices
        obj = np.zeros((len(pts), 3), np.float32)
        obj[:, :2] = idx - idx.min(axis=0)
        h, w = cv2.imread(f, cv2.IMREAD_GRAYSCALE).shape
        k0 = np.array([[535.0, 0, w / 2], [0, 535.0, h / 2], [0, 0, 1]])
        flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_ASPECT_RATIO
                 | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3)
        rms, *_ = cv2.calibrateCamera([obj], [pts], (w, h), k0, np.zeros(5), flags=flags)
        print(f"{os.path.basename(f):<12} {run.fit.rms:>28.3f} {rms:>33.3f}")


if __name__ == "__main__":
    main()

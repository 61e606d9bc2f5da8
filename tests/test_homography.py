import cv2
import numpy as np
import pytest

from compcal_gpu.homography import dlt_homography, homography_to_params, params_to_homography


def test_dlt_matches_opencv_find_homography(rng):
    h = np.array([[1.05, 0.02, 12.0], [-0.03, 0.97, -8.0], [1e-4, -5e-5, 1.0]])
    src = rng.uniform(0, 640, (60, 2))
    dst = cv2.perspectiveTransform(src[None], h)[0] + rng.normal(0, 0.3, (60, 2))
    # reference: cv2.findHomography(src, dst, 0) (plain least squares on all points)
    ref, _ = cv2.findHomography(src, dst, 0)
    ours = dlt_homography(src, dst)
    probe = rng.uniform(0, 640, (50, 2))
    np.testing.assert_allclose(cv2.perspectiveTransform(probe[None], ours)[0],
                               cv2.perspectiveTransform(probe[None], ref)[0], atol=0.05)


def test_dlt_is_exact_without_noise(rng):
    h = np.array([[0.9, 0.1, 5.0], [0.05, 1.1, -3.0], [2e-4, 1e-4, 1.0]])
    src = rng.uniform(0, 500, (10, 2))
    dst = cv2.perspectiveTransform(src[None], h)[0]
    np.testing.assert_allclose(dlt_homography(src, dst), h, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(params_to_homography(homography_to_params(h)), h)


def test_dlt_needs_four_points():
    with pytest.raises(ValueError, match="at least 4 points"):
        dlt_homography(np.zeros((3, 2)), np.zeros((3, 2)))

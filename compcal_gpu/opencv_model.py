"""OpenCV's pinhole camera in our model: import a ``cv2.calibrateCamera`` result as a calibration,
and export a calibration's lens part as OpenCV's camera (:func:`to_opencv`).

OpenCV undistorts (``cv2.initUndistortRectifyMap(K, D, None, P, size, ...)``, ``cv2.undistort``)
by mapping each output pixel ``x'`` to normalised coordinates ``n = P^-1 x'``, distorting them
with ``D = (k1, k2, p1, p2[, k3])`` and taking them to the photo with ``K``. In our model that is:

* the planar part ``p = K P^-1 x'`` (an affine map; the identity when ``P = K``), the undistorted
  point in the photo's pixels;
* the lens part about the principal point ``c = (cx, cy)`` with ``f = sqrt(fx fy)``: ``k = k1 /
  f^2``, ``k2 = k2' / f^4``, ``k3 = k3' / f^6``, ``p1 = p1' / f``, ``p2 = p2' / f``
  (:mod:`compcal_gpu.models`).

This is exact for square pixels without skew (``fx = fy``, ``K[0, 1] = 0``, as
``CALIB_FIX_ASPECT_RATIO`` gives). Otherwise OpenCV's lens acts on an ellipse where ours acts on a
circle, and :func:`from_opencv` measures the difference against OpenCV's own maps over every
pixel and refuses a calibration that differs by more than ``tolerance``. OpenCV's rational
(k4..k6), thin-prism (s1..s4) and tilted-sensor (taux, tauy) terms have no counterpart: a
distortion vector with any of them non-zero is refused. ``cv2.fisheye``'s model is another one
altogether (its four coefficients are not k1, k2, p1, p2) and must not be imported.
"""
from __future__ import annotations

import os

import numpy as np

from .calibration import Calibration, file_sha256
from .inverse import has_image
from .models import K2, K3, MODELS, P1, P2

__all__ = ["OPENCV_LENGTHS", "from_opencv", "known_focal", "opencv_deviation", "read_opencv_file", "to_opencv",
           "write_opencv_file"]

#: Lengths of OpenCV's distortion vector: (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, taux, tauy]]]]).
OPENCV_LENGTHS = (4, 5, 8, 12, 14)
_EXTRA = ("k4", "k5", "k6", "s1", "s2", "s3", "s4", "taux", "tauy")
#: Key pairs (camera matrix, distortion) :func:`read_opencv_file` looks for, in this order.
FILE_KEYS = (("camera_matrix", "distortion_coefficients"), ("cameraMatrix", "distCoeffs"), ("K", "D"),
             ("M1", "D1"), ("M2", "D2"))


def _matrix(value, name):
    k = np.asarray(value, dtype=np.float64)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)):
        raise ValueError(f"{name} must be a finite 3x3 matrix, got shape {k.shape}")
    if not (k[0, 0] > 0 and k[1, 1] > 0) or np.any(k[1:, 0] != 0) or k[2, 1] != 0 or k[2, 2] != 1:
        raise ValueError(f"{name} must be a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                         f"got {k.tolist()}")
    return k


def _distortion(value):
    d = np.asarray(value, dtype=np.float64).ravel()
    if d.size not in OPENCV_LENGTHS or not np.all(np.isfinite(d)):
        raise ValueError(f"dist_coeffs must be {', '.join(map(str, OPENCV_LENGTHS))} finite numbers (OpenCV's "
                         f"layout), got {d.size}: {d.tolist()}")
    extra = [f"{n}={v:g}" for n, v in zip(_EXTRA, d[5:]) if v != 0]
    if extra:
        raise ValueError(f"dist_coeffs has OpenCV terms this model lacks (rational, thin prism or tilt): "
                         f"{', '.join(extra)}")
    return np.concatenate([d[:5], np.zeros(5 - min(d.size, 5))])


def _model_for(k1, k2, p1, p2, k3):
    """The smallest of our projective models that holds these terms."""
    tangential = p1 != 0 or p2 != 0
    if k3 != 0:
        return MODELS["projective+k2+k3+p" if tangential else "projective+k2+k3"]
    if tangential:
        return MODELS["projective+k2+p"]
    return MODELS["projective+k2" if k2 != 0 else "projective"]


def opencv_deviation(cal: Calibration, camera_matrix, dist_coeffs, new_camera_matrix=None, size=None):
    """(max, rms) distance (px) between ``cal``'s input position and OpenCV's
    (``cv2.initUndistortRectifyMap``, float maps) over the output pixels of ``size`` (default
    ``cal.size``) where OpenCV's lands in the photo and ours has an image: every pixel up to a
    megapixel, beyond it every s-th row and column (about a million pixels, the last row and
    column always among them).

    Args:
        camera_matrix: (3, 3) ``K``.
        dist_coeffs: OpenCV's distortion vector.
        new_camera_matrix: (3, 3) ``P`` of the undistorted image (default ``K``).
    """
    import cv2

    w, h = (int(v) for v in (size if size is not None else cal.size))
    k = _matrix(camera_matrix, "camera_matrix")
    p = k if new_camera_matrix is None else _matrix(new_camera_matrix, "new_camera_matrix")
    # reference: cv2.initUndistortRectifyMap(K, D, None, P, (w, h), cv2.CV_32FC1)
    mx, my = cv2.initUndistortRectifyMap(k, np.asarray(dist_coeffs, dtype=np.float64).ravel(), None, p, (w, h),
                                         cv2.CV_32FC1)
    step = max(1, int(np.ceil(np.sqrt(w * h / 1e6))))
    cols = np.unique(np.r_[np.arange(0, w, step), w - 1])
    rows = np.unique(np.r_[np.arange(0, h, step), h - 1])
    xs, ys = np.meshgrid(cols.astype(np.float64), rows.astype(np.float64))
    pts = np.column_stack([xs.ravel(), ys.ravel()])
    ref = np.column_stack([mx[np.ix_(rows, cols)].ravel(), my[np.ix_(rows, cols)].ravel()]).astype(np.float64)
    sw, sh = cal.size
    ok = (ref[:, 0] >= 0) & (ref[:, 0] <= sw - 1) & (ref[:, 1] >= 0) & (ref[:, 1] <= sh - 1)
    ok &= has_image(cal.model, cal.params, pts)
    if not ok.any():
        raise ValueError("no output pixel lands in the photo under OpenCV's map: nothing to compare")
    d = np.hypot(*(cal.distort(pts[ok]) - ref[ok]).T)
    return float(d.max()), float(np.sqrt(np.mean(d * d)))


def from_opencv(camera_matrix, dist_coeffs, size, new_camera_matrix=None, tolerance: float = 0.1,
                source_path=None) -> Calibration:
    """A :class:`~compcal_gpu.calibration.Calibration` that corrects like OpenCV's undistortion.

    Args:
        camera_matrix: (3, 3) ``K`` of ``cv2.calibrateCamera``.
        dist_coeffs: (4,), (5,), (8,), (12,) or (14,) OpenCV distortion vector; the terms beyond
            k3 must be zero.
        size: (width, height) of the photos, px (the corrected image has this size).
        new_camera_matrix: (3, 3) ``P`` of the undistorted image (``cv2.getOptimalNewCameraMatrix``);
            default ``K``, as ``cv2.undistort`` without one.
        tolerance: largest distance (px) allowed between our map and OpenCV's over the frame
            (:func:`opencv_deviation`): above it (non-square pixels, skew) ``ValueError``.
        source_path: the file the values came from (recorded with its sha256).

    Returns:
        the calibration; its ``fit`` records ``"opencv"``: K, D, P and the measured deviation.

    Raises:
        ValueError: bad matrices, sizes or terms, or a deviation above ``tolerance``.
    """
    k = _matrix(camera_matrix, "camera_matrix")
    p = k if new_camera_matrix is None else _matrix(new_camera_matrix, "new_camera_matrix")
    k1, k2, p1, p2, k3 = _distortion(dist_coeffs)
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (width, height), got {size!r}") from None
    if w < 1 or h < 1:
        raise ValueError(f"size must be positive, got {w}x{h}")
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a positive number of pixels, got {tolerance!r}")
    f = float(np.sqrt(k[0, 0] * k[1, 1]))
    # the undistorted point in the photo's pixels: affine (the identity, exactly, without P)
    hom = np.eye(3) if new_camera_matrix is None else k @ np.linalg.inv(p)
    model = _model_for(k1, k2, p1, p2, k3)
    values = {"k": k1 / f ** 2, "xc": k[0, 2], "yc": k[1, 2], "a1": hom[0, 0] - 1.0, "a2": hom[0, 1],
              "a3": hom[0, 2], "b1": hom[1, 0], "b2": hom[1, 1] - 1.0, "b3": hom[1, 2], "c1": 0.0, "c2": 0.0,
              "k2": k2 / f ** 4, "k3": k3 / f ** 6, "p1": p1 / f, "p2": p2 / f}
    source = None
    if source_path is not None:
        source = {"name": os.path.basename(str(source_path)), "sha256": file_sha256(source_path)}
    cal = Calibration(model, model.pack({s: values[s] for s in model.slots}), (w, h), None,
                      ((w - 1) / 2.0, (h - 1) / 2.0), {}, source)
    dmax, drms = opencv_deviation(cal, k, dist_coeffs, p, (w, h))
    if dmax > tolerance:
        raise ValueError(f"OpenCV's camera (fx/fy = {k[0, 0] / k[1, 1]:.6g}, skew {k[0, 1]:g}) differs from "
                         f"model {model.name} by up to {dmax:.4g} px over the {w}x{h} frame (rms {drms:.3g}), above "
                         f"the tolerance {tolerance:g} px")
    cal.fit = {"opencv": {"camera_matrix": k.tolist(), "dist_coeffs": [float(v) for v in np.ravel(dist_coeffs)],
                          "new_camera_matrix": p.tolist(), "max_deviation_px": dmax, "rms_deviation_px": drms}}
    return cal


def read_opencv_file(path, camera=None):
    """``(K (3, 3), D, (width, height) or None)`` from an OpenCV FileStorage file (YAML, XML or
    JSON, as ``cv2.FileStorage`` writes them): the first pair of :data:`FILE_KEYS` present
    (``camera`` 1 or 2 picks a stereo file's M1/D1 or M2/D2; ROS camera_info's ``rows``, ``cols``,
    ``data`` matrices too), the size from ``image_width``,
    ``image_height`` where present; or from mrcal's ``.cameramodel`` of an OpenCV lens model
    (:func:`compcal_gpu.mrcal_model.read_cameramodel`).

    Raises:
        ValueError: the file cannot be read or holds no camera matrix and distortion; the message
            names the file.
    """
    import cv2

    path = str(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file")
    if path.lower().endswith(".cameramodel"):  # mrcal's file of an OpenCV lens model
        from .mrcal_model import read_cameramodel

        if camera is not None:
            raise ValueError(f"{path}: an mrcal camera model holds one camera; --camera is for OpenCV's stereo files")
        k, d, size = read_cameramodel(path)
        try:
            _matrix(k, "intrinsics")
            _distortion(d)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        return k, d, size
    try:
        fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
        opened = fs.isOpened()
    except (cv2.error, SystemError) as exc:  # OpenCV's parser raises through a SystemError in places
        cause = exc.__cause__ if isinstance(exc, SystemError) and exc.__cause__ is not None else exc
        why = str(cause).strip().splitlines()[-1] if str(cause).strip() else type(cause).__name__
        why = why.split("error: ", 1)[-1]
        raise ValueError(f"{path}: not an OpenCV FileStorage file (YAML, XML or JSON): {why}") from None
    if not opened:
        raise ValueError(f"{path}: not an OpenCV FileStorage file (YAML, XML or JSON)")
    try:
        keys = FILE_KEYS if camera is None else ((f"M{camera}", f"D{camera}"),)
        for km, kd in keys:
            m, d = fs.getNode(km), fs.getNode(kd)
            if not m.empty() and not d.empty():
                break
        else:
            names = " / ".join(f"{a} + {b}" for a, b in keys)
            raise ValueError(f"{path}: no camera matrix and distortion in it (looked for {names})")
        kmat, dist = _node_matrix(m), _node_matrix(d)
        if kmat is None or dist is None:
            raise ValueError(f"{path}: {km} or {kd} is not a matrix")
        model = fs.getNode("distortion_model")  # ROS's camera_info: plumb_bob, rational_polynomial, equidistant
        if not model.empty() and model.isString() and model.string() not in ("plumb_bob", "rational_polynomial"):
            raise ValueError(f"{path}: distortion_model {model.string()!r} is not OpenCV's pinhole lens "
                             "(plumb_bob or rational_polynomial); a fisheye (equidistant) camera is another model")
        wn, hn = fs.getNode("image_width"), fs.getNode("image_height")
        size = (int(wn.real()), int(hn.real())) if not wn.empty() and not hn.empty() else None
    finally:
        fs.release()
    try:
        _matrix(kmat, km)
        _distortion(dist)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return np.asarray(kmat, dtype=np.float64), np.asarray(dist, dtype=np.float64).ravel(), size


def _node_matrix(node):
    """A FileStorage node as a float64 array: OpenCV's ``!!opencv-matrix``, ROS camera_info's map
    of ``rows``, ``cols`` and ``data``, or a plain sequence of numbers; None where it is none."""
    import cv2

    def numbers(seq):  # a sequence node of numbers, else None
        if not seq.isSeq() or not all(seq.at(i).isReal() or seq.at(i).isInt() for i in range(seq.size())):
            return None
        return np.array([seq.at(i).real() for i in range(seq.size())], dtype=np.float64)

    if node.isMap() and not node.getNode("data").empty():
        values, rows, cols = numbers(node.getNode("data")), node.getNode("rows"), node.getNode("cols")
        if values is not None and not rows.empty() and not cols.empty() and \
                int(rows.real()) * int(cols.real()) == values.size:
            return values.reshape(int(rows.real()), int(cols.real()))
        return values
    if node.isSeq():
        return numbers(node)
    try:
        return node.mat()
    except (cv2.error, SystemError):
        return None


def known_focal(cal: Calibration):
    """``(f, source)``: the focal length (px) of ``cal``'s camera where the calibration knows it,
    ``source`` ``"rigid"`` (``fit["focal_px"]`` of ``--planes rigid``) or ``"opencv"`` (an import's
    camera matrix); ``(None, None)`` otherwise."""
    fit = cal.fit or {}
    if fit.get("focal_px"):
        return float(fit["focal_px"]), "rigid"
    if isinstance(fit.get("opencv"), dict):
        k0 = np.asarray(fit["opencv"]["camera_matrix"], dtype=np.float64)
        return float(np.sqrt(k0[0, 0] * k0[1, 1])), "opencv"
    return None, None


def to_opencv(cal: Calibration, focal=None):
    """OpenCV's camera for ``cal``'s lens part: ``(K (3, 3), D (5,) = (k1, k2, p1, p2, k3))`` with
    the principal point at the lens centre and ``cv2.initUndistortRectifyMap(K, D, None, K, size)``
    equal to the lens-only correction (``--what lens``) for any focal length, so ``focal``
    matters only to tools that also project with K: default the calibration's own
    (:func:`known_focal`), else the frame's half diagonal, an arbitrary scale. The planar part (a perspective) has no counterpart in OpenCV's
    camera and is left out.

    Raises ``ValueError`` for a ``paper``-family model or a non-positive ``focal``."""
    if cal.model.family != "projective":
        raise ValueError(f"model {cal.model.name!r} is not OpenCV's camera (only the projective family's lens is)")
    if focal is None:
        focal = known_focal(cal)[0] or 0.5 * float(np.hypot(*cal.size))
    focal = float(focal)
    if not (np.isfinite(focal) and focal > 0):
        raise ValueError(f"focal must be a positive number of px, got {focal!r}")
    full = cal.model.expand(cal.params)  # (a model without a slot has it zero)
    k, xc, yc, k2, k3, p1, p2 = full[0], full[1], full[2], full[K2], full[K3], full[P1], full[P2]
    kmat = np.array([[focal, 0.0, xc], [0.0, focal, yc], [0.0, 0.0, 1.0]])
    return kmat, np.array([k * focal ** 2, k2 * focal ** 4, p1 * focal, p2 * focal, k3 * focal ** 6])


def write_ros_file(path, camera_matrix, dist_coeffs, size, name="compcal") -> None:
    """Write OpenCV's camera as ROS's camera_info YAML (camera_calibration_parsers' layout:
    ``camera_matrix``, ``distortion_model: plumb_bob``, ``distortion_coefficients``,
    ``rectification_matrix`` (identity) and ``projection_matrix`` ``[K | 0]``, each as ``rows``,
    ``cols``, ``data``), atomically."""
    from ._io import atomic_write_bytes

    k = np.asarray(camera_matrix, dtype=np.float64)
    d = np.asarray(dist_coeffs, dtype=np.float64).ravel()
    p = np.hstack([k, np.zeros((3, 1))])

    def block(key, m):
        m = np.atleast_2d(m)
        return (f"{key}:\n  rows: {m.shape[0]}\n  cols: {m.shape[1]}\n  data: ["
                + ", ".join(repr(float(v)) for v in m.ravel()) + "]\n")

    text = (f"image_width: {int(size[0])}\nimage_height: {int(size[1])}\ncamera_name: {name}\n"
            + block("camera_matrix", k) + "distortion_model: plumb_bob\n" + block("distortion_coefficients", d)
            + block("rectification_matrix", np.eye(3)) + block("projection_matrix", p))
    atomic_write_bytes(os.fspath(path), text.encode("utf-8"))


def write_opencv_file(path, camera_matrix, dist_coeffs, size) -> None:
    """Write ``camera_matrix``, ``distortion_coefficients``, ``image_width`` and ``image_height``
    as an OpenCV FileStorage file (YAML, XML or JSON by the extension of ``path``: what
    :func:`read_opencv_file` and ``cv2.FileStorage`` read), or as mrcal's ``.cameramodel``
    (:func:`compcal_gpu.mrcal_model.write_cameramodel`), atomically."""
    import cv2

    from ._io import atomic_output

    ext = os.path.splitext(str(path))[1].lower()
    if ext == ".cameramodel":
        from .mrcal_model import write_cameramodel

        return write_cameramodel(path, camera_matrix, dist_coeffs, size)
    if ext not in (".yml", ".yaml", ".xml", ".json"):
        raise ValueError(f"{path}: an OpenCV file must end .yml, .yaml, .xml, .json (or mrcal's .cameramodel)")
    with atomic_output(path) as tmp:
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("image_width", int(size[0]))
            fs.write("image_height", int(size[1]))
            fs.write("camera_matrix", np.asarray(camera_matrix, dtype=np.float64))
            fs.write("distortion_coefficients", np.asarray(dist_coeffs, dtype=np.float64).reshape(-1, 1))
        finally:
            fs.release()

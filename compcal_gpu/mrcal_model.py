"""mrcal's ``.cameramodel`` files (https://mrcal.secretsauce.net/cameramodels.html), for the
lens models that are OpenCV's: ``LENSMODEL_PINHOLE``, ``LENSMODEL_OPENCV4`` (k1, k2, p1, p2),
``LENSMODEL_OPENCV5`` (and k3), ``LENSMODEL_OPENCV8`` (and the rational k4, k5, k6) and
``LENSMODEL_OPENCV12`` (and the thin-prism s1..s4), which mrcal evaluates with OpenCV's formula.

A file is a Python literal: a dict with ``'lensmodel'``, ``'intrinsics'`` ``[fx, fy, cx, cy,
distortion...]``, ``'imagersize'`` ``[width, height]`` and optionally ``'extrinsics'`` and
``'optimization_inputs'`` (not used here: the correction of one camera's photos needs neither),
with ``#`` comments. It is read with :func:`ast.literal_eval`, which evaluates no code.
"""
from __future__ import annotations

import ast
import os

import numpy as np

__all__ = ["LENSMODELS", "read_cameramodel", "write_cameramodel"]

#: mrcal's lens models that are OpenCV's, and their number of distortion terms.
LENSMODELS = {"LENSMODEL_PINHOLE": 0, "LENSMODEL_OPENCV4": 4, "LENSMODEL_OPENCV5": 5, "LENSMODEL_OPENCV8": 8,
              "LENSMODEL_OPENCV12": 12}
_MAX_BYTES = 256 << 20


def read_cameramodel(path):
    """``(K (3, 3), D (n,) in OpenCV's order, (width, height))`` from a ``.cameramodel`` file.

    Raises:
        ValueError: the file cannot be read or parsed, or its lens model is not one of
            :data:`LENSMODELS` (the message names the file and the model).
    """
    path = str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read(_MAX_BYTES + 1)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(raw) > _MAX_BYTES:
        raise ValueError(f"{path}: larger than {_MAX_BYTES >> 20} MB; not a camera model")
    try:
        d = ast.literal_eval(raw.decode("utf-8"))
    except (UnicodeDecodeError, SyntaxError, ValueError, TypeError, MemoryError, RecursionError) as exc:
        raise ValueError(f"{path}: not an mrcal .cameramodel file ({type(exc).__name__})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: not an mrcal .cameramodel file (not a dict)")
    model = d.get("lensmodel")
    if model not in LENSMODELS:
        known = ", ".join(LENSMODELS)
        raise ValueError(f"{path}: lens model {model!r} is not one of OpenCV's ({known}); convert it with "
                         "mrcal-convert-lensmodel first")
    intr = d.get("intrinsics")
    n = 4 + LENSMODELS[model]
    try:
        intr = np.asarray(intr, dtype=np.float64).ravel()
        size = tuple(int(v) for v in d.get("imagersize"))
    except (TypeError, ValueError):
        raise ValueError(f"{path}: 'intrinsics' must be numbers and 'imagersize' [width, height]") from None
    if intr.size != n or not np.all(np.isfinite(intr)):
        raise ValueError(f"{path}: {model} needs {n} finite intrinsics, got {intr.size}")
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"{path}: 'imagersize' must be [width, height], got {d.get('imagersize')!r}")
    fx, fy, cx, cy = intr[:4]
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    dist = intr[4:] if intr.size > 4 else np.zeros(4)
    return k, dist, size


def write_cameramodel(path, camera_matrix, dist_coeffs, size) -> None:
    """Write OpenCV's camera (``camera_matrix`` (3, 3) without skew, ``dist_coeffs`` (5,)) as an
    mrcal ``LENSMODEL_OPENCV5`` model of photos of ``size`` (width, height), with identity
    extrinsics, atomically."""
    from ._io import atomic_write_bytes

    if not str(path).lower().endswith(".cameramodel"):
        raise ValueError(f"{path}: an mrcal camera model must end .cameramodel")
    k = np.asarray(camera_matrix, dtype=np.float64)
    d = np.zeros(5)
    dc = np.asarray(dist_coeffs, dtype=np.float64).ravel()
    d[:min(5, dc.size)] = dc[:5]
    intr = [k[0, 0], k[1, 1], k[0, 2], k[1, 2], *d]
    text = ("# written by compcal-gpu (export-opencv): the lens part of a compcal calibration\n{\n"
            "    'lensmodel':  'LENSMODEL_OPENCV5',\n"
            f"    'intrinsics': [ {', '.join(repr(float(v)) for v in intr)} ],\n"
            "    'extrinsics': [ 0.0, 0.0, 0.0, 0.0, 0.0, 0.0 ],\n"
            f"    'imagersize': [ {int(size[0])}, {int(size[1])} ],\n}}\n")
    atomic_write_bytes(os.fspath(path), text.encode("utf-8"))

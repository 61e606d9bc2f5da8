"""Exporting the correction as maps for other tools: OpenCV float maps, Nuke-style STMaps and
FFmpeg's remap maps.

The correction itself never builds these (the kernels evaluate the map inline); they are for
tools that only take maps: ``cv2.remap``, NPP, Nuke's STMap node, game engines, FFmpeg's ``remap``
filter (``compcal maps`` writes each).
"""
from __future__ import annotations

import os

import numpy as np

from ._io import atomic_output
from .calibration import Calibration
from .geometry import output_geometry

__all__ = ["FFMPEG_OUTSIDE", "ffmpeg_maps", "remap_maps", "stmap", "write_ffmpeg_maps", "write_opencv_maps",
           "write_stmap"]

#: The value of an FFmpeg remap map that names no input pixel (the filter fills every value at or
#: beyond the input's width or height).
FFMPEG_OUTSIDE = 65535


def _lens_only(cal: Calibration, what: str):
    if what not in ("all", "lens"):
        raise ValueError(f"what must be 'all' or 'lens', got {what!r}")
    cal = cal.lens_only() if what == "lens" else cal
    return cal.model, cal.params


def _ideal_grid(geom):
    wo, ho = geom.size
    yy, xx = np.mgrid[0:ho, 0:wo].astype(np.float64)
    return np.column_stack([xx.ravel() * geom.scale + geom.origin[0], yy.ravel() * geom.scale + geom.origin[1]])


def _size(input_size):
    """(width, height) of the input images, validated."""
    try:
        w, h = (int(v) for v in input_size)
    except (TypeError, ValueError):
        raise ValueError(f"input_size must be (width, height), got {input_size!r}") from None
    if w < 1 or h < 1:
        raise ValueError(f"input_size must be two positive integers (width, height), got {input_size!r}")
    return w, h


def _forward_field(cal: Calibration, input_size, output_size, mode, scale, origin, what):
    """((Ho, Wo, 2) float64 input positions, -1 where the model has no image; (Ho, Wo) mask of the
    others) for the output geometry these arguments give."""
    model, params = _lens_only(cal, what)
    geom = output_geometry(model, params, _size(input_size), output_size, mode, scale, origin)
    d, ok = _forward_or_outside(model, params, _ideal_grid(geom))
    wo, ho = geom.size
    return d.reshape(ho, wo, 2), ok.reshape(ho, wo)


def remap_maps(cal: Calibration, input_size, output_size=None, mode="same", scale=None, origin=None, what="all"):
    """``(map_x, map_y)``, each (Ho, Wo) float32, for ``cv2.remap(img, map_x, map_y, ...)``: the
    input position that each output pixel samples (computed in float64); -1 where the model has
    no image (beyond its radial fold or horizon: outside, as the kernels treat it).

    Args:
        cal: the calibration.
        input_size: (width, height) of the images to correct.
        output_size, mode, scale, origin, what: as for :func:`compcal_gpu.correct`.
    """
    d, _ = _forward_field(cal, input_size, output_size, mode, scale, origin, what)
    return d[..., 0].astype(np.float32), d[..., 1].astype(np.float32)


def ffmpeg_maps(cal: Calibration, input_size, output_size=None, mode="same", scale=None, origin=None, what="all"):
    """``(xmap, ymap)``, each (Ho, Wo) uint16, for FFmpeg's ``remap`` filter, which samples the
    nearest pixel: each output pixel's input position rounded to the nearest pixel centre, and
    :data:`FFMPEG_OUTSIDE` in both maps where that pixel is outside the input or the model has no
    image (the filter then writes its fill colour). Arguments as for :func:`remap_maps`; the input
    may be at most 65535 pixels a side.
    """
    w, h = _size(input_size)
    if max(w, h) >= FFMPEG_OUTSIDE:
        raise ValueError(f"input_size must be below {FFMPEG_OUTSIDE} pixels a side for FFmpeg's 16-bit maps, "
                         f"got {input_size!r}")
    d, ok = _forward_field(cal, (w, h), output_size, mode, scale, origin, what)
    ix = np.floor(d[..., 0] + 0.5)
    iy = np.floor(d[..., 1] + 0.5)
    inside = ok & (ix >= 0) & (ix <= w - 1) & (iy >= 0) & (iy <= h - 1)
    xmap = np.where(inside, ix, FFMPEG_OUTSIDE).astype(np.uint16)
    ymap = np.where(inside, iy, FFMPEG_OUTSIDE).astype(np.uint16)
    return xmap, ymap


def _forward_or_outside(model, params, ideal):
    """(the forward map of ideal points (N, 2) with -1, outside the input, where the model has no
    image, as the kernels treat those pixels; the (N,) mask of the others), see
    :func:`compcal_gpu.inverse.has_image`."""
    from .inverse import has_image

    with np.errstate(all="ignore"):  # on the horizon the map divides by zero: no image there anyway
        d = model.forward(params, ideal)
    ok = has_image(model, params, ideal)
    d[~ok] = -1.0
    return d, ok


def stmap(cal: Calibration, input_size, direction="forward", output_size=None, mode="same", scale=None,
          origin=None, what="all") -> np.ndarray:
    """A Nuke-style STMap (H, W, 3) float32: R = (x + 0.5) / width, G = 1 - (y + 0.5) / height
    (origin bottom-left, pixel centres), B = 0.

    ``direction="forward"`` (the undistorting map): an image of the output size whose pixels hold
    the input UV to sample (-1 where the model has no image). ``direction="backward"`` (the
    redistorting map): an image of the input size whose pixels hold the output UV where that
    input pixel lands; pixels with no ideal position (beyond the radial model's valid radius)
    hold -1.
    """
    model, params = _lens_only(cal, what)
    w, h = _size(input_size)
    geom = output_geometry(model, params, (w, h), output_size, mode, scale, origin)
    wo, ho = geom.size
    if direction == "forward":
        d, ok = _forward_or_outside(model, params, _ideal_grid(geom))
        uv = np.column_stack([(d[:, 0] + 0.5) / w, 1.0 - (d[:, 1] + 0.5) / h])
        uv[~ok] = -1.0
        shape = (ho, wo)
    elif direction == "backward":
        from .inverse import radial_limit, undistort_points

        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        pts = np.column_stack([xx.ravel(), yy.ravel()])
        uv = np.full((pts.shape[0], 2), -1.0)
        centre, lim = radial_limit(model, params)
        ok = np.hypot(pts[:, 0] - centre[0], pts[:, 1] - centre[1]) < lim
        ideal = undistort_points(model, params, pts[ok])
        o = (ideal - np.asarray(geom.origin)) / geom.scale
        uv[ok] = np.column_stack([(o[:, 0] + 0.5) / wo, 1.0 - (o[:, 1] + 0.5) / ho])
        shape = (h, w)
    else:
        raise ValueError(f"direction must be 'forward' or 'backward', got {direction!r}")
    out = np.zeros(shape + (3,), np.float32)
    out[..., 0] = uv[:, 0].reshape(shape)
    out[..., 1] = uv[:, 1].reshape(shape)
    return out


def write_stmap(path, cal: Calibration, input_size, direction="forward", **kw) -> None:
    """Write :func:`stmap` as a float32 EXR through OpenImageIO (atomically); ``path`` must end
    in ``.exr``."""
    import OpenImageIO as oiio

    _need_extension(path, ".exr", "an STMap is a float EXR")

    img = stmap(cal, input_size, direction, **kw)
    h, w = img.shape[:2]
    with atomic_output(path, ".exr") as tmp:
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise OSError(f"{path}: OpenImageIO cannot write EXR ({oiio.geterror()})")
        spec = oiio.ImageSpec(w, h, 3, "float")
        spec.attribute("compression", "zip")
        if not (out.open(tmp, spec) and out.write_image(img) and out.close()):
            raise OSError(f"{path}: writing the STMap failed ({out.geterror()})")


def _need_extension(path, ext, what):
    if os.path.splitext(os.fspath(path))[1].lower() != ext:
        raise ValueError(f"{path}: {what}; give a name ending in {ext}")


def write_opencv_maps(path, cal: Calibration, input_size, **kw) -> None:
    """Write :func:`remap_maps` to ``path`` (``.npz``, atomically): arrays ``map_x`` and ``map_y``
    (Ho, Wo) float32 for ``cv2.remap``, ``input_size`` and ``output_size`` (width, height)."""
    _need_extension(path, ".npz", "OpenCV maps are written as a NumPy .npz archive")
    mx, my = remap_maps(cal, input_size, **kw)
    with atomic_output(path, ".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, map_x=mx, map_y=my, input_size=np.array(_size(input_size)),
                     output_size=np.array(mx.shape[::-1]))


def write_ffmpeg_maps(path_x, path_y, cal: Calibration, input_size, **kw) -> None:
    """Write :func:`ffmpeg_maps` as two 16-bit PGM files (atomically), for
    ``ffmpeg -i IN -i X.pgm -i Y.pgm -lavfi remap OUT``."""
    import cv2

    for p in (path_x, path_y):
        _need_extension(p, ".pgm", "FFmpeg's remap maps are written as 16-bit PGM images")
    maps = ffmpeg_maps(cal, input_size, **kw)
    for p, m in zip((path_x, path_y), maps):
        with atomic_output(p, ".pgm") as tmp:
            if not cv2.imwrite(tmp, m):
                raise OSError(f"{p}: writing the map failed")

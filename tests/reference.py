"""Independent float64 numpy references for the correction kernels (no Warp)."""
from __future__ import annotations

import numpy as np


def keys_cubic(t):
    a = np.abs(t)
    return np.where(a < 1, (1.5 * a - 2.5) * a * a + 1, np.where(a < 2, ((-0.5 * a + 2.5) * a - 4) * a + 2, 0.0))


def _index(i, n, border):
    if border in ("constant", "replicate"):
        return np.clip(i, 0, n - 1)
    if n == 1:
        return np.zeros_like(i)
    period = 2 * (n - 1)
    j = np.abs(i) % period
    return np.where(j >= n, period - j, j)


def sample(img, xs, ys, interp="bilinear", border="constant", fill=0.0):
    """Sample img (H, W, C) at float64 positions xs, ys (Ho, Wo) -> (Ho, Wo, C) float64."""
    h, w, c = img.shape
    img = img.astype(np.float64)
    x0 = np.floor(xs).astype(np.int64)
    y0 = np.floor(ys).astype(np.int64)
    fx, fy = xs - x0, ys - y0
    if interp == "bilinear":
        offs = [0, 1]
        wxs = [1 - fx, fx]
        wys = [1 - fy, fy]
    else:
        offs = [-1, 0, 1, 2]
        wxs = [keys_cubic(fx + 1), keys_cubic(fx), keys_cubic(1 - fx), keys_cubic(2 - fx)]
        wys = [keys_cubic(fy + 1), keys_cubic(fy), keys_cubic(1 - fy), keys_cubic(2 - fy)]
    out = np.zeros(xs.shape + (c,))
    wsum = np.zeros(xs.shape)
    for j, wy in zip(offs, wys):
        yy = y0 + j
        for i, wx in zip(offs, wxs):
            xx = x0 + i
            wgt = wx * wy
            if border == "constant":
                wgt = wgt * ((xx >= 0) & (xx < w) & (yy >= 0) & (yy < h))
            out += wgt[..., None] * img[_index(yy, h, border), _index(xx, w, border)]
            wsum += wgt
    if border == "constant":
        out += (1 - wsum)[..., None] * fill
    return out


def to_dtype(v, dtype):
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return np.clip(np.floor(v + 0.5), info.min, info.max).astype(dtype)
    return v.astype(dtype)


def reference_correct(img, model, params, out_size=None, scale=1.0, origin=(0.0, 0.0), **kw):
    """float64 reference of the correction of one (H, W, C) image."""
    h, w, _ = img.shape
    wo, ho = out_size or (w, h)
    yy, xx = np.mgrid[0:ho, 0:wo].astype(np.float64)
    ideal = np.column_stack([xx.ravel() * scale + origin[0], yy.ravel() * scale + origin[1]])
    d = model.forward(params, ideal)
    return sample(img, d[:, 0].reshape(ho, wo), d[:, 1].reshape(ho, wo), **kw)


def central_differences(fun, x, columns=None, rel=1e-6):
    """(M, P) Jacobian of ``fun`` (P,) -> (M,) at ``x`` by central differences, step ``rel`` times
    each |x| (at least ``rel * 1e-6``); only ``columns`` (default all), the others 0."""
    x = np.asarray(x, dtype=np.float64)
    f0 = np.asarray(fun(x)).reshape(-1)
    out = np.zeros((f0.size, x.size))
    for k in (range(x.size) if columns is None else columns):
        h = rel * max(abs(x[k]), 1e-6)
        up, dn = x.copy(), x.copy()
        up[k] += h
        dn[k] -= h
        out[:, k] = (np.asarray(fun(up)).reshape(-1) - np.asarray(fun(dn)).reshape(-1)) / (2 * h)
    return out

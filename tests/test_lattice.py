import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.lattice import label_lattice, nearest_neighbour_spacing, nearest_other_sq
from compcal_gpu.models import MODELS


def lattice_case(seed, crop=True, occlude=0.1, clutter=20):
    """Truth points of a random compound distortion, cropped, occluded, with clutter added."""
    rng = np.random.default_rng(seed)
    w, h = 1280, 960
    m = MODELS["projective"]
    r = 0.5 * np.hypot(w, h)
    th = m.pack(dict(k=rng.uniform(-0.15, 0.15) / r ** 2, xc=w / 2 + rng.uniform(-40, 40), yc=h / 2 + rng.uniform(-40, 40),
                     a1=rng.uniform(-.1, .1), a2=rng.uniform(-.1, .1), a3=rng.uniform(-30, 30),
                     b1=rng.uniform(-.1, .1), b2=rng.uniform(-.1, .1), b3=rng.uniform(-30, 30),
                     c1=rng.uniform(-2e-4, 2e-4), c2=rng.uniform(-2e-4, 2e-4)))
    ii, jj = np.meshgrid(np.arange(-25, 26), np.arange(-20, 21))
    idx = np.column_stack([ii.ravel(), jj.ravel()])
    d = m.forward(th, idx * 40.0 + [(w - 1) / 2, (h - 1) / 2]) + rng.normal(0, 0.3, (len(idx), 2))
    x0, y0, cw, ch = (rng.uniform(0, 0.4 * w), rng.uniform(0, 0.4 * h), 0.6 * w, 0.6 * h) if crop else (0, 0, w, h)
    sel = (d[:, 0] >= x0) & (d[:, 0] < x0 + cw) & (d[:, 1] >= y0) & (d[:, 1] < y0 + ch)
    sel &= rng.uniform(size=len(d)) >= occlude
    pts = d[sel] - [x0, y0]
    noise = rng.uniform(0, 1, (clutter, 2)) * [cw, ch]
    return np.vstack([pts, noise]), idx[sel], len(pts), (cw, ch)


def test_zero_mislabels_and_coverage_over_300_random_lattices():
    labelled = visible = 0
    for seed in range(300):
        pts, truth, n_true, size = lattice_case(seed)
        try:
            keep, idx = label_lattice(pts, size)
        except ValueError:
            visible += n_true
            continue
        real = keep < n_true
        offsets = truth[keep[real]] - idx[real]
        # one constant offset between our labels and the truth: no point mislabelled
        assert len(np.unique(offsets, axis=0)) == 1, seed
        labelled += int(real.sum())
        visible += n_true
    assert labelled / visible >= 0.95


def test_orientation_and_origin():
    pts, truth, n_true, size = lattice_case(3, crop=False, occlude=0.0, clutter=0)
    keep, idx = label_lattice(pts, size)
    p = {tuple(i): pts[k] for k, i in zip(keep, idx)}
    assert p[(1, 0)][0] > p[(0, 0)][0] and p[(0, 1)][1] > p[(0, 0)][1]  # i right, j down
    centre = np.array(size) / 2
    d0 = np.hypot(*(p[(0, 0)] - centre))
    assert d0 <= np.min(np.hypot(*(pts[:n_true] - centre).T)) + 1e-9  # (0, 0) nearest the centre


def test_rejects_too_few_points():
    with pytest.raises(ValueError, match="at least 5"):
        label_lattice(np.zeros((3, 2)))


def test_rejects_more_points_than_the_label_keys_hold():
    # the compiled growth packs (i, j) into one 64-bit key with 2^20 either side: a lattice of
    # 1024 x 1024 candidates is refused by name and count, not mislabelled
    from compcal_gpu.lattice_grow import OFF

    side = int(np.sqrt(OFF))
    g = np.stack(np.meshgrid(np.arange(side, dtype=float), np.arange(side, dtype=float)), -1).reshape(-1, 2) * 10.0
    with pytest.raises(ValueError, match=f"too many candidate points.*{OFF}"):
        label_lattice(g, spacing=10.0)


def test_spacing_estimate():
    g = cc.grid_points(10, 8, 25.0, (100, 100))
    assert nearest_neighbour_spacing(g) == pytest.approx(25.0)


@pytest.mark.parametrize("kind", ["uniform", "ties", "clustered", "collinear", "grid", "few"])
def test_nearest_other_exact(kind):
    """The binned nearest-neighbour search equals the full float64 distance matrix, bit for bit,
    on sets that stress its cells: ties and duplicates, a dense cluster beside sparse points, a
    line (degenerate cells), a jittered grid (neighbours near the cell size), fewer than 64."""
    rng = np.random.default_rng(["uniform", "ties", "clustered", "collinear", "grid", "few"].index(kind))
    n = 1500
    if kind == "uniform":
        p = rng.uniform(0, 1000, (n, 2))
    elif kind == "ties":
        p = np.round(rng.uniform(0, 40, (n, 2))) * 20.0
    elif kind == "clustered":
        p = np.vstack([rng.normal(0, 1, (n // 2, 2)), rng.uniform(0, 5000, (n, 2))])
    elif kind == "collinear":
        p = np.column_stack([rng.uniform(0, 1000, n), np.full(n, 3.0)])
    elif kind == "grid":
        gx, gy = np.meshgrid(np.arange(40) * 48.0, np.arange(23) * 48.0)
        p = np.column_stack([gx.ravel(), gy.ravel()]) + rng.normal(0, 1.0, (920, 2))
    else:
        p = rng.uniform(0, 100, (7, 2))
    d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    np.testing.assert_array_equal(nearest_other_sq(p), d2.min(axis=1))


def test_nearest_other_lone_point():
    assert nearest_other_sq(np.array([[1.0, 2.0]])).tolist() == [np.inf]

import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.detect import DetectionError, detect
from compcal_gpu.models import MODELS
from compcal_gpu.render import RenderSpec, render


def calibration(w, h):
    m = MODELS["projective"]
    return cc.Calibration("projective", m.pack(dict(k=-0.08 / (0.5 * np.hypot(w, h)) ** 2, xc=w / 2 + 5, yc=h / 2 - 3,
                                                    a1=0.03, a2=-0.04, a3=6, b1=0.02, b2=0.01, b3=-4,
                                                    c1=5e-5, c2=3e-5)), (w, h))


def test_render_truth_lies_on_the_drawn_crossings():
    w, h = 320, 240
    cal = calibration(w, h)
    r = render(cal, RenderSpec("lines", (w, h), 30.0, line_width=3.0, supersample=3))
    assert r.image.shape == (h, w) and r.image.dtype == np.uint8
    vis = r.points[r.visible]
    assert len(vis) > 40
    # a crossing of dark lines is dark; the cell centres between them are light
    xy = np.round(vis).astype(int)
    assert np.median(r.image[xy[:, 1], xy[:, 0]]) < 100
    cells = cal.distort(r.ideal[r.visible] + 15.0)
    ok = (cells[:, 0] > 0) & (cells[:, 0] < w - 1) & (cells[:, 1] > 0) & (cells[:, 1] < h - 1)
    c = np.round(cells[ok]).astype(int)
    assert np.median(r.image[c[:, 1], c[:, 0]]) > 180
    # the truth positions are the model's forward map of the ideal lattice
    np.testing.assert_allclose(r.points, cal.distort(r.ideal))


def test_render_crop_shifts_the_truth():
    cal = calibration(200, 160)
    full = render(cal, RenderSpec("dots", (200, 160), 25.0, supersample=2))
    crop = render(cal, RenderSpec("dots", (200, 160), 25.0, supersample=2, crop=(30, 20, 100, 90)))
    assert crop.image.shape == (90, 100)
    np.testing.assert_allclose(crop.points, full.points - [30, 20])
    np.testing.assert_array_equal(crop.image, full.image[20:110, 30:130])


def test_render_rejects_unknown_target():
    with pytest.raises(ValueError, match="target must be one of"):
        render(calibration(64, 64), RenderSpec("hexagons", (64, 64)))


def test_detection_of_a_blank_image_is_a_clear_error():
    with pytest.raises(DetectionError):
        detect(np.full((100, 100), 128, np.uint8), "lines")


@pytest.mark.parametrize("field, value, pattern", [
    ("blur", -1.0, "blur must be finite and >= 0"), ("noise", float("nan"), "noise must be finite"),
    ("line_width", -2.0, "line_width must be"), ("dot_radius", float("inf"), "dot_radius must be"),
    ("light", 1.5, "light must be in"), ("jpeg", 101, "jpeg must be a quality"), ("jpeg", -3, "jpeg must be"),
    ("occlude", 1.2, "occlude must be a fraction"), ("supersample", 0, "supersample must be at least 1"),
    ("crop", (0, 0, 9999, 9999), "crop must be x,y,w,h inside the 64x48 photo"),
    ("crop", (-1, 0, 20, 20), "crop must be"), ("crop", (0, 0, 4, 20), "crop must be")])
def test_render_rejects_bad_spec_values(field, value, pattern):
    spec = RenderSpec("lines", (64, 48), 10.0, **{"supersample": 1, field: value})
    with pytest.raises(ValueError, match=pattern):
        render(cc.Calibration("projective", MODELS["projective"].identity((32.0, 24.0)), (64, 48)), spec)

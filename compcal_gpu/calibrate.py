"""One photo of a grid target -> calibration: detect, fit, report (the paper's Table 3 quantities)."""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace

import numpy as np

from ._io import atomic_imwrite, atomic_output
from .calibration import Calibration
from .detect import TARGETS, Detection, DetectionError, detect
from .fitting import FitResult, fit
from .pictures import as_8bit, as_bgr, draw_crosses, residual_picture, side_by_side, uncertainty_picture

__all__ = ["CalibrationRun", "CheckResult", "auto_model", "calibrate_detection", "calibrate_image", "calibrate_images",
           "check_image", "dot_centre_bias", "read_image", "table3", "write_report"]

#: Fit / bias-correction rounds for dot grids (the bias changes little once the model is close).
DOT_ROUNDS = 3
#: A fit whose rms residual exceeds this (px) is suspect (``compcal calibrate`` warns of it, and
#: ``target="auto"`` prefers the targets that fit within it): a real target photographed in focus
#: fits to 0.02-0.25 px (OpenCV's 26 sample views <= 0.25 px, discorpy's grid 0.07 px), so more is
#: a wrong target type, points on something else, or a lens the model does not describe.
FIT_RMS_WARN = 0.5
#: what ``calibrate_image``'s ``target`` takes: a target, or "auto" (each tried)
CALIBRATE_TARGETS = TARGETS + ("auto",)
#: ``model="auto"``: take ``projective+k2`` when its k2 is at least this many standard errors from
#: zero, else ``projective``.
AUTO_K2_T = 3.0


def read_image(path) -> np.ndarray:
    """Read an image file (any depth, grey or colour) through OpenImageIO, the reader the
    correction uses, laid out as OpenCV lays it out: (H, W) grey, (H, W, C) colour as BGR(A).
    Grey with alpha gives the grey alone. ``ValueError`` naming the file and the problem (a cut or
    damaged stream included, which OpenCV decodes with a libjpeg warning on stderr)."""
    from . import images

    img = images.read_image(path).pixels  # ImageError (a ValueError) names the file and the problem
    if img.shape[2] <= 2:
        return img[:, :, 0]
    return img[:, :, [2, 1, 0] + list(range(3, img.shape[2]))]


@dataclass
class CalibrationRun:
    """What :func:`calibrate_image` produced."""

    calibration: Calibration
    fit: FitResult
    detection: Detection  # (of the first photo, with several)
    ideal: np.ndarray  # (N, 2) ideal points of the detected ones
    table3: dict  # (over every photo's points, with several)
    views: list = field(default_factory=list)  # several photos: (path, Detection, (N_m, 2) ideal points) each
    _umaps: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def uncertainty(self, what: str = "all"):
        """:func:`~compcal_gpu.uncertainty.uncertainty_map` of the calibration (``what`` "all" or
        "lens"), computed once a run (the command line and the report both show it)."""
        if what not in self._umaps:
            from .uncertainty import uncertainty_map

            self._umaps[what] = uncertainty_map(self.calibration, what=what)
        return self._umaps[what]

    @property
    def planes_differ(self) -> bool:
        """Each photo's grid on a plane of its own (``planes="each"`` or ``"rigid"``): the lens-only
        correction (``--what lens``) is what serves other scenes."""
        return self.calibration.fit.get("planes") in ("each", "rigid")

    @property
    def plane_points(self) -> np.ndarray:
        """(N, 2) the grid points in the calibration's ideal frame: every photo's where they share
        the plane (``planes="same"``), else the (first) photo's."""
        if self.calibration.fit.get("planes") == "same":
            return np.vstack([v[2] for v in self.views])
        return self.ideal


def table3(ideal, observed, cal: Calibration) -> dict:
    """The paper's Table 3: mean and max distance of the points from the ideal grid before
    correction (observed) and after (observed points mapped through the inverse), and the ratio
    of calibration ``(1 - E_corrected / E_distorted) * 100`` for each."""
    before = np.hypot(*(observed - ideal).T)
    after = np.hypot(*(cal.undistort(observed) - ideal).T)
    out = {"distorted_mean": float(before.mean()), "distorted_max": float(before.max()),
           "corrected_mean": float(after.mean()), "corrected_max": float(after.max())}
    out["ratio_mean"] = (1 - out["corrected_mean"] / out["distorted_mean"]) * 100 if out["distorted_mean"] else 0.0
    out["ratio_max"] = (1 - out["corrected_max"] / out["distorted_max"]) * 100 if out["distorted_max"] else 0.0
    return out


def _local_spacing(det: Detection) -> float:
    """Median distance between 4-neighbours within the central third of the image (px)."""
    lut = {(int(i), int(j)): p for (i, j), p in zip(det.indices, det.points)}
    w, h = det.image_size
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    radius = max(w, h) / 3.0
    d = []
    for (i, j), p in lut.items():
        if np.hypot(*(p - c)) > radius:
            continue
        for di, dj in ((1, 0), (0, 1)):
            q = lut.get((i + di, j + dj))
            if q is not None:
                d.append(np.hypot(*(q - p)))
    if not d:
        d = [np.hypot(*(lut[k2] - p)) for (i, j), p in lut.items() for k2 in ((i + 1, j),) if k2 in lut]
    if not d:
        raise ValueError("cannot estimate the grid spacing: no two neighbouring points")
    return float(np.median(d))


def dot_centre_bias(cal: Calibration, centres, radius, n=128) -> np.ndarray:
    """(N, 2) offset of each dot's image centroid from the image of its centre, px.

    A circle of ``radius`` (ideal px) around each ideal centre (N, 2) is mapped through the model
    as a polygon of ``n`` vertices; its area centroid minus the mapped centre is the bias that a
    blob centroid carries (second order in the radius: perspective and lens curvature)."""
    c = np.asarray(centres, dtype=np.float64)
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    ring = c[:, None, :] + radius * np.stack([np.cos(t), np.sin(t)], axis=-1)[None]
    p = cal.distort(ring.reshape(-1, 2)).reshape(len(c), n, 2)
    x, y = p[..., 0], p[..., 1]
    x1, y1 = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    cross = x * y1 - x1 * y
    area = cross.sum(axis=1) / 2.0
    cx = ((x + x1) * cross).sum(axis=1) / (6.0 * area)
    cy = ((y + y1) * cross).sum(axis=1) / (6.0 * area)
    return np.column_stack([cx, cy]) - cal.distort(c)


def auto_model(ideal, observed, image_size, ideal_center):
    """``("projective+k2", its fit)`` where the photo's points call for the r^4 term (its fitted
    k2 at least :data:`AUTO_K2_T` standard errors from zero), else ``("projective", None)``."""
    ext = fit(ideal, observed, "projective+k2", image_size=image_size, ideal_center=ideal_center)
    se = float(ext.stderr[-1])
    if ext.success and se > 0 and abs(float(ext.params[-1])) >= AUTO_K2_T * se:
        return "projective+k2", ext
    return "projective", None


def calibrate_image(path, target="lines", grid=None, spacing=None, model="projective") -> CalibrationRun:
    """Detect the target in the photo at ``path`` and fit ``model`` to it: :func:`read_image`,
    :func:`~compcal_gpu.detect.detect`, then :func:`calibrate_detection` (see there).

    ``target``: one of :data:`~compcal_gpu.detect.TARGETS`, or ``"auto"``: each of them is tried
    and the calibration from the most points among those that fit within :data:`FIT_RMS_WARN`
    is kept (else the one that fits best); the run's ``detection.target`` says which it was.

    Raises:
        ValueError (DetectionError included): unreadable image, no grid, too few points, no fit.
    """
    if target not in CALIBRATE_TARGETS:
        raise ValueError(f"target must be one of {CALIBRATE_TARGETS}, got {target!r}")
    img = read_image(path)
    if target != "auto":
        try:
            det = detect(img, target, grid=grid)
        except ValueError as exc:  # DetectionError, or an image detect cannot take (too small, ...)
            raise type(exc)(f"{path}: {exc}") from None
        return calibrate_detection(det, model, spacing, source_path=path)
    runs, why = [], []
    for t in TARGETS:
        try:
            runs.append(calibrate_detection(detect(img, t, grid=grid), model, spacing, source_path=path))
        except DetectionError as exc:
            why.append(f"{t}: {exc}")
        except ValueError as exc:  # a fit that did not converge: not this target
            why.append(f"{t}: {str(exc).removeprefix(f'{path}: ')}")
    if not runs:
        raise DetectionError(f"{path}: no grid target found ({'; '.join(why)})")
    good = [r for r in runs if r.fit.rms <= FIT_RMS_WARN]
    return max(good, key=lambda r: len(r.detection.points)) if good else min(runs, key=lambda r: r.fit.rms)


def calibrate_images(paths, target="lines", grid=None, spacing=None, model="projective",
                     planes="same", skipped=None, focal=None) -> CalibrationRun:
    """One calibration from several photos of the same grid moved about on the plane the camera
    looks at (:mod:`compcal_gpu.views`): each photo detected (``target`` as for
    :func:`calibrate_image`, ``"auto"`` choosing per photo), the ideal frame the first photo's
    (its spacing near the centre, or ``spacing``; its lattice index (0, 0) at the image centre),
    the model (one of :data:`~compcal_gpu.views.VIEW_MODELS`, or ``"auto"``: ``projective+k2``
    where its k2 is at least :data:`AUTO_K2_T` standard errors from zero) fitted to every photo's
    points with each further grid's placement (``planes="same"``), or with each photo's own
    planar part (``"each"``: the grid held at other tilts; only the lens part is shared, the
    calibration keeps the first photo's plane and Table 3 is the first photo's), or ``"rigid"``:
    as ``"each"`` with every photo's planar part ``K [r1 r2 t]`` of one pinhole camera
    (:mod:`compcal_gpu.rigid`; ``fit["focal_px"]`` its focal length). The calibration's
    ``fit["views"]`` lists each photo (name, sha256, points, rms, and its ``pose`` or ``planar``)
    and ``fit["planes"]`` the mode. ``skipped``: a list; where given, a photo that is unreadable,
    shows no grid or is of another size than the first good one is left out and ``(path,
    reason)`` appended to it, instead of raising (at least two photos must remain). ``focal``:
    ``"rigid"`` with the camera's focal length (px) known and held fixed.

    Raises:
        ValueError (DetectionError included): fewer than two photos, a photo unreadable or without
            a grid (named), photos of different sizes, or no fit.
    """
    from .calibration import file_sha256

    paths = list(paths)
    if len(paths) < 2:
        raise ValueError(f"paths must name at least two photos, got {len(paths)}")
    _check_view_model(model)
    dets, used = [], []
    for p in paths:
        try:
            det = calibrate_image(p, target, grid, spacing).detection if target == "auto" else None
            if det is None:
                img = read_image(p)
                try:
                    det = detect(img, target, grid=grid)
                except ValueError as exc:
                    raise type(exc)(f"{p}: {exc}") from None
            if dets and det.image_size != dets[0].image_size:
                raise ValueError(f"{p}: {det.image_size[0]}x{det.image_size[1]}, but {used[0]} is "
                                 f"{dets[0].image_size[0]}x{dets[0].image_size[1]}: the photos must come from one "
                                 "camera")
        except ValueError as exc:
            if skipped is None:
                raise
            skipped.append((str(p), str(exc)))
            continue
        dets.append(det)
        used.append(p)
    if len(used) < 2:
        raise ValueError(f"{len(used)} of {len(paths)} photos could be used ({'; '.join(r for _, r in skipped)}); "
                         "at least two are needed")
    return calibrate_views(dets, [str(p) for p in used], [file_sha256(p) for p in used], spacing, model, planes,
                           source_path=used[0], focal=focal)


def grid_tilt(planar, focal, centre) -> float:
    """The angle (degrees) between a grid's plane and the image plane of a pinhole camera (focal
    length ``focal`` px, principal point ``centre``) whose planar part (8,) ``planar`` images it:
    the plane's normal against the camera's axis (:func:`~compcal_gpu.rigid.pose_from_homography`)."""
    import cv2

    from .homography import params_to_homography
    from .rigid import pose_from_homography

    rvec, _ = pose_from_homography(params_to_homography(planar), float(focal), centre)
    r = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    return float(np.degrees(np.arccos(min(1.0, abs(r[2, 2])))))


def _check_view_model(model) -> None:
    from .views import VIEW_MODELS

    if model not in VIEW_MODELS + ("auto",):
        raise ValueError(f"model must be one of {VIEW_MODELS + ('auto',)} for several photos, got {model!r}")


def calibrate_views(dets, names, hashes, spacing=None, model="projective", planes="same", source_path=None,
                    focal=None) -> CalibrationRun:
    """:func:`calibrate_images` from detections made already: ``dets`` (M >= 2) of photos of one
    size, ``names`` and ``hashes`` (M) what ``fit["views"]`` records of each (a file's name and
    sha256, or a video's frame), ``source_path`` the file the calibration names as its source.

    Raises ``ValueError``: fewer than two detections, detections of photos of other sizes, lists of
    other lengths, a bad model, or no fit."""
    from .views import fit_views, place, with_planar

    _check_view_model(model)
    paths = list(names)
    if len(dets) < 2 or not len(dets) == len(paths) == len(hashes):
        raise ValueError(f"dets, names and hashes must be lists of one length of at least 2, got {len(dets)}, "
                         f"{len(paths)} and {len(hashes)}")
    sizes = sorted({tuple(d.image_size) for d in dets})
    if len(sizes) > 1:
        raise ValueError(f"the detections are of photos of several sizes ({', '.join(f'{a}x{b}' for a, b in sizes)}): "
                         "the photos must come from one camera")
    w, h = dets[0].image_size
    s = float(spacing) if spacing is not None else _local_spacing(dets[0])
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"spacing must be positive, got {spacing!r}")
    origin = ((w - 1) / 2.0, (h - 1) / 2.0)
    lattice = [d.indices * s for d in dets]
    observed = [d.points for d in dets]
    dots = all(d.target == "dots" and np.isfinite(d.radius) for d in dets)
    for r in range(DOT_ROUNDS if dots else 1):
        if model == "auto":
            ext = fit_views(lattice, observed, "projective+k2", origin=origin, image_size=(w, h), planes=planes,
                            focal=focal)
            se = float(ext.fit.stderr[-1])
            k2_ok = ext.fit.success and se > 0 and abs(float(ext.fit.params[-1])) >= AUTO_K2_T * se
            vf = ext if k2_ok else fit_views(lattice, observed, "projective", origin=origin, image_size=(w, h),
                                             planes=planes, focal=focal)
        else:
            vf = fit_views(lattice, observed, model, origin=origin, image_size=(w, h), planes=planes, focal=focal)
        if not vf.fit.success:
            raise ValueError(f"{', '.join(map(str, paths))}: the joint fit did not converge ({vf.fit.message})")
        cal = Calibration.from_fit(vf.fit, (w, h), s, origin, source_path=source_path)
        if planes == "same":
            ideal = [place(q, po, origin) for q, po in zip(lattice, vf.poses)]
            seen = [cal] * len(dets)
        else:  # each photo's points in its own plane's ideal frame, seen through its own planar part
            ideal = [q + np.asarray(origin) for q in lattice]
            seen = [Calibration(cal.model, with_planar(cal.model, cal.params, po), (w, h)) for po in vf.poses]
        if r + 1 < (DOT_ROUNDS if dots else 1):
            observed = [d.points - dot_centre_bias(c, i, d.radius * s / d.spacing)
                        for d, i, c in zip(dets, ideal, seen)]
    dets = [replace(d, points=o) for d, o in zip(dets, observed)] if dots else dets
    key = "pose" if planes == "same" else "planar"
    cal.fit["planes"] = planes
    if vf.focal is not None:
        cal.fit["focal_px"] = vf.focal
        cal.fit["focal_stderr_px"] = vf.focal_stderr
    cal.fit["views"] = [{"name": os.path.basename(str(p)), "sha256": hx, "n_points": int(n),
                         "rms": float(e), key: [float(v) for v in po]}
                        for p, hx, n, e, po in zip(paths, hashes, vf.view_points, vf.view_rms, vf.poses)]
    if vf.focal is not None:  # each grid's tilt from the camera's axis: what pins the focal length down
        for v, po in zip(cal.fit["views"], vf.poses):
            v["tilt_deg"] = grid_tilt(po, vf.focal, (cal.coefficients["xc"], cal.coefficients["yc"]))
    if planes == "same":
        t3 = table3(np.vstack(ideal), np.vstack([d.points for d in dets]), cal)
    else:
        t3 = table3(ideal[0], dets[0].points, cal)
    return CalibrationRun(cal, vf.fit, dets[0], ideal[0], t3, list(zip(paths, dets, ideal)))


@dataclass
class CheckResult:
    """What :func:`check_image` found: the photo's ``detection``, its grid's ``placement``
    (:class:`~compcal_gpu.views.Placement`: residuals, rms, max) under the fixed calibration, and
    whether the rms is within ``tolerance`` (px)."""

    path: str
    detection: Detection
    placement: object
    tolerance: float
    within: bool


def check_image(cal: Calibration, path, target="lines", grid=None, planes="same", tolerance=FIT_RMS_WARN) -> CheckResult:
    """Does the camera still have ``cal``'s distortion? Detect the grid in the photo at ``path``
    (``target`` and ``grid`` as for :func:`calibrate_image`), place it under the fixed calibration
    (:func:`~compcal_gpu.views.place_grid`: on the calibration's plane with ``planes="same"``, on
    its own with ``"each"``, which tests the lens part alone, or ``"rigid"``: posed in front of the
    calibration's pinhole camera, which tests the lens part and the focal length, of a
    ``--planes rigid`` calibration or an OpenCV import) and compare the residuals' rms with
    ``tolerance`` (px; default :data:`FIT_RMS_WARN`). A camera that has moved, a lens refocused
    or zoomed, or another camera leave residuals well above a fit's.

    Raises:
        ValueError (DetectionError included): unreadable image, no grid (named), a photo of
            another size than the calibration's, a bad ``tolerance``, ``"rigid"`` for a
            calibration without a focal length.
    """
    _check_tolerance(tolerance)
    _check_focal(cal, planes)
    if target == "auto":
        det = calibrate_image(path, target, grid, cal.spacing).detection
    else:
        try:
            det = detect(read_image(path), target, grid=grid)
        except ValueError as exc:
            raise type(exc)(f"{path}: {exc}") from None
    return check_detection(cal, det, path, planes, tolerance)


def _check_tolerance(tolerance) -> None:
    if not (isinstance(tolerance, (int, float)) and np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a positive number of px, got {tolerance!r}")


def _check_focal(cal: Calibration, planes):
    """The focal length ``planes="rigid"`` needs (None for the other modes)."""
    from .opencv_model import known_focal

    focal = known_focal(cal)[0] if planes == "rigid" else None
    if planes == "rigid" and focal is None:
        raise ValueError("planes 'rigid' needs a calibration that knows its camera's focal length (made with "
                         "--planes rigid, or imported from OpenCV); check this one with planes 'each'")
    return focal


def check_detection(cal: Calibration, det: Detection, path, planes="same", tolerance=FIT_RMS_WARN) -> CheckResult:
    """:func:`check_image` of a detection made already (``path`` names its photo, or a video's
    frame, in the result and in messages)."""
    from .views import place_grid

    _check_tolerance(tolerance)
    focal = _check_focal(cal, planes)
    if tuple(det.image_size) != tuple(cal.size):
        raise ValueError(f"{path}: {det.image_size[0]}x{det.image_size[1]}, but the calibration is of "
                         f"{cal.size[0]}x{cal.size[1]} photos")
    spacing = cal.spacing if cal.spacing else _local_spacing(det)
    try:
        pl = place_grid(cal, det.indices * spacing, det.points, planes, focal=focal)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return CheckResult(str(path), det, pl, float(tolerance), bool(pl.success and pl.rms <= tolerance))


def calibrate_detection(det: Detection, model="projective", spacing=None, source_path=None) -> CalibrationRun:
    """Fit ``model`` (a model name, or ``"auto"``: :func:`auto_model` chooses from the points) to
    a detection, so that one detection can be fitted with several models.

    The ideal grid has spacing ``spacing`` (default: the photo's own spacing near its centre) and
    lattice index (0, 0) (the point nearest the image centre) at the image centre. For dot grids
    the blob centroids are corrected for the ellipse-centre bias (:func:`dot_centre_bias`) under
    the model fitted so far, and the model is fitted again (``DOT_ROUNDS`` fits in all); the
    returned detection holds the corrected points. ``source_path``: the photo, named (with its
    sha256) in the calibration and in error messages.

    Raises:
        ValueError: the spacing is not positive, or the fit did not converge.
    """
    w, h = det.image_size
    where = f"{source_path}: " if source_path is not None else ""
    s = float(spacing) if spacing is not None else _local_spacing(det)
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"spacing must be positive, got {spacing!r}")
    origin = ((w - 1) / 2.0, (h - 1) / 2.0)
    ideal = det.indices * s + np.asarray(origin)
    observed = det.points
    rounds = DOT_ROUNDS if det.target == "dots" and np.isfinite(det.radius) else 1
    res = None
    if model == "auto":
        model, res = auto_model(ideal, observed, (w, h), origin)  # res: the first round's fit, if made
    for r in range(rounds):
        if r or res is None:
            res = fit(ideal, observed, model, image_size=(w, h), ideal_center=origin)
        if not res.success:
            hint = ""
            if not any(sl in res.model.slots for sl in ("a1", "a3", "c1")):
                # no planar part: the detected grid must already sit on the ideal one
                hint = ("; this model has no planar part, so the photo's grid would have to face the camera "
                        "squarely with its crossing nearest the centre at the image centre: fit projective "
                        "(and correct with --what lens to remove only the lens part)")
            raise ValueError(f"{where}the fit did not converge ({res.message}){hint}")
        cal = Calibration.from_fit(res, (w, h), s, origin, source_path=source_path)
        if r + 1 < rounds:  # blob centroids -> images of the dot centres, under the model so far
            observed = det.points - dot_centre_bias(cal, ideal, det.radius * s / det.spacing)
    if rounds > 1:
        det = replace(det, points=observed)
    return CalibrationRun(cal, res, det, ideal, table3(ideal, det.points, cal))


def uncertainty_line(umap, ideal=None, what="all") -> str:
    """One line on :class:`~compcal_gpu.uncertainty.UncertaintyMap` ``umap`` (of the correction
    ``--what what``): within the hull of the grid's ``ideal`` points (N, 2) where given, at the
    frame's centre, its median and its largest value over the frame."""
    grid = f"{umap.within(ideal):.3g} px at most within the grid's points, " if ideal is not None else ""
    x, y = umap.max_at
    name = "correction uncertainty" if what == "all" else "lens-only (--what lens) correction uncertainty"
    return (f"{name} (1 sigma, from the fit's covariance): {grid}{umap.centre:.3g} px at the "
            f"frame's centre, median {umap.median:.3g} px, max {umap.max:.3g} px at ({x:.0f}, {y:.0f})")


def write_report(run: CalibrationRun, image, out_dir, device=None) -> list:
    """Pictures and a summary: detected points with labels, magnified residual vectors, the
    corrected preview, before and after side by side (the after with the ideal lattice's points as
    crosses, where the corrected grid's points should sit), the correction's uncertainty over the
    frame (:mod:`compcal_gpu.uncertainty`), with several photos where each photo's grid lay
    (``coverage.png``, on the first) and ``summary.txt``. Returns the paths written (each
    atomically)."""
    import cv2

    from .correct import correct

    os.makedirs(out_dir, exist_ok=True)
    img8 = as_8bit(image)
    base = as_bgr(img8)
    det, res = run.detection, run.fit
    overlay = base.copy()
    for (i, j), p in zip(det.indices, det.points):
        c = tuple(int(round(v * 16)) for v in p)
        cv2.circle(overlay, c, 3 * 16, (0, 0, 255), 1, cv2.LINE_AA, 4)
        if (i % 5 == 0 and j % 5 == 0) or len(det.points) < 150:
            cv2.putText(overlay, f"{i},{j}", (int(p[0]) + 4, int(p[1]) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.3,
                        (0, 160, 0), 1, cv2.LINE_AA)
    resid = residual_picture(base, det.points, res.residuals[:len(det.points)], det.spacing,
                             f"rms {res.rms:.3f} px, max {res.max:.3f} px")
    corrected = correct(img8, run.calibration, device=device)  # an 8-bit preview, whatever the depth
    # the check: in the corrected image the grid's points should sit on the ideal lattice (crosses)
    check = draw_crosses(as_bgr(corrected), run.ideal, size=max(3, int(0.15 * run.calibration.spacing)))
    t3 = run.table3
    umap = run.uncertainty()
    every = run.plane_points
    # photos on planes of their own: the lens-only correction is what serves other scenes, so it is mapped
    what = "lens" if run.planes_differ else "all"
    shown = run.uncertainty(what)
    summary = "\n".join([
        f"source: {run.calibration.source['name']} (sha256 {run.calibration.source['sha256'][:16]}...)",
        f"target: {det.target}, points: {len(det.points)} labelled of {len(det.candidates)} candidates "
        f"(labelled by {det.labeller})",
        f"model: {res.model.name}, rms {res.rms:.4f} px, max {res.max:.4f} px, start {res.start}",
        f"ideal grid: spacing {run.calibration.spacing:.3f} px, index (0, 0) at {run.calibration.origin}"] + (
        [f"plane: grid pitch {run.calibration.pitch:g} {run.calibration.unit}, "
         f"{run.calibration.spacing / run.calibration.pitch:.6g} px per {run.calibration.unit}"]
        if run.calibration.pitch else []) + (
        [f"one pinhole camera (--planes rigid): focal length {run.calibration.fit['focal_px']:.3f} px"]
        if run.calibration.fit.get("focal_px") else []) + [
        "Table 3 (px): distorted mean {distorted_mean:.3f} max {distorted_max:.3f}; corrected mean "
        "{corrected_mean:.3f} max {corrected_max:.3f}; ratio of calibration mean {ratio_mean:.2f} % "
        "max {ratio_max:.2f} %".format(**t3),
        uncertainty_line(umap, every)] + ([uncertainty_line(shown, what="lens")] if what == "lens" else []) + [
        f"photo {k}: {os.path.basename(str(p))}, {len(d.points)} points, rms {v['rms']:.4f} px, " + (
            f"grid placed at a {v['pose'][0]:.5f} b {v['pose'][1]:.5f} t ({v['pose'][2]:.2f}, {v['pose'][3]:.2f}) px"
            if "pose" in v else "its plane: " + " ".join(f"{x:.6g}" for x in v["planar"]))
        for k, ((p, d, _), v) in enumerate(zip(run.views, run.calibration.fit.get("views", [])), start=1)] + [
        "", res.summary(), ""])
    paths = []
    pics = (("detected.png", overlay), ("residuals.png", resid), ("corrected.png", corrected),
            ("before_after.png", side_by_side(base, check, ("before", "after (+ ideal grid)"),
                                              half=base.shape[1] > 960)),
            ("uncertainty.png", uncertainty_picture(corrected, shown, every,
                                                    "lens-only correction" if what == "lens" else "correction")))
    if run.views:  # where each photo's grid lay, drawn on the first photo
        cover = base.copy()
        colours = ((0, 0, 255), (0, 200, 0), (255, 80, 0), (0, 200, 255), (255, 0, 255), (255, 255, 0))
        for k, (_, d, _) in enumerate(run.views):
            c = colours[k % len(colours)]
            for q in d.points:
                cv2.circle(cover, tuple(int(round(v * 16)) for v in q), 3 * 16, c, 1, cv2.LINE_AA, 4)
            cv2.putText(cover, f"photo {k + 1}: {len(d.points)} points", (10, 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX,
                        0.5, c, 1, cv2.LINE_AA)
        pics += (("coverage.png", cover),)
    for name, pic in pics:
        path = os.path.join(out_dir, name)
        atomic_imwrite(path, pic)
        paths.append(path)
    path = os.path.join(out_dir, "summary.txt")
    with atomic_output(path) as tmp:
        with open(tmp, "w") as f:
            f.write(summary)
    paths.append(path)
    return paths

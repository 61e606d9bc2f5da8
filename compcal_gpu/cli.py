"""The ``compcal`` command.

Exit codes: 0 success; 1 some inputs failed (the rest were processed), a video input was
truncated or corrupt, or ``check`` found a photo out of tolerance; 2 usage or configuration error (bad calibration file, unsafe output folder,
existing outputs, unreadable video); 130 interrupted (Ctrl-C), 143 terminated (SIGTERM), each
leaving no temporary file behind. Expected bad input prints one line ``compcal: error: ...`` naming the file and the problem,
never a traceback.
"""
from __future__ import annotations

import argparse
import os
import sys

EXIT_OK, EXIT_PARTIAL, EXIT_USAGE = 0, 1, 2
#: The models `calibrate` and `synth` offer (the stage models are internal to a fit).
FIT_MODELS = ["projective", "projective+k2", "projective+k2+k3", "projective+k2+p", "projective+k2+k3+p", "paper",
              "radial", "radial+k2", "radial+k2+k3", "radial+k2+p", "radial+k2+k3+p"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors: one line, exit 2
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _folder_arg(path) -> None:
    """An output folder argument that names an existing file is refused before the work."""
    from ._io import check_output_folder

    check_output_folder(path)


def _file_arg(path, what) -> None:
    """An output file argument that names a folder is refused before the work (``what``: the file's name
    in the message)."""
    if path and os.path.isdir(path):
        raise ValueError(f"{path}: is a folder; give the {what} file's name")


def _new_file(path, overwrite) -> None:
    """An output file that exists already is kept unless ``--overwrite``, refused before the work."""
    if path and os.path.exists(path) and not overwrite:
        raise ValueError(f"{path}: exists already; pass --overwrite")


def _cmd_paper(args) -> int:
    from .paper import format_tables, run_paper, write_figures

    _folder_arg(args.out)
    run = run_paper()
    print(format_tables(run))
    if args.out:
        paths = write_figures(run, args.out)
        print(f"\nwrote {len(paths)} figures to {args.out}: " + ", ".join(p.rsplit('/', 1)[-1] for p in paths))
    ok = run.proposed.success
    return EXIT_OK if ok else EXIT_PARTIAL


def _pair_arg(name, form, minimum):
    """An argparse type for ``AxB`` integer pairs, each at least ``minimum``."""

    def parse(text):
        try:
            a, b = (int(v) for v in text.lower().split("x"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {form}, got {text!r}") from None
        if a < minimum or b < minimum:
            raise argparse.ArgumentTypeError(f"{name} must be at least {minimum}x{minimum}, got {text!r}")
        return a, b

    return parse


_grid_arg = _pair_arg("grid", "COLSxROWS (e.g. 9x6)", 2)
_size_arg = _pair_arg("size", "WIDTHxHEIGHT", 8)


def _pitch_arg(text):
    """``--pitch``: a positive length with an optional unit of :data:`~compcal_gpu.calibration.UNITS`
    (default mm): "5mm", "0.25in", "12.5"."""
    import math
    import re

    from .calibration import UNITS

    m = re.fullmatch(r"\s*([0-9.eE+-]+)\s*([a-z]*)\s*", text)
    try:
        value = float(m.group(1)) if m else math.nan
    except ValueError:
        value = math.nan
    unit = (m.group(2) if m else "") or "mm"
    if not (math.isfinite(value) and value > 0) or unit not in UNITS:
        raise argparse.ArgumentTypeError(f"pitch must be a positive length with a unit of {', '.join(UNITS)} "
                                         f"(e.g. 5mm), got {text!r}")
    return value, unit


def _point_arg(text):
    """A photo pixel "X,Y"."""
    import math

    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        x = y = math.nan
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"a point must be X,Y (photo pixels), got {text!r}")
    return x, y


def _parent(path):
    """Create the folder an output file goes in (like ``correct`` creates OUTDIR)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)


#: ``_warn_fold`` warns where the correction leaves more than this fraction of the frame empty.
EMPTY_WARN = 0.5


def _warn_fold(cal, name, what="all") -> None:
    """A warning line where the correction's forward map folds inside the frame, and one where it
    leaves most of the frame empty."""
    used = cal.lens_only() if what == "lens" else cal
    e = used.empty_fraction()
    if e > EMPTY_WARN:
        print(f"compcal: warning: {name}: the correction leaves {100 * e:.1f} % of the frame empty (those ideal "
              f"points map outside the photo); check the coefficients' units (k is px^-2: OpenCV's k1 / f^2)",
              file=sys.stderr)
    f = used.folded_fraction()
    if f > 0:
        w, h = cal.size
        share = f"{100 * f:.1f} %" if f >= 0.001 else f"{100 * f:.2g} %"  # (not "0.0 %")
        print(f"compcal: warning: {name}: the model folds over {share} of the {w}x{h} frame (no "
              f"image there: the correction fills it like pixels outside the photo); a grid that covers more "
              f"of the frame extends the fit", file=sys.stderr)


def _warn_fit(run, image, target) -> None:
    """One warning line where the fit is poor (:data:`compcal_gpu.calibrate.FIT_RMS_WARN`), with
    what to check."""
    from .calibrate import FIT_RMS_WARN

    r = run.fit
    target = run.detection.target if target == "auto" else target
    if r.rms > FIT_RMS_WARN:
        others = ", ".join(t for t in ("lines", "chessboard", "dots") if t != target)
        print(f"compcal: warning: {image}: the fit's rms is {r.rms:.2f} px over {r.n_points} points "
              f"(a {target} target in focus fits to a few tenths of a pixel at most): the calibration is saved but "
              f"suspect; check that the target is {target} (else --target {others.replace(', ', ' or ')}) and look "
              f"at the detected points (--report DIR), or try --model projective+k2", file=sys.stderr)


#: ``calibrate --planes rigid`` warns when the focal length's standard error exceeds this fraction of it.
FOCAL_SE_WARN = 0.01

#: ``_warn_uncertain`` warns where the correction is uncertain by more than this somewhere in the frame (px).
UNCERTAIN_WARN = 1.0


def _warn_uncertain(umap, name, what="the correction") -> None:
    """A warning line where the correction's 1-sigma uncertainty exceeds :data:`UNCERTAIN_WARN`
    somewhere in the frame (a fit extrapolated far beyond its grid)."""
    if umap.max > UNCERTAIN_WARN:
        x, y = umap.max_at
        print(f"compcal: warning: {name}: {what} is uncertain by up to {umap.max:.2g} px (1 sigma) at "
              f"({x:.0f}, {y:.0f}), where the fit extrapolates beyond the grid; a grid photo that fills more of the "
              f"frame pins it down (see uncertainty.png of --report)", file=sys.stderr)


def _photos_of(paths, report=None) -> list:
    """``paths`` with each folder replaced by its image files (recursively, in name order; not
    those of the ``report`` folder, an earlier run's pictures). ``ValueError`` for a folder without
    images."""
    from .batch import walk_images

    photos, skip = [], {os.path.realpath(report)} if report else set()
    for p in paths:
        found = walk_images(p, skip)[0] if os.path.isdir(p) else [p]
        if not found:
            raise ValueError(f"{p}: a folder with no image files")
        photos += found
    return photos


def _cmd_calibrate(args) -> int:
    from .calibrate import calibrate_image, calibrate_images, uncertainty_line, write_report

    _file_arg(args.output, "calibration")
    _new_file(args.output, args.overwrite)
    _folder_arg(args.report)
    from .video_views import calibrate_video, is_video

    args.image = _photos_of(args.image, args.report)
    name = ", ".join(args.image)
    video = len(args.image) == 1 and is_video(args.image[0])
    if len(args.image) == 1 and args.planes != "same" and not video:
        print(f"compcal: warning: --planes {args.planes} is for several photos; {args.image[0]} is fitted alone",
              file=sys.stderr)
    preview, skipped = None, []
    if args.focal is not None and (args.planes != "rigid" or not (args.focal > 0)):
        raise ValueError(f"--focal (the camera's known focal length, px) is for --planes rigid and must be positive, "
                         f"got {args.focal:g} with --planes {args.planes}")
    if video and args.frames < 2:
        raise ValueError(f"--frames must be at least 2, got {args.frames}")
    if video:  # frames of a clip
        from .progress import Progress

        shown = {}

        def searched(done, total):
            bar = shown.setdefault("bar", Progress(total, "frames", quiet=args.quiet, label="searched: "))
            bar.update(done - bar.done)

        try:
            run, preview = calibrate_video(args.image[0], args.target, args.grid, args.spacing, args.model,
                                           args.planes, max_frames=args.frames, progress=searched, focal=args.focal)
        finally:
            if "bar" in shown:
                shown["bar"].close()
    elif len(args.image) > 1:  # a photo that fails is left out (named), the rest fitted: exit 1
        run = calibrate_images(args.image, args.target, args.grid, args.spacing, args.model, args.planes, skipped,
                               args.focal)
        for _, why in skipped:
            print(f"compcal: warning: left out: {why}", file=sys.stderr)
    else:
        run = calibrate_image(args.image[0], args.target, args.grid, args.spacing, args.model)
    if args.pitch:
        if run.planes_differ:
            print(f"compcal: warning: --pitch with --planes {args.planes}: the photos' planes differ, so the file "
                  "measures no one plane; the pitch is left out", file=sys.stderr)
        else:
            from dataclasses import replace

            run.calibration = replace(run.calibration, pitch=args.pitch[0], unit=args.pitch[1])
    _warn_fold(run.calibration, name)
    _warn_fit(run, name, args.target)
    _parent(args.output)
    run.calibration.save(args.output)
    r, t3 = run.fit, run.table3
    found = f" of a {run.detection.target} target" if args.target == "auto" else ""
    if run.views:
        per = ", ".join(f"{v['n_points']} ({v['rms']:.3f} px)" for v in run.calibration.fit["views"])
        found += f" in {len(run.views)} photos: {per}"
    print(f"{name}: {r.n_points} points{found}, model {r.model.name}, rms {r.rms:.4f} px, "
          f"max {r.max:.4f} px -> {args.output}")
    if run.calibration.fit.get("focal_px"):
        fit = run.calibration.fit
        tilts = [v["tilt_deg"] for v in fit["views"]]
        held = " (--focal, held)" if args.focal else f" +- {fit['focal_stderr_px']:.2g}"
        print(f"one pinhole camera (--planes rigid): focal length {fit['focal_px']:.2f}{held} px, principal point the lens centre ({r.coefficients['xc']:.2f}, "
              f"{r.coefficients['yc']:.2f}); the grids tilted {min(tilts):.1f}-{max(tilts):.1f} degrees from square "
              "to the camera")
        if fit["focal_stderr_px"] > FOCAL_SE_WARN * fit["focal_px"]:
            print(f"compcal: warning: {name}: the focal length is uncertain by {fit['focal_stderr_px']:.2g} px (1 "
                  f"sigma, {100 * fit['focal_stderr_px'] / fit['focal_px']:.1f} %); photos with the grid turned "
                  f"further (20-45 degrees; these: {max(tilts):.0f} at most) pin it down", file=sys.stderr)
    print("Table 3: distorted mean {distorted_mean:.3f} / max {distorted_max:.3f} px; corrected mean "
          "{corrected_mean:.3f} / max {corrected_max:.3f} px; ratio {ratio_mean:.2f} % / {ratio_max:.2f} %".format(**t3))
    umap = run.uncertainty()
    print(uncertainty_line(umap, run.plane_points))
    if run.planes_differ:  # the lens part serves other scenes
        lens = run.uncertainty("lens")
        print(uncertainty_line(lens, what="lens"))
        _warn_uncertain(lens, name, "the lens-only correction (--what lens)")
    else:
        _warn_uncertain(umap, name)
    if args.report:
        from .calibrate import read_image

        first = run.views[0][0] if run.views else args.image[0]  # (the first photo fitted)
        paths = write_report(run, preview if video else read_image(first), args.report, device=args.device)
        print(f"report: {', '.join(paths)}")
    if skipped:
        print(f"{len(skipped)} of {len(args.image)} photos left out (named above); the calibration is of the other "
              f"{len(args.image) - len(skipped)}", file=sys.stderr)
        return EXIT_PARTIAL
    return EXIT_OK


def _tilted(model, params, tilt, focal):
    """``--tilt`` "RX,RY[,RZ]" (degrees) and ``--focal`` checked, then
    :func:`compcal_gpu.synthetic.tilted`."""
    import numpy as np

    from .synthetic import tilted

    try:
        angles = [float(v) for v in tilt.split(",")]
    except ValueError:
        angles = []
    if len(angles) not in (2, 3) or not all(np.isfinite(angles)) or max(abs(a) for a in angles[:2]) >= 80:
        raise ValueError(f"--tilt must be RX,RY[,RZ] in degrees (turns about x and y below 80), got {tilt!r}")
    if not (np.isfinite(focal) and focal > 0):
        raise ValueError(f"--focal must be a positive number of px, got {focal:g}")
    if "xc" not in model.slots or "a1" not in model.slots:
        raise ValueError(f"--tilt needs a model with a planar part and a lens centre, not {model.name!r}")
    return tilted(model, params, angles, focal)


def _cmd_synth(args) -> int:
    import numpy as np

    from ._io import atomic_imwrite, atomic_write_bytes
    from .calibration import Calibration
    from .models import MODELS
    from .render import RenderSpec, render
    from .synthetic import camera_distortion

    w, h = args.size
    m = MODELS[args.model]
    if args.distortion == "none":
        params = m.identity(((w - 1) / 2, (h - 1) / 2))
    else:
        params = camera_distortion(m, w, h, args.seed if args.distortion == "random" else None)
    if args.tilt:
        params = _tilted(m, params, args.tilt, args.focal or float(w))
    cal = Calibration(m, params, (w, h))
    crop = tuple(int(v) for v in args.crop.split(",")) if args.crop else None
    at = None
    if args.at:
        try:
            at = tuple(float(v) for v in args.at.split(","))
        except ValueError:
            at = ()
        if len(at) != 2 or not all(np.isfinite(at)):
            raise ValueError(f"--at must be X,Y (two numbers, ideal px), got {args.at!r}")
    spec = RenderSpec(args.target, (w, h), args.spacing, origin=at, line_width=args.line_width, blur=args.blur,
                      noise=args.noise, light=args.light, jpeg=args.jpeg, crop=crop, seed=args.seed,
                      supersample=args.supersample,
                      extent=None if args.target == "lines" or args.cells == 0 else
                      (-args.cells, args.cells, -args.cells * 3 // 4, args.cells * 3 // 4))
    truth = args.truth or os.path.splitext(args.output)[0] + ".truth.json"
    for path in (args.output, truth):
        _new_file(path, args.overwrite)
    out = render(cal, spec)
    _parent(args.output)
    atomic_imwrite(args.output, out.image)
    _parent(truth)
    atomic_write_bytes(truth, out.truth_json().encode())
    print(f"wrote {args.output} ({out.image.shape[1]}x{out.image.shape[0]}, {int(out.visible.sum())} visible "
          f"points) and {truth}")
    return EXIT_OK


def _cmd_correct(args) -> int:
    from ._io import atomic_write_bytes
    from .batch import BatchOptions, correct_files, plan_jobs, stale_partials
    from .calibration import Calibration
    from .progress import Progress

    cal = Calibration.load(args.calibration)
    _warn_fold(cal, args.calibration, args.what)
    opts = BatchOptions(batch=args.batch, jobs=args.jobs, device=args.device, interp=args.interp, border=args.border,
                        fill=args.fill, what=args.what, mode=args.mode, quality=args.quality, png_level=args.png_level,
                        metadata=not args.no_metadata, codecs=args.codecs, host_encode=args.host_encode,
                        sync=not args.no_sync, procs=args.procs,
                        jpeg_encoder=args.jpeg_encoder)
    jobs, ignored = plan_jobs(args.inputs, args.output, args.calibration, args.overwrite, args.resume,
                              args.inside_input)
    todo = [j for j in jobs if j.action == "correct"]
    if args.dry_run:
        for j in jobs:
            print(f"{'skip (up to date)' if j.action == 'skip' else 'correct'}: {j.src} -> {j.dst}")
        print(f"dry run: {len(todo)} to correct, {len(jobs) - len(todo)} up to date, {ignored} non-image files ignored")
        return EXIT_OK
    for p in stale_partials(jobs):
        os.unlink(p)  # a temporary file of a killed run, never a final output
    progress = Progress(len(todo), "files", quiet=args.quiet, label="correct: ")
    if args.summary:  # its folder made, or found unusable, before the work
        _file_arg(args.summary, "summary")
        _parent(args.summary)
    summary = correct_files(cal, jobs, opts, progress)
    for f in summary.failed:
        print(f"compcal: error: {f['error']}", file=sys.stderr)
    if not args.quiet or summary.failed:
        print(f"{summary.done} corrected, {summary.skipped} up to date, {len(summary.failed)} failed, "
              f"{ignored} non-image files ignored; {summary.wall_s:.1f} s, {summary.files_per_s:.1f} files/s on "
              f"{summary.device} (decode {summary.decode_s:.1f} s, kernel {summary.kernel_s:.1f} s, encode "
              f"{summary.encode_s:.1f} s of thread time)", file=sys.stderr)
    if args.summary:
        atomic_write_bytes(args.summary, summary.to_json().encode())
    return EXIT_PARTIAL if summary.failed else EXIT_OK


def _cmd_video(args) -> int:
    from .calibration import Calibration
    from .progress import Progress
    from .video import VideoOptions, correct_video, probe_frames

    cal = Calibration.load(args.calibration)
    _warn_fold(cal, args.calibration, args.what)
    _file_arg(args.output, "output video")
    _new_file(args.output, args.overwrite)
    _parent(args.output)  # as correct makes OUTDIR and calibrate its output's folder
    opts = VideoOptions(codec=args.codec, crf=args.crf, preset=args.preset, batch=args.batch, device=args.device,
                        interp=args.interp, border=args.border, what=args.what, strict=args.strict,
                        decoder=args.decoder)
    progress = Progress(probe_frames(args.input), "frames", quiet=args.quiet, label="video: ")
    s = correct_video(args.input, args.output, cal, opts, progress)
    for d in s.dropped:
        print(f"compcal: warning: {s.dst}: not copied: {d}", file=sys.stderr)
    for w in s.warnings:
        print(f"compcal: warning: {s.src}: {w}", file=sys.stderr)
    if s.error:
        kept = f"kept {s.frames} corrected frames in {s.dst}" if s.written else "no output written"
        print(f"compcal: error: {s.error}; {kept}", file=sys.stderr)
    if not args.quiet:
        print(f"{s.src} -> {s.dst}: {s.frames} frames ({s.path}, {s.pix_fmt}, {s.codec}) in {s.wall_s:.1f} s, "
              f"{s.fps:.1f} fps; correction {s.kernel_s:.1f} s", file=sys.stderr)
    return EXIT_PARTIAL if s.error else EXIT_OK


#: What ``maps`` writes for each output extension.
MAP_FORMATS = {".exr": "STMap", ".npz": "OpenCV maps", ".pgm": "FFmpeg remap maps"}


def _map_paths(output) -> list:
    """The files ``maps`` writes for OUT: itself, or for FFmpeg (``.pgm``) NAME_x.pgm and NAME_y.pgm."""
    base, ext = os.path.splitext(output)
    if ext.lower() not in MAP_FORMATS:
        raise ValueError(f"{output}: the map format is picked by the extension: " +
                         ", ".join(f"{e} ({what})" for e, what in MAP_FORMATS.items()))
    return [base + "_x" + ext, base + "_y" + ext] if ext.lower() == ".pgm" else [output]


def _cmd_maps(args) -> int:
    from .calibration import Calibration
    from .maps import write_ffmpeg_maps, write_opencv_maps, write_stmap

    paths = _map_paths(args.output)
    ext = os.path.splitext(args.output)[1].lower()
    if args.direction == "backward" and ext != ".exr":
        raise ValueError(f"{args.output}: --direction backward is written only as an STMap (.exr)")
    for p in paths:
        _file_arg(p, "map")
        _new_file(p, args.overwrite)
    cal = Calibration.load(args.calibration)
    size = args.size or cal.size
    _warn_fold(cal, args.calibration, args.what)
    kw = dict(mode=args.mode, what=args.what)
    _parent(args.output)
    if ext == ".exr":
        write_stmap(args.output, cal, size, args.direction, **kw)
    elif ext == ".npz":
        write_opencv_maps(args.output, cal, size, **kw)
    else:
        write_ffmpeg_maps(paths[0], paths[1], cal, size, **kw)
    if not args.quiet:
        print(f"wrote {', '.join(paths)}: {args.direction} {MAP_FORMATS[ext]} for {size[0]}x{size[1]} inputs "
              f"(--mode {args.mode}, --what {args.what})", file=sys.stderr)
        if ext == ".pgm":
            print(f"use: ffmpeg -i IN -i {paths[0]} -i {paths[1]} -lavfi \"[0][1][2]remap\" OUT "
                  f"(nearest pixel; compcal video samples bilinear)", file=sys.stderr)
    return EXIT_OK


def _cmd_import_opencv(args) -> int:
    import cv2
    import numpy as np

    from .opencv_model import from_opencv, read_opencv_file

    _file_arg(args.output, "calibration")
    _new_file(args.output, args.overwrite)
    k, d, size = read_opencv_file(args.file, args.camera)
    size = args.size or size
    if size is None:
        raise ValueError(f"{args.file}: no image_width / image_height in it: give --size WIDTHxHEIGHT")
    p = None
    if args.alpha is not None:
        if not 0.0 <= args.alpha <= 1.0:
            raise ValueError(f"--alpha must lie in [0, 1], got {args.alpha:g}")
        # as cv2.getOptimalNewCameraMatrix(K, D, size, alpha): 0 all pixels valid, 1 all source pixels kept
        p, _ = cv2.getOptimalNewCameraMatrix(k, d, tuple(size), args.alpha)
    try:
        cal = from_opencv(k, d, size, p, args.tolerance, source_path=args.file)
    except ValueError as exc:
        raise ValueError(f"{args.file}: {exc}") from None
    _parent(args.output)
    cal.save(args.output)
    o = cal.fit["opencv"]
    terms = ", ".join(f"{n}={v:.6g}" for n, v in zip(("k1", "k2", "p1", "p2", "k3"), np.ravel(d)[:5]))
    print(f"{args.file}: OpenCV camera fx={k[0, 0]:.6g} fy={k[1, 1]:.6g} c=({k[0, 2]:.6g}, {k[1, 2]:.6g}), {terms} "
          f"-> model {cal.model.name}, within {o['max_deviation_px']:.2g} px of OpenCV's map over "
          f"{size[0]}x{size[1]} -> {args.output}")
    return EXIT_OK


def _cmd_export_opencv(args) -> int:
    import numpy as np

    from .calibration import Calibration
    from .opencv_model import known_focal, to_opencv, write_opencv_file

    _file_arg(args.output, "OpenCV camera")
    _new_file(args.output, args.overwrite)
    if args.ros and not args.output.lower().endswith((".yaml", ".yml")):
        raise ValueError(f"{args.output}: --ros writes YAML; name it .yaml")
    cal = Calibration.load(args.calibration)
    size = args.size or cal.size
    try:
        k, d = to_opencv(cal, args.focal)
    except ValueError as exc:
        raise ValueError(f"{args.calibration}: {exc}") from None
    _parent(args.output)
    if args.ros:
        from .opencv_model import write_ros_file

        write_ros_file(args.output, k, d, size)
    else:
        write_opencv_file(args.output, k, d, size)
    whence = "--focal" if args.focal else {
        "rigid": "--planes rigid's focal length", "opencv": "the imported camera's focal length",
        None: "the frame's half diagonal, an arbitrary focal length: the undistortion does not depend on it"}[
        known_focal(cal)[1]]
    planar = np.any(cal.model.expand(cal.params)[3:11] != 0)
    print(f"{args.calibration}: the lens part as OpenCV's camera, f = {k[0, 0]:.6g} px ({whence}), centre "
          f"({k[0, 2]:.6g}, {k[1, 2]:.6g}), D = [{', '.join(f'{v:.6g}' for v in d)}] -> {args.output}"
          + ("; cv2.undistort with it removes the lens only (--what lens): the planar part (perspective) is "
             "not an OpenCV camera" if planar else ""))
    return EXIT_OK


def _cmd_info(args) -> int:
    import json

    from .calibration import Calibration

    cal = Calibration.load(args.calibration)
    d = cal.describe(args.size)
    if args.json:
        print(json.dumps({"file": args.calibration, **d}, indent=2))
        return EXIT_OK
    fit, src = d["fit"], d["source"]
    where = f", from {src.get('name')} (sha256 {str(src.get('sha256', ''))[:16]}...)" if src else ""
    pts = (f"; fitted to {fit.get('n_points', '?')} points: rms {fit['rms']:.4g} px, max {fit['max']:.4g} px"
           if {"rms", "max"} <= set(fit) else "")
    print(f"{args.calibration}: model {d['model']}{where}{pts}")
    if "focal_px" in fit:
        se = f" +- {fit['focal_stderr_px']:.2g}" if fit.get("focal_stderr_px") is not None else ""
        print(f"one pinhole camera (--planes rigid): focal length {fit['focal_px']:.2f}{se} px")
    views = (cal.fit or {}).get("views") or []
    if views:
        print(f"{len(views)} photos (--planes {fit.get('planes', 'same')}): " + ", ".join(
            f"{v['name']} {v['n_points']} points rms {v['rms']:.3g} px"
            + (f" tilt {v['tilt_deg']:.0f} deg" if "tilt_deg" in v else "") for v in views))
    if "opencv" in fit:
        o = fit["opencv"]
        print(f"imported from OpenCV's camera (compcal import-opencv): within {o['max_deviation_px']:.2g} px of "
              f"OpenCV's map (rms {o['rms_deviation_px']:.2g}); distortion {o['dist_coeffs']}")
    ideal = d["ideal"]
    spacing = f"grid spacing {ideal['spacing']:.4g} px, " if ideal["spacing"] else ""
    print(f"ideal frame {ideal['size'][0]}x{ideal['size'][1]}, {spacing}lattice index (0, 0) at "
          f"({ideal['origin'][0]:.6g}, {ideal['origin'][1]:.6g})")
    if ideal.get("pitch"):
        print(f"plane: grid pitch {ideal['pitch']:g} {ideal['unit']}, so {ideal['spacing'] / ideal['pitch']:.6g} px "
              f"per {ideal['unit']} in the corrected image (compcal measure)")
    err = d["stderr"] or {}
    print("coefficients" + (" (+- 1 sigma)" if err else "") + ":")
    for name, v in d["coefficients"].items():
        print(f"  {name:>3} = {v: .10g}" + (f"  +- {err[name]:.3g}" if name in err else ""))
    if "valid_radius" in d:
        r = d["valid_radius"]
        print("radial part: " + (f"undistortion defined within {r:.6g} px of (xc, yc)" if r is not None else
                                 "undistortion defined everywhere (the radial factor does not turn back)"))
    w, h = d["input_size"]
    for what, g in d["what"].items():
        line = (f"--what {what} on {w}x{h} images: {100 * g['empty_fraction']:.1f} % of the frame empty, folds over "
                f"{100 * g['folded_fraction']:.2g} %")
        for mode in ("full", "crop"):
            line += f"; --mode {mode}: {g[mode]['size'][0]}x{g[mode]['size'][1]}, scale {g[mode]['scale']:.4g}"
        print(line)
    print(d["uncertainty_line"])
    if d["uncertainty_lens"] is not None:
        print(d["uncertainty_lens_line"])
    return EXIT_OK


def _check_frames(cal, path, args):
    """``check`` of a video: (``"NAME frame N"``, CheckResult or ValueError, the frame) for at most
    ``--frames`` of the frames where the grid is found, evenly spaced among about 150 searched; a
    ``ValueError`` where it is found in none."""
    import numpy as np

    from .calibrate import check_detection
    from .video_views import frames_at, search_frames

    # the detections only (a long 4K clip's frames would not fit in memory); the report's frames decoded again
    found = [(n, det) for n, _, det in search_frames(path, args.target, args.grid) if det is not None]
    if not found:
        raise ValueError(f"{path}: the grid ({args.target}) was found in none of the frames searched")
    keep = np.unique(np.linspace(0, len(found) - 1, min(args.frames, len(found))).round().astype(int))
    frames = frames_at(path, [found[k][0] for k in keep]) if args.report else {}
    for k in keep:
        n, det = found[k]
        grey = frames.get(n)
        name = f"{path} frame {n}"
        try:
            yield name, check_detection(cal, det, name, args.planes, args.tolerance), grey
        except ValueError as exc:
            yield name, exc, None


def _check_picture(res, folder, image=None) -> str:
    """``NAME.check.png`` in ``folder``: the photo (``image``, else read from ``res.path``) with
    its residuals under the calibration."""
    from ._io import atomic_imwrite
    from .calibrate import read_image
    from .pictures import as_8bit, residual_picture

    img8 = as_8bit(read_image(res.path) if image is None else image)
    pl = res.placement
    pic = residual_picture(img8, res.detection.points, pl.residuals, res.detection.spacing,
                           f"rms {pl.rms:.3f} px, max {pl.max:.3f} px: "
                           + ("within" if res.within else "OUT OF") + f" tolerance {res.tolerance:g} px")
    stem = os.path.basename(res.path)
    stem = stem.replace(" ", "_") if image is not None else os.path.splitext(stem)[0]  # "clip.mp4_frame_12"
    path = os.path.join(folder, stem + ".check.png")
    atomic_imwrite(path, pic)
    return path


def _cmd_check(args) -> int:
    import json

    from .calibrate import _check_focal, check_image
    from .calibration import Calibration

    cal = Calibration.load(args.calibration)
    if not (args.tolerance > 0):
        raise ValueError(f"--tolerance must be a positive number of px, got {args.tolerance}")
    try:
        _check_focal(cal, args.planes)  # before any photo is read
    except ValueError as exc:
        raise ValueError(f"{args.calibration}: {exc}") from None
    if args.frames < 1:
        raise ValueError(f"--frames must be at least 1, got {args.frames}")
    if args.report:
        _folder_arg(args.report)
        os.makedirs(args.report, exist_ok=True)
    from .video_views import is_video

    def checked():
        """(name, CheckResult or ValueError, the image for the report or None) of each photo, and of
        each checked frame of each video."""
        for path in args.images:
            if not is_video(path):
                try:
                    yield path, check_image(cal, path, args.target, args.grid, args.planes, args.tolerance), None
                except ValueError as exc:
                    yield path, exc, None
                continue
            try:
                yield from _check_frames(cal, path, args)
            except ValueError as exc:
                yield path, exc, None

    args.images = _photos_of(args.images, args.report)
    rows, bad = [], 0
    for path, res, frame in checked():
        if isinstance(res, ValueError):  # this photo: reported, the others go on
            print(f"compcal: error: {res}", file=sys.stderr)
            rows.append({"image": path, "error": str(res)})
            bad += 1
            continue
        pl = res.placement
        rows.append({"image": path, "points": len(res.detection.points), "rms": pl.rms, "max": pl.max,
                     "within": res.within})
        if args.report:
            rows[-1]["picture"] = _check_picture(res, args.report, frame)
        bad += not res.within
        if not args.json:
            verdict = (f"within the tolerance ({args.tolerance:g} px)" if res.within else
                       f"OUT OF TOLERANCE (rms > {args.tolerance:g} px): the camera, its lens "
                       + {"same": "or the plane", "each": "or its focus", "rigid": "or its focus or zoom"}[args.planes]
                       + " has changed since the calibration, or the target is another")
            print(f"{path}: {len(res.detection.points)} points, rms {pl.rms:.4f} px, max {pl.max:.4f} px under "
                  f"{args.calibration}: {verdict}")
    if args.json:
        print(json.dumps({"calibration": args.calibration, "tolerance": args.tolerance, "planes": args.planes,
                          "images": rows}, indent=2))
    return EXIT_PARTIAL if bad else EXIT_OK


def _cmd_diff(args) -> int:
    import json

    import numpy as np

    from .calibration import Calibration
    from .compare import compare_calibrations

    if args.tolerance is not None and not (args.tolerance > 0):
        raise ValueError(f"--tolerance must be a positive number of px, got {args.tolerance}")
    if args.image and not args.picture:
        raise ValueError("--image is the background of --picture; give --picture OUT.png too")
    if args.picture:
        _file_arg(args.picture, "picture")
        _new_file(args.picture, args.overwrite)
        if not args.picture.lower().endswith((".png", ".jpg", ".jpeg", ".tif", ".tiff")):
            raise ValueError(f"{args.picture}: --picture must end in .png, .jpg or .tif")
    a, b = Calibration.load(args.a), Calibration.load(args.b)
    try:
        d = compare_calibrations(a, b, args.what, args.fit, args.samples)
    except ValueError as exc:
        raise ValueError(f"{args.a} against {args.b}: {exc}") from None
    within = args.tolerance is None or d.max <= args.tolerance
    if args.picture:
        from ._io import atomic_imwrite
        from .pictures import as_8bit, heat_picture

        if args.image:
            from .calibrate import read_image
            from .correct import correct

            photo = read_image(args.image)
            if photo.shape[1::-1] != tuple(a.size):
                raise ValueError(f"{args.image}: {photo.shape[1]}x{photo.shape[0]} px, but {args.a} is for "
                                 f"{a.size[0]}x{a.size[1]} photos")
            photo = as_8bit(photo)
            background = correct(photo, a.lens_only() if args.what == "lens" else a, device=args.device)
        else:
            background = np.full(a.size[::-1], 96, np.uint8)
        what = "lens-only corrections" if args.what == "lens" else "corrections"
        atomic_imwrite(args.picture, heat_picture(
            background, d.distance, title=f"difference of the {what} (px): median {d.median:.3g}, max {d.max:.3g}"))
    if args.json:
        print(json.dumps({"a": args.a, "b": args.b, **d.to_dict(), "tolerance": args.tolerance, "within": within},
                         indent=2))
    else:
        print(f"{args.b} against {args.a}: {d.summary()}")
        if args.tolerance is not None:
            print(f"within the tolerance ({args.tolerance:g} px)" if within else
                  f"OUT OF TOLERANCE: the corrections differ by up to {d.max:.3g} px (> {args.tolerance:g} px)")
        if args.picture:
            print(f"picture: {args.picture}")
    return EXIT_OK if within else EXIT_PARTIAL


def _cmd_measure(args) -> int:
    import json

    import numpy as np

    from .calibration import Calibration

    cal = Calibration.load(args.calibration)
    pts = list(args.points)
    if args.file:
        try:
            rows = np.loadtxt(args.file, delimiter=None if not args.file.endswith(".csv") else ",", ndmin=2)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{args.file}: not a file of X Y rows ({exc})") from None
        if rows.shape[1] != 2 or not np.all(np.isfinite(rows)):
            raise ValueError(f"{args.file}: needs two finite columns (X, Y photo pixels), got {rows.shape[1]}")
        pts += [tuple(r) for r in rows]
    if not pts:
        raise ValueError("no points: give X,Y arguments or --file")
    photo = np.array(pts, dtype=np.float64)
    try:
        # pixels of an image corrected with --mode same --what all are the ideal frame's own
        plane = cal.ideal_to_plane(photo) if args.corrected else cal.to_plane(photo)
    except ValueError as exc:
        raise ValueError(f"{args.calibration}: {exc}") from None
    steps = np.hypot(*np.diff(plane, axis=0).T)
    u = cal.unit
    if args.json:
        print(json.dumps({"calibration": args.calibration, "unit": u,
                          "points": [{"corrected" if args.corrected else "photo": list(p), "plane": list(q)}
                                     for p, q in zip(photo.tolist(), plane.tolist())],
                          "distances": steps.tolist()}, indent=2))
        return EXIT_OK
    for k, (p, q) in enumerate(zip(photo, plane)):
        step = f"   {steps[k - 1]:.4g} {u} from the one before" if k else ""
        print(f"({p[0]:.2f}, {p[1]:.2f}) px -> ({q[0]:.4f}, {q[1]:.4f}) {u}{step}")
    if len(plane) > 2:
        print(f"path length {steps.sum():.4g} {u}")
    return EXIT_OK


def _cmd_demo(args) -> int:
    from .demo import run_demo

    _folder_arg(args.out)
    run_demo(args.out, device=args.device, frames=args.frames)
    return EXIT_OK


def _add_correction_options(p):
    """Options shared by ``correct`` and ``video``."""
    p.add_argument("-c", "--calibration", required=True, metavar="CALIB.json")
    p.add_argument("--device", default=None,
                   help="Warp device (cuda, cuda:1, cpu), a list (cuda:0,cuda:1) or 'all' to deal batches over "
                        "several GPUs (default: CUDA if present, else cpu)")
    p.add_argument("--interp", choices=["bilinear", "bicubic"], default="bilinear")
    p.add_argument("--border", choices=["constant", "replicate", "reflect"], default="constant")
    p.add_argument("--what", choices=["all", "lens"], default="all",
                   help="all: the full rectification; lens: remove only the radial part")
    p.add_argument("--quiet", action="store_true", help="no progress display")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    ap = _Parser(prog="compcal", description="Compound (perspective + radial) distortion calibration and correction.")
    ap.add_argument("--version", action="version", version=f"compcal-gpu {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    p = sub.add_parser("paper", help="reproduce the paper's synthetic experiment (Tables 1-2, Figs. 5-10)",
                       description="Reproduce Han & Kim 2001's synthetic experiment: staged fit, Tables 1 and 2 "
                                   "beside the printed values, the traditional radial-only comparison, Figs. 5-10.")
    p.add_argument("--out", metavar="DIR", help="write Figs. 5-10 as PNG files into DIR")
    p.set_defaults(func=_cmd_paper)

    c = sub.add_parser("calibrate", help="detect a grid target in a photo and fit the distortion",
                       description="Detect a line grid, chessboard or dot grid in IMAGE, fit the model and write "
                                   "the calibration file. Several IMAGEs: photos of one grid moved about on the "
                                   "plane a fixed camera looks at, fitted together (the first photo's grid sets "
                                   "the ideal frame). A folder: its photos in name order. One video IMAGE: its frames, "
                                   "as several photos (--frames). "
                                   "Exit 2 with a one-line reason when no grid is found.")
    c.add_argument("image", nargs="+", metavar="IMAGE")
    c.add_argument("--target", choices=["lines", "chessboard", "dots", "auto"], default="lines",
                   help="the target photographed (default lines, the paper's); auto: each is tried and the one "
                        "that fits most points within 0.5 px rms is kept")
    c.add_argument("--grid", type=_grid_arg,
                   help="chessboard: inner corners COLSxROWS (optional: OpenCV's detector for a whole board of "
                        "that count; without it, or where that finds none, compcal's own, which takes any count and "
                        "boards running off the photo); dots COLSxROWS (optional: lets cv2.findCirclesGrid label a "
                        "whole symmetric grid)")
    c.add_argument("--spacing", type=float, help="ideal grid spacing in px (default: the photo's, near its centre)")
    c.add_argument("--frames", type=int, default=20, metavar="N",
                   help="a video IMAGE (.mp4, .mov, .mkv, ...): fit at most N of its frames (default 20), picked "
                        "for where the grid lies and how it is turned among about 150 searched")
    c.add_argument("--quiet", action="store_true", help="a video: no progress display")
    c.add_argument("--focal", type=float, metavar="PX",
                   help="--planes rigid: the camera's focal length in px where known (the lens's focal length over "
                        "the sensor's pixel pitch), held fixed: for photos whose tilts do not determine it")
    c.add_argument("--pitch", type=_pitch_arg, metavar="LENGTH",
                   help="the grid's spacing on the plane, e.g. 5mm (units: um, mm, cm, m, in): the file then "
                        "measures the plane (compcal measure, info's scale)")
    c.add_argument("--model", choices=FIT_MODELS + ["auto"], default="projective",
                   help="projective (default), projective+k2 (adds the r^4 lens term), projective+k2+k3 (and "
                        "r^6), a +p ending (and the tangential terms p1, p2: OpenCV's five-coefficient lens with "
                        "projective+k2+k3+p), paper, radial, radial+k2, radial+k2+k3, or auto (projective+k2 where "
                        "its k2 is significant, else projective)")
    c.add_argument("--planes", choices=["same", "each", "rigid"], default="same",
                   help="several IMAGEs: same (default): the grid moved about one plane (a fixed camera's "
                        "conveyor or table; the whole correction shared); each: the grid held at other tilts "
                        "(only the lens part shared: correct other scenes with --what lens); rigid: as each, "
                        "every photo's plane seen by one pinhole camera (a pose each, one focal length: "
                        "OpenCV's calibrateCamera model, which pins the lens's centre down better)")
    c.add_argument("-o", "--output", required=True, metavar="CALIB.json")
    c.add_argument("--overwrite", action="store_true", help="replace an existing CALIB.json")
    c.add_argument("--report", metavar="DIR", help="write detected points, residuals, corrected preview, summary")
    c.add_argument("--device", default=None, help="Warp device for the preview (default: CUDA if present, else cpu)")
    c.set_defaults(func=_cmd_calibrate)

    y = sub.add_parser("synth", help="render a synthetic grid photo and its truth",
                       description="Render a line grid, chessboard or dot grid through a model (supersampled), "
                                   "with optional blur, noise, uneven light, JPEG and crop; writes the image and "
                                   "a truth JSON (the model and every lattice point's true position).")
    y.add_argument("output", metavar="OUT.png")
    y.add_argument("--target", choices=["lines", "chessboard", "dots"], default="lines")
    y.add_argument("--size", type=_size_arg, default=(1280, 960))
    y.add_argument("--spacing", type=float, default=40.0)
    y.add_argument("--line-width", type=float, default=3.0)
    y.add_argument("--cells", type=int, default=8, help="half-extent of chessboards and dot grids, in cells (0: running off "
                   "every edge of the photo, as line grids do)")
    y.add_argument("--at", metavar="X,Y", help="ideal position of the grid's lattice index (0, 0) (default: the image "
                   "centre): with --cells, photos of one small grid moved about the plane, for calibrate with several "
                   "photos")
    y.add_argument("--model", choices=FIT_MODELS, default="projective")
    y.add_argument("--tilt", metavar="RX,RY[,RZ]", help="the grid's plane turned by these angles (degrees) in front "
                   "of a pinhole camera (photos for calibrate --planes rigid; replaces the distortion's planar part; "
                   "write --tilt=-20,0 where the first angle is negative)")
    y.add_argument("--focal", type=float, help="that camera's focal length in px (default: the image width)")
    y.add_argument("--distortion", choices=["preset", "random", "none"], default="preset")
    y.add_argument("--seed", type=int, default=0)
    y.add_argument("--blur", type=float, default=0.0)
    y.add_argument("--noise", type=float, default=0.0)
    y.add_argument("--light", type=float, default=0.0)
    y.add_argument("--jpeg", type=int, default=0)
    y.add_argument("--crop", help="x,y,width,height")
    y.add_argument("--supersample", type=int, default=4)
    y.add_argument("--truth", metavar="TRUTH.json", help="default: OUT.truth.json")
    y.add_argument("--overwrite", action="store_true", help="replace existing OUT.png and TRUTH.json")
    y.set_defaults(func=_cmd_synth)
    k = sub.add_parser("correct", help="correct image files and folders",
                       description="Correct image files and folders (recursive) into OUTDIR, mirroring the input "
                                   "tree, in each file's own format, bit depth, channels and metadata. Outputs are "
                                   "written under temporary names and renamed; a bad file is reported and the "
                                   "batch goes on (exit 1 at the end).")
    k.add_argument("inputs", nargs="+", metavar="INPUT")
    k.add_argument("-o", "--output", required=True, metavar="OUTDIR")
    _add_correction_options(k)
    k.add_argument("--fill", type=float, default=0.0, help="constant border value (code values)")
    k.add_argument("--mode", choices=["same", "full", "crop"], default="same",
                   help="output geometry: the input's size, the whole corrected field, or the largest valid rectangle")
    k.add_argument("--batch", type=int, default=8, help="images per GPU batch")
    k.add_argument("--jobs", type=int, default=0, help="decode and encode threads (default: all cores; 4 when every file takes the GPU JPEG path)")
    k.add_argument("--procs", type=int, default=0,
                   help="worker processes, each running the decode, GPU and encode threads on its share of the "
                        "files (default 0, auto: 4 where 5,000 or more JPEGs take the GPU JPEG path, whose work "
                        "one interpreter cannot keep up with; else 1)")
    g = k.add_mutually_exclusive_group()
    g.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    g.add_argument("--resume", action="store_true", help="skip outputs newer than their input and the calibration")
    k.add_argument("--dry-run", action="store_true", help="list what would be done, write nothing")
    k.add_argument("--inside-input", action="store_true", help="allow OUTDIR inside an input folder")
    k.add_argument("--quality", type=int, default=95, help="JPEG quality of JPEG outputs")
    k.add_argument("--png-level", type=int, default=1, choices=range(10), metavar="0..9",
                   help="zlib level of PNG outputs (lossless at every level): 1 writes about as fast as "
                        "cv2.imwrite with smaller files; 6 is libpng's default, 3-5x slower and 10-30 %% smaller "
                        "again; 9 smallest")
    k.add_argument("--no-metadata", action="store_true", help="do not copy EXIF, ICC and other metadata")
    k.add_argument("--no-sync", action="store_true",
                   help="do not flush each output to the disk before its rename (faster where the disk is "
                        "slower than the pipeline; a killed run still leaves no partial file, a power cut may)")
    k.add_argument("--codecs", choices=["auto", "gpu", "cpu"], default="auto",
                   help="JPEG to JPEG: decode and encode on the GPU with nvImageCodec (gpu; auto when it is "
                        "installed, the devices are CUDA and 2,000 or more JPEGs take it: its set-up, about 2 s, "
                        "costs more than it wins on fewer); TIFF to TIFF (uncompressed or LZW): with our own "
                        "Warp kernels (gpu; auto on CUDA devices); or with OpenImageIO on the host cores (cpu)")
    k.add_argument("--jpeg-encoder", choices=["auto", "nvimgcodec", "warp"], default="auto",
                   help="with GPU codecs, what encodes: compcal's own baseline JPEG encoder in Warp kernels (warp; "
                        "libjpeg's tables at --quality, a restart marker every 8 MCUs; auto on CUDA devices) or "
                        "nvImageCodec's encoder (nvimgcodec; auto on the CPU device)")
    k.add_argument("--host-encode", action="store_true",
                   help="with GPU codecs, let the host's cores encode part of each batch (default: every JPEG is "
                        "encoded on the GPU, which measured faster)")
    k.add_argument("--summary", metavar="FILE.json", help="write a JSON summary")
    k.set_defaults(func=_cmd_correct)

    v = sub.add_parser("video", help="correct a video file",
                       description="Correct the video stream of IN into OUT (container from OUT's extension). "
                                   "4:2:0 video is corrected as planes (no RGB round trip); time stamps, colour "
                                   "tags and rotation are kept; audio and subtitles are copied. A truncated or "
                                   "corrupt input ends with exit 1 and the frames done (none with --strict).")
    v.add_argument("input", metavar="IN")
    v.add_argument("-o", "--output", required=True, metavar="OUT")
    _add_correction_options(v)
    v.add_argument("--codec", help="encoder (default: the input codec's: libx264 for H.264, prores_ks for ProRes, "
                        "png for PNG-in-MOV, ...; H.264 where FFmpeg cannot encode it)")
    v.add_argument("--crf", type=float, help="constant-rate factor (x264, x265, vp9, svt-av1)")
    v.add_argument("--preset", help="encoder preset (x264, x265)")
    v.add_argument("--batch", type=int, default=8, help="frames per GPU batch")
    v.add_argument("--decoder", choices=["auto", "gpu", "cpu"], default="auto",
                   help="decode on the card's video decoder (NVDEC through FFmpeg's CUDA hwaccel: gpu) or with "
                        "FFmpeg's software decoder (cpu; auto, which measured faster in the whole pipeline)")
    v.add_argument("--strict", action="store_true", help="write no output when the input is truncated or corrupt")
    v.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    v.set_defaults(func=_cmd_video)

    h = sub.add_parser("check", help="check new photos of the grid against a calibration (has the camera moved?)",
                       description="Detect the grid in each IMAGE, place it under the fixed calibration and compare "
                                   "the residuals' rms with --tolerance: exit 0 when every photo is within it, 1 "
                                   "when one is not or could not be checked (each named).")
    h.add_argument("images", nargs="+", metavar="IMAGE")
    h.add_argument("-c", "--calibration", required=True, metavar="CALIB.json")
    h.add_argument("--target", choices=["lines", "chessboard", "dots", "auto"], default="lines")
    h.add_argument("--grid", type=_grid_arg, help="as for calibrate")
    h.add_argument("--planes", choices=["same", "each", "rigid"], default="same",
                   help="same (default): the grid lies on the calibration's plane (checks the whole correction); "
                        "each: anywhere, at any tilt (checks the lens part alone); rigid: anywhere, posed in front "
                        "of the calibration's pinhole camera (checks the lens part and the focal length; for a "
                        "--planes rigid calibration or an OpenCV import)")
    h.add_argument("--tolerance", type=float, default=0.5, metavar="PX",
                   help="largest rms residual (px) of a camera that has not changed (default 0.5; a fit of a "
                        "sharp target is 0.02-0.25)")
    h.add_argument("--json", action="store_true", help="print the results as one JSON object")
    h.add_argument("--report", metavar="DIR", help="write NAME.check.png for each photo: its residuals, magnified")
    h.add_argument("--frames", type=int, default=10, metavar="N",
                   help="a video IMAGE: check N of the frames where the grid is found (default 10), evenly spaced")
    h.set_defaults(func=_cmd_check)

    f = sub.add_parser("diff", help="how far apart two calibrations' corrections are, over the frame",
                       description="Compare calibration B's correction with A's: for each output pixel (a grid of "
                                   "--samples x --samples over A's frame), the distance between the photo positions "
                                   "the two sample, px; in units of the two fits' noise where both files carry "
                                   "their covariance (below about 3: they agree as well as their photos allow). "
                                   "Exit 0, or 1 when --tolerance is given and exceeded.")
    f.add_argument("a", metavar="A.json")
    f.add_argument("b", metavar="B.json")
    f.add_argument("--what", choices=["all", "lens"], default="all",
                   help="all (default): the full corrections; lens: the lens-only ones (--what lens), e.g. of "
                        "photos at other tilts")
    f.add_argument("--fit", choices=["none", "similarity", "homography"], default="none",
                   help="none (default): output pixel x of A against x of B; similarity: against B's pixel under "
                        "the turn, scale and shift of the frame that fits best (the grid placed elsewhere on the "
                        "plane: what is left is the cameras' difference, a moved camera's included); homography: "
                        "under the best homography (which also takes up any planar difference: the lenses' is left)")
    f.add_argument("--samples", type=int, default=64, help="grid samples a side (default 64)")
    f.add_argument("--tolerance", type=float, metavar="PX", help="exit 1 when the corrections differ by more")
    f.add_argument("--picture", metavar="OUT.png", help="write the difference as a heat map over the frame")
    f.add_argument("--image", metavar="PHOTO", help="with --picture: draw it over this photo, corrected by A")
    f.add_argument("--device", default=None, help="Warp device for --image's correction (default: CUDA if "
                   "present, else cpu)")
    f.add_argument("--json", action="store_true", help="print the results as one JSON object")
    f.add_argument("--overwrite", action="store_true", help="replace an existing --picture")
    f.set_defaults(func=_cmd_diff)

    q = sub.add_parser("measure", help="photo pixels to positions on the calibrated plane (mm, ...)",
                       description="Map photo pixels through a calibration that knows its grid's pitch (calibrate "
                                   "--pitch) to positions on the plane, in its unit, from the grid's point of index "
                                   "(0, 0) along its rows and columns, and the distances between consecutive points.")
    q.add_argument("points", nargs="*", type=_point_arg, metavar="X,Y")
    q.add_argument("-c", "--calibration", required=True, metavar="CALIB.json")
    q.add_argument("--file", metavar="POINTS.csv", help="more points, two columns X Y a row (commas in a .csv)")
    q.add_argument("--corrected", action="store_true", help="the points are pixels of an image corrected with the "
                   "calibration (compcal correct's default --mode same --what all), not of a photo")
    q.add_argument("--json", action="store_true", help="print the results as one JSON object")
    q.set_defaults(func=_cmd_measure)

    n = sub.add_parser("info", help="describe a calibration file",
                       description="Print a calibration's model, coefficients with their standard errors, fit, the "
                                   "output geometry of each --mode and --what, and the correction's uncertainty "
                                   "over the frame.")
    n.add_argument("calibration", metavar="CALIB.json")
    n.add_argument("--size", type=_size_arg, help="WIDTHxHEIGHT of the images to correct (default: the "
                   "calibration's)")
    n.add_argument("--json", action="store_true", help="print the same as one JSON object (for scripts: e.g. "
                   "refuse a calibration whose uncertainty max exceeds a limit)")
    n.set_defaults(func=_cmd_info)

    o = sub.add_parser("import-opencv", help="make a calibration from OpenCV's camera matrix and distortion",
                       description="Read a cv2.calibrateCamera result (camera matrix K and distortion k1, k2, p1, "
                                   "p2[, k3]) from an OpenCV FileStorage file (YAML, XML or JSON; keys "
                                   "camera_matrix / distortion_coefficients, cameraMatrix / distCoeffs, K / D, or "
                                   "a stereo file's M1 / D1; or mrcal's .cameramodel of an OpenCV lens model) and "
                                   "write the calibration that corrects like "
                                   "cv2.undistort, measured against OpenCV's own map over the frame; then "
                                   "correct, video and maps take it. Not for cv2.fisheye calibrations (another "
                                   "model).")
    o.add_argument("file", metavar="OPENCV.yml")
    o.add_argument("-o", "--output", required=True, metavar="CALIB.json")
    o.add_argument("--camera", type=int, choices=[1, 2], help="a stereo file's camera (M1/D1 or M2/D2)")
    o.add_argument("--size", type=_size_arg, help="WIDTHxHEIGHT of the photos (default: the file's image_width "
                   "and image_height)")
    o.add_argument("--alpha", type=float, help="the undistorted image's camera from "
                   "cv2.getOptimalNewCameraMatrix with this alpha (0: only valid pixels, 1: every source pixel); "
                   "default: the camera matrix itself, as cv2.undistort")
    o.add_argument("--tolerance", type=float, default=0.1,
                   help="largest distance from OpenCV's map allowed over the frame, px (default 0.1; non-square "
                        "pixels and skew are approximated)")
    o.add_argument("--overwrite", action="store_true", help="replace an existing CALIB.json")
    o.set_defaults(func=_cmd_import_opencv)

    x = sub.add_parser("export-opencv", help="write a calibration's lens part as OpenCV's camera matrix and "
                       "distortion", description="Write CALIB.json's lens part as OpenCV's camera (camera_matrix "
                       "with the principal point at the lens centre, distortion_coefficients k1, k2, p1, p2, k3, "
                       "image_width, image_height) in a FileStorage file (.yml, .xml or .json; .cameramodel: "
                       "mrcal's LENSMODEL_OPENCV5), for tools built "
                       "on OpenCV: cv2.undistort with it equals compcal correct --what lens. The planar part (a "
                       "perspective) has no counterpart there.")
    x.add_argument("calibration", metavar="CALIB.json")
    x.add_argument("-o", "--output", required=True, metavar="OPENCV.yml")
    x.add_argument("--focal", type=float, help="focal length in px (default: the calibration's, from --planes "
                   "rigid or an OpenCV import; else the frame's half diagonal, which the undistortion does not "
                   "depend on)")
    x.add_argument("--size", type=_size_arg, help="image_width x image_height to record (default: the "
                   "calibration's)")
    x.add_argument("--ros", action="store_true", help="write ROS's camera_info YAML (camera_calibration_parsers' "
                   "layout) instead of OpenCV's FileStorage YAML")
    x.add_argument("--overwrite", action="store_true", help="replace an existing file")
    x.set_defaults(func=_cmd_export_opencv)

    m = sub.add_parser("maps", help="export the correction as maps for other tools (STMap, OpenCV, FFmpeg)",
                       description="Write the correction of CALIB.json as maps for tools that take them, the "
                                   "format picked by OUT's extension: .exr a Nuke-style STMap (float EXR; R, G = "
                                   "the input UV, origin bottom-left; forward: undistorting, backward: "
                                   "redistorting), .npz OpenCV float maps (map_x, map_y for cv2.remap), .pgm "
                                   "FFmpeg remap maps (NAME_x.pgm and NAME_y.pgm, 16-bit, nearest pixel). "
                                   "Files are written under temporary names and renamed.")
    m.add_argument("-c", "--calibration", required=True, metavar="CALIB.json")
    m.add_argument("-o", "--output", required=True, metavar="OUT")
    m.add_argument("--direction", choices=["forward", "backward"], default="forward",
                   help="forward (default): output pixel -> input position, the correction; backward: input "
                        "pixel -> output position (STMap only)")
    m.add_argument("--size", type=_size_arg, help="WIDTHxHEIGHT of the images to correct (default: the "
                   "calibration's)")
    m.add_argument("--mode", choices=["same", "full", "crop"], default="same",
                   help="output geometry, as for correct")
    m.add_argument("--what", choices=["all", "lens"], default="all",
                   help="all: the full rectification; lens: remove only the radial part")
    m.add_argument("--overwrite", action="store_true", help="replace existing map files")
    m.add_argument("--quiet", action="store_true", help="no summary line")
    m.set_defaults(func=_cmd_maps)

    d = sub.add_parser("demo", help="the whole job on built-in data: render, calibrate, correct a photo and a clip",
                       description="Render a compound-distorted line-grid photo and a scene, calibrate from the grid, "
                                   "correct the scene and a short generated clip (on the GPU when present) and write "
                                   "before/after images and the calibration report into DIR.")
    d.add_argument("--out", default="out/demo", metavar="DIR")
    d.add_argument("--device", default=None, help="Warp device (default: CUDA if present, else cpu)")
    d.add_argument("--frames", type=int, default=36, help="frames of the generated clip (0: no clip)")
    d.set_defaults(func=_cmd_demo)
    return ap


class _Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, ``docker stop``, systemd), unwound like Ctrl-C so that temporary files go."""


def _on_sigterm(signum, frame):
    raise _Terminated()


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help(sys.stderr)
        return EXIT_USAGE
    import signal
    import threading

    from ._stderr import LibraryLines

    old = None
    if threading.current_thread() is threading.main_thread():
        old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        with LibraryLines():  # libpng's copies of the errors our one line reports: not printed
            try:
                return args.func(args)
            except BrokenPipeError:  # stdout closed early (``compcal info ... | head``): quietly, like cat
                try:
                    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
                except (OSError, ValueError):
                    pass
                return 128 + signal.SIGPIPE
            except (ValueError, OSError) as exc:
                print(f"compcal: error: {exc}", file=sys.stderr)
                return EXIT_USAGE
            except KeyboardInterrupt as exc:
                term = isinstance(exc, _Terminated)
                print(f"compcal: {'terminated' if term else 'interrupted'}", file=sys.stderr)
                return 128 + (signal.SIGTERM if term else signal.SIGINT)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The ``compcal`` command.

Exit codes: 0 success; 1 some inputs failed (the rest were processed); 2 usage or configuration
error. Expected bad input prints one line ``compcal: error: ...`` naming the file and the problem,
never a traceback.
"""
from __future__ import annotations

import argparse
import os
import sys

EXIT_OK, EXIT_PARTIAL, EXIT_USAGE = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors: one line, exit 2
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _cmd_paper(args) -> int:
    from .paper import format_tables, run_paper, write_figures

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


def _cmd_calibrate(args) -> int:
    from .calibrate import calibrate_image, write_report

    run = calibrate_image(args.image, args.target, args.grid, args.spacing, args.model)
    run.calibration.save(args.output)
    r, t3 = run.fit, run.table3
    print(f"{args.image}: {len(run.detection.points)} points, model {r.model.name}, rms {r.rms:.4f} px, "
          f"max {r.max:.4f} px -> {args.output}")
    print("Table 3: distorted mean {distorted_mean:.3f} / max {distorted_max:.3f} px; corrected mean "
          "{corrected_mean:.3f} / max {corrected_max:.3f} px; ratio {ratio_mean:.2f} % / {ratio_max:.2f} %".format(**t3))
    if args.report:
        from .calibrate import read_image

        paths = write_report(run, read_image(args.image), args.report, device=args.device)
        print(f"report: {', '.join(paths)}")
    return EXIT_OK


def _cmd_synth(args) -> int:
    import cv2
    import numpy as np

    from ._io import atomic_output, atomic_write_bytes
    from .calibration import Calibration
    from .models import MODELS
    from .render import RenderSpec, render

    w, h = args.size
    m = MODELS[args.model]
    if args.distortion == "none":
        params = m.identity(((w - 1) / 2, (h - 1) / 2))
    else:
        rng = np.random.default_rng(args.seed)
        r = 0.5 * np.hypot(w, h)
        scale = 1.0 if args.distortion == "random" else 0.0
        vals = {"k": (rng.uniform(-0.12, 0.12) if scale else -0.08) / r ** 2,
                "xc": w / 2 + rng.uniform(-20, 20) * scale, "yc": h / 2 + rng.uniform(-20, 20) * scale,
                "a1": rng.uniform(-0.05, 0.05) if scale else 0.02, "a2": rng.uniform(-0.05, 0.05) if scale else -0.03,
                "a3": rng.uniform(-10, 10) if scale else 8.0, "b1": rng.uniform(-0.05, 0.05) if scale else 0.02,
                "b2": rng.uniform(-0.05, 0.05) if scale else 0.01, "b3": rng.uniform(-10, 10) if scale else -6.0,
                "c1": rng.uniform(-1e-4, 1e-4) * 1280 / w if scale else 4e-5 * 1280 / w,
                "c2": rng.uniform(-1e-4, 1e-4) * 960 / h if scale else 3e-5 * 960 / h}
        params = m.pack({k: vals[k] for k in m.slots})
    cal = Calibration(m, params, (w, h))
    crop = tuple(int(v) for v in args.crop.split(",")) if args.crop else None
    spec = RenderSpec(args.target, (w, h), args.spacing, line_width=args.line_width, blur=args.blur,
                      noise=args.noise, light=args.light, jpeg=args.jpeg, crop=crop, seed=args.seed,
                      supersample=args.supersample,
                      extent=None if args.target == "lines" else (-args.cells, args.cells, -args.cells * 3 // 4,
                                                                   args.cells * 3 // 4))
    out = render(cal, spec)
    with atomic_output(args.output) as tmp:
        if not cv2.imwrite(tmp, out.image):
            raise OSError(f"{args.output}: could not write the image")
    truth = args.truth or os.path.splitext(args.output)[0] + ".truth.json"
    atomic_write_bytes(truth, out.truth_json().encode())
    print(f"wrote {args.output} ({out.image.shape[1]}x{out.image.shape[0]}, {int(out.visible.sum())} visible "
          f"points) and {truth}")
    return EXIT_OK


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
                                   "the calibration file. Exit 2 with a one-line reason when no grid is found.")
    c.add_argument("image")
    c.add_argument("--target", choices=["lines", "chessboard", "dots"], default="lines")
    c.add_argument("--grid", type=_grid_arg, help="inner corners COLSxROWS (chessboard)")
    c.add_argument("--spacing", type=float, help="ideal grid spacing in px (default: the photo's, near its centre)")
    c.add_argument("--model", choices=["projective", "paper", "radial"], default="projective")
    c.add_argument("-o", "--output", required=True, metavar="CALIB.json")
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
    y.add_argument("--cells", type=int, default=8, help="half-extent of chessboards and dot grids, in cells")
    y.add_argument("--model", choices=["projective", "paper", "radial"], default="projective")
    y.add_argument("--distortion", choices=["preset", "random", "none"], default="preset")
    y.add_argument("--seed", type=int, default=0)
    y.add_argument("--blur", type=float, default=0.0)
    y.add_argument("--noise", type=float, default=0.0)
    y.add_argument("--light", type=float, default=0.0)
    y.add_argument("--jpeg", type=int, default=0)
    y.add_argument("--crop", help="x,y,width,height")
    y.add_argument("--supersample", type=int, default=4)
    y.add_argument("--truth", metavar="TRUTH.json", help="default: OUT.truth.json")
    y.set_defaults(func=_cmd_synth)
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return args.func(args)
    except (ValueError, OSError) as exc:
        print(f"compcal: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("compcal: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The ``compcal`` command.

Exit codes: 0 success; 1 some inputs failed (the rest were processed); 2 usage or configuration
error. Expected bad input prints one line ``compcal: error: ...`` naming the file and the problem,
never a traceback.
"""
from __future__ import annotations

import argparse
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

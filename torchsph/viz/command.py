"""The command line of the pictures: ``torchsph plot|animate|report RUN [options]``."""

from __future__ import annotations

import argparse
import sys

from ..io.reader import RunFileError
from .movie import animate
from .plot import plot_frame
from .source import FIELDS, VizError
from .timeseries import report

__all__ = ["main"]


def _view_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("3D runs")
    g.add_argument(
        "--slice",
        dest="slice_at",
        type=float,
        default=None,
        metavar="POS",
        help="slice position along the normal axis (default: middle of the fluid)",
    )
    g.add_argument(
        "--thickness",
        type=float,
        default=None,
        help="keep particles with |x_n - POS| < THICKNESS (default: particle spacing)",
    )
    g.add_argument(
        "--normal",
        default=None,
        choices=("x", "y", "z"),
        help="axis normal to the picture (default y: a side view, z up)",
    )
    g.add_argument("--project", action="store_true", help="project all particles instead")


def _colour_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--field", default="speed", help="one of: " + ", ".join(FIELDS))
    p.add_argument("--vmin", type=float, default=None, help="colour range minimum")
    p.add_argument("--vmax", type=float, default=None, help="colour range maximum")


_SIZE_HELP = "figure size in inches (pixels = size * dpi; default: fit the domain)"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="torchsph", description="Quick-look pictures of a run.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="{plot,animate,report}")

    p = sub.add_parser("plot", help="picture of one frame (PNG)")
    p.add_argument("run", help="run file (.h5), its run folder or its .xdmf")
    _colour_args(p)
    sel = p.add_mutually_exclusive_group()
    sel.add_argument("--frame", type=int, default=None, help="frame index (negative: from end)")
    sel.add_argument("--t", type=float, default=None, help="simulated time [s] (nearest frame)")
    p.add_argument("--out", default=None, help="output PNG")
    p.add_argument("--dpi", type=int, default=150)
    p.add_argument("--size", type=float, nargs=2, default=None, metavar=("W", "H"), help=_SIZE_HELP)
    p.add_argument("--method", default="raster", choices=("raster", "scatter"))
    _view_args(p)

    a = sub.add_parser("animate", help="animation of all frames (GIF, or MP4 with ffmpeg)")
    a.add_argument("run", help="run file (.h5), its run folder or its .xdmf")
    _colour_args(a)
    a.add_argument("--out", default=None, help="output .gif or .mp4")
    a.add_argument("--fps", type=int, default=10)
    a.add_argument("--dpi", type=int, default=100)
    a.add_argument("--size", type=float, nargs=2, default=None, metavar=("W", "H"), help=_SIZE_HELP)
    a.add_argument("--no-progress", action="store_true", help="no progress bar")
    _view_args(a)

    r = sub.add_parser("report", help="time-series panels of the run (PNG)")
    r.add_argument("run", help="run file (.h5), its run folder or its .xdmf")
    r.add_argument("--out", default=None, help="output PNG")
    r.add_argument("--dpi", type=int, default=120)
    return ap


def _check_size(args) -> None:
    if args.dpi <= 0 or (args.size is not None and min(args.size) <= 0):
        raise VizError("--dpi and --size must be positive")


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``argv[0]`` is the subcommand (plot, animate or report)."""
    ap = _parser()
    try:
        args = ap.parse_args(sys.argv[1:] if argv is None else list(argv))
    except SystemExit as e:  # argparse already printed the message
        return int(e.code) if isinstance(e.code, int) else 2
    try:
        if args.command in ("plot", "animate"):
            _check_size(args)
            view = dict(
                field=args.field,
                out=args.out,
                dpi=args.dpi,
                size=None if args.size is None else tuple(args.size),
                slice_at=args.slice_at,
                thickness=args.thickness,
                project=args.project,
                normal=args.normal,
                vmin=args.vmin,
                vmax=args.vmax,
            )
        if args.command == "plot":
            out = plot_frame(args.run, frame=args.frame, t=args.t, method=args.method, **view)
        elif args.command == "animate":
            out = animate(args.run, fps=args.fps, progress=not args.no_progress, **view)
        else:
            out = report(args.run, out=args.out, dpi=args.dpi)
    except (VizError, RunFileError) as e:
        print(f"torchsph {args.command}: error: {e}", file=sys.stderr)
        return 1
    except (OSError, KeyError) as e:
        print(f"torchsph {args.command}: error: {args.run}: {e}", file=sys.stderr)
        return 1
    print(out)
    return 0

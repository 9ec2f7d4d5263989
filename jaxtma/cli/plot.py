"""``jaxtma plot TRACK.csv [--truth TRUTH.csv] -o TRACK.png``: the picture of a track.

Thin layer over :func:`jaxtma.plots.track_figure`: reads the track CSV written by ``jaxtma
track`` (and optionally a truth file, format in the README, ``jaxtma.io.read_truth``), draws the
paths, course/speed/elevation with their 3-sigma bands, the detector and, with a truth file,
the errors against the acceptance bounds, and writes the figure (format by extension: PNG,
SVG, PDF). Bad input: a message naming the file and row or column, exit code 2, nothing written.
"""

from __future__ import annotations

import argparse
import sys

from jaxtma.cli import options


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``jaxtma plot`` to ``parser``.

    Args:
        parser: the ``plot`` subcommand's parser, changed in place.
    """
    parser.add_argument("track", metavar="TRACK.csv", help="track CSV written by jaxtma track")
    parser.add_argument(
        "-o",
        "--output",
        metavar="TRACK.png",
        required=True,
        help="figure to write (PNG, SVG or PDF by extension); an existing file is replaced",
    )
    parser.add_argument(
        "--truth",
        metavar="TRUTH.csv",
        help="true state per time (columns time_s, vx_mps, vy_mps, vz_mps, rx_m, ry_m, rz_m): "
        "adds the truth and the errors against the acceptance bounds",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        metavar="C",
        help="detector threshold drawn on the window statistic (default: the default full "
        "detector's, chi2(15) 99 %% = 30.58, unless the gate is soft or --no-threshold)",
    )
    parser.add_argument(
        "--no-threshold", action="store_true", help="draw no threshold (e.g. for an IMM track)"
    )
    parser.add_argument("--title", default="", help="figure title")


def main(args) -> int:
    """Run ``jaxtma plot`` on the parsed ``args``; returns the exit code (0, or 2: bad input).

    Args:
        args: the namespace parsed by the options of :func:`configure` and
            :func:`jaxtma.cli.options.add_runtime_arguments`.
    """
    from jaxtma import detect, io, plots

    try:
        io.check_output_path(
            args.output, inputs=[args.track, args.truth or args.track], flag="--output"
        )
        track = io.read_track(args.track)
        truth = io.read_truth(args.truth) if args.truth else None
        threshold, label = args.threshold, None
        gate = track["maneuver"]
        soft = bool(((gate > 0) & (gate < 1)).any())
        if threshold is None and not args.no_threshold and not soft:
            threshold = detect.default_threshold()
            label = f"default threshold {threshold:.4g} (chi2(15) 99 %; set --threshold)"
        if threshold is not None and not threshold > 0:
            raise ValueError(f"--threshold: {threshold!r} must be > 0")
        plots.track_figure(
            track,
            truth,
            threshold=None if args.no_threshold else threshold,
            threshold_label=label,
            title=args.title,
            path=args.output,
        )
    except (ValueError, OSError) as err:
        print(f"jaxtma plot: error: {err}", file=sys.stderr)
        return options.EXIT_BAD_INPUT
    print(f"wrote {args.output}")
    return 0

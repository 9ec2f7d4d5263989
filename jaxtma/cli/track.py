"""``jaxtma track LOG.csv -o OUT.csv``: run a filter over a recorded sonar log.

Thin layer: parse the options, check the output path, choose the filter
(:func:`jaxtma.cli.options.filter_from_args`), run the library's pipeline
(:func:`jaxtma.io.tracks.track_log`: read, validate, filter and write), print its result.

* Filter settings: the filter's defaults (``--filter``, default ukf), then ``--params FILE`` or
  ``--preset NAME`` (format in ``jaxtma.io``), then the flags, which override the file.
* The log streams (``io.track_log``): it is read, validated and filtered in chunks of
  :data:`CHUNK_ROWS` rows (one compiled chunk function, the scan carry carried across, equal
  bit for bit to one pass over the whole log), and the track is written as it goes to a
  temporary file beside the output, renamed over it only at the end. Memory does not grow
  with the log's length.
* Bad input (log, parameter file, flag values, output path) is reported on stderr with the row,
  column or field, the exit code is 2, and nothing is written: a bad row anywhere in the log, or
  too few rows, removes the temporary file. If the filter's estimates go non-finite (which the
  log limits of ``jaxtma.io`` are there to prevent), the exit code is 3, the first non-finite
  row is named, and nothing is written either.
* The output path: an existing file is replaced (atomically; a symlink's target is replaced
  and the link kept); an output that is the input log (also through a link), a folder, a
  FIFO, a device or a path ending in ``/`` is refused (``io.check_output_path``).
* The log is recentred on its first row (in float64) before the cast to the computation dtype
  (the filter only sees differences), so ``--dtype float32`` keeps its precision on epoch times
  and large navigation coordinates. The output keeps the log's own times, as read (float64).
* ``--dtype float64`` (default) enables JAX's x64 mode for this process.
* ``--plot TRACK.png`` also draws the track (:func:`jaxtma.plots.track_figure`, the figure of
  ``jaxtma plot``), with the filter's own threshold, once the CSV is written.
"""

from __future__ import annotations

import argparse
import sys
import time as _time

from jaxtma.cli import header, options

EXIT_BAD_INPUT = options.EXIT_BAD_INPUT
#: Exit code when the filter's output is not finite (nothing is written).
EXIT_NONFINITE = 3
#: Rows per chunk (the compiled length of the filter's chunk function).
CHUNK_ROWS = 4096


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``jaxtma track`` to ``parser``.

    Args:
        parser: the ``track`` subcommand's parser, changed in place.
    """
    parser.add_argument("log", metavar="LOG.csv", help="recorded log (see README, Recorded logs)")
    parser.add_argument(
        "-o",
        "--output",
        metavar="OUT.csv",
        required=True,
        help="per-sample track CSV to write; an existing file is replaced (atomically, only "
        "once the whole log has been filtered); the input log itself, folders, FIFOs and "
        "devices are refused",
    )
    parser.add_argument(
        "--elevation-from-horizontal",
        action="store_true",
        help="elevation column is from the horizontal in [-90, 90], positive "
        "below the horizon (deeper); default: paper convention, from the "
        "vertical in [0, 180]",
    )
    parser.add_argument(
        "--plot",
        metavar="TRACK.png",
        help="also draw the track (paths, course/speed/elevation with 3-sigma bands, detector) "
        "into this figure (PNG/SVG/PDF by extension); see also jaxtma plot",
    )
    options.add_filter_arguments(parser)
    options.add_dtype_argument(
        parser, help="computation dtype (float64; float32 accepts a narrower range of logs)"
    )


def _fail(message: str, code: int = EXIT_BAD_INPUT) -> int:
    print(f"jaxtma track: error: {message}", file=sys.stderr)
    return code


def main(args) -> int:
    """Run ``jaxtma track`` on the parsed ``args``; returns the exit code (0, 2 or 3).

    Args:
        args: the namespace parsed by the options of :func:`configure` and
            :func:`jaxtma.cli.options.add_runtime_arguments`.

    Returns:
        0 on success, 2 (:data:`EXIT_BAD_INPUT`) on bad input, 3 (:data:`EXIT_NONFINITE`)
        when the filter's estimate is not finite; nothing is written on 2 or 3.
    """
    dtype = options.dtype_from_args(args)

    from jaxtma import io

    try:
        io.check_output_path(args.output, inputs=[args.log], flag="--output")
        if args.plot is not None:
            io.check_output_path(args.plot, inputs=[args.log, args.output], flag="--plot")
        filt, params = options.filter_from_args(args, dtype)
    except (ValueError, OSError) as err:
        return _fail(str(err))

    print(
        header.header_line(
            "track", filt, source=header.params_source(args), family=None, dtype=args.dtype
        ),
        file=sys.stderr,
    )
    print(f"filtering {args.log} ...", file=sys.stderr)
    start = _time.perf_counter()
    try:
        result = io.track_log(
            args.log,
            args.output,
            filt,
            params,
            dtype=dtype,
            elevation_from_horizontal=args.elevation_from_horizontal,
            chunk_rows=CHUNK_ROWS,
            flag="--output",
        )
    except (ValueError, OSError) as err:  # io.LogError is a ValueError
        return _fail(str(err))
    if not result.written:
        return _fail(
            f"{args.log}: row {result.nonfinite_row} (line {result.nonfinite_line}): the "
            "filter's estimate is not finite there (NaN or infinite); nothing written. The log "
            "passed the checks of jaxtma.io; "
            f"{'try --dtype float64, or ' if args.dtype == 'float32' else ''}check the "
            "settings and the rows around it",
            EXIT_NONFINITE,
        )
    elapsed = _time.perf_counter() - start

    final = result.final
    print(f"wrote {args.output}: {result.rows} rows in {elapsed:.2f} s")
    print(
        f"  fused {result.fused}, missing {result.missing}, manoeuvre flag on "
        f"{result.maneuver_on}, initialised at row {result.first_initialised_row}"
        + (f", covariance repairs {result.repairs}" if result.repairs else "")
    )
    print(
        f"  final (t = {final['time_s']!r} s): course {final['course_deg']:.2f} deg, "
        f"speed {final['speed_mps']:.3f} m/s, elevation {final['elevation_deg']:.2f} deg, "
        f"range {final['range_m']:.1f} m, bearing {final['bearing_deg']:.2f} deg"
    )
    if args.plot is not None:
        from jaxtma import plots

        threshold = getattr(params, "threshold", None)
        try:
            plots.track_figure(
                args.output,
                threshold=None if threshold is None else float(threshold),
                title=f"{args.log}: {filt.kind.upper()}, settings {header.params_source(args)}",
                path=args.plot,
            )
        except (ValueError, OSError) as err:
            return _fail(str(err))
        print(f"wrote {args.plot}")
    return 0

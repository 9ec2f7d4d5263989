"""``jaxtma track LOG.csv -o OUT.csv``: run a filter over a recorded sonar log.

Thin layer: parse, validate (``jaxtma.io``), run the filter (``filters.drivers.stream_filter``),
write, print.

* Filter settings: the filter's defaults (``--filter``, default ukf), then ``--params FILE`` or
  ``--preset NAME`` (format in ``jaxtma.io``), then the flags, which override the file.
* The log streams: it is read, validated and filtered in chunks of :data:`CHUNK_ROWS` rows (one
  compiled chunk function, the scan carry carried across, equal bit for bit to one pass over
  the whole log), and the track is written as it goes to a temporary file beside the output,
  renamed over it only at the end. Memory does not grow with the log's length.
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
"""

from __future__ import annotations

import argparse
import math
import sys
import time as _time
from typing import cast

import numpy as np

from jaxtma.cli import options

EXIT_BAD_INPUT = options.EXIT_BAD_INPUT
#: Exit code when the filter's output is not finite (nothing is written).
EXIT_NONFINITE = 3
#: Rows per chunk (the compiled length of the filter's chunk function).
CHUNK_ROWS = 4096


def configure(parser: argparse.ArgumentParser) -> None:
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
    options.add_filter_arguments(parser)
    options.add_dtype_argument(
        parser, help="computation dtype (float64; float32 accepts a narrower range of logs)"
    )


def _fail(message: str, code: int = EXIT_BAD_INPUT) -> int:
    print(f"jaxtma track: error: {message}", file=sys.stderr)
    return code


def _deg(x) -> float:
    return math.degrees(float(x))


class _NonFinite(Exception):
    """The filter's output went non-finite at a row (raised to abandon the output file)."""


class _Totals:
    """What the summary lines report, accumulated over the chunks."""

    def __init__(self):
        self.rows = self.fused = self.missing = self.gate_on = self.repairs = 0
        self.first_init = None
        self.last_time = math.nan
        self.last_x = None
        self.nonfinite = None  # (row, line) of the first non-finite output

    def add(self, chunk, est, info, table):
        from jaxtma import io

        fused = np.asarray(info.fused)
        init = np.asarray(info.initialised)
        self.rows += len(chunk.time)
        self.fused += int(fused.sum())
        self.missing += int((~np.all(np.isfinite(chunk.z), axis=1)).sum())
        self.gate_on += int((np.asarray(info.gate) > 0.5).sum())
        self.repairs += int(np.asarray(info.repaired).sum())
        if self.first_init is None and init.any():
            self.first_init = chunk.first_row + int(np.argmax(init))
        self.last_time = float(chunk.time[-1])
        self.last_x = np.asarray(est.x[-1], dtype=np.float64)
        # Every cell that should hold a number: estimates and variances once initialised, NIS
        # where fused, window statistic and gate everywhere.
        cols = {c: i for i, c in enumerate(io.TRACK_COLUMNS)}
        est_cols = [cols[c] for c in io.TRACK_COLUMNS[1:12]] + [
            cols[c] for c in io.TRACK_COLUMNS if c.startswith("var_")
        ]
        ok = np.where(init, np.all(np.isfinite(table[:, est_cols]), axis=1), True)
        ok &= np.where(fused, np.isfinite(table[:, cols["nis"]]), True)
        ok &= np.isfinite(table[:, cols["window_statistic"]]) & np.isfinite(
            table[:, cols["maneuver"]]
        )
        if not ok.all():
            i = int(np.argmax(~ok))
            self.nonfinite = (chunk.first_row + i, int(chunk.line[i]))


def main(args) -> int:
    dtype = options.dtype_from_args(args)
    import jax
    import jax.numpy as jnp

    from jaxtma import geometry, io
    from jaxtma.filters import drivers
    from jaxtma.scenario import Measurements

    try:
        io.check_output_path(args.output, inputs=[args.log], flag="--output")
        filt, params = options.filter_from_args(args, dtype)
    except (ValueError, OSError) as err:
        return _fail(str(err))

    print(f"filtering {args.log} ({args.dtype}, {filt!r}) ...", file=sys.stderr)
    start = _time.perf_counter()
    totals = _Totals()
    origin = None

    def measurements(reader, held):
        nonlocal origin
        for chunk in reader:
            if totals.nonfinite is not None:
                continue  # validate the rest of the log (a bad row is exit 2), filter no more
            if origin is None:
                origin = (chunk.time[0], chunk.observer_position[0].copy())
            held.append(chunk)
            yield Measurements(
                time=jnp.asarray(chunk.time - origin[0], dtype=dtype),
                z=jnp.asarray(chunk.z, dtype=dtype),
                observer_position=jnp.asarray(chunk.observer_position - origin[1], dtype=dtype),
            )

    try:
        with io.atomic_writer(args.output, inputs=[args.log], flag="--output") as fh:
            fh.write(",".join(io.TRACK_COLUMNS) + "\n")
            reader = io.iter_log(
                args.log,
                elevation_from_horizontal=args.elevation_from_horizontal,
                dtype=dtype,
                chunk_rows=CHUNK_ROWS,
            )
            held: list[io.LogChunk] = []
            chunks = measurements(reader, held)
            for est, info in drivers.stream_filter(filt, params, chunks, chunk_length=CHUNK_ROWS):
                chunk = held.pop(0)
                # The file's numpy values: track_table only reads them (np.asarray).
                meas = Measurements(
                    cast(jax.Array, chunk.time),
                    cast(jax.Array, chunk.z),
                    cast(jax.Array, chunk.observer_position),
                )
                table = io.track_table(meas, est, info)
                totals.add(chunk, est, info, table)
                if totals.nonfinite is not None:
                    continue
                fh.write(io.format_track_rows(chunk.time, table, dtype))
            if totals.nonfinite is not None:
                raise _NonFinite()
    except io.LogError as err:
        return _fail(str(err))
    except _NonFinite:
        row, line = totals.nonfinite
        return _fail(
            f"{args.log}: row {row} (line {line}): the filter's estimate is not finite there "
            f"(NaN or infinite); nothing written. The log passed the checks of jaxtma.io; "
            f"{'try --dtype float64, or ' if args.dtype == 'float32' else ''}check the "
            "settings and the rows around it",
            EXIT_NONFINITE,
        )
    except (ValueError, OSError) as err:
        return _fail(str(err))
    elapsed = _time.perf_counter() - start

    print(f"wrote {args.output}: {totals.rows} rows in {elapsed:.2f} s")
    print(
        f"  fused {totals.fused}, missing {totals.missing}, manoeuvre flag on {totals.gate_on}, "
        f"initialised at row {totals.first_init}"
        + (f", covariance repairs {totals.repairs}" if totals.repairs else "")
    )
    x = totals.last_x
    v, r = x[:3], x[3:]
    course = _deg(geometry.wrap_to_2pi(geometry.course(v))) % 360.0
    speed = float(np.linalg.norm(v))
    rng, brg, elev = geometry.cartesian_to_polar(r)
    print(
        f"  final (t = {totals.last_time!r} s): course {course:.2f} deg, "
        f"speed {speed:.3f} m/s, elevation {_deg(elev):.2f} deg, range {float(rng):.1f} m, "
        f"bearing {_deg(geometry.wrap_to_2pi(brg)) % 360.0:.2f} deg"
    )
    return 0

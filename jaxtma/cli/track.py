"""``jaxtma track LOG.csv -o OUT.csv``: run a filter over a recorded sonar log.

Thin layer: parse, validate (``jaxtma.io``), call the filter's ``run`` (jit), write, print.

* Filter settings: the filter's defaults (``--filter``, default ukf), then ``--params FILE`` or
  ``--preset NAME`` (format in ``jaxtma.io``), then the flags, which override the file.
* Bad input (log, parameter file or flag values) is reported on stderr with the row, column or
  field, the exit code is 2, and nothing is written: the log is validated, and the parameters
  built, before the filter runs, and the output is written atomically at the end.
* The log is recentred on its first row before filtering (``io.shift_origin``; the filter only
  sees differences), so ``--dtype float32`` keeps its precision on epoch times and large
  navigation coordinates. The output keeps the log's own times.
* ``--dtype float64`` (default) enables JAX's x64 mode for this process.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time as _time

import numpy as np

from jaxtma.cli import options

EXIT_BAD_INPUT = options.EXIT_BAD_INPUT

_run = None


def _jitted_run():
    # Built once per process so repeated in-process calls reuse the compiled filter.
    global _run
    if _run is None:
        import jax

        _run = jax.jit(lambda filt, params, meas: filt.run(params, meas), static_argnums=0)
    return _run


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG.csv", help="recorded log (see README, Recorded logs)")
    parser.add_argument(
        "-o", "--output", metavar="OUT.csv", required=True, help="per-sample track CSV to write"
    )
    parser.add_argument(
        "--elevation-from-horizontal",
        action="store_true",
        help="elevation column is from the horizontal in [-90, 90], positive "
        "below the horizon (deeper); default: paper convention, from the "
        "vertical in [0, 180]",
    )
    options.add_filter_arguments(parser)
    parser.add_argument(
        "--dtype",
        choices=("float64", "float32"),
        default="float64",
        help="computation dtype (float64)",
    )


def _fail(message: str) -> int:
    print(f"jaxtma track: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _deg(x) -> float:
    return math.degrees(float(x))


def main(args) -> int:
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jaxtma import geometry, io

    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    log_path, out_path = os.path.abspath(args.log), os.path.abspath(args.output)
    if log_path == out_path:
        return _fail(f"the output {args.output} is the input log; choose another file")
    out_dir = os.path.dirname(out_path)
    if not os.path.isdir(out_dir):
        return _fail(f"output folder {out_dir} does not exist")

    try:
        filt, params = options.filter_from_args(args, dtype)
    except (ValueError, OSError) as err:
        return _fail(str(err))

    try:
        measurements = io.read_log(
            args.log, elevation_from_horizontal=args.elevation_from_horizontal, dtype=jnp.float64
        )
    except io.LogError as err:
        return _fail(str(err))
    except OSError as err:
        return _fail(str(err))

    rows = int(measurements.time.shape[0])
    print(
        f"filtering {rows} rows ({args.dtype}, {filt!r}) ...",
        file=sys.stderr,
    )
    start = _time.perf_counter()
    estimates, info = _jitted_run()(filt, params, io.shift_origin(measurements, dtype))
    jax.block_until_ready(estimates)
    elapsed = _time.perf_counter() - start

    try:
        io.write_track(args.output, measurements, estimates, info)
    except OSError as err:
        return _fail(f"cannot write {args.output}: {err}")

    z = np.asarray(measurements.z)
    fused = np.asarray(info.fused)
    gate = np.asarray(info.gate, dtype=np.float64)
    initialised = np.asarray(info.initialised)
    repaired = int(np.asarray(info.repaired).sum())
    x = np.asarray(estimates.x[-1], dtype=np.float64)
    finite = bool(np.all(np.isfinite(np.asarray(estimates.x))))
    first_init = int(np.argmax(initialised)) + 1
    print(f"wrote {args.output}: {rows} rows in {elapsed:.2f} s")
    print(
        f"  fused {int(fused.sum())}, missing {int((~np.all(np.isfinite(z), axis=1)).sum())}, "
        f"manoeuvre flag on {int((gate > 0.5).sum())}, initialised at row {first_init}"
        + (f", covariance repairs {repaired}" if repaired else "")
    )
    v, r = x[:3], x[3:]
    course = _deg(geometry.wrap_to_2pi(geometry.course(v))) % 360.0
    speed = float(np.linalg.norm(v))
    rng, brg, elev = geometry.cartesian_to_polar(r)
    print(
        f"  final (t = {float(measurements.time[-1]):g} s): course {course:.2f} deg, "
        f"speed {speed:.3f} m/s, elevation {_deg(elev):.2f} deg, range {float(rng):.1f} m, "
        f"bearing {_deg(geometry.wrap_to_2pi(brg)) % 360.0:.2f} deg"
    )
    if not finite:
        print("jaxtma track: warning: the filter produced non-finite estimates", file=sys.stderr)
    return 0

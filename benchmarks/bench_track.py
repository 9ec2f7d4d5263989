"""Benchmark of ``jaxtma track`` on long logs: wall time and peak memory against the log length.

The track command streams its log (chunks of 4096 rows, the filter's scan carry carried across),
so peak memory should not grow with the number of rows. This script writes synthetic logs of
the requested lengths (a target circling 3 km from an observer that runs straight at 5 m/s,
1 s steps, the paper's noise), runs ``python -m jaxtma track LOG -o OUT`` on each in a fresh
process, and prints the wall time, the child's peak resident set size (``ru_maxrss``) and the
output's size. Each length runs in its own process, one after the other, so the figures of one
run are comparable with each other (and only with each other).

Usage::

    python benchmarks/bench_track.py                       # 10 000 and 1 000 000 rows
    python benchmarks/bench_track.py --rows 10000,100000 --json track.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HEADER = "time_s,range_m,bearing_deg,elevation_deg,observer_x_m,observer_y_m,observer_z_m"

# The child: run the command in-process and report its own peak RSS (ru_maxrss is in KiB).
_CHILD = """
import json, resource, sys, time
from jaxtma import cli
t = time.perf_counter()
rc = cli.main(sys.argv[1:])
wall = time.perf_counter() - t
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"rc": rc, "wall_s": wall, "peak_rss_mib": rss}))
"""


def write_log(path: str, rows: int, seed: int = 0) -> None:
    """A synthetic log of ``rows`` rows: noisy range, bearing, elevation of a circling target."""
    rng = np.random.default_rng(seed)
    t = np.arange(rows, dtype=np.float64)
    obs = np.stack([5.0 * t, np.zeros(rows), np.full(rows, 100.0)], axis=1)
    w = 2 * math.pi / 2000.0  # one circle every 2000 s (about 9.4 m/s)
    rel = np.stack([3000 * np.sin(w * t), 3000 * np.cos(w * t), np.full(rows, 400.0)], axis=1)
    horiz = np.hypot(rel[:, 0], rel[:, 1])
    rng_m = np.linalg.norm(rel, axis=1) + 10.0 * rng.standard_normal(rows)
    sig = math.radians(0.33)
    bearing = np.degrees(np.arctan2(rel[:, 0], rel[:, 1]) + sig * rng.standard_normal(rows))
    elevation = np.degrees(np.arctan2(horiz, rel[:, 2]) + sig * rng.standard_normal(rows))
    table = np.column_stack([t, rng_m, np.mod(bearing, 360.0), elevation, obs])
    np.savetxt(path, table, delimiter=",", header=HEADER, comments="", fmt="%.6f")


def run_track(log: str, out: str, extra: list[str]) -> dict:
    """Run ``jaxtma track LOG -o OUT`` in a fresh Python process and time it.

    Args:
        log: the log file to track.
        out: the track file to write.
        extra: further command-line arguments (e.g. ``["--dtype", "float32"]``).

    Returns:
        The child's report ``{"rc", "wall_s", "peak_rss_mib"}`` (wall time of the command
        in-process, peak RSS in MiB) plus ``process_s``, the wall time of the whole process.

    Raises:
        SystemExit: if the child process fails (its stderr's tail in the message).
    """
    cmd = [sys.executable, "-c", _CHILD, "track", log, "-o", out, *extra]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    total = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"track failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    row["process_s"] = total  # with the interpreter's and jax's start-up
    return row


def main(argv=None) -> int:
    """Benchmark each requested log length and print (and optionally save) the table.

    Args:
        argv: command-line arguments (``None``: ``sys.argv[1:]``).

    Returns:
        The exit code, 0.
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default="10000,1000000", help="comma list of log lengths")
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--json", default=None, help="write the rows as JSON")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.rows.split(",") if s]
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}", file=sys.stderr)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            log, out = os.path.join(tmp, f"log{n}.csv"), os.path.join(tmp, f"track{n}.csv")
            write_log(log, n)
            r = run_track(log, out, ["--dtype", args.dtype])
            r.update(rows=n, dtype=args.dtype, log_mib=os.path.getsize(log) / 2**20,
                     track_mib=os.path.getsize(out) / 2**20)  # fmt: skip
            rows.append(r)
            os.remove(log), os.remove(out)
    print(f"{'rows':>10} {'dtype':>8} {'wall s':>8} {'process s':>10} {'peak RSS MiB':>13} "
          f"{'log MiB':>8} {'track MiB':>10}")  # fmt: skip
    for r in rows:
        print(
            f"{r['rows']:>10} {r['dtype']:>8} {r['wall_s']:>8.1f} {r['process_s']:>10.1f} "
            f"{r['peak_rss_mib']:>13.0f} {r['log_mib']:>8.1f} {r['track_mib']:>10.1f}"
        )
    if len(rows) > 1:
        lo, hi = rows[0], rows[-1]
        print(f"peak RSS {hi['rows']} rows / {lo['rows']} rows: "
              f"{hi['peak_rss_mib'] / lo['peak_rss_mib']:.2f}")  # fmt: skip
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}", file=sys.stderr)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

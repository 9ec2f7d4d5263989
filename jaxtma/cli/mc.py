"""``jaxtma mc``: batched Monte Carlo over a scenario family and a filter bank.

Examples::

    jaxtma mc --family paper --runs 10000 --bank 'fudge=1,10,100;threshold=22.307,30.578'
    jaxtma mc --family broad --runs 20000 --dtype float32 --json broad.json
    jaxtma mc --family scenario2 --runs 500 --params tuned.json --bank-file bank.json

``--bank`` is a grid: ``field=v1,v2,...`` groups separated by ``;`` (Cartesian product, last
field varying fastest). ``--bank-file`` is a JSON list of settings (``[{"fudge": 5}, ...]``)
or ``{"bank": [...]}``. Fields are the user-unit keys of the filter's schema (those of the
params JSON: fudge, threshold, sigma_w, ... for the UKF and EKF; sigma_w, sigma_w_high,
rate_up, ... for the IMM). ``--filter``, ``--params``, ``--preset`` and the parameter flags
give the filter and the base values for the fields a setting does not set. ``--reference``
runs the vmapped readable filter instead of the UKF's batch-last kernel (what the removed
``--backend reference`` did). Convergence samples, delays and detection delays are in
samples; the JSON's ``null`` marks a percentile that falls among non-converged runs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from jaxtma._checks import short as _short
from jaxtma.cli import options

FAMILY_NAMES = ("paper", "broad", "scenario1", "scenario2")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--family", default="paper", choices=FAMILY_NAMES, help="scenario family (default: paper)"
    )
    parser.add_argument("--runs", type=int, default=1000, help="trajectories N (default 1000)")
    parser.add_argument(
        "--samples", type=int, default=600, help="samples per trajectory T (default 600)"
    )
    parser.add_argument(
        "--maneuver-fraction",
        type=float,
        default=0.5,
        help="fraction of manoeuvring targets of the paper family (default 0.5)",
    )
    parser.add_argument(
        "--bank",
        default=None,
        help="grid of filter settings, e.g. 'fudge=1,10,100;threshold=22.3,30.6'",
    )
    parser.add_argument(
        "--bank-file", default=None, help="JSON list of filter settings (user units)"
    )
    options.add_filter_arguments(parser)
    options.add_seed_argument(parser, "base PRNG seed")
    parser.add_argument(
        "--block-size",
        type=int,
        default=None,
        help="trajectories per device per compiled block (default: chosen from --runs and "
        "the devices for at most 5%% padding, up to 4096 on the CPU)",
    )
    parser.add_argument(
        "--reference",
        action="store_true",
        help="run the vmapped readable filter, not the UKF's batch-last kernel",
    )
    options.add_dtype_argument(parser)
    parser.add_argument(
        "--json",
        default=None,
        help="write the summary as JSON to this path (its folder must exist; an existing "
        "file is replaced atomically)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _parse_grid(text: str) -> dict:
    grid = {}
    for part in text.split(";"):
        part = part.strip()
        if not part:
            continue
        if "=" not in part:
            raise ValueError(f"--bank: {_short(part)} is not field=v1,v2,...")
        name, values = (s.strip() for s in part.split("=", 1))
        if name in grid:
            raise ValueError(f"--bank: field {_short(name)} given twice")
        try:
            grid[name] = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ValueError(
                f"--bank: {_short(name)}: values must be numbers, got {_short(values)}"
            ) from None
        if not grid[name]:
            raise ValueError(f"--bank: field {_short(name)} has no values")
    if not grid:
        raise ValueError("--bank is empty")
    return grid


def _read_bank_file(path: str) -> list:
    from jaxtma import io

    p = Path(path)
    if p.is_dir():
        raise ValueError(f"--bank-file {path}: is a folder, not a JSON file")
    try:
        data = io._read_json(p, "cannot read the bank")
    except ValueError as err:
        raise ValueError(f"--bank-file {err}") from None
    if isinstance(data, dict) and "bank" in data:
        data = data["bank"]
    if not isinstance(data, list) or not data:
        raise ValueError(f"--bank-file {path}: must be a non-empty JSON list of settings")
    return data


def _fmt(v, digits=1):
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return "-"
    return f"{v:.{digits}f}"


def _label(params: dict, varied) -> str:
    if not varied:
        return "default" if not params else "base"
    return " ".join(f"{k}={params[k]:g}" for k in varied)


def format_table(stats: list, varied) -> str:
    """Plain-text table, one row per bank member."""
    head = (
        "setting",
        "conv",
        "total med [p10,p90]",
        "delay med",
        "det",
        "det delay",
        "FA rate",
        "pos RMSE",
        "NIS",
        "repairs",
        "nonfin",
    )
    rows = []
    for s in stats:
        t = s["total"]
        rows.append(
            (
                _label(s["params"], varied),
                f"{100 * t['fraction_converged']:.1f}%",
                f"{_fmt(t['sample_median'])} [{_fmt(t['sample_p10'])},{_fmt(t['sample_p90'])}]",
                _fmt(t["delay_median"]),
                "-" if s["fraction_detected"] is None else f"{100 * s['fraction_detected']:.1f}%",
                _fmt(s["detection_delay_median"]),
                "-" if s["false_alarm_rate"] is None else f"{100 * s['false_alarm_rate']:.2f}%",
                _fmt(s["position_rmse_mean"]),
                _fmt(s["mean_nis"], 2),
                str(s["repairs"]),
                str(s["nonfinite"]),
            )
        )
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    lines = [
        "  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)),
        "  ".join("-" * w for w in widths),
    ]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def _validate(args) -> None:
    if args.runs < 1:
        raise ValueError(f"--runs = {args.runs}: allowed integer >= 1")
    if args.samples < 3:
        raise ValueError(f"--samples = {args.samples}: allowed integer >= 3")
    if args.block_size is not None and args.block_size < 1:
        raise ValueError(f"--block-size = {args.block_size}: allowed integer >= 1")
    if not 0.0 <= args.maneuver_fraction <= 1.0:
        raise ValueError(f"--maneuver-fraction = {args.maneuver_fraction}: allowed [0, 1]")
    if args.bank is not None and args.bank_file is not None:
        raise ValueError("--bank and --bank-file are exclusive: give one")


def main(args) -> int:
    try:
        _validate(args)
        if args.json is not None:
            options.check_output_file(args.json, "--json", inputs=[args.params, args.bank_file])
    except (ValueError, OSError) as err:
        print(f"jaxtma mc: error: {err}", file=sys.stderr)
        return 2

    dtype = options.dtype_from_args(args)
    import jax

    from jaxtma import families, io, montecarlo
    from jaxtma import params as params_lib
    from jaxtma.filters import Vmapped

    try:
        filt, base = options.filter_from_args(args, dtype)
        if args.reference:
            filt = Vmapped(filt)
        settings: dict | list | None
        if args.bank is not None:
            settings = _parse_grid(args.bank)
            varied = [k for k, v in settings.items() if len(v) > 1] or list(settings)
        elif args.bank_file is not None:
            settings = _read_bank_file(args.bank_file)
            varied = sorted({k for s in settings if isinstance(s, dict) for k in s})
        else:
            settings, varied = None, []
        bank = params_lib.make_bank(filt, settings, base=base, dtype=dtype)
        if args.family == "paper":
            family = families.Paper(args.maneuver_fraction, args.samples, dtype).validate()
        else:
            family = families.get_family(args.family, args.samples, dtype)
        result = montecarlo.run(
            jax.random.PRNGKey(args.seed),
            family,
            filt,
            bank,
            args.samples,
            args.runs,
            block_size=args.block_size,
            progress=not args.no_progress,
            dtype=dtype,
        )
    except (ValueError, OSError) as err:
        print(f"jaxtma mc: error: {err}", file=sys.stderr)
        return 2

    from jaxtma import stats as stats_lib

    stats = stats_lib.summarise_bank(result)
    steps = result.num_runs * result.num_samples * len(stats)
    run_s = max(result.wall_time_s - result.compile_time_s, 1e-9)
    print(
        f"family {args.family}, {result.num_runs} runs x {result.num_samples} samples, "
        f"{len(stats)} filter setting(s), {result.dtype}, filter {filt!r}"
    )
    print(format_table(stats, varied))
    print(
        f"wall {result.wall_time_s:.1f} s (compile {result.compile_time_s:.1f} s), "
        f"{steps / run_s:,.0f} trajectory-steps/s over {result.num_devices} device(s), "
        f"{result.num_blocks} block(s) of {result.block_size} per device, padding "
        f"{100 * result.padding_fraction:.1f} %; "
        f"sample numbers and delays in samples, conv = fraction converged (total)"
    )
    if args.json is not None:
        payload = {
            "command": "mc",
            "family": args.family,
            "runs": result.num_runs,
            "samples": result.num_samples,
            "seed": args.seed,
            "filter": filt.kind,
            "reference": bool(args.reference),
            "dtype": result.dtype,
            "config": dict(getattr(filt, "filter", filt)._asdict()),
            "block_size": result.block_size,
            "num_blocks": result.num_blocks,
            "padding_fraction": result.padding_fraction,
            "num_devices": result.num_devices,
            "wall_time_s": result.wall_time_s,
            "compile_time_s": result.compile_time_s,
            "results": stats,
        }
        try:
            io.atomic_write_text(
                args.json,
                json.dumps(payload, indent=2, allow_nan=False) + "\n",
                inputs=[args.params, args.bank_file],
                flag="--json",
            )
        except (OSError, ValueError) as err:
            print(f"jaxtma mc: error: cannot write {args.json}: {err}", file=sys.stderr)
            return 2
        print(f"wrote {args.json}")
    return 0

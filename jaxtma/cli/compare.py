"""``jaxtma compare``: UKF, EKF and IMM against each other and the posterior Cramér-Rao bound.

A thin layer over :func:`jaxtma.compare.run`. Rows: ``ukf-full`` (sliding-window detector on
the full innovation, the default), ``ukf-bearing`` (bearing-only detector, its own 99 %
threshold), ``ekf`` (same detector as ``ukf-full``), ``imm`` (two constant-velocity models at
their defaults; its ``gate`` is the high-noise mode probability), ``clairvoyant`` (the UKF with
Q inflated exactly over each run's true turn: the bound for detectors that drive Q inflation;
every row then reports the fraction of the default-to-bound gap it closes) and ``tuned`` (the
settings of ``--params FILE`` or ``--preset NAME``, whatever filter they name).
"""

from __future__ import annotations

import argparse
import json
import sys

from jaxtma._checks import short as _short
from jaxtma.cli import options

FILTER_NAMES = ("ukf-full", "ukf-bearing", "ekf", "imm", "clairvoyant", "tuned")
DEFAULT_FILTERS = ("ukf-full", "ukf-bearing", "ekf", "imm", "clairvoyant")
#: The clairvoyant gate's settings: the best of its schedule family on the tuning study's
#: held-out mixed runs (``jaxtma tune --study full``: f = 1000, margin 2, sigma_w 0.015).
CLAIRVOYANT = dict(fudge=1000.0, sigma_w=0.015)
CLAIRVOYANT_MARGIN = 2


def configure(parser: argparse.ArgumentParser) -> None:
    from jaxtma import compare

    parser.add_argument("--runs", type=int, default=200, help="Monte Carlo runs per case (200)")
    parser.add_argument("--samples", type=int, default=600, help="run length (default 600)")
    parser.add_argument(
        "--family",
        choices=("paper", "broad"),
        default="paper",
        help="scenario family of the third case (default paper)",
    )
    options.add_results_json_argument(parser)
    parser.add_argument(
        "--out",
        default=None,
        help="folder for figures (none if omitted; created if missing; figures replaced)",
    )
    options.add_seed_argument(parser)
    parser.add_argument(
        "--at",
        default=",".join(map(str, compare.DEFAULT_AT)),
        help="samples at which RMSE is tabled (default 50,100,300,350,600)",
    )
    parser.add_argument(
        "--filters",
        default=None,
        help=f"comma-separated subset of {','.join(FILTER_NAMES)} (default: all but tuned; "
        "tuned is added when --params or --preset is given)",
    )
    parser.add_argument(
        "--cases", default=None, help=f"comma-separated subset of {','.join(compare.CASES)}"
    )
    options.add_filter_arguments(parser, flags=False)


def _validate(args):
    from jaxtma import compare

    if not 2 <= args.runs <= 100000:
        raise ValueError(f"--runs = {args.runs} is out of range: allowed [2, 100000]")
    if not 5 <= args.samples <= 100000:
        raise ValueError(f"--samples = {args.samples} is out of range: allowed [5, 100000]")
    try:
        at = sorted({int(s) for s in args.at.split(",") if s.strip()})
    except ValueError:
        raise ValueError(
            f"--at = {_short(args.at)}: allowed comma-separated sample numbers"
        ) from None
    if not at or at[0] < 1:
        raise ValueError(
            f"--at = {_short(args.at)}: allowed sample numbers >= 1 (those beyond --samples "
            "are dropped)"
        )
    tuned_given = args.params is not None or args.preset is not None
    if args.filters is None:
        filters = DEFAULT_FILTERS + (("tuned",) if tuned_given else ())
    else:
        filters = tuple(f.strip() for f in args.filters.split(",") if f.strip())
    for f in filters:
        if f not in FILTER_NAMES:
            raise ValueError(
                f"--filters: unknown filter {_short(f)}; allowed {', '.join(FILTER_NAMES)}"
            )
    if "tuned" in filters and not tuned_given:
        raise ValueError("--filters tuned needs its settings: give --params FILE or --preset NAME")
    if not filters:
        raise ValueError("--filters: nothing to run")
    cases = (
        compare.CASES
        if args.cases is None
        else tuple(c.strip() for c in args.cases.split(",") if c.strip())
    )
    for c in cases:
        if c not in compare.CASES:
            raise ValueError(
                f"--cases: unknown case {_short(c)}; allowed {', '.join(compare.CASES)}"
            )
    return at, filters, cases


def _rows(names, args, dtype):
    from jaxtma.filters import EKF, IMM, UKF

    rows = {}
    for name in names:
        if name == "ukf-full":
            filt = UKF()
        elif name == "ukf-bearing":
            filt = UKF(detector="bearing")
        elif name == "ekf":
            filt = EKF()
        elif name == "imm":
            filt = IMM()
        elif name == "clairvoyant":
            filt = UKF(gate_source="truth", truth_margin=CLAIRVOYANT_MARGIN)
            rows[name] = (filt, filt.make_params(dtype=dtype, **CLAIRVOYANT))
            continue
        else:
            rows[name] = options.filter_from_args(args, dtype)
            continue
        rows[name] = (filt, filt.default_params(dtype))
    return rows


def main(args) -> int:
    try:
        at, filter_names, cases = _validate(args)
        if args.out is not None:
            options.check_output_folder(args.out, "--out")
        if args.json_path:
            options.check_output_file(
                args.json_path, "--json", inputs=[args.params], created_folder=args.out
            )
    except (ValueError, OSError) as err:
        print(f"jaxtma compare: {err}", file=sys.stderr)
        return 2

    options.select_dtype("float64")
    import jax.numpy as jnp

    from jaxtma import compare, families, io

    try:
        rows = _rows(filter_names, args, jnp.float64)
    except (ValueError, OSError) as err:
        print(f"jaxtma compare: {err}", file=sys.stderr)
        return 2
    family = families.get_family(args.family, args.samples, jnp.float64)
    text, report = compare.run(
        rows,
        cases=cases,
        family=family,
        family_name=args.family,
        runs=args.runs,
        num_samples=args.samples,
        seed=args.seed,
        at=at,
        out_dir=args.out,
    )
    report["settings"]["params"] = args.params
    report["settings"]["preset"] = args.preset
    print(text)
    print(f"total {report['seconds_total']:.1f} s", file=sys.stderr)
    if args.json_path:
        try:
            io.atomic_write_text(
                args.json_path,
                json.dumps(io.to_jsonable(report), indent=1, allow_nan=False) + "\n",
                inputs=[args.params],
                flag="--json",
            )
        except (ValueError, OSError) as err:
            print(f"jaxtma compare: cannot write {args.json_path}: {err}", file=sys.stderr)
            return 2
        print(f"wrote {args.json_path}", file=sys.stderr)
    return 0

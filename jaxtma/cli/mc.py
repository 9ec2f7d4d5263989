"""``jaxtma mc``: batched Monte Carlo over a scenario family and a filter bank.

Examples::

    jaxtma mc --family paper --runs 10000 --bank 'fudge=1,10,100;threshold=22.307,30.578'
    jaxtma mc --family broad --runs 20000 --dtype float32 --json broad.json
    jaxtma mc --family scenario2 --runs 500 --params tuned.json --bank-file bank.json
    jaxtma mc --family my_engagements.toml --runs 2000

``--family`` is a name (``jaxtma families`` lists them: paper, mixed, broad, scenario1, ...)
or the path of a family file (README, "Your own engagements: family files").

``--bank`` is a grid: ``field=v1,v2,...`` groups separated by ``;`` (Cartesian product, last
field varying fastest). ``--bank-file`` is a JSON list of settings (``[{"fudge": 5}, ...]``)
or ``{"bank": [...]}``. Fields are the user-unit keys of the filter's schema (those of the
params JSON: fudge, threshold, sigma_w, ... for the UKF and EKF; sigma_w, sigma_w_high,
rate_up, ... for the IMM). ``--filter``, ``--params``, ``--preset`` and the parameter flags
give the filter and the base values for the fields a setting does not set. ``--reference``
runs the vmapped readable filter instead of the UKF's batch-last kernel (what the removed
``--backend reference`` did). Convergence samples, delays and detection delays are in
samples; the JSON's ``null`` marks a percentile that falls among non-converged runs.

Long runs: ``--checkpoint DIR`` writes every finished block to ``DIR`` (atomically, with a
checksum, under a manifest of the run's settings); ``--resume`` continues from the complete
blocks, and the results are the same bits as an uninterrupted run. SIGINT (Ctrl-C) and SIGTERM
(what SLURM sends before a kill) stop the run cleanly between blocks: exit 130 or 143, no
traceback, nothing partial written, and a line saying how to resume. The memory a run needs is
estimated from its sizes before anything is allocated; a run that does not fit is refused (exit
2) with the estimate, and an automatic block is made smaller to fit (with a note).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path

from jaxtma import _limits
from jaxtma._checks import short as _short
from jaxtma.cli import header, options, progress, stop
from jaxtma.cli.families import add_family_argument, family_from_args


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``jaxtma mc`` to ``parser``.

    Args:
        parser: the ``mc`` subcommand's parser, changed in place.
    """
    add_family_argument(parser)
    parser.add_argument("--runs", type=int, default=1000, help="trajectories N (default 1000)")
    parser.add_argument(
        "--samples",
        type=int,
        default=None,
        help="samples per trajectory T (default: the family file's, 600 for the shipped ones; "
        f"at most {_limits.MAX_SAMPLES}, the bound of every command)",
    )
    parser.add_argument(
        "--maneuver-fraction",
        type=float,
        default=None,
        help="fraction of manoeuvring targets (default: the family's, 0.5 for paper/mixed)",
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
    parser.add_argument(
        "--checkpoint",
        default=None,
        metavar="DIR",
        help="write every finished block to this folder (created if missing), so that an "
        "interrupted run can be continued with --resume",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --checkpoint DIR from its complete blocks (the manifest must "
        "match this command; corrupt blocks are recomputed)",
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
        data = io.read_json(p, "cannot read the bank")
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
    """Plain-text table, one row per bank member.

    Args:
        stats: one dict per bank member, as :func:`jaxtma.stats.summarise_bank` returns
            (``params``, ``total``, ``fraction_detected``, ``detection_delay_median``,
            ``false_alarm_rate``, ``position_rmse_mean``, ``mean_nis``, ``repairs``,
            ``nonfinite``); undefined figures (``None``) print as ``-``.
        varied: the parameter keys that label the rows (``key=value``); empty: the row is
            ``default`` (no params) or ``base``.

    Returns:
        The table's lines joined by newlines: header, rule, one row per member.
    """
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


#: Largest --runs: trajectory indices are uint32.
MAX_RUNS = 2**32 - 1


def _estimate_text(args, bank_size: int) -> tuple[int, str]:
    """Estimated peak bytes of the run from the flags alone, and a sentence giving it."""
    samples = args.samples if args.samples is not None else 600
    block = min(args.block_size or 4096, max(args.runs, 1))
    itemsize = 8 if args.dtype == "float64" else 4
    est = _limits.mc_memory(max(args.runs, 1), samples, bank_size, block, 1, itemsize)
    f = _limits.format_bytes
    text = (
        f"--runs {args.runs} x --samples {samples} x {bank_size} setting(s) needs about "
        f"{f(est['total'])} of memory (summaries {f(est['summaries'])}, blocks "
        f"{f(est['block'])})"
    )
    return est["total"], text


def _grid_size(args) -> int:
    if args.bank is None:
        return 1
    return math.prod(len(v) for v in _parse_grid(args.bank).values())


def _check_memory(args, bank_size: int) -> None:
    """Refuse, before anything is allocated, a run that cannot fit the available memory."""
    total, text = _estimate_text(args, bank_size)
    available = _limits.available_memory()
    if available is not None and total > available:
        raise ValueError(
            f"{text} but {_limits.format_bytes(available)} is available: lower --runs (or "
            "split the run over processes), --samples, the --bank size or --block-size"
        )


def _validate(args) -> None:
    if not 1 <= args.runs <= MAX_RUNS:
        more = f" ({_estimate_text(args, 1)[1]})" if args.runs > MAX_RUNS else ""
        raise ValueError(f"--runs = {args.runs}: allowed integer in [1, {MAX_RUNS}]{more}")
    if args.samples is not None and not 3 <= args.samples <= _limits.MAX_SAMPLES:
        more = f" ({_estimate_text(args, 1)[1]})" if args.samples > _limits.MAX_SAMPLES else ""
        raise ValueError(
            f"--samples = {args.samples}: allowed integer in [3, {_limits.MAX_SAMPLES}]{more}"
        )
    if args.resume and args.checkpoint is None:
        raise ValueError("--resume needs --checkpoint DIR (the folder of the run to continue)")
    if args.block_size is not None and args.block_size < 1:
        raise ValueError(f"--block-size = {args.block_size}: allowed integer >= 1")
    if args.maneuver_fraction is not None and not 0.0 <= args.maneuver_fraction <= 1.0:
        raise ValueError(f"--maneuver-fraction = {args.maneuver_fraction}: allowed [0, 1]")
    if args.bank is not None and args.bank_file is not None:
        raise ValueError("--bank and --bank-file are exclusive: give one")


def main(args) -> int:
    """Run ``jaxtma mc`` on the parsed ``args``; returns the exit code.

    0 on success, 2 on bad input (or a run that does not fit in memory), and ``128 + signum``
    (130, 143) when SIGINT or SIGTERM stops the run between blocks.

    Args:
        args: the namespace parsed by the options of :func:`configure` and
            :func:`jaxtma.cli.options.add_runtime_arguments`.
    """
    try:
        _validate(args)
        _check_memory(args, _grid_size(args))
        if args.json is not None:
            options.check_output_file(args.json, "--json", inputs=[args.params, args.bank_file])
        if args.checkpoint is not None:
            options.check_output_folder(args.checkpoint, "--checkpoint")
    except (ValueError, OSError) as err:
        print(f"jaxtma mc: error: {err}", file=sys.stderr)
        return 2
    return stop.run_stoppable("mc", lambda: _main(args), args.checkpoint, "block")


def _main(args) -> int:
    dtype = options.dtype_from_args(args)
    import jax

    from jaxtma import io, montecarlo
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
        family = family_from_args(args, args.samples, dtype,
                                  maneuver_fraction=args.maneuver_fraction)  # fmt: skip
        num_samples = args.samples if args.samples is not None else getattr(family, "samples", 600)
        line = header.header_line(
            "mc", filt, source=header.params_source(args), family=args.family, dtype=args.dtype
        )
        print(line, file=sys.stderr)
        beat = progress.Heartbeat(f"jaxtma mc {filt.kind}", False if args.no_progress else None)
        with warnings.catch_warnings(record=True) as caught, beat:  # compile heartbeat, stderr
            warnings.simplefilter("always", montecarlo.MemoryNote)
            result = montecarlo.run(
                jax.random.PRNGKey(args.seed),
                family,
                filt,
                bank,
                num_samples,
                args.runs,
                block_size=args.block_size,
                progress=not args.no_progress,
                dtype=dtype,
                checkpoint=args.checkpoint,
                resume=args.resume,
            )
        for w in caught:
            if issubclass(w.category, montecarlo.MemoryNote):
                print(f"jaxtma mc: note: {w.message}", file=sys.stderr)
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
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
    if args.checkpoint is not None:
        print(
            f"checkpoint {args.checkpoint}: {result.resumed_blocks} block(s) resumed, "
            f"{result.num_blocks - result.resumed_blocks} computed, {result.corrupt_blocks} "
            "corrupt block file(s) recomputed"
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

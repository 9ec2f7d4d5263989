"""``jaxtma compare``: UKF, EKF and IMM against each other and the posterior Cramér-Rao bound.

A thin layer over :func:`jaxtma.experiments.compare.run`, whose :class:`Comparison` it formats
as text (:func:`format_text`) and JSON (:func:`to_json`); :func:`jaxtma.plots.comparison_figures`
draws it into ``--out``. The rows (``ukf-full``, ``ukf-bearing``, ``ekf``, ``imm``,
``clairvoyant``, ``tuned``) are those of :data:`jaxtma.experiments.compare.ROW_NAMES`; ``tuned``
has the settings of ``--params FILE`` or ``--preset NAME``, whatever filter they name.
"""

from __future__ import annotations

import argparse
import json
import sys

from jaxtma import stats
from jaxtma._checks import short as _short
from jaxtma._limits import MAX_SAMPLES
from jaxtma.cli import header, options, progress
from jaxtma.cli.families import add_family_argument


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``jaxtma compare`` to ``parser``."""
    from jaxtma.experiments import compare

    parser.add_argument("--runs", type=int, default=200, help="Monte Carlo runs per case (200)")
    parser.add_argument(
        "--samples",
        type=int,
        default=600,
        help="run length, 5 to 100000 (the bound of every command; default 600)",
    )
    add_family_argument(parser, help="scenario family of the third case")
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
        help=f"comma-separated subset of {','.join(compare.ROW_NAMES)} (default: all but tuned; "
        "tuned is added when --params or --preset is given)",
    )
    parser.add_argument(
        "--cases", default=None, help=f"comma-separated subset of {','.join(compare.CASES)}"
    )
    options.add_filter_arguments(parser, flags=False)


def _validate(args):
    from jaxtma.experiments import compare

    if not 2 <= args.runs <= 100000:
        raise ValueError(f"--runs = {args.runs} is out of range: allowed [2, 100000]")
    if not 5 <= args.samples <= MAX_SAMPLES:
        raise ValueError(f"--samples = {args.samples} is out of range: allowed [5, {MAX_SAMPLES}]")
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
        filters = compare.DEFAULT_ROWS + (("tuned",) if tuned_given else ())
    else:
        filters = tuple(f.strip() for f in args.filters.split(",") if f.strip())
    for f in filters:
        if f not in compare.ROW_NAMES:
            raise ValueError(
                f"--filters: unknown filter {_short(f)}; allowed {', '.join(compare.ROW_NAMES)}"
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


def _fmt(v, spec=".0f"):
    return "n.c." if v is None else format(v, spec)


def format_case(case, runs: int, samples: int) -> str:
    """The table of one :class:`jaxtma.experiments.compare.Case`, as text.

    It fits 100 columns for up to two tabled samples; each further sample adds 28 columns.

    Args:
        case: the :class:`jaxtma.experiments.compare.Case`.
        runs: Monte Carlo runs, for the title.
        samples: run length, for the title.
    """
    rows = case.rows
    first = next(iter(rows.values()))
    lines = [
        f"{case.label} ({runs} runs x {samples} samples; RMSE m, m/s "
        f"(ratio to sqrt(PCRLB)); convergence "
        f"{'delay after k0' if first.measure == 'delay' else 'sample'})"
    ]
    head = f"  {'filter':<12} {'conv med [p10,p90]':>20} {'conv%':>6}"
    for a in first.rmse_at:
        head += f" {'pos@' + str(a.sample):>13} {'vel@' + str(a.sample):>13}"
    head += f" {'ANEES':>7} {'out%':>5} {'steps/s':>9}"
    if case.gaps:
        head += f" {'gap':>5}"
    lines.append(head)
    for name, r in rows.items():
        c = r.convergence
        conv = f"{_fmt(c['median'])} [{_fmt(c['p10'])},{_fmt(c['p90'])}]"
        row = f"  {name:<12} {conv:>20} {100 * r.metrics.total.fraction_converged:>5.0f}%"
        for a in r.rmse_at:
            row += (
                f" {a.position_m:>6.1f}({a.position_ratio:>4.2f})"
                f" {a.velocity_mps:>6.2f}({a.velocity_ratio:>4.2f})"
            )
        row += (
            f" {r.anees_mean:>7.2f} {100 * r.anees_fraction_outside:>4.0f}%"
            f" {r.throughput_steps_per_s:>9.0f}"
        )
        if case.gaps:
            g = r.gap_closed
            row += f" {100 * g:>4.0f}%" if g is not None else "     -"
        lines.append(row)
    return "\n".join(lines)


def verdict_text(v) -> str:
    """The sentence of a :class:`jaxtma.experiments.compare.Verdict`."""
    parts = []
    for name, o in v.others.items():
        ps = "n/a" if o.paired_median_difference is None else f"{o.paired_median_difference:+.0f}"
        es = "n/a" if o.fraction_best_earlier is None else f"{100 * o.fraction_best_earlier:.0f} %"
        parts.append(
            f"{name} {_fmt(o.median_delay)} (paired median {ps}, {v.first} earlier in {es} of runs)"
        )
    if v.tied_with:
        lead = (
            f"Scenario 2: {v.first} ties with {', '.join(v.tied_with)} on the median convergence "
            "after the manoeuvre"
        )
    else:
        lead = f"Scenario 2: {v.first} converges first after the manoeuvre"
    return (
        f"{lead}, median total convergence delay {_fmt(v.median_delay)} samples after the "
        f"onset (sample {v.onset}); others: " + "; ".join(parts) + "."
    )


def format_text(comparison) -> str:
    """What ``jaxtma compare`` prints: a table per case, the matched-truth check, the verdict."""
    from jaxtma.experiments import compare

    c = comparison
    text = ["\n\n".join(format_case(case, c.runs, c.samples) for case in c.cases.values())]
    if c.matched_check is not None:
        text.append(
            f"\nMatched-truth check ({c.cases['matched'].label}; targets: RMSE <= "
            f"{compare.RATIO_TARGET} x sqrt(PCRLB) after convergence, ANEES outside its 95 % "
            f"band in <= {100 * compare.OUTSIDE_TARGET:.0f} % of samples):"
        )
        for n, m in c.matched_check.items():
            text.append(
                f"  {n:<12} from sample {m.from_sample}: position RMSE/sqrt(bound) mean "
                f"{m.position_ratio_mean:.3f} (max {m.position_ratio_max:.3f}), velocity "
                f"{m.velocity_ratio_mean:.3f} (max {m.velocity_ratio_max:.3f}); ANEES "
                f"{m.anees_mean:.2f}, band [{m.anees_band[0]:.2f}, {m.anees_band[1]:.2f}], "
                f"outside {100 * m.anees_fraction_outside:.1f} % -> "
                f"{'PASS' if m.passed else 'FAIL'}"
            )
    if c.scenario2_verdict is not None:
        text.append("\n" + verdict_text(c.scenario2_verdict))
    return "\n".join(text)


def _row_json(r, gaps: bool) -> dict:
    c = r.convergence
    out = dict(
        convergence_measure=r.measure,
        convergence_median=c["median"],
        convergence_mean=c["mean"],
        convergence_p10=c["p10"],
        convergence_p90=c["p90"],
        fraction_converged=r.metrics.total.fraction_converged,
        rmse_at={
            str(a.sample): dict(
                position_m=a.position_m,
                velocity_mps=a.velocity_mps,
                position_ratio=a.position_ratio,
                velocity_ratio=a.velocity_ratio,
            )
            for a in r.rmse_at
        },
        anees_mean=r.anees_mean,
        anees_band_mean=None if r.anees_band_mean is None else list(r.anees_band_mean),
        anees_fraction_outside=r.anees_fraction_outside,
        anis_mean=r.anis_mean,
        anis_fraction_outside=r.anis_fraction_outside,
        nonfinite=r.metrics.nonfinite,
        **{name: getattr(r.metrics, name) for name in stats.CONSISTENCY_FIELDS},
        seconds=r.seconds,
        throughput_steps_per_s=r.throughput_steps_per_s,
    )
    if gaps:
        out["gap_closed"] = r.gap_closed
    return out


def to_json(comparison, *, params=None, preset=None) -> dict:
    """The JSON report of a :class:`jaxtma.experiments.compare.Comparison`.

    Args:
        comparison: the :class:`jaxtma.experiments.compare.Comparison`.
        params: the ``--params`` file of the tuned row, recorded in the settings.
        preset: the ``--preset`` name of the tuned row, recorded in the settings.

    Returns:
        The report dict, before :func:`jaxtma.io.to_jsonable`.
    """
    c = comparison
    report: dict = dict(
        settings=dict(
            runs=c.runs,
            samples=c.samples,
            family=c.family,
            seed=c.seed,
            rmse_at=list(c.at),
            settle_sample=c.settle_sample,
            filters=dict(c.filters),
            dtype=c.dtype,
            devices=list(c.devices),
            params=params,
            preset=preset,
        ),
        cases={
            name: dict(
                label=case.label,
                bound=dict(
                    position_m=case.bound.position,
                    velocity_mps=case.bound.velocity,
                    defined=case.bound.defined,
                ),
                filters={n: _row_json(r, case.gaps) for n, r in case.rows.items()},
            )
            for name, case in c.cases.items()
        },
    )
    if c.matched_check is not None:
        report["matched_check"] = {n: m._asdict() for n, m in c.matched_check.items()}
    v = c.scenario2_verdict
    if v is not None:
        verdict: dict = dict(
            first=v.first,
            median_delay=v.median_delay,
            others={n: o._asdict() for n, o in v.others.items()},
        )
        if v.tied_with:
            verdict["tied_with"] = list(v.tied_with)
        verdict["text"] = verdict_text(v)
        report["scenario2_verdict"] = verdict
    report["seconds_total"] = c.seconds_total
    return report


def main(args) -> int:
    """Run ``jaxtma compare`` on the parsed ``args``; returns the exit code (0, or 2: bad input)."""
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

    from jaxtma import families, io
    from jaxtma.experiments import compare

    try:
        tuned = options.filter_from_args(args, jnp.float64) if "tuned" in filter_names else None
        rows = compare.make_rows(filter_names, tuned, jnp.float64)
        family = families.get_family(args.family, args.samples, jnp.float64)
    except (ValueError, OSError) as err:
        print(f"jaxtma compare: {err}", file=sys.stderr)
        return 2
    print(header.header_line("compare", ", ".join(filter_names), source=header.params_source(args),
                             family=args.family, dtype="float64"), file=sys.stderr)  # fmt: skip
    # compare names its stages ("compiling ukf-full ...") and runs each in one call, without a
    # bar: the heartbeat gives the elapsed time in between.
    with progress.Heartbeat("jaxtma compare", what="working"):
        comparison = compare.run(
            rows,
            cases=cases,
            family=family,
            family_name=args.family,
            runs=args.runs,
            num_samples=args.samples,
            seed=args.seed,
            at=at,
        )
    if args.out is not None:
        from jaxtma import plots

        plots.comparison_figures(comparison, args.out)
    text = format_text(comparison)
    report = to_json(comparison, params=args.params, preset=args.preset)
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

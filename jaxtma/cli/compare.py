"""``jaxtma compare``: UKF, EKF and IMM against each other and the posterior Cramér-Rao bound.

A thin layer over :func:`jaxtma.experiments.compare.run`, whose :class:`Comparison` it formats
as text (:func:`format_text`) and JSON (:func:`to_json`); :func:`jaxtma.plots.comparison_figures`
draws it into ``--out``. The rows (``ukf-full``, ``ukf-bearing``, ``ekf``, ``imm``,
``clairvoyant``, ``tuned``) are those of :data:`jaxtma.experiments.compare.ROW_NAMES`; ``tuned``
has the settings of ``--params FILE`` or ``--preset NAME``, whatever filter they name.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import textwrap
from io import StringIO

from jaxtma import stats
from jaxtma._checks import short as _short
from jaxtma._limits import MAX_SAMPLES
from jaxtma.cli import header, options, progress
from jaxtma.cli.families import add_family_argument


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``jaxtma compare`` to ``parser``.

    Args:
        parser: the subcommand's ``argparse.ArgumentParser``.
    """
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
        "--csv",
        default=None,
        metavar="FILE",
        help="write every figure of the tables as CSV, one row per case and filter",
    )
    parser.add_argument(
        "--wide",
        action="store_true",
        help="print the full tables (every --at sample, the NIS columns; wider than 100 columns)",
    )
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


#: The widest line of the default (narrow) tables, the legends and the wrapped sentences.
WIDTH = 100


def _num(v, decimals: int, width: int) -> str:
    """``v`` with up to ``decimals`` decimals in at most ``width`` characters (then ``1e5``)."""
    if v is None:
        return "n.c."
    v = float(v)
    if not math.isfinite(v):
        return str(v)
    for d in range(decimals, -1, -1):
        text = f"{v:.{d}f}"
        if len(text) <= width:
            return text
    mantissa, exponent = f"{v:.0e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def _conv(r) -> str:
    c = r.convergence
    return f"{_num(c['median'], 0, 5)} [{_num(c['p10'], 0, 5)},{_num(c['p90'], 0, 5)}]"


def _pct(v, width: int = 5) -> str:
    return "-" if v is None else _num(100 * v, 1, width)


def headline(at) -> tuple:
    """The tabled samples the narrow table shows: :data:`HEADLINE_SAMPLE` or the last one.

    Args:
        at: the tabled samples (``Comparison.at``).

    Returns:
        A tuple of at most one sample (empty when nothing is tabled).
    """
    from jaxtma.experiments import compare

    if not at:
        return ()
    return (compare.HEADLINE_SAMPLE,) if compare.HEADLINE_SAMPLE in at else (at[-1],)


def _columns(case, samples, wide: bool) -> list:
    """``[(header, cell(row) -> str)]`` of one case's table; the first column is left-aligned."""
    cols: list = [
        ("filter", lambda r: r.name),
        ("conv med [p10,p90]", _conv),
        ("conv%", lambda r: _num(100 * r.metrics.total.fraction_converged, 0, 4)),
    ]
    for k in samples:

        def pos(r, k=k):
            a = next(a for a in r.rmse_at if a.sample == k)
            return f"{_num(a.position_m, 1, 6)}({_num(a.position_ratio, 2, 4)})"

        def vel(r, k=k):
            a = next(a for a in r.rmse_at if a.sample == k)
            return f"{_num(a.velocity_mps, 2, 5)}({_num(a.velocity_ratio, 2, 4)})"

        cols += [(f"pos@{k}", pos), (f"vel@{k}", vel)]
    cols += [
        ("ANEES", lambda r: _num(r.anees_mean, 2, 6)),
        ("out%", lambda r: _pct(r.anees_fraction_outside)),
    ]
    if wide:
        cols += [
            ("ANIS", lambda r: _num(r.anis_mean, 2, 6)),
            ("NIS out%", lambda r: _pct(r.anis_fraction_outside)),
            ("s", lambda r: _num(r.seconds, 2, 6)),
        ]
    cols.append(("steps/s", lambda r: _num(r.throughput_steps_per_s, 0, 8)))
    if case.gaps:
        cols.append(
            ("gap", lambda r: "-" if r.gap_closed is None else _num(100 * r.gap_closed, 0, 4) + "%")
        )
    return cols


def _table(cols, rows) -> list:
    """Lines of a table: headers over right-aligned cells (the first column left-aligned)."""
    cells = [[cell(r) for _, cell in cols] for r in rows]
    widths = [max([len(h)] + [len(c[j]) for c in cells]) for j, (h, _) in enumerate(cols)]

    def line(items):
        first = f"{items[0]:<{widths[0]}}"
        return "  " + " ".join(
            [first] + [f"{v:>{w}}" for v, w in zip(items[1:], widths[1:], strict=True)]
        )

    return [line([h for h, _ in cols])] + [line(c) for c in cells]


def format_case(case, runs: int, samples: int, *, at=None, wide: bool = False) -> str:
    """The table of one :class:`jaxtma.experiments.compare.Case`, as text.

    The narrow table (the default) fits :data:`WIDTH` columns: RMSE at one sample
    (:func:`headline`); ``wide`` adds every tabled sample, ANIS, the NIS's "% outside" and the
    seconds. :func:`legend_lines` explains the columns.

    Args:
        case: the :class:`jaxtma.experiments.compare.Case`.
        runs: Monte Carlo runs, for the title.
        samples: run length, for the title.
        at: the tabled samples (``Comparison.at``; default: those of the case's rows).
        wide: every column.

    Returns:
        The title line and the table, newline-separated.
    """
    rows = list(case.rows.values())
    first = rows[0]
    at = tuple(a.sample for a in first.rmse_at) if at is None else tuple(at)
    shown = at if wide else headline(at)
    measure = "; convergence: delay after k0" if first.measure == "delay" else ""
    # A family given by its file's path can make the title long: wrapped, never cut.
    title = textwrap.wrap(f"{case.label}: {runs} runs x {samples} samples{measure}", WIDTH)
    return "\n".join(title + _table(_columns(case, shown, wide), rows))


def legend_lines(comparison, *, wide: bool = False) -> list[str]:
    """The legend under the case tables: one entry per column, each line within :data:`WIDTH`.

    Args:
        comparison: the :class:`jaxtma.experiments.compare.Comparison` tabled.
        wide: whether the tables are the wide ones (their extra columns are explained too).

    Returns:
        The lines.
    """
    from jaxtma.experiments import compare

    c = comparison
    start = _band_start(c)
    shown = c.at if wide else headline(c.at)
    samples = ", ".join(map(str, shown)) or "none tabled"
    gaps = any(case.gaps for case in c.cases.values())
    out = [
        "Legend (every table above; --wide: every --at sample and the NIS columns; --csv, --json:",
        "every figure):",
        "  filter      the row: ukf-full (UKF, full-innovation detector; the paper's default),",
        "              ukf-bearing, ekf, imm, ct-ukf, mixed-imm (the turn models), clairvoyant",
        "              (Q inflated over the true turn), turn-bound (the UKF told the true turn",
        "              rate: the bound of turn models), tuned",
        "  conv med [p10,p90]  total convergence: median, 10th and 90th percentile over runs of",
        "              the sample (delay after k0 for the family) from which course, speed and",
        "              elevation stay within their bounds; n.c.: falls on a run never converged",
        "  conv%       runs converged by the last sample, in %",
        f"  pos@K       position RMSE over runs (m) at sample K ({samples}), and in brackets its",
        "              ratio to sqrt(PCRLB), the posterior Cramer-Rao bound with the filters' Q",
        "  vel@K       velocity RMSE (m/s) at sample K, and its ratio to sqrt(PCRLB)",
        f"  ANEES       NEES averaged over runs and over samples from {start} on (6 if consistent)",
        f"  out%        % outside: of the samples from {start} on, the share whose ANEES lies",
        "              outside its chi2 95 % band (5 % if consistent; a target on the matched",
        f"              truth: <= {100 * compare.OUTSIDE_TARGET:.0f} %)",
    ]
    if wide:
        out += [
            f"  ANIS        full-innovation NIS averaged over runs and samples from {start} (3 if",
            "              consistent); NIS out%: % outside its chi2 95 % band, as out%",
            "  s           wall time of the compiled batch (simulation, filter and metrics)",
        ]
    out.append("  steps/s     trajectory-steps per second of that batch (compilation excluded)")
    if gaps:
        out += [
            f"  gap         share of the {compare.REFERENCE_ROW}-to-{compare.BOUND_ROW} gap in "
            "mean convergence that the row",
            "              closes; -: the bound is less than 5 % better (no gap to close)",
        ]
    return out


def _band_start(comparison) -> int:
    """The first sample of ANEES and "% outside", as the rows computed it."""
    for case in comparison.cases.values():
        for r in case.rows.values():
            return int(r.consistency.first_sample)
    return int(comparison.settle_sample)


def matched_lines(comparison) -> list[str]:
    """The matched-truth check as a table with its legend (empty without the matched case).

    Args:
        comparison: the :class:`jaxtma.experiments.compare.Comparison`.

    Returns:
        The lines, each within :data:`WIDTH`.
    """
    from jaxtma.experiments import compare

    c = comparison
    if c.matched_check is None:
        return []
    checks = list(c.matched_check.items())
    cols = [
        ("filter", lambda nm: nm[0]),
        ("RMSE from", lambda nm: str(nm[1].from_sample)),
        (
            "pos mean (max)",
            lambda nm: f"{nm[1].position_ratio_mean:.3f} ({nm[1].position_ratio_max:.3f})",
        ),
        (
            "vel mean (max)",
            lambda nm: f"{nm[1].velocity_ratio_mean:.3f} ({nm[1].velocity_ratio_max:.3f})",
        ),
        ("ANEES", lambda nm: _num(nm[1].anees_mean, 2, 6)),
        ("band", lambda nm: f"[{nm[1].anees_band[0]:.2f}, {nm[1].anees_band[1]:.2f}]"),
        ("out%", lambda nm: _pct(nm[1].anees_fraction_outside)),
        ("check", lambda nm: "PASS" if nm[1].passed else "FAIL"),
    ]
    start = checks[0][1].anees_from_sample
    return [
        *textwrap.wrap(f"Matched-truth check, {c.cases['matched'].label}:", WIDTH),
        *_table(cols, checks),
        "Legend:",
        "  RMSE from   first sample of the RMSE ratios: after convergence, max("
        f"{compare.SETTLE_SAMPLE}, the row's p90",
        "              convergence sample on scenario 1)",
        "  pos/vel mean (max)  position / velocity RMSE over sqrt(PCRLB), averaged over those",
        f"              samples (and the largest); target: mean <= {compare.RATIO_TARGET}",
        f"  ANEES, out% as in the tables above (from sample {start}); band: the 95 % band of one",
        f"              sample's ANEES; target: out% <= {100 * compare.OUTSIDE_TARGET:.0f} %",
        "  check       PASS where both targets are met",
    ]


def verdict_text(v) -> str:
    """The sentence of a :class:`jaxtma.experiments.compare.Verdict`.

    Args:
        v: the verdict.

    Returns:
        One line (:func:`format_text` wraps it).
    """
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


def verdict_lines(v) -> list[str]:
    """:func:`verdict_text` as printed: the lead wrapped to :data:`WIDTH`, one line per other row.

    Args:
        v: the :class:`jaxtma.experiments.compare.Verdict`.

    Returns:
        The lines.
    """
    lead, _, rest = verdict_text(v).partition("; others: ")
    others = rest.removesuffix(".").split("; ") if rest else []
    lines = textwrap.wrap(lead + ("; others:" if others else "."), WIDTH, break_on_hyphens=False)
    for i, o in enumerate(others):
        end = "." if i == len(others) - 1 else ";"
        lines += textwrap.wrap(
            o + end, WIDTH, initial_indent="  ", subsequent_indent="    ", break_on_hyphens=False
        )
    return lines


def format_text(comparison, *, wide: bool = False) -> str:
    """What ``jaxtma compare`` prints: a table per case, the legend, the matched check, the verdict.

    Args:
        comparison: the :class:`jaxtma.experiments.compare.Comparison`.
        wide: the wide tables (every tabled sample and the NIS columns); the default tables,
            the legends and the wrapped verdict fit :data:`WIDTH` columns.

    Returns:
        The text, newline-separated.
    """
    c = comparison
    text = [
        "\n\n".join(
            format_case(case, c.runs, c.samples, at=c.at, wide=wide) for case in c.cases.values()
        ),
        "",
        *legend_lines(c, wide=wide),
    ]
    matched = matched_lines(c)
    if matched:
        text += ["", *matched]
    if c.scenario2_verdict is not None:
        text += ["", *verdict_lines(c.scenario2_verdict)]
    return "\n".join(text)


#: Columns of ``--csv`` before the RMSE ones (one row per case and filter).
CSV_HEAD = (
    "case",
    "filter",
    "kind",
    "convergence_measure",
    "convergence_median",
    "convergence_mean",
    "convergence_p10",
    "convergence_p90",
    "fraction_converged",
)


def csv_rows(comparison) -> tuple[list[str], list[list]]:
    """The ``--csv`` table: one row per case and filter with every figure of the JSON's rows.

    Columns: :data:`CSV_HEAD`, then per tabled sample ``K`` ``position_m_at_K``,
    ``position_ratio_at_K``, ``velocity_mps_at_K``, ``velocity_ratio_at_K``, then the rest of
    the JSON row (ANEES and its band, "% outside" as a fraction and the sample it counts from,
    ANIS, the consistency metrics, timing, ``gap_closed``); empty where a figure is undefined.

    Args:
        comparison: the :class:`jaxtma.experiments.compare.Comparison`.

    Returns:
        ``(header, rows)``.
    """
    c = comparison
    rmse = [
        f"{q}_at_{k}"
        for k in c.at
        for q in ("position_m", "position_ratio", "velocity_mps", "velocity_ratio")
    ]
    header: list[str] = [*CSV_HEAD, *rmse]
    rows = []
    for name, case in c.cases.items():
        for n, r in case.rows.items():
            flat: dict = dict(case=name, filter=n, kind=r.kind)
            for key, value in _row_json(r, True).items():
                if key == "rmse_at":
                    for k, v in value.items():
                        flat.update({f"{q}_at_{k}": x for q, x in v.items()})
                elif key == "anees_band_mean":
                    low, high = value or (None, None)
                    flat.update(anees_band_mean_low=low, anees_band_mean_high=high)
                else:
                    flat[key] = value
            for key in flat:
                if key not in header:
                    header.append(key)
            rows.append(flat)
    return header, [[_csv_cell(row.get(h)) for h in header] for row in rows]


def _csv_cell(v):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, float):
        return f"{v:.10g}"
    return v


def csv_text(comparison) -> str:
    """:func:`csv_rows` as CSV text (``csv`` module, header first).

    Args:
        comparison: the :class:`jaxtma.experiments.compare.Comparison`.

    Returns:
        The CSV text.
    """
    header, rows = csv_rows(comparison)
    buf = StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue()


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
        outside_from_sample=int(r.consistency.first_sample),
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
    """Run ``jaxtma compare`` on the parsed ``args``; returns the exit code (0, or 2: bad input).

    Every output (``--out``, ``--json``, ``--csv``) is checked before the run; bad input is a
    message on stderr and exit code 2, with nothing written.

    Args:
        args: the ``argparse.Namespace`` of :func:`configure`'s options.

    Returns:
        The exit code.
    """
    try:
        at, filter_names, cases = _validate(args)
        if args.out is not None:
            options.check_output_folder(args.out, "--out")
        if args.json_path:
            options.check_output_file(
                args.json_path, "--json", inputs=[args.params], created_folder=args.out
            )
        if args.csv:
            options.check_output_file(
                args.csv, "--csv", inputs=[args.params], created_folder=args.out
            )
            if args.json_path and os.path.abspath(args.csv) == os.path.abspath(args.json_path):
                raise ValueError(f"--csv {_short(args.csv)}: the same file as --json")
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
    text = format_text(comparison, wide=args.wide)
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
    if args.csv:
        try:
            io.atomic_write_text(args.csv, csv_text(comparison), inputs=[args.params], flag="--csv")
        except (ValueError, OSError) as err:
            print(f"jaxtma compare: cannot write {args.csv}: {err}", file=sys.stderr)
            return 2
        print(f"wrote {args.csv}", file=sys.stderr)
    return 0

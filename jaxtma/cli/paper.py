"""``jaxtma paper``: reproduce the paper's Tables 3 and 5 and Figures 5-12.

Prints a table beside the paper's (paper value, this single run, Monte Carlo median, 10th and
90th percentiles, fraction converged), writes PNG figures into ``--out`` and, with ``--json``,
the numbers as JSON. float64 unless ``--dtype float32``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from jaxtma._limits import MAX_SAMPLES
from jaxtma.cli import header, options, progress

FIGURES = {
    1: {"paths": 5, "speed": 6, "course": 7, "elevation": 8},
    2: {"paths": 9, "speed": 10, "course": 11, "elevation": 12},
}


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``jaxtma paper`` to ``parser``.

    Args:
        parser: the ``paper`` subcommand's parser, changed in place.
    """
    options.add_seed_argument(parser)
    parser.add_argument(
        "--runs", type=int, default=1000, help="Monte Carlo runs per scenario (default 1000)"
    )
    parser.add_argument(
        "--samples",
        type=int,
        default=600,
        help=f"run length, 320 to {MAX_SAMPLES} (the bound of every command; default 600)",
    )
    parser.add_argument(
        "--out",
        default="paper_out",
        help="output folder for figures (created if missing; existing figures are replaced)",
    )
    options.add_results_json_argument(parser)
    options.add_dtype_argument(parser)
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    options.add_filter_arguments(parser)


class _Progress:
    """The Monte Carlo bar of each scenario (tqdm on stderr: runs done, rate, time left).

    A bar starts at the first finished block (so that its rate excludes the compile, which
    the heartbeat of :mod:`jaxtma.cli.progress` covers) and ends with the scenario.
    """

    def __init__(self):
        self.bar = None
        self.scenario = None

    def __call__(self, scenario_id, done, total):
        from tqdm import tqdm

        if self.bar is None or self.scenario != scenario_id:
            self.close()
            self.scenario = scenario_id
            self.bar = tqdm(total=total, initial=done, desc=f"  scenario {scenario_id}: Monte "
                            "Carlo", unit="run", file=sys.stderr, dynamic_ncols=True)  # fmt: skip
        else:
            self.bar.update(done - self.bar.n)
        if done >= total:
            self.close()

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _fmt(value):
    if value is None:
        return "n/c"
    if isinstance(value, float):
        return f"{value:.1f}"
    return str(value)


def format_table(record) -> str:
    """The text table of one scenario record (:func:`jaxtma.experiments.paper.table_row`).

    Args:
        record: the scenario's JSON record (``id``, ``paper``, ``single_run``,
            ``monte_carlo``).

    Returns:
        The table's lines joined by newlines: title, header, one row per quantity (course,
        speed, elevation, total) and the Monte Carlo footnote.
    """
    mc = record["monte_carlo"]
    title = (
        "Table 3 - scenario 1, non-manoeuvring"
        if record["id"] == 1
        else "Table 5 - scenario 2, manoeuvring (turn at sample 300)"
    )
    lines = [
        f"{title}: convergence sample",
        "",
        f"{'quantity':<10} {'paper':>6} {'single':>7} {'MC median':>10} {'MC p10':>7} "
        f"{'MC p90':>7} {'converged':>10}",
    ]
    for key in ("course", "speed", "elevation", "total"):
        lines.append(
            f"{key:<10} {record['paper'][key]:>6} {_fmt(record['single_run'][key]):>7} "
            f"{_fmt(mc['median'][key]):>10} {_fmt(mc['p10'][key]):>7} {_fmt(mc['p90'][key]):>7} "
            f"{mc['fraction_converged'][key]:>10.3f}"
        )
    lines += [
        f"({mc['runs']} Monte Carlo runs; n/c = not converged by the last sample;",
        f" gate on {100 * mc['gate_fraction']:.2f} % of samples; "
        f"{mc['covariance_repairs']} covariance repairs; "
        f"{mc['nonfinite_values']} non-finite values)",
    ]
    return "\n".join(lines)


def _figures(result, out_dir, runs):
    from jaxtma import plots

    sid = result.scenario_id
    numbers = FIGURES[sid]
    truth = result.single_truth
    est_target = result.single_estimate[:, 3:] + truth.observer_position
    est_target = np.where(result.single_initialised[:, None], est_target, np.nan)
    onset = result.onset
    written = []
    label = f"scenario {sid}"
    fig = plots.paths_figure(
        truth.target_position,
        est_target,
        truth.observer_position,
        f"Fig. {numbers['paths']}: true and estimated target paths, {label}",
        onset_index=None if onset is None else onset - 1,
    )
    written.append(
        plots.save(fig, os.path.join(out_dir, f"fig{numbers['paths']:02d}_paths_scenario{sid}.png"))
    )
    k0 = 3 if onset is None else onset
    specs = (
        ("speed", 1, 1.0, "speed error (m/s)"),
        ("course", 0, 3.0, "course error (deg)"),
        ("elevation", 2, 1.0, "elevation error (deg)"),
    )
    for name, col, bound, ylabel in specs:
        p5, p50, p95 = (result.mc_error_percentiles[i, :, col] for i in range(3))
        fig = plots.error_figure(
            result.single_errors[:, col],
            p50,
            p5,
            p95,
            bound,
            ylabel,
            f"Fig. {numbers[name]}: {name} error, {label}",
            k0=k0,
            onset=onset,
            runs=runs,
        )
        written.append(
            plots.save(
                fig, os.path.join(out_dir, f"fig{numbers[name]:02d}_{name}_error_scenario{sid}.png")
            )
        )
    return written


def main(args) -> int:
    """Run ``jaxtma paper`` on the parsed ``args``; returns the exit code (0, or 2: bad input).

    Args:
        args: the namespace parsed by the options of :func:`configure` and
            :func:`jaxtma.cli.options.add_runtime_arguments`; ``runs`` in ``[1, 10000000]``,
            ``samples`` in ``[320, MAX_SAMPLES]``.
    """
    if args.runs < 1 or args.runs > 10_000_000:
        print(
            f"jaxtma paper: --runs = {args.runs} is out of range: allowed [1, 10000000]",
            file=sys.stderr,
        )
        return 2
    if args.samples < 320 or args.samples > MAX_SAMPLES:
        print(
            f"jaxtma paper: --samples = {args.samples} is out of range: allowed "
            f"[320, {MAX_SAMPLES}] (scenario 2 turns at sample 300-312)",
            file=sys.stderr,
        )
        return 2
    dtype = options.dtype_from_args(args)

    from jaxtma import io
    from jaxtma.experiments import paper

    try:
        figures = not args.no_figures
        if figures:
            options.check_output_folder(args.out, "--out")
        if args.json_path:
            options.check_output_file(
                args.json_path,
                "--json",
                inputs=[args.params],
                created_folder=args.out if figures else None,
            )
        filt, params = options.filter_from_args(args, dtype)
        if figures:
            os.makedirs(args.out, exist_ok=True)
    except (OSError, ValueError) as exc:
        print(f"jaxtma paper: {exc}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    print(
        header.header_line(
            "paper",
            filt,
            source=header.params_source(args),
            family="the paper's scenarios 1 and 2 (Tables 2 and 4)",
            dtype=args.dtype,
        ),
        file=sys.stderr,
    )
    print(
        f"jaxtma paper: scenarios 1 and 2, single run + {args.runs} Monte Carlo runs each, "
        f"{args.samples} samples, {args.dtype}",
        file=sys.stderr,
    )
    bars = _Progress()
    # Figures are drawn on one worker thread as each scenario finishes: scenario 1's overlap
    # scenario 2's Monte Carlo, whose compiled calls release the GIL.
    drawing = []
    with ThreadPoolExecutor(max_workers=1) as pool:
        with progress.Heartbeat("jaxtma paper"):
            results = paper.reproduce(
                filt,
                params,
                seed=args.seed,
                runs=args.runs,
                num_samples=args.samples,
                dtype=dtype,
                progress=bars,
                on_result=None
                if args.no_figures
                else lambda r: drawing.append(pool.submit(_figures, r, args.out, args.runs)),
            )
        bars.close()
        records = [paper.table_row(r) for r in results]
        for record in records:
            print()
            print(format_table(record))
        written = [path for future in drawing for path in future.result()]
    if not args.no_figures:
        print(f"\nfigures: {len(written)} PNG files in {args.out}/")
    if args.json_path:
        config_record = {
            "seed": args.seed,
            "runs": args.runs,
            "samples": args.samples,
            "dtype": args.dtype,
            "filter_kind": filt.kind,
            "filter": {k: float(v) for k, v in params._asdict().items()},
            "filter_units": "SI and radians (sigma_bearing, sigma_elevation in rad)",
            "filter_config": filt._asdict(),
            "scenarios": {str(r.scenario_id): _scenario_record(r.scenario_id) for r in results},
            "acceptance": {"course_deg": 3.0, "speed_mps": 1.0, "elevation_deg": 1.0},
            "wall_time_s": round(time.perf_counter() - start, 2),
        }
        payload = {"scenarios": records, "config": config_record}
        try:
            io.atomic_write_text(
                args.json_path, json.dumps(payload, indent=2), inputs=[args.params], flag="--json"
            )
        except (OSError, ValueError) as exc:
            print(f"jaxtma paper: cannot write {args.json_path}: {exc}", file=sys.stderr)
            return 2
        print(f"results: {args.json_path}")
    print(f"done in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0


def _scenario_record(sid):
    from jaxtma import scenario as scenario_lib

    scen = (scenario_lib.scenario1 if sid == 1 else scenario_lib.scenario2)()
    out = {}
    for name, value in scen._asdict().items():
        arr = np.asarray(value)
        out[name] = (
            arr.tolist() if arr.ndim else (int(arr) if arr.dtype.kind == "i" else float(arr))
        )
    out["units"] = "SI and radians; onsets are sample numbers (2**30 = none)"
    return out

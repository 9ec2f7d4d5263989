"""``jaxtma tune``: gradient-based tuning of a filter's parameters, and its evaluation.

Tunes the chosen filter (``--filter ukf|ekf|imm``; default parameters: fudge and threshold for
the UKF and EKF, the high-noise model's ``sigma_w_high`` and ``rate_up`` for the IMM) on training
trajectories of a scenario family with the relaxed loss (soft gate, soft convergence delay),
grid-searches the same two parameters as a filter bank, and evaluates the filter's defaults,
the tuned and the grid-best settings on held-out trajectories with the hard filter and the hard
metric. The UKF's gradients run through its readable reference (``Vmapped(UKF())``).
Writes the tuned settings (``--params-out``, the
:func:`jaxtma.io.save_params` format, evaluation under ``"evaluation"``) and the full study
(``--json``), and prints the evaluation table.

The defaults finish in a few minutes on a 2-core CPU. Bigger settings (for the figures in the
README): ``--runs 32 --steps 40 --grid 16 --eval-runs 1000 --tune sigma_w,alpha``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from jaxtma.cli import options


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=32, help="trajectories per step (32)")
    parser.add_argument("--steps", type=int, default=30, help="optimiser steps (30)")
    parser.add_argument(
        "--family",
        default="mixed",
        help="scenario family: mixed (default), paper, scenario1, scenario2",
    )
    parser.add_argument(
        "--maneuver-fraction",
        type=float,
        default=0.5,
        help="fraction of manoeuvring targets of the mixed family (0.5)",
    )
    parser.add_argument("--samples", type=int, default=600, help="run length T (600)")
    parser.add_argument(
        "--grid",
        type=int,
        default=8,
        help="grid size per axis (8; 16 for the full study; 0 = no grid)",
    )
    parser.add_argument(
        "--grid-runs", type=int, default=None, help="trajectories per grid cell (default: --runs)"
    )
    parser.add_argument(
        "--eval-runs", type=int, default=256, help="held-out trajectories for the evaluation (256)"
    )
    parser.add_argument(
        "--mode", choices=("forward", "reverse"), default="forward", help="gradient mode (forward)"
    )
    parser.add_argument(
        "--tune", default="", help="extra parameters tuned in a second run, e.g. sigma_w,alpha"
    )
    parser.add_argument("--loss", choices=("mean", "quantile", "post_maneuver"), default="mean")
    parser.add_argument("--quantile", type=float, default=0.9, help="for --loss quantile")
    parser.add_argument(
        "--temperature-scale",
        type=float,
        default=50.0,
        help="soft-violation temperatures = bounds / this (50)",
    )
    parser.add_argument(
        "--gate-temperature",
        type=float,
        default=1.0,
        help="soft gate temperature (1.0, statistic units)",
    )
    parser.add_argument(
        "--horizon",
        type=int,
        default=0,
        help="samples counted by the soft convergence from k0 (0 = all, the default)",
    )
    parser.add_argument("--lr", type=float, default=0.15, help="peak learning rate (0.15)")
    parser.add_argument(
        "--crn", action="store_true", help="common random numbers: one fixed training batch"
    )
    parser.add_argument(
        "--no-soft-grid", action="store_true", help="skip the soft-loss grid (rank correlation)"
    )
    options.add_seed_argument(parser)
    options.add_filter_arguments(parser, flags=False)
    parser.add_argument(
        "--params-out",
        default="tuned.json",
        help="tuned settings (JSON; default tuned.json; an existing file is replaced atomically)",
    )
    parser.add_argument(
        "--json", default=None, help="full study (JSON; an existing file is replaced atomically)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def main(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jaxtma import families, io, tune, tuning_study
    from jaxtma.filters import UKF, Vmapped

    extra = tuple(n.strip() for n in args.tune.split(",") if n.strip())
    try:
        settings = tune.LossSettings(
            kind=args.loss,
            quantile=args.quantile,
            temperature_scale=args.temperature_scale,
            gate_temperature=args.gate_temperature,
            horizon=args.horizon or None,
        ).validate()
        options.check_output_file(args.params_out, "--params-out", inputs=[args.params])
        if args.json:
            options.check_output_file(args.json, "--json", inputs=[args.params])
            if os.path.realpath(args.json) == os.path.realpath(args.params_out):
                raise ValueError(f"--json {args.json}: is also --params-out; give two files")
        filt, base = options.filter_from_args(args, jnp.float64)
        family = families.by_name(
            args.family, args.samples, maneuver_fraction=args.maneuver_fraction
        )
        for name in ("runs", "steps", "eval_runs"):
            if getattr(args, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} = {getattr(args, name)}: allowed >= 1"
                )
        if args.grid < 0 or args.grid == 1:
            raise ValueError(f"--grid = {args.grid}: allowed 0 or >= 2")
        result = tuning_study.study(
            filt,
            family=family,
            base=base,
            grad_filter=Vmapped(filt) if isinstance(filt, UKF) else filt,
            num_samples=args.samples,
            runs=args.runs,
            steps=args.steps,
            grid_size=args.grid,
            grid_runs=args.grid_runs,
            eval_runs=args.eval_runs,
            seed=args.seed,
            extra=extra,
            mode=args.mode,
            settings=settings,
            learning_rate=args.lr,
            fresh_batches=not args.crn,
            soft_grid=not args.no_soft_grid,
            progress=not args.quiet,
        )
    except (ValueError, OSError) as err:
        print(f"jaxtma tune: error: {err}", file=sys.stderr)
        return 2
    report = result.report
    report["family"] = {"name": args.family, "maneuver_fraction": args.maneuver_fraction}
    try:
        io.save_params(
            args.params_out,
            filt,
            result.tuned.params,
            extra={
                "evaluation": {
                    "table": report["evaluation"],
                    "comparisons": report["comparisons"],
                    "compute_trajectory_steps": report["compute_trajectory_steps"],
                }
            },
            inputs=[args.params],
        )
        if args.json:
            io.atomic_write_text(
                args.json,
                json.dumps(io.to_jsonable(report), indent=2) + "\n",
                inputs=[args.params],
                flag="--json",
            )
    except (ValueError, OSError) as err:
        print(f"jaxtma tune: error: cannot write the results: {err}", file=sys.stderr)
        return 2
    print(tuning_study.format_table(result.evaluation, result.compute))
    for name, c in result.comparisons.items():
        se = c["mean_diff_se"]
        rel = c["relative"]
        p90 = c["straight_p90_relative"]
        print(
            f"{name:<15} mean delay diff {c['mean_diff']:+7.2f} ± {se:.2f} samples "
            f"({100 * rel:+.1f} %), straight p90 "
            + (f"{100 * p90:+.1f} %" if p90 is not None else "n/a")
        )
    if result.grid is not None and not args.no_soft_grid:
        print(f"Spearman(soft loss, hard metric) over the grid: {result.grid.spearman:.3f}")
    print(f"tuned settings written to {args.params_out}", file=sys.stderr)
    return 0

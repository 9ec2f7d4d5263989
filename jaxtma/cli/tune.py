"""``jaxtma tune``: find the best settings of the UKF, the EKF and the IMM, and report them on
held-out runs.

A thin layer over :func:`jaxtma.tuning_study.search_study`: for each filter kind, a global
filter bank over the full parameter ranges and the enumerated static structures, multi-start
gradient refinement (optax, forward mode) of the best cells, selection on separate runs under
the constraints (false alarms <= 1 % of straight samples, straight-target p90 within 5 % of the
paper defaults'); then the held-out evaluation against the paper's defaults, no inflation, the
IMM's defaults and the clairvoyant bound. Prints the table, writes the winner
(``--params-out``; the shipped preset with ``--preset-out``) and the study (``--json``).

Sizes: ``--study quick`` (default: a few minutes on 2 cores) and ``--study full`` (the README's
figures and the shipped presets). ``--filter all`` (default) searches every kind.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from jaxtma.cli import options


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--filter",
        default="all",
        choices=("all", *options.filter_kinds()),
        help="filter kind to search (default all)",
    )
    parser.add_argument(
        "--study", default="quick", choices=("quick", "full", "test"), help="size (quick)"
    )
    parser.add_argument("--samples", type=int, default=600, help="run length T (600)")
    options.add_seed_argument(parser, help="seed of the study")
    parser.add_argument("--eval-runs", type=int, default=None, help="held-out trajectories")
    parser.add_argument("--params-out", default="tuned.json", help="the winner (params JSON)")
    parser.add_argument(
        "--preset-out", default=None, help="also write the winner as a preset (with its report)"
    )
    parser.add_argument(
        "--ukf-preset-out", default=None, help="write the best UKF-detector setting as a preset"
    )
    parser.add_argument(
        "--generalise",
        action="store_true",
        help="also evaluate the winners on other families (paper, broad, scenarios 1 and 2, "
        "a mixed variant with other onsets and observer course)",
    )
    parser.add_argument(
        "--json",
        default=None,
        help="the full study (JSON; replaced atomically)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def main(args) -> int:
    from jaxtma._checks import check_int

    try:
        check_int("--samples", args.samples, 320, 100_000)
        if args.eval_runs is not None:
            check_int("--eval-runs", args.eval_runs, 2, 10**7)
        # Every output is checked before the (long) study runs, and no two may be one file.
        seen: dict[str, str] = {}
        for flag in ("params_out", "preset_out", "ukf_preset_out", "json"):
            path = getattr(args, flag)
            if path is None:
                continue
            name = "--" + flag.replace("_", "-")
            options.check_output_file(path, name)
            real = os.path.realpath(path)
            if real in seen:
                raise ValueError(f"{name} {path}: is also {seen[real]}; give separate files")
            seen[real] = name
    except (ValueError, OSError) as err:
        print(f"jaxtma tune: error: {err}", file=sys.stderr)
        return 2

    options.select_dtype("float64")
    from jaxtma import io
    from jaxtma.experiments import tuning_study

    kinds = ("ukf", "imm", "ekf") if args.filter == "all" else (args.filter,)
    overrides = {} if args.eval_runs is None else {"eval_runs": args.eval_runs}
    study = tuning_study.search_study(
        kinds,
        profile=args.study,
        seed=args.seed,
        num_samples=args.samples,
        progress=not args.quiet,
        **overrides,
    )
    ev = study.evaluation
    print(tuning_study.format_table(ev, study.compute))
    best_filter, best_params = study.winners["preset"]
    summary = {k: v for k, v in study.report["evaluation"]["preset"].items()}
    io.save_params(
        args.params_out,
        best_filter,
        best_params,
        extra={"evaluation": summary, "study": args.study},
    )
    print(f"winner ({best_filter.kind}) written to {args.params_out}", file=sys.stderr)
    about = (
        f"jaxtma tune --study {args.study} --seed {args.seed}: the winner of the search over "
        f"{', '.join(kinds)} on the mixed family (half manoeuvring), selected on separate runs "
        "under the constraints, evaluated on held-out runs (evaluation below)."
    )
    if args.preset_out:
        data = tuning_study.preset_dict(best_filter, best_params, about=about,
                                        evaluation=summary)  # fmt: skip
        io.atomic_write_text(args.preset_out, json.dumps(data, indent=2) + "\n")
        print(f"preset written to {args.preset_out}", file=sys.stderr)
    if args.ukf_preset_out and "ukf" in study.winners:
        f, p = study.winners["ukf"]
        data = tuning_study.preset_dict(
            f, p, about=about.replace("the winner of", "the best UKF detector of"),
            evaluation={k: v for k, v in study.report["evaluation"]["ukf"].items()},
        )  # fmt: skip
        io.atomic_write_text(args.ukf_preset_out, json.dumps(data, indent=2) + "\n")
        print(f"UKF preset written to {args.ukf_preset_out}", file=sys.stderr)
    if args.generalise:
        presets = {"preset": study.winners["preset"]}
        if "ukf" in study.winners:
            presets["ukf"] = study.winners["ukf"]
        runs = study.report["size"]["eval_runs"]
        gen = tuning_study.generalisation(
            presets, num_runs=runs, num_samples=args.samples, seed=args.seed,
            progress=not args.quiet,
        )  # fmt: skip
        study.report["generalisation"] = gen
        print(f"\nOther families ({runs} held-out runs each; mean delay ± se, vs the defaults):")
        for fam, rows in gen.items():
            cells = [
                f"{label} {r['mean']:6.1f}±{r['mean_se'] or 0:.1f} ({100 * r['relative']:+.0f}%, "
                f"conv {r['fraction_converged']:.3f}, nonfinite {r['nonfinite']})"
                for label, r in rows.items()
            ]
            print(f"  {fam:<14} " + "; ".join(cells))
    if args.json:
        io.atomic_write_text(args.json, json.dumps(io.to_jsonable(study.report), indent=2) + "\n")
    return 0

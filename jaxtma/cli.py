"""Command-line entry point: ``jaxtma paper | track | mc | tune | compare``.

A thin layer: each sub-command lives in its own ``cli_<name>`` module exposing
``configure(parser)`` and ``main(args) -> int``; they parse, call the library, print and write
files. Modules are imported lazily so ``jaxtma --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

COMMANDS = {
    "paper": ("jaxtma.cli_paper", "reproduce the paper's Tables 3 and 5 and Figures 5-12"),
    "track": ("jaxtma.cli_track", "run the filter over a recorded sonar log (CSV)"),
    "mc": ("jaxtma.cli_mc", "batched Monte Carlo over a scenario family and a filter bank"),
    "tune": ("jaxtma.cli_tune", "gradient-based tuning of the fudge factor and threshold"),
    "compare": ("jaxtma.cli_compare", "compare the UKF, EKF and IMM against the CRLB"),
}


def avoid_cpu_scheduler_deadlock() -> None:
    """Turn off XLA:CPU's concurrency-optimised scheduler unless the user set it.

    With jaxlib 0.10.2 on a 2-core machine, large batched programs (the IMM at >= 64 runs, and
    more rarely the UKF at 200 runs) hung for good inside ``block_until_ready``, every thread
    idle on a futex; with this flag off the same programs run. The flag only orders the thunks
    (results are unchanged). It is read when the CPU backend starts, so it must be set before
    the first computation: the CLI, the test suite and the benchmarks call this first.
    """
    flag = "--xla_cpu_enable_concurrency_optimized_scheduler"
    flags = os.environ.get("XLA_FLAGS", "")
    if flag not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {flag}=false".strip()


def main(argv=None) -> int:
    avoid_cpu_scheduler_deadlock()
    parser = argparse.ArgumentParser(prog="jaxtma", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = argv[0] if argv and argv[0] in COMMANDS else None
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            module = importlib.import_module(module_name)
            module.configure(p)
            p.set_defaults(_module=module)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return int(args._module.main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

"""Command-line entry point: ``jaxtma paper | track | mc | tune | compare``.

A thin layer: each sub-command lives in its own ``cli_<name>`` module exposing
``configure(parser)`` and ``main(args) -> int``; they parse, call the library, print and write
files. Modules are imported lazily so ``jaxtma --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {
    "paper": ("jaxtma.cli_paper", "reproduce the paper's Tables 3 and 5 and Figures 5-12"),
    "track": ("jaxtma.cli_track", "run the filter over a recorded sonar log (CSV)"),
    "mc": ("jaxtma.cli_mc", "batched Monte Carlo over a scenario family and a filter bank"),
    "tune": ("jaxtma.cli_tune", "gradient-based tuning of the fudge factor and threshold"),
    "compare": ("jaxtma.cli_compare", "compare the UKF, EKF and IMM against the CRLB"),
}


def main(argv=None) -> int:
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

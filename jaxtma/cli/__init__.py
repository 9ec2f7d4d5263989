"""Command-line entry point: ``jaxtma paper | track | plot | mc | tune | compare | families``.

A thin layer: each sub-command lives in its own module of this package exposing
``configure(parser)`` and ``main(args) -> int``; they parse, call the library, print and write
files. Names become filter values only here (:mod:`jaxtma.cli.options`). Modules are imported
lazily so ``jaxtma --help`` stays fast. Exit codes: 0 success, 2 bad input (nothing written),
3 ``jaxtma track`` only: the filter's output went non-finite (nothing written either). Every
file a command writes goes through ``jaxtma.io.atomic_writer`` (an existing file is replaced
atomically; inputs, folders, FIFOs and devices are refused); seeds are integers in
``[0, 2**32 - 1]`` in every command (``jaxtma.cli.options.SEED_RANGE``). Every command runs on
one CPU host device per usable core unless ``--devices N`` or ``XLA_FLAGS`` says otherwise, and
uses JAX's persistent compilation cache unless ``--no-cache`` or ``JAXTMA_NO_CACHE=1``
(``jaxtma.cli.options.setup_runtime``); neither changes a result.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from jaxtma.runtime import avoid_cpu_scheduler_deadlock

COMMANDS = {
    "paper": ("jaxtma.cli.paper", "reproduce the paper's Tables 3 and 5 and Figures 5-12"),
    "track": ("jaxtma.cli.track", "run a filter over a recorded sonar log (CSV)"),
    "plot": ("jaxtma.cli.plot", "draw a track CSV (paths, course/speed/elevation, detector)"),
    "mc": ("jaxtma.cli.mc", "batched Monte Carlo over a scenario family and a filter bank"),
    "tune": ("jaxtma.cli.tune", "tune a filter's parameters (UKF, EKF or IMM)"),
    "compare": ("jaxtma.cli.compare", "compare the UKF, EKF and IMM against the CRLB"),
    "families": ("jaxtma.cli.families", "list the engagement families; show one as a file"),
}


def version() -> str:
    """The installed distribution's version (``importlib.metadata``), else ``__version__``."""
    from importlib import metadata

    try:
        return metadata.version("jaxtma")
    except metadata.PackageNotFoundError:
        import jaxtma

        return jaxtma.__version__


def main(argv=None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); returns the exit code.

    Args:
        argv: the arguments after the program name (strings), or ``None`` for
            ``sys.argv[1:]``.

    Returns:
        The command's exit code; 2 without a command or for a bad runtime option
        (:func:`jaxtma.cli.options.setup_runtime`, message on stderr).

    Raises:
        SystemExit: from ``argparse``: code 2 for an unknown or malformed option, 0 after
            ``--help`` or ``--version``.
    """
    avoid_cpu_scheduler_deadlock()
    parser = argparse.ArgumentParser(prog="jaxtma", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = argv[0] if argv and argv[0] in COMMANDS else None
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            module = importlib.import_module(module_name)
            module.configure(p)
            from jaxtma.cli import options

            options.add_runtime_arguments(p)
            p.set_defaults(_module=module)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    # Before the command's first computation: the device count is read when JAX starts.
    from jaxtma.cli import options

    error = options.setup_runtime(args)
    if error is not None:
        print(f"jaxtma {args.command}: error: {error}", file=sys.stderr)
        return 2
    return int(args._module.main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

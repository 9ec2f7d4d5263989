"""``jaxtma families``: the shipped engagement families; ``--family NAME|FILE`` for commands.

Examples::

    jaxtma families                     # one line per named family
    jaxtma families show two_leg > mine.toml   # a file to copy and edit
    jaxtma mc --family mine.toml --runs 500

Every command's ``--family`` takes a name (``jaxtma families``) or the path of a family file
(TOML or JSON; README, "Your own engagements: family files"): :func:`add_family_argument`
declares it, :func:`family_from_args` turns it into a family value
(:func:`jaxtma.families.resolve`), raising ``ValueError`` for a bad name or file.
"""

from __future__ import annotations

import argparse
import sys


def add_family_argument(parser: argparse.ArgumentParser, default: str = "paper",
                        help: str = "scenario family") -> None:  # fmt: skip
    """Add ``--family NAME|FILE`` (a shipped name or a family file's path).

    Args:
        parser: the command's parser.
        default: the default family name.
        help: the start of the option's help text.
    """
    parser.add_argument(
        "--family",
        default=default,
        metavar="NAME|FILE",
        help=f"{help}: a name listed by 'jaxtma families' or a .toml/.json family file, or "
        f"several joined by '+' (a mixture, equal shares: two_leg+zigzag) (default {default})",
    )


def family_from_args(args, num_samples: int | None = None, dtype=None, *,
                     maneuver_fraction: float | None = None):  # fmt: skip
    """The family of ``args.family`` (:func:`jaxtma.families.resolve`).

    Args:
        args: the parsed namespace (``args.family``: a name or a family file's path).
        num_samples: run length (``None``: the family's own).
        dtype: floating dtype of the scenario leaves (``None``: the default float).
        maneuver_fraction: replaces the family's ``maneuver.fraction`` (``None``: keep it).

    Returns:
        The family value (hashable, ``key -> Scenario``).

    Raises:
        ValueError: an unknown name that is no file, or a bad family file (naming the key).
    """
    from jaxtma import families

    return families.resolve(args.family, num_samples, dtype, maneuver_fraction=maneuver_fraction)


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``show NAME`` action to the ``jaxtma families`` subcommand's parser.

    Args:
        parser: the ``families`` subparser.
    """
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    show = sub.add_parser("show", help="print a family as a family file to copy and edit")
    show.add_argument("name", help="a name listed by 'jaxtma families' (or a file's path)")


def main(args) -> int:
    """Run ``jaxtma families``: list the named families, or ``show`` one as a family file.

    Args:
        args: the parsed namespace; ``args.action`` is ``"show"`` (with ``args.name``) or
            absent for the listing.

    Returns:
        The exit code: 0, or 2 (message on stderr) for an unknown name, a bad family file, or
        a Python family that has no family-file form.
    """
    from jaxtma import families

    if getattr(args, "action", None) == "show":
        try:
            family = families.resolve(args.name)
        except ValueError as err:
            print(f"jaxtma families: error: {err}", file=sys.stderr)
            return 2
        if not isinstance(family, families.Spec):
            print(
                f"jaxtma families: error: {args.name} is a Python family (resample-and-select),"
                " not a family file: see jaxtma.families.broad_family",
                file=sys.stderr,
            )
            return 2
        name = families.ALIASES.get(args.name, args.name)
        spec = families.shipped(name) if name in families.SHIPPED else family
        sys.stdout.write(families.to_toml(spec._replace(dtype=None)))
        return 0
    rows = families.describe()
    width = max(len(n) for n, _ in rows)
    for name, text in rows:
        print(f"{name:<{width}}  {text}"[:100])
    print("\n'jaxtma families show NAME' prints one as a file; '--family FILE' runs your own.")
    return 0

"""Command-line options shared by the commands: choosing a filter and its parameters.

This is the one place where a name becomes a filter value (``--filter imm``, ``--preset
tuned-mixed``, the ``"filter"`` key of ``--params FILE``); the library below receives the value.
The parameter flags are derived from the filters' schemas (:mod:`jaxtma.params`): one
``--key-with-dashes`` per user-unit key, validated by the schema with the allowed range named;
the configuration flags (``--detector``, ``--window``, ...) from their ``config_options``. The
filters are those of :data:`jaxtma.filters.FILTER_CLASSES` when the parser is built, so a class
added with :func:`jaxtma.filters.register` has its ``--filter`` name and its flags. ``--dtype``
and the x64 switch are here too (:func:`add_dtype_argument`, :func:`dtype_from_args`).
Precedence: the filter's defaults, then ``--params FILE`` or ``--preset NAME``, then the flags.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from jaxtma.filters import FILTER_CLASSES

__all__ = [
    "filter_kinds",
    "add_filter_arguments",
    "DTYPES",
    "add_dtype_argument",
    "dtype_from_args",
    "select_dtype",
    "settings_source",
    "filter_from_args",
    "EXIT_BAD_INPUT",
    "ensure_output_folder",
    "SEED_RANGE",
    "seed_value",
    "add_seed_argument",
    "add_results_json_argument",
    "check_output_folder",
    "check_output_file",
    "add_runtime_arguments",
    "devices_value",
    "runs_linalg",
    "setup_runtime",
]

EXIT_BAD_INPUT = 2


def filter_kinds() -> tuple[str, ...]:
    """The ``--filter`` names: the kinds of :data:`jaxtma.filters.FILTER_CLASSES`, in order."""
    return tuple(cls.kind for cls in FILTER_CLASSES)


def _param_fields():
    """Every schema field by user key (a key shared by two filters appears once)."""
    fields: dict[str, tuple[Any, list[str]]] = {}
    for cls in FILTER_CLASSES:
        for f in cls.schema.fields:
            fields.setdefault(f.key, (f, []))[1].append(cls.kind)
    return fields


def _config_options() -> dict[str, tuple[Any, list[str]]]:
    """Every static option (``config_options``) by name, as :func:`_param_fields`."""
    options: dict[str, tuple[Any, list[str]]] = {}
    for cls in FILTER_CLASSES:
        for o in cls.config_options.options:
            options.setdefault(o.name, (o, []))[1].append(cls.kind)
    return options


def add_filter_arguments(parser: argparse.ArgumentParser, *, flags: bool = True) -> None:
    """``--filter``, ``--params``, ``--preset`` and (with ``flags``) one flag per parameter.

    Args:
        parser: the command's parser, changed in place.
        flags: also add the parameter flags (``--sigma-w``..., stored as ``p_<key>``) and
            the static option flags (``--window``..., stored as ``c_<key>``) of every filter
            kind.
    """
    from jaxtma import io

    names = filter_kinds()
    parser.add_argument(
        "--filter",
        choices=names,
        default=None,
        help=f"filter: {', '.join(names)} (default ukf); a --params file or --preset names its own",
    )
    parser.add_argument(
        "--params", metavar="FILE.json", default=None, help="filter settings (jaxtma tune JSON)"
    )
    parser.add_argument(
        "--preset",
        metavar="NAME",
        default=None,
        help=f"shipped settings by name: {', '.join(io.preset_names())}",
    )
    if not flags:
        return
    g = parser.add_argument_group("filter parameters (override --params/--preset)")
    for key, (f, kinds) in _param_fields().items():
        default = "derived" if f.default is None else f"{f.default:g}"
        only = "" if len(kinds) == len(FILTER_CLASSES) else f" [{'/'.join(kinds)}]"
        g.add_argument(
            f"--{key.replace('_', '-')}",
            dest=f"p_{key}",
            type=float,
            default=None,
            help=f"{f.help}, {f.allowed()} (default {default}){only}".replace("%", "%%"),
        )
    for key, (o, owners) in _config_options().items():
        only = "" if len(owners) == len(FILTER_CLASSES) else f" [{'/'.join(owners)}]"
        if o.choices is None:
            high = "" if o.high is None else f", {o.high}"
            spec: dict[str, Any] = dict(type=int, metavar="N")
            allowed = f"integer [{o.low}{high}]" if o.high is not None else f"integer >= {o.low}"
        else:
            spec, allowed = dict(choices=o.choices), ""
        text = f"{o.help}{', ' + allowed if allowed else ''} (default {o.default}){only}"
        g.add_argument(
            f"--{key.replace('_', '-')}",
            dest=f"c_{key}",
            default=None,
            help=text.replace("%", "%%"),
            **spec,
        )


def settings_source(args) -> tuple[dict, str]:
    """The settings the options name, unvalidated, and how messages name their source.

    ``--params FILE`` (its JSON), ``--preset NAME`` (the shipped file), else ``{"filter":
    --filter or "ukf"}`` with no source. Reads JSON only, so it may run before JAX starts
    (:func:`runs_linalg`).

    Args:
        args: the parsed options (``params``, ``preset``, ``filter``; any may be absent).

    Returns:
        ``(data, source)``.

    Raises:
        ValueError: for both ``--params`` and ``--preset``, an unknown preset, or a file that is
            missing, a folder or not a JSON object.
        OSError: for an unreadable file.
    """
    from jaxtma import io

    params, preset = getattr(args, "params", None), getattr(args, "preset", None)
    if params is not None and preset is not None:
        raise ValueError("--params and --preset are exclusive: give one")
    if params is not None:
        return io.load_settings(params, flag="--params"), params
    if preset is not None:
        return io.read_preset(preset, label="--preset"), f"preset {preset}"
    return {"filter": getattr(args, "filter", None) or "ukf"}, ""


def filter_from_args(args, dtype):
    """``(filter, params)`` from the parsed options (see the module docstring).

    Args:
        args: namespace parsed with :func:`add_filter_arguments` (``filter``, ``params``,
            ``preset`` and the ``p_*``/``c_*`` flags; flags left out count as not given).
        dtype: floating dtype of the parameter leaves (:func:`select_dtype`).

    Returns:
        ``(filter, params)``: the filter value and its validated params container (scalar
        leaves of ``dtype``), flags overriding the file's or preset's values.

    Raises:
        ValueError: naming the flag, file or field at fault.
        OSError: for an unreadable file.
    """
    from jaxtma import io

    data, source = settings_source(args)
    kind = io.filter_kind(data, source)
    if args.filter is not None and kind != args.filter:
        raise ValueError(
            f"--filter {args.filter} but {source} holds {kind!r} settings; drop --filter or "
            "choose settings of that filter"
        )
    overrides = {}
    for key in _param_fields():
        value = getattr(args, f"p_{key}", None)
        if value is not None:
            overrides[key] = value
    for key in _config_options():
        value = getattr(args, f"c_{key}", None)
        if value is not None:
            overrides[key] = value
    cls = {c.kind: c for c in FILTER_CLASSES}.get(kind)
    if cls is not None:
        for key in overrides:
            if key not in cls.schema.keys() and key not in cls._fields:
                raise ValueError(
                    f"--{key.replace('_', '-')} does not apply to the {kind} filter; its "
                    f"parameters: {', '.join(cls.schema.keys())}; its options: "
                    f"{', '.join(cls._fields)}"
                )
        given = (data.get("params") or {}) if isinstance(data.get("params"), dict) else {}
        changes_detector = any(k in overrides for k in ("detector", "window"))
        if changes_detector and given.get("threshold") is not None and "threshold" not in overrides:
            raise ValueError(
                f"--detector/--window change the detector of {source}, whose threshold "
                f"{given['threshold']!r} was set for its own detector; give --threshold too"
            )
    return io.params_from_dict(data, overrides=overrides, dtype=dtype, source=source)


#: The ``--dtype`` choices.
DTYPES = ("float64", "float32")


def add_dtype_argument(
    parser: argparse.ArgumentParser, help: str = "computation dtype (default float64)"
) -> None:
    """``--dtype`` of every command that has one: ``float64`` (default) or ``float32``.

    Args:
        parser: the command's parser, changed in place.
        help: the option's help text.
    """
    parser.add_argument("--dtype", choices=DTYPES, default="float64", help=help)


def select_dtype(name: str):
    """The JAX dtype ``name`` of :data:`DTYPES`; ``float64`` switches x64 on for the process.

    The CLI chooses the dtype; the library never enables x64 (it follows its inputs), so this
    is the one place that does.

    Args:
        name: ``"float64"`` or ``"float32"``.

    Returns:
        ``jnp.float64`` or ``jnp.float32``.

    Raises:
        ValueError: for a name outside :data:`DTYPES`.
    """
    if name not in DTYPES:
        raise ValueError(f"--dtype {name!r}: allowed {', '.join(DTYPES)}")
    import jax

    if name == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    return jnp.float64 if name == "float64" else jnp.float32


def dtype_from_args(args):
    """:func:`select_dtype` of the parsed ``--dtype`` (:func:`add_dtype_argument`).

    Args:
        args: namespace with ``dtype``, one of :data:`DTYPES`.

    Returns:
        ``jnp.float64`` (x64 switched on) or ``jnp.float32``.

    Raises:
        ValueError: for a name outside :data:`DTYPES`.
    """
    return select_dtype(args.dtype)


def ensure_output_folder(path: str, flag: str) -> None:
    """Raise ``ValueError`` unless the folder that will hold ``path`` exists.

    Args:
        path: the file to be written (``~`` expanded, links resolved).
        flag: how the message names it (e.g. ``"--json"``).

    Raises:
        ValueError: naming ``flag``, ``path`` and the missing folder.
    """
    folder = Path(path).expanduser().resolve().parent
    if not folder.is_dir():
        raise ValueError(f"{flag} {path}: folder {folder} does not exist")


#: Seeds are integers in ``[0, 2**32 - 1]`` in every command (a ``jax.random.PRNGKey`` seed).
SEED_RANGE = (0, 2**32 - 1)


def seed_value(text: str) -> int:
    """``argparse`` type of ``--seed``: an integer in :data:`SEED_RANGE`.

    Args:
        text: the option's text.

    Returns:
        The seed.

    Raises:
        argparse.ArgumentTypeError: for text that is not an integer or lies outside
            :data:`SEED_RANGE` (argparse reports it with exit code 2).
    """
    from jaxtma._checks import short as _short

    low, high = SEED_RANGE
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{_short(text)} is not an integer: allowed [{low}, {high}]"
        ) from None
    if not low <= value <= high:
        raise argparse.ArgumentTypeError(f"{_short(text)} is out of range: allowed [{low}, {high}]")
    return value


def add_seed_argument(parser: argparse.ArgumentParser, help: str = "random seed") -> None:
    """``--seed`` with the one rule of every command (:data:`SEED_RANGE`, default 0).

    Args:
        parser: the command's parser, changed in place.
        help: the start of the option's help text (the range and default are appended).
    """
    low, high = SEED_RANGE
    parser.add_argument(
        "--seed", type=seed_value, default=0, help=f"{help}, integer [{low}, {high}] (default 0)"
    )


def add_results_json_argument(parser: argparse.ArgumentParser) -> None:
    """``--json`` (``args.json_path``) of a command that also writes figures into ``--out``.

    Args:
        parser: the command's parser, changed in place.
    """
    parser.add_argument(
        "--json",
        dest="json_path",
        default=None,
        help="write results as JSON (an existing file is replaced atomically; its folder must "
        "exist, or be --out)",
    )


def check_output_folder(path: str, flag: str) -> Path:
    """Check a folder the command will create (if missing) and write figures into.

    The CLI's edge of :func:`jaxtma.io.files.check_output_folder`.

    Args:
        path: the folder.
        flag: how messages name it (e.g. ``"--out"``).

    Returns:
        The folder, symbolic links resolved.

    Raises:
        ValueError: if ``path`` is empty or names an existing file (not a folder).
        OSError: if the nearest existing folder above it is not writable.
    """
    from jaxtma import io

    return io.check_output_folder(path, flag)


def check_output_file(path: str, flag: str, *, inputs=(), created_folder=None) -> None:
    """Check a file the command will write (:func:`jaxtma.io.files.check_output_file`).

    ``created_folder``: a folder the command creates before writing (its ``--out``); a file
    directly inside it may name a folder that does not exist yet.

    Args:
        path: the file.
        flag: how messages name it (e.g. ``"--json"``).
        inputs: files the command reads, which ``path`` must not replace (``None`` entries
            are skipped).
        created_folder: see above; ``None``: none.

    Raises:
        ValueError, OSError: naming the flag (see :func:`jaxtma.io.check_output_path`).
    """
    from jaxtma import io

    io.check_output_file(path, flag, inputs=inputs, created_folder=created_folder)


def devices_value(text: str) -> int:
    """``argparse`` type of ``--devices``: an integer in ``[1, runtime.MAX_DEVICES]``.

    Args:
        text: the option's text.

    Returns:
        The device count.

    Raises:
        argparse.ArgumentTypeError: for text that is not an integer or lies outside
            ``[1, MAX_DEVICES]`` (argparse reports it with exit code 2).
    """
    from jaxtma._checks import short as _short
    from jaxtma.runtime import MAX_DEVICES

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{_short(text)} is not an integer: allowed [1, {MAX_DEVICES}]"
        ) from None
    if not 1 <= value <= MAX_DEVICES:
        raise argparse.ArgumentTypeError(f"{value} is out of range: allowed [1, {MAX_DEVICES}]")
    return value


def add_runtime_arguments(parser: argparse.ArgumentParser) -> None:
    """``--devices N`` and ``--no-cache``, the options every command has (:func:`setup_runtime`).

    Args:
        parser: the command's parser, changed in place (``devices``, ``no_cache``).
    """
    from jaxtma.runtime import MAX_DEVICES

    g = parser.add_argument_group("runtime (every command)")
    g.add_argument(
        "--devices",
        type=devices_value,
        default=None,
        metavar="N",
        help=f"CPU host devices, integer [1, {MAX_DEVICES}] (default: one per usable core, or "
        "the count XLA_FLAGS sets with --xla_force_host_platform_device_count); results do "
        "not depend on it",
    )
    g.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use the persistent compilation cache ($JAXTMA_CACHE_DIR, else "
        "$XDG_CACHE_HOME/jaxtma/xla or ~/.cache/jaxtma/xla; JAXTMA_NO_CACHE=1 also turns it "
        "off); the cache never changes a result, only the time to compile",
    )


def runs_linalg(args) -> bool:
    """Whether a command will run filters whose batched path calls LAPACK kernels.

    Those run on every host device only with a larger XLA:CPU thread pool, which slows the
    UKF's batch-last kernel (:func:`jaxtma.runtime.use_all_cores`), so the CLI sizes the pool
    for these commands only: ``tune`` searching several kinds or one whose class declares
    ``host_linalg`` (:class:`jaxtma.filters.base.Driven`), ``compare`` (its EKF, IMM and turn
    rows), and ``mc``/``paper`` whose filter (the one :func:`settings_source` names) declares
    it or that run ``--reference``. Read before JAX starts, from the arguments and JSON
    alone; settings that cannot be read count as the UKF (the command reports them).

    Args:
        args: the parsed options of the command.
    """
    from jaxtma import io

    command = getattr(args, "command", None)
    if command == "compare":
        return True
    if command == "tune":
        kind = getattr(args, "filter", "auto")
        if kind in ("auto", "all"):
            return True
    elif command in ("mc", "paper"):
        if getattr(args, "reference", False):
            return True
        try:
            data, source = settings_source(args)
            kind = io.filter_kind(data, source)
        except (OSError, ValueError):
            return False
    else:
        return False
    cls = io.filter_classes().get(kind)
    # A registered class written without ReferenceFilter may lack the declaration: the larger
    # pool is the safe answer (it only slows the UKF's kernel).
    return cls is not None and bool(getattr(cls, "host_linalg", True))


def setup_runtime(args, stream=None) -> str | None:
    """Apply ``--devices`` and the compilation cache before JAX starts; an error or ``None``.

    The host device count: ``--devices N``, else a count set in ``XLA_FLAGS``, else one per
    usable core (:func:`jaxtma.runtime.use_all_cores`). Where JAX already runs in this process
    (the CLI called from Python after a computation) the devices are kept as they are, and
    ``--devices`` must match them. The cache: :func:`jaxtma.runtime.enable_compilation_cache`
    unless ``--no-cache`` or ``JAXTMA_NO_CACHE``; a folder that cannot be created is a note on
    ``stream`` (default stderr) and the run goes on uncached.

    Args:
        args: the parsed options (``devices``, ``no_cache``; either may be absent).
        stream: where notes go.

    Returns:
        The message of a bad setting (the command exits with 2), else ``None``.
    """
    import sys

    from jaxtma import runtime

    stream = sys.stderr if stream is None else stream
    devices = getattr(args, "devices", None)
    try:
        if runtime.backends_initialised():
            import jax

            running = jax.local_device_count()
            if devices is not None and devices != running:
                return (
                    f"--devices {devices}: JAX already runs with {running} device(s) in this "
                    "process; the device count is fixed when JAX starts"
                )
        else:  # keeps a count set in XLA_FLAGS unless --devices is given
            runtime.use_all_cores(devices, linalg=runs_linalg(args))
        folder = None if getattr(args, "no_cache", False) else runtime.compilation_cache_dir()
    except ValueError as err:
        return str(err)
    if folder is not None:
        try:
            runtime.enable_compilation_cache(folder)
        except OSError as err:
            print(f"note: compilation cache off ({folder}: {err})", file=stream)
    return None

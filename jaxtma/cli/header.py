"""The one-line header every command prints first: what ran.

``jaxtma <command> <version>: filter <repr> | settings <source> | family <name> | dtype <d> |
devices <list>`` (on stderr, so that the tables on stdout stay as they are). Shared by the
commands: :func:`header_line` builds it, :func:`params_source` names where the settings came
from (``--params FILE``, ``--preset NAME`` or the filter's defaults).
"""

from __future__ import annotations

__all__ = ["header_line", "params_source", "devices_text"]


def params_source(args) -> str:
    """Where the filter settings came from, from parsed ``--params``/``--preset`` options.

    Args:
        args: the parsed options (``params`` and ``preset`` attributes, either may be absent).

    Returns:
        ``"--params FILE"``, ``"--preset NAME"`` or ``"defaults"``; ``" + flags"`` appended
        when parameter flags (``p_*`` or ``c_*`` options) override them.
    """
    params, preset = getattr(args, "params", None), getattr(args, "preset", None)
    source = f"--params {params}" if params else f"--preset {preset}" if preset else "defaults"
    flagged = sorted(
        k[2:].replace("_", "-")
        for k, v in vars(args).items()
        if k.startswith(("p_", "c_")) and v is not None
    )
    if flagged:
        source += " + " + " ".join(f"--{k}" for k in flagged)
    return source


def devices_text(devices=None) -> str:
    """The JAX devices, e.g. ``"cpu x1"`` or ``"gpu x4 (NVIDIA H100)"``.

    Args:
        devices: a list of devices; default ``jax.devices()``.
    """
    import jax

    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        return "none"
    kinds: dict[tuple[str, str], int] = {}
    for d in devices:
        key = (d.platform, getattr(d, "device_kind", d.platform))
        kinds[key] = kinds.get(key, 0) + 1
    parts = []
    for (platform, kind), count in kinds.items():
        parts.append(f"{platform} x{count}" + (f" ({kind})" if kind != platform else ""))
    return ", ".join(parts)


def header_line(
    command: str,
    filter=None,
    *,
    source: str = "defaults",
    family=None,
    dtype=None,
    devices=None,
    extra: str = "",
) -> str:
    """``jaxtma COMMAND VERSION: filter ... | settings ... | family ... | dtype ... | devices``.

    Args:
        command: the sub-command name.
        filter: the filter value (its ``repr`` names the kind and the configuration), or a
            text naming several (``compare``'s rows, ``tune``'s kinds).
        source: where the settings came from (:func:`params_source`).
        family: the engagement family name, or ``None`` where the command has none
            (``track`` filters a log).
        dtype: the computation dtype (a name or a numpy/JAX dtype).
        devices: the devices used (default ``jax.devices()``).
        extra: more text appended after a ``|``.

    Returns:
        The line (no newline).
    """
    import numpy as np

    from jaxtma.cli import version

    parts = []
    if filter is not None:
        parts.append(f"filter {filter if isinstance(filter, str) else repr(filter)}")
    parts.append(f"settings {source}")
    parts.append(f"family {family if family is not None else '- (recorded log)'}")
    if dtype is not None:
        parts.append(f"dtype {np.dtype(dtype).name}")
    parts.append(f"devices {devices_text(devices)}")
    if extra:
        parts.append(extra)
    return f"jaxtma {command} {version()}: " + " | ".join(parts)

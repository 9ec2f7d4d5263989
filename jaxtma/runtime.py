"""Process-level runtime settings that must be made before JAX starts its backend.

Imported by the command line, the tests and the benchmarks; the library itself never calls it.
A library user who wants what the CLI does calls, before the first JAX computation::

    from jaxtma import runtime
    runtime.avoid_cpu_scheduler_deadlock()
    runtime.use_all_cores()                       # one host device per usable core
    runtime.enable_compilation_cache()            # optional: the CLI's persistent cache
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = [
    "avoid_cpu_scheduler_deadlock",
    "DEVICE_COUNT_FLAG",
    "MAX_DEVICES",
    "usable_cores",
    "device_count_flag",
    "backends_initialised",
    "use_all_cores",
    "CACHE_MIN_COMPILE_SECS",
    "compilation_cache_dir",
    "enable_compilation_cache",
]


def avoid_cpu_scheduler_deadlock() -> None:
    """Turn off XLA:CPU's concurrency-optimised scheduler unless the user set it.

    With jaxlib 0.10.2 on a 2-core machine, large batched programs (the IMM at >= 64 runs, and
    more rarely the UKF at 200 runs) hung for good inside ``block_until_ready``, every thread
    idle on a futex; with this flag off the same programs run. The flag only orders the thunks
    (results are unchanged) and only concerns the CPU backend. It is read when the CPU backend
    starts, so it must be set before the first computation. When ``JAX_PLATFORMS`` names only
    other platforms (an accelerator run), nothing is set.
    """
    platforms = [p.strip() for p in os.environ.get("JAX_PLATFORMS", "").split(",") if p.strip()]
    if platforms and "cpu" not in platforms:
        return
    flag = "--xla_cpu_enable_concurrency_optimized_scheduler"
    flags = os.environ.get("XLA_FLAGS", "")
    if flag not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {flag}=false".strip()


#: The XLA flag that splits the CPU into host devices (read once, when the CPU backend starts).
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"

#: The largest device count :func:`use_all_cores` and ``--devices`` accept.
MAX_DEVICES = 1024


def usable_cores() -> int:
    """The cores this process may run on: its CPU affinity (``os.sched_getaffinity``).

    Not ``os.cpu_count()``: under ``taskset``, a container's CPU set or a batch scheduler the
    process is given fewer cores than the machine has, and one host device per core of the
    machine would oversubscribe them. Where affinity is not available (macOS, Windows) the
    machine's count is the best there is.
    """
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def device_count_flag(flags: str | None = None) -> int | None:
    """The host device count set in ``XLA_FLAGS`` (the last one given), or ``None``.

    Args:
        flags: the flags to read (default ``os.environ["XLA_FLAGS"]``).

    Raises:
        ValueError: if the flag is given without a positive integer value.
    """
    flags = os.environ.get("XLA_FLAGS", "") if flags is None else flags
    value = None
    for item in flags.split():
        name, _, text = item.partition("=")
        if name == DEVICE_COUNT_FLAG:
            try:
                value = int(text)
            except ValueError:
                value = 0
            if value < 1:
                raise ValueError(
                    f"XLA_FLAGS {item!r}: the device count must be an integer in [1, {MAX_DEVICES}]"
                )
    return value


def backends_initialised() -> bool:
    """Whether JAX has started its backends in this process (after which the flags are fixed)."""
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge

    return bool(xla_bridge.backends_are_initialized())


def use_all_cores(n: int | None = None) -> int:
    """Split the CPU into ``n`` host devices (default: one per usable core) for JAX.

    ``jaxtma.montecarlo.run`` shards its blocks over ``jax.devices()``; XLA:CPU shows one host
    device unless ``--xla_force_host_platform_device_count`` is set, so without this call a
    run uses one device's worth of parallelism. Results are bitwise equal for every device
    count (``montecarlo.run`` splits the runs by trajectory index, not by device). Call it
    **before JAX initialises its backends** (before the first computation, ``jax.devices()``
    or ``jax.device_put``); importing jax is fine. The command line calls it for every command.

    Args:
        n: the device count, an integer in ``[1, MAX_DEVICES]``; ``None``: :func:`usable_cores`,
            unless ``XLA_FLAGS`` already sets a device count, which is then left alone. An
            explicit ``n`` replaces a count set in ``XLA_FLAGS``.

    Returns:
        The host device count JAX will start with.

    Raises:
        ValueError: for ``n`` outside ``[1, MAX_DEVICES]``.
        RuntimeError: if JAX has already initialised its backends (the flag would be ignored).
    """
    if n is not None and (
        isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_DEVICES
    ):
        raise ValueError(f"n = {n!r} is out of range: allowed integers [1, {MAX_DEVICES}]")
    if backends_initialised():
        raise RuntimeError(
            "use_all_cores() must be called before JAX initialises its backends (before the "
            "first computation or jax.devices()); JAX is already running with "
            f"{_running_device_count()} device(s) in this process"
        )
    flags = os.environ.get("XLA_FLAGS", "")
    existing = device_count_flag(flags)
    if n is None and existing is not None:
        return existing
    count = usable_cores() if n is None else n
    kept = [f for f in flags.split() if f.partition("=")[0] != DEVICE_COUNT_FLAG]
    os.environ["XLA_FLAGS"] = " ".join([*kept, f"{DEVICE_COUNT_FLAG}={count}"])
    return count


def _running_device_count() -> int:
    import jax

    return jax.device_count()


#: ``jax_persistent_cache_min_compile_time_secs`` of the CLI's cache. At JAX's default (1 s) only
#: 2 of ``jaxtma paper``'s 47 programs were cached and a warm ``paper --runs 50`` took 19.0 s,
#: against 15.0 s with every program cached (at 0; measured once each on a busy 2-core machine).
CACHE_MIN_COMPILE_SECS = 0.0

_FALSE = ("", "0", "false", "no", "off")
_TRUE = ("1", "true", "yes", "on")


def compilation_cache_dir(environ=None) -> Path | None:
    """The CLI's persistent compilation cache folder, or ``None`` when the cache is off.

    ``JAXTMA_NO_CACHE=1`` turns it off; ``JAXTMA_CACHE_DIR`` moves it; otherwise
    ``$XDG_CACHE_HOME/jaxtma/xla`` (``~/.cache/jaxtma/xla`` when ``XDG_CACHE_HOME`` is unset).

    Args:
        environ: the environment to read (default ``os.environ``).

    Raises:
        ValueError: for a ``JAXTMA_NO_CACHE`` that is neither a yes nor a no.
    """
    env = os.environ if environ is None else environ
    off = env.get("JAXTMA_NO_CACHE", "").strip().lower()
    if off not in _FALSE + _TRUE:
        raise ValueError(
            f"JAXTMA_NO_CACHE={env['JAXTMA_NO_CACHE']!r}: allowed 1/true/yes/on (cache off) or "
            "0/false/no/off/empty (cache on)"
        )
    if off in _TRUE:
        return None
    if env.get("JAXTMA_CACHE_DIR"):
        return Path(env["JAXTMA_CACHE_DIR"]).expanduser()
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxtma" / "xla"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``path`` (the CLI does this by default).

    A program compiled once is loaded from disk by later processes instead of compiled again;
    the loaded executable is the one compiled, so results do not change. When the user set
    ``JAX_COMPILATION_CACHE_DIR`` JAX's own setting is kept. The one call a library user needs
    is ``jax.config.update("jax_compilation_cache_dir", FOLDER)``; this adds the CLI's
    :data:`CACHE_MIN_COMPILE_SECS`. Call it before the first compile.

    Args:
        path: the folder (created if missing); default :func:`compilation_cache_dir`.

    Returns:
        The folder in use, or ``None`` when the cache is off.

    Raises:
        OSError: if the folder cannot be created.
    """
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    folder = compilation_cache_dir() if path is None else Path(path).expanduser()
    if folder is None:
        return None
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_SECS)
    return folder

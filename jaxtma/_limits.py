"""Size limits shared by every command, and the memory a Monte Carlo run needs (no JAX here).

:data:`MAX_SAMPLES` is the one upper bound on a run length (``--samples``) across commands
and :func:`jaxtma.montecarlo.run`. :func:`mc_memory` estimates the peak host and device memory
of a Monte Carlo run from its sizes alone, before anything is allocated, and
:func:`available_memory` is what the process may use (the cgroup limit, or the free memory).
This module imports neither JAX nor numpy, so the command line can refuse an impossible run
in milliseconds.
"""

from __future__ import annotations

import os

__all__ = [
    "MAX_SAMPLES",
    "SUMMARY_FLOATS",
    "SUMMARY_INTS",
    "SUMMARY_BOOLS",
    "KERNEL_FLOATS_PER_SAMPLE",
    "available_memory",
    "mc_memory",
    "format_bytes",
]

#: Largest run length ``T`` (samples per trajectory) any command or ``montecarlo.run`` takes.
MAX_SAMPLES = 100_000
#: Per-trajectory, per-member summary leaves (:class:`jaxtma.summary.TrajectorySummary`):
#: floating (soft_convergence x4, two RMSEs, mean NIS, gate fraction, NEES sum and peak),
#: int32 (convergence_sample x4, k0, detection delay, false alarms and their samples, repairs,
#: nonfinite, NEES count and outliers) and bool (converged x4, detected).
SUMMARY_FLOATS, SUMMARY_INTS, SUMMARY_BOOLS = 10, 12, 5
#: Floats a trajectory holds per sample inside a block (simulated inputs, the scan's carry and
#: its temporaries; the fast kernel's ``T * 16`` inputs, doubled for XLA's buffers).
KERNEL_FLOATS_PER_SAMPLE = 32
#: Floats per sample and member of a requested history (truth, measurements, estimate, P, info).
HISTORY_FLOATS_PER_SAMPLE = 64


def _read_int(path: str) -> int | None:
    try:
        with open(path, encoding="ascii") as fh:
            text = fh.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def available_memory() -> int | None:
    """Bytes this process may still allocate, or ``None`` if that cannot be read.

    The smaller of the cgroup's room (limit less usage, v2 or v1) and ``MemAvailable`` from
    ``/proc/meminfo``; where neither can be read, ``SC_AVPHYS_PAGES`` pages.

    Returns:
        The number of bytes, or ``None`` if no source could be read.
    """
    room = []
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        limit = _read_int(limit_file)
        if limit is not None and limit < 2**60:
            room.append(max(limit - (_read_int(usage_file) or 0), 0))
            break
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    room.append(int(line.split()[1]) * 1024)
                    break
    except (OSError, ValueError):
        pass
    if not room and hasattr(os, "sysconf"):
        try:
            room.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError):
            pass
    return min(room) if room else None


def mc_memory(num_runs: int, num_samples: int, bank_size: int, block: int, num_devices: int,
              itemsize: int, num_histories: int = 0) -> dict:  # fmt: skip
    """Peak memory of a Monte Carlo run, in bytes, by part.

    Args:
        num_runs: ``N``, the number of Monte Carlo trajectories.
        num_samples: ``T``, the samples per trajectory.
        bank_size: ``F``, the number of filters in the bank.
        block: trajectories per device per compiled call.
        num_devices: devices used.
        itemsize: bytes of the float dtype (8 or 4).
        num_histories: ``H``, the trajectories whose full per-sample histories are kept.

    Returns:
        ``{"summaries": ..., "block": ..., "histories": ..., "total": ...}``: the summaries
        (held twice while the blocks are joined), two blocks in flight, the histories.
    """
    per_traj = bank_size * (SUMMARY_FLOATS * itemsize + SUMMARY_INTS * 4 + SUMMARY_BOOLS) + 1
    summaries = 2 * num_runs * per_traj
    step = block * num_devices
    blocks = 2 * step * (num_samples * KERNEL_FLOATS_PER_SAMPLE * itemsize + 16 * itemsize)
    histories = num_histories * num_samples * (bank_size + 1) * HISTORY_FLOATS_PER_SAMPLE * itemsize
    total = summaries + blocks + histories
    return {"summaries": summaries, "block": blocks, "histories": histories, "total": total}


def format_bytes(n: float) -> str:
    """``n`` bytes as ``'1.5 GiB'``.

    Args:
        n: a byte count.

    Returns:
        The size with a binary unit (B, KiB, MiB, GiB, TiB).
    """
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"

"""Process-level runtime settings that must be made before JAX starts its backend.

Imported by the command line, the tests and the benchmarks; the library itself never calls it.
"""

from __future__ import annotations

import os

__all__ = ["avoid_cpu_scheduler_deadlock"]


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

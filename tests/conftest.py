from jaxtma.cli import avoid_cpu_scheduler_deadlock

# Before jax starts its CPU backend: see jaxtma.cli.avoid_cpu_scheduler_deadlock.
avoid_cpu_scheduler_deadlock()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import os

from jaxtma.cli import avoid_cpu_scheduler_deadlock

# Before jax starts its CPU backend: see jaxtma.cli.avoid_cpu_scheduler_deadlock.
avoid_cpu_scheduler_deadlock()
# The tests (and the `jaxtma` subprocesses they start, which inherit this) never write into the
# user's compilation cache; the cache's own tests pass a tmp folder explicitly.
os.environ["JAXTMA_NO_CACHE"] = "1"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
# Start the backend now, on JAX's one CPU device: an in-process `jaxtma` call (which splits the
# CPU into one device per core when JAX has not started) then finds it running and keeps it,
# so that no test's device count depends on which test ran first in its worker.
jax.devices()

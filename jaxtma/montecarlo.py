"""Monte Carlo layer: the one place where trajectories are batched.

A trajectory's key is ``fold_in(base_key, global_index)``, so a trajectory's result never
depends on how a batch is cut.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxtma import scenario as scenario_lib, summary, ukf
from jaxtma.params import FilterConfig, FilterParams

__all__ = ["run_one", "trajectory_keys", "run_batch"]


def run_one(key, scen, params: FilterParams, config: FilterConfig, num_samples: int,
            temperatures=summary.DEFAULT_TEMPERATURES, return_history: bool = False,
            horizon=None):
    """Simulate and filter one trajectory with the reference UKF.

    Returns:
        :class:`jaxtma.summary.TrajectorySummary`, and with ``return_history`` also
        ``(truth, measurements, estimates, info)``.
    """
    truth, meas = scenario_lib.simulate(key, scen, num_samples)
    est, info = ukf.run_filter(params, meas, config)
    result = summary.summarise(truth, est, info, scen, temperatures, horizon)
    if return_history:
        return result, (truth, meas, est, info)
    return result


def trajectory_keys(base_key, start: int, count: int):
    """Keys ``fold_in(base_key, i)`` for ``i in [start, start + count)``."""
    idx = jnp.arange(start, start + count, dtype=jnp.uint32)
    return jax.vmap(lambda i: jax.random.fold_in(base_key, i))(idx)


def run_batch(base_key, scen, params: FilterParams, config: FilterConfig, num_samples: int,
              num_runs: int, return_history: bool = False):
    """Plain ``vmap`` over ``num_runs`` trajectories of one scenario (one compiled pass)."""
    keys = trajectory_keys(base_key, 0, num_runs)

    @jax.jit
    def fn(keys, scen, params):
        return jax.vmap(
            lambda k: run_one(k, scen, params, config, num_samples, return_history=return_history)
        )(keys)

    return fn(keys, scen, params)

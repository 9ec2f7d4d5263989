"""Monte Carlo layer: the one place where trajectories are batched.

A trajectory's key is ``fold_in(base_key, global_index)``, so a trajectory's result never
depends on how a batch is cut.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtma import metrics, scenario as scenario_lib, ukf
from jaxtma.params import FilterConfig, FilterParams

__all__ = ["RunMetrics", "first_counted_sample", "run_one", "trajectory_keys", "run_batch"]

FIRST_UPDATE_SAMPLE = 3


class RunMetrics(NamedTuple):
    """Per-run metrics.

    Attributes:
        convergence: :class:`jaxtma.metrics.Convergence`, ``(4,)`` per quantity and total.
        k0: first counted sample.
        gate_fraction: fraction of samples with the gate on.
        repairs: number of covariance repairs.
        finite: whether every estimate was finite.
    """

    convergence: metrics.Convergence
    k0: jax.Array
    gate_fraction: jax.Array
    repairs: jax.Array
    finite: jax.Array


def first_counted_sample(scen: scenario_lib.Scenario):
    """``k0``: the manoeuvre onset for a manoeuvring run, else 3 (the first update)."""
    return jnp.where(scenario_lib.has_maneuver(scen), scen.maneuver_onset,
                     FIRST_UPDATE_SAMPLE).astype(jnp.int32)


def run_one(key, scen, params: FilterParams, config: FilterConfig, num_samples: int,
            return_history: bool = False):
    """Simulate and filter one trajectory; returns :class:`RunMetrics` (and the history)."""
    truth, meas = scenario_lib.simulate(key, scen, num_samples)
    est, info = ukf.run_filter(params, meas, config)
    err = metrics.errors(truth.state, est.x)
    k0 = first_counted_sample(scen)
    result = RunMetrics(
        convergence=metrics.convergence(err, k0),
        k0=k0,
        gate_fraction=jnp.mean(info.gate),
        repairs=jnp.sum(info.repaired.astype(jnp.int32)),
        finite=jnp.all(jnp.isfinite(est.x)) & jnp.all(jnp.isfinite(est.P)),
    )
    if return_history:
        return result, (truth, meas, est, info, err)
    return result


def trajectory_keys(base_key, start: int, count: int):
    """Keys ``fold_in(base_key, i)`` for ``i in [start, start + count)``."""
    idx = jnp.arange(start, start + count, dtype=jnp.uint32)
    return jax.vmap(lambda i: jax.random.fold_in(base_key, i))(idx)


def run_batch(base_key, scen, params: FilterParams, config: FilterConfig, num_samples: int,
              num_runs: int, return_history: bool = False):
    """Plain ``vmap`` over ``num_runs`` trajectories of one scenario (one compiled pass)."""
    keys = trajectory_keys(base_key, 0, num_runs)
    fn = jax.jit(
        jax.vmap(lambda k: run_one(k, scen, params, config, num_samples, return_history)),
    )
    return fn(keys)

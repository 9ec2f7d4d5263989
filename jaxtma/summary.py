"""Per-trajectory summaries: the contract between the Monte Carlo engine and the filter kernels.

:func:`summarise` is the readable reference, computed from full histories of one trajectory.
The UKF's batch-last kernel (:mod:`jaxtma.filters.fast_ukf`) computes the same
:class:`TrajectorySummary` online, inside its scan, and is tested against this function.

Definitions (README, "Conventions"):

* Convergence per quantity and total, counted from ``k0`` (3, or the manoeuvre onset); censored
  runs have ``converged`` False and ``convergence_sample = K + 1`` (never report that number).
* Soft convergence sample with violation temperatures ``temperatures`` (course rad, speed m/s,
  elevation rad): see :func:`jaxtma.metrics.soft_convergence`. The one default everywhere,
  :data:`DEFAULT_TEMPERATURES`, is a fiftieth of each bound: measured on 128 runs of each
  paper scenario, its upward bias against the hard metric is 0.6 samples (scenario 1) and 0.5
  (scenario 2) with Spearman 0.97 and 0.99 over runs, where a tenth of each bound was biased by
  170 and 43 samples (table in :mod:`jaxtma.tune`).
* RMSE of position and velocity over initialised samples ``k >= 3``.
* Mean NIS over fused samples.
* Gate fraction over all samples.
* Detection delay: samples from the manoeuvre onset to the first sample at or after it with the
  gate on; ``detected`` False (censored) if the gate never comes on, or if there is no
  manoeuvre (then ``detection_delay`` is 0 and meaningless).
* False alarms: gate-on samples among the straight-motion samples that are at least 20 samples
  past the start (sample >= 21) and either before the onset or at least 50 samples after the
  end of the turn. Counts, so that rates aggregate exactly: rate = sum(alarms) / sum(samples).
* Consistency (diagnostics; no gradient flows through them): the NEES ``e^T P^-1 e`` of the
  6-state estimate (``e = x_hat - x``) at every initialised sample from :data:`NEES_START` = 10
  (the two-point start's covariance is still settling before it), skipping a sample whose ``P``
  is not positive definite. ``nees_sum`` and ``nees_count`` give the ANEES (6 for a consistent
  filter); ``nees_outliers`` counts the samples above :data:`NEES_OUTLIER`, the chi-square(6)
  99.5 % point (18.55: 0.5 % of samples for a consistent filter); ``nees_peak`` is the largest
  NEES from ``max(k0, NEES_START)``: for a manoeuvring run, the peak during and after the turn.
  A sample with a non-finite ``P`` is skipped too (it is counted in ``nonfinite``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from scipy.special import gammaincinv

from jaxtma import metrics
from jaxtma import scenario as scenario_lib

__all__ = [
    "TrajectorySummary",
    "FALSE_ALARM_START",
    "FALSE_ALARM_SETTLE",
    "DEFAULT_TEMPERATURES",
    "DEFAULT_TEMPERATURE_SCALE",
    "FIRST_UPDATE_SAMPLE",
    "NEES_START",
    "NEES_OUTLIER_PROBABILITY",
    "NEES_OUTLIER",
    "first_counted_sample",
    "false_alarm_mask",
    "summarise",
]

FIRST_UPDATE_SAMPLE = 3
FALSE_ALARM_START = 21
FALSE_ALARM_SETTLE = 50
#: Divisor of the bounds that gives the default soft-violation temperatures.
DEFAULT_TEMPERATURE_SCALE = 50.0
#: Soft-violation temperatures (course rad, speed m/s, elevation rad): a fiftieth of each bound.
DEFAULT_TEMPERATURES = tuple(b / DEFAULT_TEMPERATURE_SCALE for b in metrics.BOUNDS)
#: First sample whose NEES is counted.
NEES_START = 10
#: Probability of the chi-square(6) point above which a sample's NEES is an outlier.
NEES_OUTLIER_PROBABILITY = 0.995
#: The outlier threshold, chi-square(6) at :data:`NEES_OUTLIER_PROBABILITY` (18.548).
# scipy.stats.chi2.ppf(q, k) is 2 * gammaincinv(k / 2, q), bit for bit; scipy.stats alone takes
# 0.8 s to import, a tenth of a cached ``jaxtma paper``.
NEES_OUTLIER = float(2.0 * gammaincinv(3.0, NEES_OUTLIER_PROBABILITY))


class TrajectorySummary(NamedTuple):
    """Summary of one trajectory through one filter setting (all scalars unless noted).

    Attributes:
        convergence_sample: ``(4,)`` int32, course, speed, elevation, total (``K+1`` censored).
        converged: ``(4,)`` bool.
        k0: int32 first counted sample.
        soft_convergence: ``(4,)`` float soft convergence samples.
        position_rmse: m. velocity_rmse: m/s.
        mean_nis: mean NIS over fused samples.
        gate_fraction: fraction of samples with the gate on.
        detection_delay: int32 samples from onset to first gate-on (0 if not detected).
        detected: bool.
        false_alarms: int32 gate-on samples in the false-alarm region.
        false_alarm_samples: int32 samples in the false-alarm region.
        repairs: int32 covariance repairs.
        nonfinite: int32 count of non-finite values in the estimates (x and P).
        nees_sum: sum of the NEES over the counted samples (module docstring).
        nees_count: int32 samples whose NEES is counted.
        nees_outliers: int32 counted samples with NEES above :data:`NEES_OUTLIER`.
        nees_peak: largest counted NEES from ``max(k0, NEES_START)`` (0 if none).
    """

    convergence_sample: jax.Array
    converged: jax.Array
    k0: jax.Array
    soft_convergence: jax.Array
    position_rmse: jax.Array
    velocity_rmse: jax.Array
    mean_nis: jax.Array
    gate_fraction: jax.Array
    detection_delay: jax.Array
    detected: jax.Array
    false_alarms: jax.Array
    false_alarm_samples: jax.Array
    repairs: jax.Array
    nonfinite: jax.Array
    nees_sum: jax.Array
    nees_count: jax.Array
    nees_outliers: jax.Array
    nees_peak: jax.Array


def first_counted_sample(scen: scenario_lib.Scenario):
    """``k0``: the manoeuvre onset for a manoeuvring run, else 3 (the first update).

    Args:
        scen: :class:`jaxtma.scenario.Scenario` (any batch shape).

    Returns:
        int32 ``k0``, the batch shape.
    """
    return jnp.where(
        scenario_lib.has_maneuver(scen), scen.maneuver_onset, FIRST_UPDATE_SAMPLE
    ).astype(jnp.int32)


def false_alarm_mask(scen: scenario_lib.Scenario, num_samples: int):
    """``(T,)`` bool: samples counted for the false-alarm rate.

    Args:
        scen: :class:`jaxtma.scenario.Scenario` of one trajectory.
        num_samples: ``T`` (static).

    Returns:
        ``(T,)`` bool mask (see the module docstring, "False alarms").
    """
    onset, end = scenario_lib.maneuver_window(scen)
    samples = jnp.arange(1, num_samples + 1, dtype=jnp.int32)
    straight = (samples < onset) | (samples >= end + FALSE_ALARM_SETTLE)
    return straight & (samples >= FALSE_ALARM_START)


def summarise(truth, estimates, info, scen, temperatures=DEFAULT_TEMPERATURES, horizon=None):
    """Reference summary of one trajectory from its full histories.

    Args:
        truth: :class:`jaxtma.scenario.Truth` ``(T, ...)``.
        estimates: :class:`jaxtma.filters.Estimates` ``(T, ...)``.
        info: :class:`jaxtma.filters.StepInfo` ``(T, ...)``.
        scen: the trajectory's :class:`jaxtma.scenario.Scenario`.
        temperatures: 3 soft-violation temperatures (traced array is fine).
        horizon: optional bound on the samples counted by the soft convergence (from k0).

    Returns:
        :class:`TrajectorySummary`.
    """
    T = truth.state.shape[0]
    dtype = estimates.x.dtype
    samples = jnp.arange(1, T + 1, dtype=jnp.int32)
    err = metrics.errors(truth.state, estimates.x)
    k0 = first_counted_sample(scen)
    conv = metrics.convergence(err, k0)
    temps = jnp.asarray(temperatures, dtype)
    soft = metrics.soft_convergence(err, k0, temps, horizon=horizon)

    counted = info.initialised & (samples >= FIRST_UPDATE_SAMPLE)
    pos_rmse, vel_rmse = metrics.rmse(truth.state, estimates.x, counted)
    n_fused = jnp.sum(info.fused.astype(jnp.int32))
    mean_nis = jnp.sum(jnp.where(info.fused, info.nis, 0.0)) / jnp.maximum(n_fused, 1)

    gate_on = info.gate > 0.5
    onset, _ = scenario_lib.maneuver_window(scen)
    after = gate_on & (samples >= onset)
    first = jnp.min(jnp.where(after, samples, T + 1))
    detected = scenario_lib.has_maneuver(scen) & (first <= T)
    delay = jnp.where(detected, first - onset, 0).astype(jnp.int32)

    fa_mask = false_alarm_mask(scen, T)
    nonfinite = jnp.sum(~jnp.isfinite(estimates.x)) + jnp.sum(~jnp.isfinite(estimates.P))

    # A diagnostic: no gradient, and a non-positive-definite P (NaN NEES) is skipped.
    nees = metrics.nees(*jax.lax.stop_gradient((truth.state, estimates.x, estimates.P)))
    finite_P = jnp.all(jnp.isfinite(estimates.P), axis=(-2, -1))
    nees_ok = info.initialised & (samples >= NEES_START) & finite_P & jnp.isfinite(nees)
    nees = jnp.where(nees_ok, nees, 0.0)
    return TrajectorySummary(
        convergence_sample=conv.sample,
        converged=conv.converged,
        k0=k0,
        soft_convergence=soft.astype(dtype),
        position_rmse=pos_rmse,
        velocity_rmse=vel_rmse,
        mean_nis=mean_nis.astype(dtype),
        gate_fraction=jnp.mean(info.gate).astype(dtype),
        detection_delay=delay,
        detected=detected,
        # dtype=int32: a plain sum of int32 is int64 under x64, against the documented int32.
        false_alarms=jnp.sum(gate_on & fa_mask, dtype=jnp.int32),
        false_alarm_samples=jnp.sum(fa_mask, dtype=jnp.int32),
        repairs=jnp.sum(info.repaired, dtype=jnp.int32),
        nonfinite=nonfinite.astype(jnp.int32),
        nees_sum=jnp.sum(nees).astype(dtype),
        nees_count=jnp.sum(nees_ok, dtype=jnp.int32),
        nees_outliers=jnp.sum(nees > NEES_OUTLIER, dtype=jnp.int32),
        nees_peak=jnp.max(jnp.where(samples >= k0, nees, 0.0)).astype(dtype),
    )

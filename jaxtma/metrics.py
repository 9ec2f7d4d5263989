"""Per-sample errors, the acceptance criterion, hard and soft convergence times, RMSE, NEES/NIS.

Definitions (README, "Conventions"; the paper's section 4):

* Errors per sample: course error (wrapped difference of the estimated and true velocity
  courses), speed error ``| |v_hat| - |v| |`` (3-D speed) and elevation error (wrapped
  difference of the elevation of the estimated and true relative positions). Radians, m/s.
* Acceptance bounds: course 3 deg, speed 1 m/s, elevation 1 deg (:data:`BOUNDS`, radians).
* A non-finite error (a NaN or infinite estimate) is a violation: ``NaN > bound`` is False, so
  the test is ``not (error <= bound)``, and a run whose estimates go non-finite is censored,
  never reported converged.
* Counted samples ``k0 .. K`` (sample numbers from 1; ``K`` the last). The convergence sample
  is the last violating sample + 1, or ``k0`` if none violates. If ``K`` violates the run is
  censored: ``converged`` is False and the returned sample (``K + 1``) must not be reported as
  a number. A run with no counted sample at all (``k0 > K``: a manoeuvre onset after the last
  sample) is censored too: nothing was observed from which it could have converged. The total
  uses the union of the three violations.
* Convergence delay = convergence sample - k0.
* Soft convergence time: with per-sample violation probabilities ``p_k``,
  ``T = k0 + sum_{k>=k0} (1 - prod_{j>=k} (1 - p_j))``, computed in log space from violation
  *logits* with a reverse cumulative sum. It equals the hard sample on 0/1 violations. For the
  total, ``log(1 - p) = sum_q log(1 - p_q)`` over the three quantities.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtma import geometry

__all__ = [
    "BOUNDS",
    "QUANTITIES",
    "Errors",
    "Convergence",
    "errors",
    "violations",
    "convergence_sample",
    "convergence",
    "violation_logits",
    "soft_convergence_sample",
    "soft_convergence",
    "rmse",
    "nees",
]

QUANTITIES = ("course", "speed", "elevation")
#: Acceptance bounds (course rad, speed m/s, elevation rad).
BOUNDS = (math.radians(3.0), 1.0, math.radians(1.0))


class Errors(NamedTuple):
    """Per-sample absolute errors ``(T,)``: course (rad), speed (m/s), elevation (rad)."""

    course: jax.Array
    speed: jax.Array
    elevation: jax.Array


class Convergence(NamedTuple):
    """Convergence samples (absolute sample numbers) and flags per quantity and total.

    Each field holds a ``(..., 4)`` array ordered course, speed, elevation, total: ``sample``
    int32 (``K + 1`` where censored) and ``converged`` bool.
    """

    sample: jax.Array
    converged: jax.Array


def errors(true_state, estimated_state) -> Errors:
    """Per-sample errors from true and estimated states.

    Args:
        true_state: ``(T, 6)`` true states (velocity, then relative position).
        estimated_state: ``(T, 6)`` estimates.

    Returns:
        :class:`Errors` of ``(T,)`` absolute errors: course (rad, wrapped), speed (m/s),
        elevation (rad).
    """
    v_true, v_est = true_state[..., :3], estimated_state[..., :3]
    course_err = jnp.abs(geometry.wrap_angle(geometry.course(v_est) - geometry.course(v_true)))
    speed_err = jnp.abs(geometry.speed(v_est) - geometry.speed(v_true))
    elev_err = jnp.abs(
        geometry.elevation(estimated_state[..., 3:]) - geometry.elevation(true_state[..., 3:])
    )
    return Errors(course_err, speed_err, elev_err)


def violations(err: Errors, bounds=BOUNDS):
    """``(T, 3)`` bool: the error of each quantity exceeds its bound, or is not finite.

    Args:
        err: :class:`Errors` ``(T,)``.
        bounds: the 3 acceptance bounds (course rad, speed m/s, elevation rad).

    Returns:
        ``(T, 3)`` bool, columns course, speed, elevation.
    """
    # ``not (e <= b)`` rather than ``e > b``: a NaN error must count as a violation.
    return jnp.stack(
        [~(err.course <= bounds[0]), ~(err.speed <= bounds[1]), ~(err.elevation <= bounds[2])],
        axis=-1,
    )


def convergence_sample(violated, k0):
    """Hard convergence sample of one quantity.

    Args:
        violated: ``(T,)`` bool, sample ``i + 1`` violates its bound.
        k0: first counted sample number (scalar int, traced is fine).

    Returns:
        ``(sample, converged)``: int32 absolute sample number (``T + 1`` if censored by a
        violation at ``T``; ``k0`` if ``k0 > T``) and bool (False in both censored cases).
    """
    T = violated.shape[-1]
    samples = jnp.arange(1, T + 1, dtype=jnp.int32)
    counted = violated & (samples >= k0)
    last = jnp.max(jnp.where(counted, samples, 0), axis=-1)
    sample = jnp.where(last > 0, last + 1, jnp.asarray(k0, jnp.int32))
    return sample.astype(jnp.int32), ~counted[..., -1] & (jnp.asarray(k0) <= T)


def convergence(err: Errors, k0, bounds=BOUNDS) -> Convergence:
    """Convergence per quantity and total (union of violations).

    Args:
        err: :class:`Errors` ``(T,)``.
        k0: first counted sample number (scalar int; traced is fine).
        bounds: the 3 acceptance bounds (course rad, speed m/s, elevation rad).

    Returns:
        :class:`Convergence` of ``(4,)`` arrays: course, speed, elevation, total.
    """
    v = violations(err, bounds)
    v = jnp.concatenate([v, jnp.any(v, axis=-1, keepdims=True)], axis=-1)
    sample, conv = jax.vmap(convergence_sample, in_axes=(-1, None), out_axes=-1)(v, k0)
    return Convergence(sample, conv)


def violation_logits(err: Errors, temperatures, bounds=BOUNDS):
    """``(T, 3)`` logits ``(error - bound) / temperature`` of a soft violation per quantity.

    Args:
        err: per-sample errors (``(T,)`` fields).
        temperatures: 3 temperatures (course rad, speed m/s, elevation rad).
        bounds: 3 acceptance bounds in the same units (default :data:`BOUNDS`).

    Returns:
        ``(T, 3)`` logits, columns course, speed, elevation.
    """
    return jnp.stack(
        [
            (err.course - bounds[0]) / temperatures[0],
            (err.speed - bounds[1]) / temperatures[1],
            (err.elevation - bounds[2]) / temperatures[2],
        ],
        axis=-1,
    )


def soft_convergence_sample(log_survival, k0, horizon=None):
    """Soft convergence sample from per-sample ``log(1 - p_k)`` ``(T,)``.

    ``T_soft = k0 + sum_{k >= k0} (1 - exp(sum_{j >= k} log(1 - p_j)))``.

    Args:
        log_survival: ``(T,)`` ``log(1 - p_k)``.
        k0: first counted sample.
        horizon: optional number of samples counted from ``k0`` (samples ``k0 .. k0+horizon-1``);
            bounding it limits the upward bias from residual violation probability in the tail.
    """
    T = log_survival.shape[-1]
    samples = jnp.arange(1, T + 1)
    counted = samples >= k0
    if horizon is not None:
        counted = counted & (samples < k0 + horizon)
    log_surv = jnp.where(counted, log_survival, 0.0)
    tail = jnp.flip(jnp.cumsum(jnp.flip(log_surv, -1), axis=-1), -1)
    # -expm1 keeps precision where the tail survival is close to one.
    contrib = jnp.where(counted, -jnp.expm1(tail), 0.0)
    return k0 + jnp.sum(contrib, axis=-1)


def soft_convergence(err: Errors, k0, temperatures, bounds=BOUNDS, horizon=None):
    """Soft convergence samples ``(4,)`` (course, speed, elevation, total).

    Each per-quantity violation probability is ``sigmoid(logit)``; the total's survival is the
    product of the three survivals, ``log(1 - p) = log_sigmoid(-logit)`` summed.

    Args:
        err: :class:`Errors` ``(T,)``.
        k0: first counted sample number (scalar).
        temperatures: 3 violation temperatures (course rad, speed m/s, elevation rad).
        bounds: the 3 acceptance bounds.
        horizon: optional number of samples counted from ``k0`` (static); ``None``: all.

    Returns:
        ``(4,)`` float soft convergence samples.
    """
    logits = violation_logits(err, temperatures, bounds)
    log_surv = jax.nn.log_sigmoid(-logits)  # log(1 - sigmoid(logit)), stable
    log_surv = jnp.concatenate([log_surv, jnp.sum(log_surv, axis=-1, keepdims=True)], axis=-1)
    return jax.vmap(soft_convergence_sample, in_axes=(-1, None, None), out_axes=-1)(
        log_surv, k0, horizon
    )


def rmse(true_state, estimated_state, mask=None, axis=0):
    """Position and velocity RMSE over ``axis`` (``mask`` selects counted entries).

    Args:
        true_state: ``(..., 6)`` true states (velocity, then position).
        estimated_state: ``(..., 6)`` estimates, same shape.
        mask: optional bool of the leading shape ``(...)``; ``None`` counts every entry.
        axis: the axis (or axes) of the leading shape averaged over.

    Returns:
        ``(position_rmse, velocity_rmse)`` (m, m/s), the leading shape without ``axis``.
    """
    dv = jnp.sum((estimated_state[..., :3] - true_state[..., :3]) ** 2, axis=-1)
    dr = jnp.sum((estimated_state[..., 3:] - true_state[..., 3:]) ** 2, axis=-1)
    if mask is None:
        mask = jnp.ones_like(dv, dtype=bool)
    count = jnp.maximum(jnp.sum(mask, axis=axis), 1)
    pos = jnp.sqrt(jnp.sum(jnp.where(mask, dr, 0.0), axis=axis) / count)
    vel = jnp.sqrt(jnp.sum(jnp.where(mask, dv, 0.0), axis=axis) / count)
    return pos, vel


def nees(true_state, estimated_state, P):
    """Normalised estimation error squared ``e^T P^-1 e`` per sample.

    Args:
        true_state: ``(..., 6)`` true states.
        estimated_state: ``(..., 6)`` estimates.
        P: ``(..., 6, 6)`` covariances (positive definite; Cholesky solve, no inverse).

    Returns:
        ``(...)`` NEES.
    """
    e = estimated_state - true_state
    chol = jnp.linalg.cholesky(P)
    white = jax.scipy.linalg.solve_triangular(chol, e[..., None], lower=True)[..., 0]
    return jnp.sum(white**2, axis=-1)

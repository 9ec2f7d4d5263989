"""Motion and measurement models (paper section 2).

Glossary:

* ``x = [vx, vy, vz, rx, ry, rz]`` - the state: target velocity, then target position
  *relative to the observer* (target minus observer). The paper's order, velocities first.
* ``Phi`` - transition matrix of eq. 2 (positions += dt * velocity).
* ``b`` - known observer input ``[0, 0, 0, -dxo, -dyo, -dzo]`` (eqs. 23-24): the observer's own
  displacement over the interval, subtracted from the relative position.
* ``Gamma = [dt I3 ; dt^2/2 I3]`` - white-acceleration noise gain (velocity rows first).
* ``Q = sigma_w^2 Gamma Gamma^T`` - process-noise covariance; ``sigma_w`` in m/s^2.
* ``h(x) = [R, B, E]`` - range, bearing and elevation of the relative position.
* ``H`` - Jacobian of ``h`` (eq. 7), in radians, for the EKF baseline and the CRLB.
* ``R`` - measurement-noise covariance ``diag(sigma_R^2, sigma_B^2, sigma_E^2)``.

The coordinated-turn (CT) model (issue 16) extends the state with the horizontal turn rate:

* ``x = [vx, vy, vz, rx, ry, rz, omega]`` (7 states), ``omega`` in rad/s, the rate of change
  of the *course* (the scenarios' convention: course measured from north, ``vx = s sin c``,
  ``vy = s cos c``), so ``omega > 0`` turns clockwise seen from above (a starboard turn, as
  scenario 2's 255 -> 290 deg).
* Continuous dynamics ``dvx/dt = omega vy``, ``dvy/dt = -omega vx``, ``dvz/dt = 0``,
  ``dr/dt = v``, ``domega/dt = 0``; over ``dt``, with ``a = omega dt``, exactly
  ``vx' = vx cos a + vy sin a``, ``vy' = -vx sin a + vy cos a``,
  ``rx' = rx + S vx + C vy``, ``ry' = ry - C vx + S vy``, ``S = sin(a) / omega``,
  ``C = (1 - cos a) / omega`` (:func:`turn_factors`), vertical motion as in the CV model, and
  the own-ship input ``b`` subtracted from the relative position. At ``omega = 0`` it is the CV
  transition exactly.
* Process noise (:func:`ct_process_noise`): the CV model's white acceleration ``sigma_w``
  (m/s^2) on the Cartesian velocity and position, ``sigma_w^2 Gamma Gamma^T``, and a white
  turn acceleration ``sigma_omega`` (rad/s^2) on ``omega``, ``omega' = omega + dt w_omega``,
  variance ``(sigma_omega dt)^2``, uncorrelated with the rest (the piecewise-constant
  discretisation of the CV model, applied to ``omega``).

Everything is written for one step and one trajectory; shapes are given without batch axes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from jaxtyping import Array, ArrayLike, Float

import jax.numpy as jnp

from jaxtma import geometry

__all__ = [
    "STATE_DIM",
    "MEAS_DIM",
    "transition_matrix",
    "noise_gain",
    "process_noise",
    "observer_input",
    "predict_state",
    "measure",
    "measurement_jacobian",
    "measurement_noise",
    "CT_STATE_DIM",
    "turn_factors",
    "ct_predict_state",
    "ct_process_noise",
]

STATE_DIM = 6
MEAS_DIM = 3
#: State dimension of the coordinated-turn model: the CV state and the turn rate ``omega``.
CT_STATE_DIM = 7
#: ``|omega dt|`` below which :func:`turn_factors` uses its Taylor series (radians).
_SERIES_BELOW = 0.2


def transition_matrix(dt: Float[ArrayLike, ""]) -> Float[Array, "6 6"]:
    """Transition ``Phi`` of eq. 2 for an interval ``dt``.

    Args:
        dt: the interval (s), scalar.

    Returns:
        ``(6, 6)`` transition matrix (state: velocity, then relative position).
    """
    dt = jnp.asarray(dt)
    eye3 = jnp.eye(3, dtype=dt.dtype)
    zero3 = jnp.zeros((3, 3), dtype=dt.dtype)
    return jnp.block([[eye3, zero3], [dt * eye3, eye3]])


def noise_gain(dt: Float[ArrayLike, ""]) -> Float[Array, "6 3"]:
    """White-acceleration noise gain ``Gamma = [dt I3; dt^2/2 I3]``.

    Args:
        dt: the interval (s), scalar.

    Returns:
        ``(6, 3)`` gain.
    """
    dt = jnp.asarray(dt)
    eye3 = jnp.eye(3, dtype=dt.dtype)
    return jnp.concatenate([dt * eye3, 0.5 * dt**2 * eye3], axis=0)


def process_noise(dt: Float[ArrayLike, ""], sigma_w: Float[ArrayLike, ""]) -> Float[Array, "6 6"]:
    """Process-noise covariance ``Q = sigma_w^2 Gamma Gamma^T`` -> ``(6, 6)``.

    Args:
        dt: scalar interval (s).
        sigma_w: scalar white-acceleration standard deviation (m/s^2).
    """
    gamma = noise_gain(dt)
    return jnp.asarray(sigma_w**2 * (gamma @ gamma.T))


def observer_input(observer_displacement: Float[ArrayLike, " 3"]) -> Float[Array, " 6"]:
    """Own-ship input ``b = [0, 0, 0, -d_obs]`` of an observer displacement.

    Args:
        observer_displacement: ``(3,)`` observer displacement over the interval (m).

    Returns:
        ``(6,)`` input added to the predicted relative state.
    """
    d = jnp.asarray(observer_displacement)
    return jnp.concatenate([jnp.zeros_like(d), -d])


def predict_state(
    x: Float[Array, " 6"], dt: Float[ArrayLike, ""], observer_displacement: Float[Array, " 3"]
) -> Float[Array, " 6"]:
    """Deterministic part of eq. 1: ``Phi x + b``.

    Args:
        x: ``(6,)`` state.
        dt: scalar interval.
        observer_displacement: ``(3,)`` observer displacement over the interval.

    Returns:
        ``(6,)`` predicted state.
    """
    v, r = x[:3], x[3:]
    return jnp.concatenate([v, r + dt * v - observer_displacement])


def measure(x: Float[Array, "*shape 6"]) -> Float[Array, "*shape 3"]:
    """Measurement function ``h(x) = [R, B, E]`` (eqs. 3-5, 40-42).

    Args:
        x: ``(..., 6)`` relative states (velocity, then position; m, m/s).

    Returns:
        ``(..., 3)`` range (m), bearing and elevation from the vertical (rad).
    """
    range_, bearing_, elevation_ = geometry.cartesian_to_polar(x[..., 3:6])
    return jnp.stack([range_, bearing_, elevation_], axis=-1)


def measurement_jacobian(x: Float[Array, " 6"]) -> Float[Array, "3 6"]:
    """Jacobian of :func:`measure` (paper eq. 7, in radians).

    Singular at zero range, and where the horizontal range is zero (straight below or above
    the observer), where the bearing is undefined: there its row is zero (the bearing says
    nothing about the position to first order) instead of infinite.

    Args:
        x: ``(6,)`` relative state.

    Returns:
        ``(3, 6)`` Jacobian, rows range, bearing, elevation.
    """
    range_, b, e = geometry.cartesian_to_polar(x[3:6])
    horizontal = jnp.hypot(x[3], x[4])
    sb, cb, se, ce = jnp.sin(b), jnp.cos(b), jnp.sin(e), jnp.cos(e)
    zero = jnp.zeros_like(range_)
    over = horizontal > 0
    safe = jnp.where(over, horizontal, 1.0)
    return jnp.stack(
        [
            jnp.stack([zero, zero, zero, se * sb, se * cb, ce]),
            jnp.stack(
                [
                    zero,
                    zero,
                    zero,
                    jnp.where(over, cb / safe, zero),
                    jnp.where(over, -sb / safe, zero),
                    zero,
                ]
            ),  # fmt: skip
            jnp.stack([zero, zero, zero, ce * sb / range_, ce * cb / range_, -se / range_]),
        ]
    )


def measurement_noise(
    sigma_range: Float[ArrayLike, ""],
    sigma_bearing: Float[ArrayLike, ""],
    sigma_elevation: Float[ArrayLike, ""],
) -> Float[Array, "3 3"]:
    """Measurement-noise covariance ``R = diag(sR^2, sB^2, sE^2)`` (radians).

    Args:
        sigma_range: range noise standard deviation (m), scalar.
        sigma_bearing: bearing noise standard deviation (rad), scalar.
        sigma_elevation: elevation noise standard deviation (rad), scalar.

    Returns:
        ``(3, 3)`` diagonal covariance.
    """
    return jnp.diag(jnp.stack([sigma_range, sigma_bearing, sigma_elevation]) ** 2)


# --------------------------------------------------------------------------------------------
# Coordinated turn


def turn_factors(omega: Float[ArrayLike, ""], dt: Float[ArrayLike, ""]):
    """``(cos a, sin a, S, C)`` of the CT transition, ``a = omega dt``.

    ``S = sin(a) / omega = dt sin(a) / a`` and ``C = (1 - cos a) / omega = dt 2 sin^2(a/2) / a``
    (no cancellation). For ``|a| < 0.2`` both are Taylor series in ``a`` through ``a^8`` /
    ``a^9`` (truncation below 3e-15 relative at 0.2, and exact-branch derivatives there lose
    ``eps / a^2``, about 6e-15 in float64): smooth, with finite derivatives at ``omega = 0``,
    where they are ``S = dt``, ``C = 0`` (the CV model). The "double where": the exact branch
    is evaluated at a safe ``a`` (1) where the series is taken, so its gradient is never
    ``0/0`` there.

    Args:
        omega: scalar turn rate (rad/s).
        dt: scalar interval (s).

    Returns:
        Four scalars ``(cos a, sin a, S, C)`` (``S``, ``C`` in seconds).
    """
    a = omega * dt
    small = jnp.abs(a) < _SERIES_BELOW
    safe = jnp.where(small, jnp.ones_like(a), a)
    sinc_exact = jnp.sin(safe) / safe
    versin_exact = 2.0 * jnp.sin(0.5 * safe) ** 2 / safe
    a2 = a * a
    # sin(a)/a and (1 - cos a)/a, nested Horner forms of their series.
    sinc_series = 1.0 - a2 / 6.0 * (1.0 - a2 / 20.0 * (1.0 - a2 / 42.0 * (1.0 - a2 / 72.0)))
    versin_series = (
        a / 2.0 * (1.0 - a2 / 12.0 * (1.0 - a2 / 30.0 * (1.0 - a2 / 56.0 * (1.0 - a2 / 90.0))))
    )
    sinc = jnp.where(small, sinc_series, sinc_exact)
    versin = jnp.where(small, versin_series, versin_exact)
    return jnp.cos(a), jnp.sin(a), dt * sinc, dt * versin


def ct_predict_state(
    x: Float[Array, " 7"], dt: Float[ArrayLike, ""], observer_displacement: Float[Array, " 3"]
) -> Float[Array, " 7"]:
    """Deterministic CT transition over ``dt`` with the own-ship input (module docstring).

    Args:
        x: ``(7,)`` state ``[v, r, omega]``.
        dt: scalar interval (s).
        observer_displacement: ``(3,)`` observer displacement over the interval.

    Returns:
        ``(7,)`` predicted state; ``omega`` unchanged.
    """
    vx, vy, vz, rx, ry, rz, omega = (x[i] for i in range(7))
    cos_a, sin_a, S, C = turn_factors(omega, dt)
    d = observer_displacement
    return jnp.stack(
        [
            vx * cos_a + vy * sin_a,
            -vx * sin_a + vy * cos_a,
            vz,
            rx + S * vx + C * vy - d[0],
            ry - C * vx + S * vy - d[1],
            rz + dt * vz - d[2],
            omega,
        ]
    )


def ct_process_noise(
    dt: Float[ArrayLike, ""], sigma_w: Float[ArrayLike, ""], sigma_omega: Float[ArrayLike, ""]
) -> Float[Array, "7 7"]:
    """CT process noise ``blockdiag(sigma_w^2 Gamma Gamma^T, (sigma_omega dt)^2)`` -> ``(7, 7)``.

    Args:
        dt: scalar interval (s).
        sigma_w: white-acceleration std (m/s^2) on the Cartesian motion.
        sigma_omega: white turn-acceleration std (rad/s^2) on ``omega``.
    """
    Q6 = process_noise(dt, sigma_w)
    q_omega = (jnp.asarray(sigma_omega) * dt) ** 2
    Q = jnp.zeros((7, 7), dtype=Q6.dtype).at[:6, :6].set(Q6)
    return Q.at[6, 6].set(q_omega.astype(Q6.dtype))

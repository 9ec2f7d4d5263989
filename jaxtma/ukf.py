"""Unscented Kalman filter with sliding-window manoeuvre detection (paper Table 1, errata fixed).

This is the readable reference path: one trajectory, one step, ``lax.scan`` over time. The
batch-last fast kernels are tested against it.

Glossary: ``x`` state ``[v, r]`` (6,), ``P`` its covariance; ``Q`` process noise; ``R``
measurement noise; ``X_i`` sigma points; ``Y_i = h(X_i)``; ``y_hat`` predicted measurement;
``Pyy`` (also ``S``) innovation covariance; ``Pxy`` cross covariance; ``G`` gain; ``nu``
wrapped innovation; ``n = 6``.

Algorithm and choices:

* Prediction in closed form, ``x = Phi x + b``, ``P = Phi P Phi^T + Q(dt) * (1 + (f - 1) g)``:
  the dynamics are linear, so the unscented prediction equals it exactly (spec, eq. 12).
* Sigma points redrawn from the prediction (scaled UT, ``lambda = alpha^2 (n + kappa) - n``),
  ``X_0 = x``, ``X_{+-j} = x +- sqrt(n + lambda) L_j`` with ``L`` the Cholesky factor.
* Measurement statistics are centred on the central point: ``d_i = Y_i - Y_0`` (bearing
  wrapped), ``m = sum_i W_i d_i``, ``y_hat = Y_0 + m`` (bearing wrapped),
  ``Pyy = sum_{i>0} W_i d_i d_i^T + (beta - alpha^2) m m^T + R`` and
  ``Pxy = sum_{i>0} W_i (X_i - x) d_i^T``. These are algebraically the textbook sums, but they
  never form the large, cancelling ``W_0`` terms (``W_0 ~ 1 - 1/alpha^2`` for small alpha), and
  ``Pyy`` is positive definite whenever ``beta >= alpha^2``.
* ``G = Pxy Pyy^-1`` by Cholesky solve; ``x += G nu``; ``P -= G Pyy G^T``, symmetrised. If the
  updated ``P`` is not positive definite (float32, extreme geometry) it is replaced by the
  Joseph form with the statistically linearised ``H = (P^-1 Pxy)^T``, and if that also fails
  the update of ``P`` is skipped; every repair is counted in ``StepInfo.repaired``.
* Initialisation (spec): the first two fused measurement sets are converted to Cartesian
  relative positions; velocity = (r2 - r1 + observer displacement) / dt. The initial covariance
  is the measurement noise propagated exactly through that linearised conversion:
  ``Pr_i = J_i R J_i^T``, ``P = [[(Pr1 + Pr2)/dt^2, Pr2/dt], [Pr2/dt, Pr2]]``. The state at the
  second valid sample is the initial estimate; the first update is at the third.
* A sample with any NaN component is predicted through, not fused (``StepInfo.fused`` False,
  innovation and NIS zero there).
* Uneven intervals: ``dt`` is taken from the measurement times at every step.
* Outputs before initialisation (samples before the second valid one) are zeros, flagged by
  ``StepInfo.initialised``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtma import detect, geometry, models
from jaxtma.params import FilterConfig, FilterParams
from jaxtma.scenario import Measurements

__all__ = [
    "FilterState",
    "Estimates",
    "StepInfo",
    "sigma_weights",
    "sigma_points",
    "unscented_measurement",
    "predict",
    "update",
    "initial_state",
    "run_filter",
    "make_filter",
]

N = models.STATE_DIM


class FilterState(NamedTuple):
    """Scan carry of the filter.

    Attributes:
        x: ``(6,)`` state estimate (placeholder until initialised).
        P: ``(6, 6)`` covariance.
        window: ``(W,)`` NIS of the last ``W`` fused samples (oldest first).
        num_fused: int32 count of fused updates so far.
        gate: scalar gate decided at the last sample, used by the next prediction.
        hold: int32 samples left of the minimum on-time.
        stage: int32, 0 = no valid sample yet, 1 = one stored, 2 = running.
        first_position: ``(3,)`` relative position of the first valid sample.
        first_cov: ``(3, 3)`` its covariance.
        first_time: time of the first valid sample.
        first_observer: ``(3,)`` observer position at the first valid sample.
        time: time of the current estimate.
        observer: ``(3,)`` observer position at the current estimate.
    """

    x: jax.Array
    P: jax.Array
    window: jax.Array
    num_fused: jax.Array
    gate: jax.Array
    hold: jax.Array
    stage: jax.Array
    first_position: jax.Array
    first_cov: jax.Array
    first_time: jax.Array
    first_observer: jax.Array
    time: jax.Array
    observer: jax.Array


class Estimates(NamedTuple):
    """Per-sample estimates: ``x`` ``(T, 6)`` and ``P`` ``(T, 6, 6)`` (posterior)."""

    x: jax.Array
    P: jax.Array


class StepInfo(NamedTuple):
    """Per-sample diagnostics (leading axis ``T``).

    Attributes:
        innovation: ``(T, 3)`` wrapped innovation (zero where not fused).
        innovation_cov: ``(T, 3, 3)`` ``Pyy`` (identity where not fused).
        nis: ``(T,)`` NIS of the sample for the configured detector (zero where not fused).
        statistic: ``(T,)`` window statistic after the sample.
        gate: ``(T,)`` gate decided after the sample (drives the next prediction).
        fused: ``(T,)`` bool, the sample was used in an update.
        initialised: ``(T,)`` bool, an estimate exists at this sample.
        repaired: ``(T,)`` bool, the covariance update needed a repair.
    """

    innovation: jax.Array
    innovation_cov: jax.Array
    nis: jax.Array
    statistic: jax.Array
    gate: jax.Array
    fused: jax.Array
    initialised: jax.Array
    repaired: jax.Array


def sigma_weights(params: FilterParams, n: int = N):
    """Scaled-UT spread and weights.

    Returns:
        ``(scale, w, wc0, wm0)``: ``scale = sqrt(n + lambda)``, ``w = 1 / (2 (n + lambda))`` the
        weight of every non-central point, and the central weights ``Wc_0``, ``Wm_0``.
    """
    lam = params.alpha**2 * (n + params.kappa) - n
    wm0 = lam / (n + lam)
    wc0 = wm0 + (1.0 - params.alpha**2 + params.beta)
    return jnp.sqrt(n + lam), 0.5 / (n + lam), wc0, wm0


def sigma_points(x, P, scale):
    """Closed-form sigma points ``[x, x + scale L, x - scale L]`` -> ``(2n + 1, n)``."""
    L = jnp.linalg.cholesky(P)
    offsets = scale * L.T  # rows are the columns of L
    return jnp.concatenate([x[None], x[None] + offsets, x[None] - offsets], axis=0)


def unscented_measurement(x, P, params: FilterParams, measure=models.measure):
    """Unscented transform of ``h`` about the prediction, centred on the central point.

    Args:
        x: ``(n,)`` predicted state.
        P: ``(n, n)`` predicted covariance.
        params: filter parameters (alpha, beta, kappa).
        measure: measurement function ``(n,) -> (3,)`` (bearing is component 1).

    Returns:
        ``(y_hat, Pyy_without_R, Pxy)`` of shapes ``(3,)``, ``(3, 3)``, ``(n, 3)``.
    """
    n = x.shape[-1]
    scale, w, _, _ = sigma_weights(params, n)
    X = sigma_points(x, P, scale)
    Y = jax.vmap(measure)(X)
    d = Y[1:] - Y[0]
    d = d.at[:, 1].set(geometry.wrap_angle(d[:, 1]))
    m = w * jnp.sum(d, axis=0)
    y_hat = Y[0] + m
    y_hat = y_hat.at[1].set(geometry.wrap_angle(y_hat[1]))
    Pyy = w * d.T @ d + (params.beta - params.alpha**2) * jnp.outer(m, m)
    Pxy = w * (X[1:] - x).T @ d
    return y_hat, Pyy, Pxy


def _symmetrise(A):
    return 0.5 * (A + jnp.swapaxes(A, -1, -2))


def _is_pd(A):
    return jnp.all(jnp.isfinite(jnp.linalg.cholesky(A)))


def predict(x, P, dt, observer_displacement, sigma_w, q_multiplier):
    """Closed-form prediction over ``dt`` with process noise ``q_multiplier * Q``."""
    Phi = models.transition_matrix(dt)
    Q = models.process_noise(dt, sigma_w) * q_multiplier
    x_pred = models.predict_state(x, dt, observer_displacement)
    return x_pred, _symmetrise(Phi @ P @ Phi.T + Q)


def update(x, P, z, params: FilterParams, measure=models.measure):
    """Unscented measurement update.

    Args:
        x: ``(6,)`` predicted state; P: ``(6, 6)`` predicted covariance.
        z: ``(3,)`` measurement ``[R, B, E]``.
        params: filter parameters.
        measure: measurement function.

    Returns:
        ``(x_new, P_new, innovation, Pyy, repaired)``.
    """
    R = models.measurement_noise(params.sigma_range, params.sigma_bearing, params.sigma_elevation)
    y_hat, Pyy, Pxy = unscented_measurement(x, P, params, measure)
    Pyy = _symmetrise(Pyy + R)
    nu = z - y_hat
    nu = nu.at[1].set(geometry.wrap_angle(nu[1]))
    chol_yy = jax.scipy.linalg.cho_factor(Pyy, lower=True)
    G = jax.scipy.linalg.cho_solve(chol_yy, Pxy.T).T
    x_new = x + G @ nu
    P_std = _symmetrise(P - G @ Pyy @ G.T)
    ok = _is_pd(P_std)
    H = jnp.linalg.solve(P, Pxy).T
    IKH = jnp.eye(x.shape[-1], dtype=x.dtype) - G @ H
    P_joseph = _symmetrise(IKH @ P @ IKH.T + G @ R @ G.T)
    ok_joseph = _is_pd(P_joseph)
    P_new = jnp.where(ok, P_std, jnp.where(ok_joseph, P_joseph, P))
    return x_new, P_new, nu, Pyy, ~ok


def initial_state(z1, z2, observer1, observer2, dt, params: FilterParams):
    """Two-point initialisation (spec). Returns ``(x, P)`` at the second sample."""
    R = models.measurement_noise(params.sigma_range, params.sigma_bearing, params.sigma_elevation)
    r1, P1 = _cartesian_with_cov(z1, R)
    r2, P2 = _cartesian_with_cov(z2, R)
    return _two_point(r1, P1, r2, P2, observer2 - observer1, dt)


def _cartesian_with_cov(z, R):
    r = geometry.polar_to_cartesian(z[0], z[1], z[2])
    J = geometry.polar_to_cartesian_jacobian(z[0], z[1], z[2])
    return r, _symmetrise(J @ R @ J.T)


def _two_point(r1, P1, r2, P2, observer_displacement, dt):
    v = (r2 - r1 + observer_displacement) / dt
    x = jnp.concatenate([v, r2])
    P = jnp.block([[(P1 + P2) / dt**2, P2 / dt], [P2 / dt, P2]])
    return x, _symmetrise(P)


def _filter_step(
    params: FilterParams, config: FilterConfig, state: FilterState, inputs, update_fn=update
):
    time, z, observer = inputs
    dtype = state.x.dtype
    valid = jnp.all(jnp.isfinite(z))
    running = state.stage == 2
    fused = valid & running

    # Placeholders keep every branch finite (and its gradient NaN-free) while it is unused.
    safe_z = jnp.where(valid, z, jnp.array([1.0, 0.0, 1.0], dtype))
    placeholder_x = jnp.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0], dtype)
    eye = jnp.eye(N, dtype=dtype)
    x_run = jnp.where(running, state.x, placeholder_x)
    P_run = jnp.where(running, state.P, eye)

    dt = jnp.where(running, time - state.time, jnp.ones((), dtype))
    q_mult = detect.process_noise_multiplier(state.gate, params.fudge)
    x_pred, P_pred = predict(x_run, P_run, dt, observer - state.observer, params.sigma_w, q_mult)
    x_upd, P_upd, nu, Pyy, repaired = update_fn(x_pred, P_pred, safe_z, params)

    # Initialisation branch (second valid sample).
    R = models.measurement_noise(params.sigma_range, params.sigma_bearing, params.sigma_elevation)
    r_now, P_now = _cartesian_with_cov(safe_z, R)
    init_dt = jnp.where(state.stage == 1, time - state.first_time, jnp.ones((), dtype))
    x_init, P_init = _two_point(
        state.first_position,
        state.first_cov,
        r_now,
        P_now,
        observer - state.first_observer,
        init_dt,
    )
    initialising = valid & (state.stage == 1)

    x_new = jnp.where(fused, x_upd, x_pred)
    P_new = jnp.where(fused, P_upd, P_pred)
    x_new = jnp.where(initialising, x_init, jnp.where(running, x_new, state.x))
    P_new = jnp.where(initialising, P_init, jnp.where(running, P_new, state.P))

    sample_nis = detect.nis(nu, Pyy, config.detector)
    sample_nis = jnp.where(fused, sample_nis, jnp.zeros((), dtype))
    window = detect.push_window(state.window, sample_nis, fused)
    num_fused = state.num_fused + fused.astype(jnp.int32)
    statistic = jnp.sum(window)
    full = num_fused >= config.window
    if config.detector == "off":
        gate = jnp.zeros((), dtype)
        hold = state.hold
    else:
        gate = detect.gate_value(
            statistic, full, params.threshold, params.gate_temperature, config.gate
        )
        hold = state.hold
        if config.min_on > 0:
            opened = full & (statistic > params.threshold)
            hold = jnp.where(opened, config.min_on, jnp.maximum(state.hold - 1, 0))
            gate = jnp.maximum(gate, (hold > 0).astype(dtype))
    # A sample that was not fused leaves the window, hence the gate, as it was.
    gate = jnp.where(fused | ~running, gate, state.gate)

    storing = valid & (state.stage == 0)
    stage = state.stage + (valid & (state.stage < 2)).astype(jnp.int32)
    new_state = FilterState(
        x=x_new,
        P=P_new,
        window=window,
        num_fused=num_fused,
        gate=gate,
        hold=hold,
        stage=stage,
        first_position=jnp.where(storing, r_now, state.first_position),
        first_cov=jnp.where(storing, P_now, state.first_cov),
        first_time=jnp.where(storing, time, state.first_time),
        first_observer=jnp.where(storing, observer, state.first_observer),
        time=jnp.where(running | initialising, time, state.time),
        observer=jnp.where(running | initialising, observer, state.observer),
    )
    initialised = stage == 2
    zero_x = jnp.zeros_like(x_new)
    info = StepInfo(
        innovation=jnp.where(fused, nu, jnp.zeros_like(nu)),
        innovation_cov=jnp.where(fused, Pyy, jnp.eye(3, dtype=dtype)),
        nis=sample_nis,
        statistic=statistic,
        gate=gate,
        fused=fused,
        initialised=initialised,
        repaired=fused & repaired,
    )
    estimate = Estimates(
        x=jnp.where(initialised, x_new, zero_x),
        P=jnp.where(initialised, P_new, jnp.zeros_like(P_new)),
    )
    return new_state, (estimate, info)


def _initial_carry(dtype, window: int) -> FilterState:
    zero = jnp.zeros((), dtype)
    return FilterState(
        x=jnp.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0], dtype),
        P=jnp.eye(N, dtype=dtype),
        window=jnp.zeros((window,), dtype),
        num_fused=jnp.zeros((), jnp.int32),
        gate=zero,
        hold=jnp.zeros((), jnp.int32),
        stage=jnp.zeros((), jnp.int32),
        first_position=jnp.ones((3,), dtype),
        first_cov=jnp.eye(3, dtype=dtype),
        first_time=zero,
        first_observer=jnp.zeros((3,), dtype),
        time=zero,
        observer=jnp.zeros((3,), dtype),
    )


def make_filter(update_fn):
    """A ``run_filter`` with another measurement update in the same scan step.

    Everything but the update (initialisation, prediction, NaN handling, uneven intervals, the
    detector and its gates) is this module's; the EKF baseline uses it.

    Args:
        update_fn: ``(x_pred (6,), P_pred (6, 6), z (3,), params) -> (x_new, P_new,
            innovation (3,), Pyy (3, 3), repaired)``, with the semantics of :func:`update`
            (wrapped bearing innovation, ``Pyy`` including R).

    Returns:
        A function with the signature and outputs of :func:`run_filter`.
    """

    def run(
        params: FilterParams,
        measurements: Measurements,
        config: FilterConfig = FilterConfig(),
    ) -> tuple[Estimates, StepInfo]:
        config.validate()  # an unknown detector/gate must raise, not silently run another
        dtype = measurements.z.dtype
        params = jax.tree_util.tree_map(lambda p: jnp.asarray(p, dtype), params)
        carry = _initial_carry(dtype, config.window)

        def step(state, inputs):
            return _filter_step(params, config, state, inputs, update_fn)

        _, (estimates, info) = jax.lax.scan(
            step,
            carry,
            (
                measurements.time.astype(dtype),
                measurements.z,
                measurements.observer_position.astype(dtype),
            ),
        )
        return estimates, info

    return run


_run_ukf = make_filter(update)


def run_filter(
    params: FilterParams,
    measurements: Measurements,
    config: FilterConfig = FilterConfig(),
) -> tuple[Estimates, StepInfo]:
    """Run the UKF with manoeuvre detection over one measurement sequence.

    Args:
        params: filter parameters (array leaves; differentiable).
        measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
        config: static choices (detector, gate, window, min_on). Pass it to ``jax.jit`` as a
            static argument.

    Returns:
        ``(Estimates, StepInfo)``, every leaf with leading axis ``T``. The dtype follows
        ``measurements.z``.
    """
    return _run_ukf(params, measurements, config)

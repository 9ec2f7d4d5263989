"""The filter protocol and the scaffold every filter shares.

A *filter* is a hashable value (a ``NamedTuple`` of static configuration: detector form, gate,
window, ...) that drivers receive; they never look one up by name. Its tunable parameters are a
separate params container of array leaves (:mod:`jaxtma.params`). Every filter offers:

* per trajectory: ``init(params, dtype) -> state``, ``step(params, state, inputs) -> (state,
  (Estimates, StepInfo))`` for one sample, and ``run(params, measurements) -> (Estimates,
  StepInfo)``, a ``lax.scan`` of ``step`` over time (:func:`scan_filter`);
* per batch: ``summaries(keys, scenarios, params, num_samples, temperatures, horizon, *,
  random_acceleration=True)`` (simulate and filter a batch, one
  :class:`jaxtma.summary.TrajectorySummary` per trajectory; ``random_acceleration=False`` is
  the caller's static promise that ``sigma_accel == 0``, which lets the simulator skip that
  draw without changing any result) and
  ``histories(params, measurements)`` (full per-sample outputs of a batch). The UKF implements
  them with its batch-last kernel; the others, and :class:`Vmapped`, ``vmap`` their ``run``
  (:func:`vmap_summaries`, :func:`vmap_histories`): batching happens in these two functions and
  in the fast kernel, nowhere else;
* its parameter schema (``schema``), ``make_params(**user_values)`` (validated, with the
  filter's own derived defaults) and ``default_params()``;
* ``with_gate(gate)``: the same filter with another gate form (the relaxed filter of tuning);
  ``differentiable``: the filter value that tuning differentiates in its place;
  ``tuned_names`` and ``search_names``: the user keys that :func:`jaxtma.tune.optimise` and
  :func:`jaxtma.tune.search` tune by default (data of the filter, not a table keyed by name).

The scaffold, written once here: the track bookkeeping (stage, first sample, time and observer
of the estimate: :class:`TrackState`, :func:`begin_track`, :func:`advance_track`), the
two-point initialisation (:func:`polar_to_cartesian_with_cov`, :func:`two_point`), the
covariance update with its counted Joseph repair (:func:`covariance_update`), the scan driver
(:func:`scan_filter`) and the single-model Kalman step with the sliding-window detector
(:func:`detector_filter_step`) that the UKF and the EKF run with their own measurement update.

Conventions (README, "Conventions"):

* Sample numbers count from 1. The first two fused measurement sets are converted to
  Cartesian relative positions; the velocity is their difference plus the observer
  displacement, over the interval. The state at the second valid sample is the initial
  estimate; the first update is at the third. Outputs before initialisation are zeros,
  flagged by ``StepInfo.initialised``.
* The initial covariance is the measurement noise propagated exactly through the linearised
  conversion: ``Pr_i = J_i R J_i^T``, ``P = [[(Pr1 + Pr2)/dt^2, Pr2/dt], [Pr2/dt, Pr2]]``,
  with one floor (:func:`vertical_floor`): directly below or above the observer the bearing is
  undefined and the linearised variance across the bearing, ``(r sin E sigma_B)^2``, is zero,
  so ``Pr`` (and ``P``) would be singular. Where the horizontal range ``rho = r |sin E|`` is
  below ``r sigma_E``, the variance across the bearing is raised to ``(r sigma_E - rho)^2``
  if it is smaller: ``(r sigma_E)^2`` (the elevation noise's horizontal scatter, in every
  direction) exactly below or above, falling continuously to no change at ``rho = r sigma_E``.
  Elsewhere (every geometry more than about ``sigma_E`` from the vertical, the paper's
  scenarios included) ``Pr`` is exactly the propagated one, bit for bit.
* A sample with any missing (NaN) component is predicted through, not fused
  (``StepInfo.fused`` False; innovation and NIS zero there, never NaN).
* Uneven intervals: ``dt`` is taken from the measurement times at every step.
* Placeholders (:data:`PLACEHOLDER_STATE`, :data:`PLACEHOLDER_MEASUREMENT`) keep every unused
  branch finite, and its gradient NaN-free.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma import detect, geometry, models, summary
from jaxtma import scenario as scenario_lib
from jaxtma.params import check_int

if TYPE_CHECKING:
    from jaxtma.params import FilterConfig, FilterParams, Schema
    from jaxtma.scenario import Measurements

__all__ = [
    "Filter",
    "Estimates",
    "StepInfo",
    "TrackState",
    "TrackStep",
    "Vmapped",
    "ReferenceBatch",
    "PLACEHOLDER_STATE",
    "PLACEHOLDER_MEASUREMENT",
    "REFERENCE_SUB_BATCH",
    "symmetrise",
    "is_positive_definite",
    "polar_to_cartesian_with_cov",
    "vertical_floor",
    "two_point",
    "initial_track",
    "begin_track",
    "advance_track",
    "covariance_update",
    "detector_filter_step",
    "validate_measurements",
    "scan_filter",
    "stream_filter",
    "simulate_and_summarise",
    "vmap_summaries",
    "vmap_histories",
    "truth_gates",
    "value_semantics",
]

N = models.STATE_DIM
#: State used where no estimate exists yet (finite, non-zero position).
PLACEHOLDER_STATE = (0.0, 0.0, 0.0, 1.0, 1.0, 1.0)
#: Measurement used where a sample is missing (range 1 m, bearing 0, elevation 1 rad).
PLACEHOLDER_MEASUREMENT = (1.0, 0.0, 1.0)
#: Largest sub-batch the vmapped reference path runs at once (bounds its history memory).
REFERENCE_SUB_BATCH = 256


# --------------------------------------------------------------------------------------------
# Outputs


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
        gate: ``(T,)`` gate decided after the sample (drives the next prediction); for the
            IMM, the posterior probability of the high-noise model.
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


# --------------------------------------------------------------------------------------------
# The protocol


class Filter(Protocol):
    """What drivers (Monte Carlo, tuning, paper, compare, CLI) may rely on."""

    kind: str
    schema: Schema

    def validate(self) -> Any: ...

    def with_gate(self, gate: str) -> Any: ...

    @property
    def differentiable(self) -> Any: ...

    @property
    def tuned_names(self) -> tuple[str, ...]: ...

    @property
    def search_names(self) -> tuple[str, ...]: ...

    def make_params(self, *, dtype=None, prefix: str = "", **values) -> Any: ...

    def default_params(self, dtype=None) -> Any: ...

    def init(self, params, dtype) -> Any: ...

    def step(self, params, state, inputs) -> tuple[Any, tuple[Estimates, StepInfo]]: ...

    def run(self, params, measurements: Measurements) -> tuple[Estimates, StepInfo]: ...

    def summaries(
        self, keys, scenarios, params, num_samples: int, temperatures=..., horizon=None, *,
        random_acceleration: bool = True,
    ) -> summary.TrajectorySummary: ...  # fmt: skip

    def histories(self, params, measurements: Measurements) -> tuple[Estimates, StepInfo]: ...


def value_semantics(cls):
    """Class decorator: equality and hash include the class, not only the fields.

    Filters are ``NamedTuple`` s, whose tuple equality ignores the type: ``UKF() == EKF()``
    would hold, and ``jax.jit`` would share a compiled function between them. This makes two
    filter values equal only if they are of the same class with the same fields.
    """

    def __eq__(self, other):
        return type(self) is type(other) and tuple.__eq__(self, other)

    def __ne__(self, other):
        return not __eq__(self, other)

    def __hash__(self):
        return hash((type(self).__qualname__, tuple(self)))

    cls.__eq__, cls.__ne__, cls.__hash__ = __eq__, __ne__, __hash__
    return cls


# --------------------------------------------------------------------------------------------
# Numerics shared by the updates


def symmetrise(A):
    """``(A + A^T) / 2`` on the last two axes."""
    return 0.5 * (A + jnp.swapaxes(A, -1, -2))


def is_positive_definite(A):
    """Whether LAPACK's Cholesky factor of ``A`` is finite (numerically positive definite)."""
    return jnp.all(jnp.isfinite(jnp.linalg.cholesky(A)))


def covariance_update(P, G, S, H, R):
    """Posterior covariance ``P - G S G^T`` with the counted Joseph repair.

    If the standard form is not positive definite (float32, extreme geometry) it is replaced
    by the Joseph form ``(I - G H) P (I - G H)^T + G R G^T``, and if that also fails the update
    of ``P`` is skipped.

    Args:
        P: ``(n, n)`` prior covariance.
        G: ``(n, 3)`` gain.
        S: ``(3, 3)`` innovation covariance (R included).
        H: ``(3, n)`` measurement Jacobian (the UKF's statistically linearised one).
        R: ``(3, 3)`` measurement noise.

    Returns:
        ``(P_new, repaired)``: ``repaired`` is True where the standard form failed.
    """
    P_std = symmetrise(P - G @ S @ G.T)
    ok = is_positive_definite(P_std)
    IKH = jnp.eye(P.shape[-1], dtype=P.dtype) - G @ H
    P_joseph = symmetrise(IKH @ P @ IKH.T + G @ R @ G.T)
    ok_joseph = is_positive_definite(P_joseph)
    return jnp.where(ok, P_std, jnp.where(ok_joseph, P_joseph, P)), ~ok


# --------------------------------------------------------------------------------------------
# Initialisation and track bookkeeping


def polar_to_cartesian_with_cov(z, R):
    """Relative position of a measurement ``z = [R, B, E]`` and its covariance ``(3, 3)``:
    ``J R J^T`` with the :func:`vertical_floor`."""
    r = geometry.polar_to_cartesian(z[0], z[1], z[2])
    J = geometry.polar_to_cartesian_jacobian(z[0], z[1], z[2])
    return r, vertical_floor(symmetrise(J @ R @ J.T), z, R)


def vertical_floor(P, z, R):
    """Keep a converted measurement's covariance positive definite below and above the observer.

    The linearised variance across the bearing (horizontal direction ``u = [cos B, -sin B]``)
    is ``(rho sigma_B)^2`` with ``rho = r |sin E|`` the horizontal range: zero straight below
    or above the observer, where the bearing is undefined. It is raised to
    ``floor = max(r sigma_E - rho, 0)^2`` where it is smaller, by adding
    ``(floor - (rho sigma_B)^2) u u^T`` to the horizontal block; elsewhere ``P`` is returned
    unchanged (a select, so bit for bit).

    Args:
        P: ``(3, 3)`` ``J R J^T``.
        z: ``(3,)`` the measurement ``[R, B, E]``.
        R: ``(3, 3)`` diagonal measurement noise.
    """
    dtype = P.dtype
    rng, b, e = z[0], z[1], z[2]
    rho = jnp.abs(rng * jnp.sin(e))
    floor = jnp.maximum(jnp.abs(rng) * jnp.sqrt(R[2, 2]) - rho, 0.0) ** 2
    deficit = floor - rho * rho * R[1, 1]
    u = jnp.stack([jnp.cos(b), -jnp.sin(b), jnp.zeros((), dtype)])
    return jnp.where(deficit > 0, P + deficit * jnp.outer(u, u), P)


def two_point(r1, P1, r2, P2, observer_displacement, dt):
    """Two-point initial state ``[(r2 - r1 + d_obs) / dt, r2]`` and its covariance."""
    v = (r2 - r1 + observer_displacement) / dt
    x = jnp.concatenate([v, r2])
    P = jnp.block([[(P1 + P2) / dt**2, P2 / dt], [P2 / dt, P2]])
    return x, symmetrise(P)


class TrackState(NamedTuple):
    """Bookkeeping carried by every filter.

    Attributes:
        stage: int32, 0 = no valid sample yet, 1 = one stored, 2 = running.
        first_position: ``(3,)`` relative position of the first valid sample.
        first_cov: ``(3, 3)`` its covariance.
        first_time: time of the first valid sample.
        first_observer: ``(3,)`` observer position at the first valid sample.
        time: time of the current estimate.
        observer: ``(3,)`` observer position at the current estimate.
    """

    stage: jax.Array
    first_position: jax.Array
    first_cov: jax.Array
    first_time: jax.Array
    first_observer: jax.Array
    time: jax.Array
    observer: jax.Array


def initial_track(dtype) -> TrackState:
    """Bookkeeping before the first sample."""
    zero = jnp.zeros((), dtype)
    return TrackState(
        stage=jnp.zeros((), jnp.int32),
        first_position=jnp.ones((3,), dtype),
        first_cov=jnp.eye(3, dtype=dtype),
        first_time=zero,
        first_observer=jnp.zeros((3,), dtype),
        time=zero,
        observer=jnp.zeros((3,), dtype),
    )


class TrackStep(NamedTuple):
    """What one sample means for the bookkeeping (see :func:`begin_track`).

    Attributes:
        valid: bool, every component of ``z`` is finite.
        running: bool, an estimate existed before this sample.
        fused: bool, ``valid & running``: this sample updates the estimate.
        initialising: bool, this is the second valid sample: the estimate starts here.
        storing: bool, this is the first valid sample.
        safe_z: ``(3,)`` ``z``, or the placeholder where it is missing.
        dt: interval since the estimate (1 where not running).
        displacement: ``(3,)`` observer displacement since the estimate.
        x_init, P_init: the two-point initial state and covariance (used where initialising).
        position, position_cov: this sample's Cartesian position and its covariance.
    """

    valid: jax.Array
    running: jax.Array
    fused: jax.Array
    initialising: jax.Array
    storing: jax.Array
    safe_z: jax.Array
    dt: jax.Array
    displacement: jax.Array
    x_init: jax.Array
    P_init: jax.Array
    position: jax.Array
    position_cov: jax.Array


def begin_track(track: TrackState, time, z, observer, R) -> TrackStep:
    """Classify one sample and build the two-point initialisation it would give.

    Args:
        track: the bookkeeping before the sample.
        time: the sample's time; z: ``(3,)`` measurement (NaN = missing); observer: ``(3,)``.
        R: ``(3, 3)`` measurement noise (for the initial covariance).
    """
    dtype = time.dtype
    valid = jnp.all(jnp.isfinite(z))
    running = track.stage == 2
    safe_z = jnp.where(valid, z, jnp.array(PLACEHOLDER_MEASUREMENT, dtype))
    dt = jnp.where(running, time - track.time, jnp.ones((), dtype))
    r_now, P_now = polar_to_cartesian_with_cov(safe_z, R)
    init_dt = jnp.where(track.stage == 1, time - track.first_time, jnp.ones((), dtype))
    x_init, P_init = two_point(
        track.first_position, track.first_cov, r_now, P_now, observer - track.first_observer,
        init_dt,
    )  # fmt: skip
    return TrackStep(
        valid=valid,
        running=running,
        fused=valid & running,
        initialising=valid & (track.stage == 1),
        storing=valid & (track.stage == 0),
        safe_z=safe_z,
        dt=dt,
        displacement=observer - track.observer,
        x_init=x_init,
        P_init=P_init,
        position=r_now,
        position_cov=P_now,
    )


def advance_track(track: TrackState, step: TrackStep, time, observer) -> TrackState:
    """Bookkeeping after the sample."""
    keep = step.running | step.initialising
    return TrackState(
        stage=track.stage + (step.valid & (track.stage < 2)).astype(jnp.int32),
        first_position=jnp.where(step.storing, step.position, track.first_position),
        first_cov=jnp.where(step.storing, step.position_cov, track.first_cov),
        first_time=jnp.where(step.storing, time, track.first_time),
        first_observer=jnp.where(step.storing, observer, track.first_observer),
        time=jnp.where(keep, time, track.time),
        observer=jnp.where(keep, observer, track.observer),
    )


# --------------------------------------------------------------------------------------------
# The single-model step with the detector (UKF and EKF)


class DetectorFilterState(NamedTuple):
    """Scan carry of a single-model filter with the sliding-window detector.

    Attributes:
        x: ``(6,)`` state estimate (placeholder until initialised); P: ``(6, 6)``.
        detector: :class:`jaxtma.detect.DetectorState`.
        track: :class:`TrackState`.
    """

    x: jax.Array
    P: jax.Array
    detector: detect.DetectorState
    track: TrackState


def initial_detector_state(config: FilterConfig, dtype) -> DetectorFilterState:
    return DetectorFilterState(
        x=jnp.array(PLACEHOLDER_STATE, dtype),
        P=jnp.eye(N, dtype=dtype),
        detector=detect.initial_detector(config, dtype),
        track=initial_track(dtype),
    )


def predict(x, P, dt, observer_displacement, sigma_w, q_multiplier):
    """Closed-form prediction over ``dt`` with process noise ``q_multiplier * Q``.

    The dynamics are linear, so this equals the unscented prediction exactly.
    """
    Phi = models.transition_matrix(dt)
    Q = models.process_noise(dt, sigma_w) * q_multiplier
    x_pred = models.predict_state(x, dt, observer_displacement)
    return x_pred, symmetrise(Phi @ P @ Phi.T + Q)


def measurement_noise(params):
    """``R`` of a params container with ``sigma_range``, ``sigma_bearing``, ``sigma_elevation``."""
    return models.measurement_noise(
        params.sigma_range, params.sigma_bearing, params.sigma_elevation
    )


def detector_filter_step(
    update_fn, config: FilterConfig, params: FilterParams, state: DetectorFilterState, inputs
):
    """One sample of a single-model filter: predict, update, detect.

    Args:
        update_fn: ``(x_pred (6,), P_pred (6, 6), z (3,), params) -> (x_new, P_new,
            innovation (3,), Pyy (3, 3), repaired)`` (wrapped bearing innovation, ``Pyy``
            including R).
        config: static detector configuration.
        params: filter parameters (scalar leaves, dtype of the measurements).
        state: the carry.
        inputs: ``(time, z (3,), observer (3,))``, or with a fourth entry, the external gate of
            this sample (it replaces the detector's decision; see
            :func:`jaxtma.detect.detector_step`).

    Returns:
        ``(state, (Estimates, StepInfo))`` of this sample.
    """
    time, z, observer = inputs[:3]
    external_gate = inputs[3] if len(inputs) > 3 else None
    dtype = state.x.dtype
    R = measurement_noise(params)
    tr = begin_track(state.track, time, z, observer, R)
    x_run = jnp.where(tr.running, state.x, jnp.array(PLACEHOLDER_STATE, dtype))
    P_run = jnp.where(tr.running, state.P, jnp.eye(N, dtype=dtype))

    q_mult = detect.process_noise_multiplier(state.detector.gate, params.fudge)
    x_pred, P_pred = predict(x_run, P_run, tr.dt, tr.displacement, params.sigma_w, q_mult)
    x_upd, P_upd, nu, Pyy, repaired = update_fn(x_pred, P_pred, tr.safe_z, params)

    x_new = jnp.where(tr.fused, x_upd, x_pred)
    P_new = jnp.where(tr.fused, P_upd, P_pred)
    x_new = jnp.where(tr.initialising, tr.x_init, jnp.where(tr.running, x_new, state.x))
    P_new = jnp.where(tr.initialising, tr.P_init, jnp.where(tr.running, P_new, state.P))

    normalised = None
    if config.statistic == "ewma":
        sd = jnp.sqrt(jnp.diagonal(Pyy))
        normalised = tuple(nu[i] / sd[i] for i in range(3))
    det, sample_nis, statistic, gate = detect.detector_step(
        config, params, state.detector, detect.nis(nu, Pyy, config.detector), tr.fused,
        tr.running, external_gate, normalised,
    )  # fmt: skip
    track = advance_track(state.track, tr, time, observer)
    out = step_outputs(
        track.stage == 2, tr.fused, x_new, P_new, nu, Pyy, sample_nis, statistic, gate,
        tr.fused & repaired,
    )  # fmt: skip
    return DetectorFilterState(x_new, P_new, det, track), out


def step_outputs(initialised, fused, x, P, nu, S, nis, statistic, gate, repaired):
    """``(Estimates, StepInfo)`` of one sample, zeroed where not initialised / not fused."""
    dtype = x.dtype
    info = StepInfo(
        innovation=jnp.where(fused, nu, jnp.zeros_like(nu)),
        innovation_cov=jnp.where(fused, S, jnp.eye(3, dtype=dtype)),
        nis=nis,
        statistic=statistic,
        gate=gate,
        fused=fused,
        initialised=initialised,
        repaired=repaired,
    )
    estimate = Estimates(
        x=jnp.where(initialised, x, jnp.zeros_like(x)),
        P=jnp.where(initialised, P, jnp.zeros_like(P)),
    )
    return estimate, info


# --------------------------------------------------------------------------------------------
# Drivers


def _concrete(*arrays) -> bool:
    return not any(isinstance(a, jax.core.Tracer) for a in arrays)


def validate_measurements(measurements: Measurements, *, name: str = "measurements"):
    """Check a measurement sequence before anything is traced; returns it unchanged.

    Always (shapes and dtypes are known even under ``jit``): ``z`` is ``(..., T, 3)`` with
    ``T >= 1`` and a floating dtype (float32 or float64: an integer ``z`` would be truncated),
    ``time`` is ``(..., T)`` and ``observer_position`` ``(..., T, 3)``, both real (integer or
    floating). Where the arrays are concrete (not traced), also their values: ``time`` and
    ``observer_position`` finite (a NaN there is no "missing sample" but a broken log) and
    ``time`` strictly increasing along ``T``. A NaN (or infinite) component of ``z`` means
    "not measured" and is allowed. The run entry points (``UKF.run``, ``EKF.run``, ``IMM.run``,
    ``histories``) call this; inside a traced function only the static checks run.

    Raises:
        ValueError: naming the field, the sample (1-based, and the batch index if any) and
            what is allowed.
    """
    try:
        time, z, observer = measurements
    except (TypeError, ValueError):
        raise ValueError(
            f"{name} must be a Measurements(time, z, observer_position), got "
            f"{type(measurements).__name__}"
        ) from None
    shapes = [jnp.shape(a) for a in (time, z, observer)]
    if len(shapes[1]) < 2 or shapes[1][-1] != 3 or shapes[1][-2] < 1:
        raise ValueError(f"{name}.z has shape {shapes[1]}: allowed (T, 3) with T >= 1")
    lead = shapes[1][:-1]
    if shapes[0] != lead:
        raise ValueError(
            f"{name}.time has shape {shapes[0]} but z has {shapes[1]}: allowed {lead} "
            "(one time per measurement)"
        )
    if shapes[2] != shapes[1]:
        raise ValueError(
            f"{name}.observer_position has shape {shapes[2]} but z has {shapes[1]}: allowed "
            f"{shapes[1]}"
        )
    z_dtype = jnp.result_type(z)
    if z_dtype not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
        raise ValueError(
            f"{name}.z has dtype {z_dtype.name}: allowed float32, float64 (the filter runs in "
            "the dtype of z; cast integer measurements first)"
        )
    for field, a in (("time", time), ("observer_position", observer)):
        kind = jnp.result_type(a).kind
        if kind not in "iuf":
            raise ValueError(
                f"{name}.{field} has dtype {jnp.result_type(a).name}: allowed a real "
                "(integer or floating) dtype"
            )
    if not _concrete(time, observer):
        return measurements
    t = np.asarray(time, dtype=np.float64)
    o = np.asarray(observer, dtype=np.float64)

    def where(index) -> str:
        *batch, k = (int(i) for i in index)
        return f"sample {k + 1}" + (f" of trajectory {tuple(batch)}" if batch else "")

    bad = ~np.isfinite(t)
    if bad.any():
        index = np.unravel_index(int(np.argmax(bad)), t.shape)
        raise ValueError(
            f"{name}.time at {where(index)} is {float(t[index])!r}: times must be finite "
            "(a missing measurement is a NaN in z, not in time)"
        )
    bad = ~np.all(np.isfinite(o), axis=-1)
    if bad.any():
        index = np.unravel_index(int(np.argmax(bad)), bad.shape)
        raise ValueError(
            f"{name}.observer_position at {where(index)} is {o[index].tolist()!r}: observer "
            "positions must be finite"
        )
    bad = ~(np.diff(t, axis=-1) > 0)
    if bad.any():
        index = np.unravel_index(int(np.argmax(bad)), bad.shape)
        after = (*index[:-1], index[-1] + 1)
        raise ValueError(
            f"{name}.time at {where(after)} is {float(t[after])!r}, not after the previous "
            f"{float(t[index])!r}: times must be strictly increasing"
        )
    return measurements


def cast_params(params, dtype):
    """Every leaf of ``params`` as an array of ``dtype``."""
    return jax.tree_util.tree_map(lambda p: jnp.asarray(p, dtype), params)


def scan_filter(step, carry, measurements: Measurements, gates=None):
    """``lax.scan`` of ``step(carry, (time, z, observer[, gate]))`` over a measurement sequence.

    Time and observer positions are cast to the dtype of ``measurements.z``.

    Args:
        step: one-sample step.
        carry: initial carry.
        measurements: ``(T, ...)`` leaves.
        gates: optional ``(T,)`` external gate sequence (passed as the fourth input).

    Returns:
        The stacked per-sample outputs of ``step``.
    """
    dtype = measurements.z.dtype
    xs: tuple = (
        measurements.time.astype(dtype),
        measurements.z,
        measurements.observer_position.astype(dtype),
    )
    if gates is not None:
        xs = xs + (jnp.asarray(gates, dtype),)
    _, outputs = jax.lax.scan(step, carry, xs)
    return outputs


def truth_gates(filter, scen, num_samples: int, dtype):
    """The clairvoyant gates ``(T,)`` of ``scen`` for a filter with ``gate_source="truth"``,
    else ``None``."""
    if getattr(filter, "gate_source", "detector") != "truth":
        return None
    onset, end = scenario_lib.maneuver_window(scen)
    return detect.clairvoyant_gates(onset, end, num_samples, filter.truth_margin, dtype)


@functools.partial(jax.jit, static_argnums=(0, 2))
def _start_stream(filter, params, dtype):
    params = cast_params(params, dtype)
    return params, filter.init(params, dtype)


@functools.partial(jax.jit, static_argnums=0)
def _scan_chunk(filter, params, carry, xs):
    def step(state, inputs):
        return filter.step(params, state, inputs)

    return jax.lax.scan(step, carry, xs)


def stream_filter(filter, params, chunks, *, chunk_length: int = 4096):
    """Run ``filter`` over a long sequence given in chunks, the scan carry carried across.

    One compiled function serves every chunk (a ``lax.scan`` of ``filter.step`` over
    ``chunk_length`` samples, from ``filter.init``); a shorter chunk is padded to that length
    by repeating its last sample and its padded outputs dropped, so only the *last* chunk may
    be shorter. The outputs equal ``filter.run`` over the concatenated chunks bit for bit
    (tested), and memory stays that of one chunk whatever the length.

    Args:
        filter: a filter value (``init``, ``step``).
        params: its parameters (scalar leaves; cast to the dtype of the first chunk's ``z``).
        chunks: iterable of :class:`Measurements`, each ``(n, ...)`` with
            ``1 <= n <= chunk_length``, of one dtype.
        chunk_length: the compiled length (static).

    Yields:
        ``(Estimates, StepInfo)`` of each chunk as numpy arrays, leading axis ``n``. Chunk
        ``k`` is yielded once chunk ``k + 1`` has been dispatched (JAX runs it asynchronously),
        so that the consumer's work on ``k`` (formatting, writing) overlaps the filter's.

    Raises:
        ValueError: for a chunk longer than ``chunk_length``, a short chunk that is not the
            last, or bad measurements (:func:`validate_measurements`).
    """
    filter.validate()
    chunk_length = check_int("chunk_length", chunk_length, 1)
    carry, dtype, short, pending = None, None, None, None
    for index, chunk in enumerate(chunks):
        validate_measurements(chunk, name=f"chunk {index}")
        n = int(np.shape(chunk.z)[0])
        if n > chunk_length:
            raise ValueError(f"chunk {index} has {n} samples: allowed at most {chunk_length}")
        if short is not None:
            raise ValueError(
                f"chunk {short} had fewer than chunk_length = {chunk_length} samples but was "
                "not the last: only the last chunk may be short"
            )
        if carry is None:
            dtype = np.dtype(chunk.z.dtype)
            params, carry = _start_stream(filter, params, dtype)
        elif np.dtype(chunk.z.dtype) != dtype:
            raise ValueError(f"chunk {index} has dtype {chunk.z.dtype}: allowed {dtype}")
        # Host arrays, padded with numpy: no eager device op (each would compile) per chunk.
        xs = tuple(np.asarray(a).astype(dtype, copy=False) for a in chunk)
        if n < chunk_length:
            short = index
            xs = tuple(np.concatenate([a, np.repeat(a[-1:], chunk_length - n, axis=0)]) for a in xs)
        carry, outputs = _scan_chunk(filter, params, carry, xs)  # dispatched, not awaited
        if pending is not None:
            yield _host(*pending)  # the previous chunk, while this one computes
        pending = (outputs, n)
    if pending is not None:
        yield _host(*pending)


def _host(outputs, n):
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:n], outputs)


def simulate_and_summarise(
    filter, key, scen, params, num_samples: int, temperatures=None, horizon=None,
    return_history: bool = False, *, random_acceleration: bool = True,
):  # fmt: skip
    """Simulate one trajectory, run ``filter`` over it and summarise it (reference path).

    ``random_acceleration`` is passed to :func:`jaxtma.scenario.simulate` (static).

    Returns:
        :class:`jaxtma.summary.TrajectorySummary`, and with ``return_history`` also
        ``(truth, measurements, estimates, info)``.
    """
    temperatures = summary.DEFAULT_TEMPERATURES if temperatures is None else temperatures
    truth, meas = scenario_lib.simulate(
        key, scen, num_samples, random_acceleration=random_acceleration
    )
    gates = truth_gates(filter, scen, num_samples, meas.z.dtype)
    est, info = filter.run(params, meas) if gates is None else filter.run(params, meas, gates)
    result = summary.summarise(truth, est, info, scen, temperatures, horizon)
    if return_history:
        return result, (truth, meas, est, info)
    return result


def vmap_summaries(
    filter, keys, scenarios, params, num_samples, temperatures=None, horizon=None, *,
    random_acceleration: bool = True,
):  # fmt: skip
    """Summaries of a batch through ``filter.run`` under ``vmap``, in sub-batches of at most
    :data:`REFERENCE_SUB_BATCH` trajectories (``lax.map``) to bound the histories' memory.

    Args:
        filter: any filter value (its ``run`` is the per-trajectory function).
        keys: ``(B,)`` trajectory keys; scenarios: leaves ``(B, ...)``.
        params: scalar leaves (one setting for the whole batch).
        random_acceleration: static (:func:`simulate_and_summarise`).
    """

    def one(args):
        key, scen = args
        return simulate_and_summarise(
            filter, key, scen, params, num_samples, temperatures, horizon,
            random_acceleration=random_acceleration,
        )  # fmt: skip

    B = keys.shape[0]
    return jax.lax.map(one, (keys, scenarios), batch_size=min(B, REFERENCE_SUB_BATCH))


def vmap_histories(filter, params, measurements: Measurements):
    """``(Estimates, StepInfo)`` with leading axes ``(B, T)`` from ``vmap(filter.run)``."""
    validate_measurements(measurements)
    return jax.vmap(lambda m: filter.run(params, m))(measurements)


class ReferenceBatch:
    """Mixin: the batched methods of a filter without a batch-last kernel ``vmap`` its ``run``."""

    __slots__ = ()

    def summaries(
        self, keys, scenarios, params, num_samples: int, temperatures=None, horizon=None, *,
        random_acceleration: bool = True,
    ) -> summary.TrajectorySummary:  # fmt: skip
        return vmap_summaries(
            self, keys, scenarios, params, num_samples, temperatures, horizon,
            random_acceleration=random_acceleration,
        )  # fmt: skip

    def histories(self, params, measurements):
        return vmap_histories(self, params, measurements)


class _VmappedFields(NamedTuple):
    filter: Any


@value_semantics
class Vmapped(_VmappedFields):
    """A filter whose batched methods ``vmap`` its per-trajectory ``run``.

    ``Vmapped(UKF())`` is the readable reference of the UKF's batch-last kernel (the tests
    compare them); ``Vmapped`` of a filter without a fast kernel is that filter. Everything
    else (schema, params, ``init``, ``step``, ``run``) is the wrapped filter's.
    """

    @property
    def kind(self):
        return self.filter.kind

    @property
    def schema(self):
        return self.filter.schema

    def validate(self):
        self.filter.validate()
        return self

    def with_gate(self, gate: str):
        return Vmapped(self.filter.with_gate(gate))

    @property
    def differentiable(self):
        return self

    @property
    def tuned_names(self):
        return self.filter.tuned_names

    @property
    def search_names(self):
        return self.filter.search_names

    def make_params(self, *, dtype=None, prefix: str = "", **values):
        return self.filter.make_params(dtype=dtype, prefix=prefix, **values)

    def default_params(self, dtype=None):
        return self.filter.default_params(dtype)

    def init(self, params, dtype):
        return self.filter.init(params, dtype)

    def step(self, params, state, inputs):
        return self.filter.step(params, state, inputs)

    def run(self, params, measurements, gates=None):
        if gates is None:
            return self.filter.run(params, measurements)
        return self.filter.run(params, measurements, gates)

    @property
    def gate_source(self):
        return getattr(self.filter, "gate_source", "detector")

    @property
    def truth_margin(self):
        return getattr(self.filter, "truth_margin", 0)

    def summaries(
        self, keys, scenarios, params, num_samples, temperatures=None, horizon=None, *,
        random_acceleration: bool = True,
    ):  # fmt: skip
        return vmap_summaries(
            self.filter, keys, scenarios, params, num_samples, temperatures, horizon,
            random_acceleration=random_acceleration,
        )  # fmt: skip

    def histories(self, params, measurements):
        return vmap_histories(self.filter, params, measurements)

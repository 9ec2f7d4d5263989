"""The scaffold of the single-model Kalman filters: one place for what the UKF and EKF share.

:class:`DetectorFilter` is the filter value that :class:`jaxtma.filters.UKF` and
:class:`jaxtma.filters.EKF` subclass: its static configuration is
:class:`jaxtma.detect.FilterConfig` (fields described by :data:`jaxtma.detect.CONFIG_OPTIONS`),
its parameters :class:`jaxtma.params.FilterParams`, and a subclass gives only its measurement
``update``. Written once here: the track bookkeeping (stage, first sample, time and observer of
the estimate: :class:`TrackState`, :func:`begin_track`, :func:`advance_track`), the two-point
initialisation (:func:`polar_to_cartesian_with_cov`, :func:`two_point`), the covariance update
with its counted Joseph repair (:func:`covariance_update`) and the single-model Kalman step with
the sliding-window detector (:func:`detector_filter_step`, scanned by
:func:`run_detector_filter`). The IMM uses the bookkeeping, the initialisation and the
prediction too.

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

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

from jaxtma import detect, geometry, models
from jaxtma import params as params_lib
from jaxtma.detect import FilterConfig
from jaxtma.filters import drivers
from jaxtma.filters.base import Estimates, StepInfo, validate_measurements
from jaxtma.params import FilterParams

if TYPE_CHECKING:
    from jaxtma.scenario import Measurements

__all__ = [
    "DetectorFilter",
    "DetectorFilterState",
    "TrackState",
    "TrackStep",
    "PLACEHOLDER_STATE",
    "PLACEHOLDER_MEASUREMENT",
    "symmetrise",
    "mixture_moments",
    "is_positive_definite",
    "polar_to_cartesian_with_cov",
    "vertical_floor",
    "two_point",
    "initial_track",
    "begin_track",
    "advance_track",
    "covariance_update",
    "initial_detector_state",
    "predict",
    "measurement_noise",
    "detector_filter_step",
    "step_outputs",
    "run_detector_filter",
]

N = models.STATE_DIM
#: State used where no estimate exists yet (finite, non-zero position).
PLACEHOLDER_STATE = (0.0, 0.0, 0.0, 1.0, 1.0, 1.0)
#: Measurement used where a sample is missing (range 1 m, bearing 0, elevation 1 rad).
PLACEHOLDER_MEASUREMENT = (1.0, 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# Numerics shared by the updates


def symmetrise(A):
    """``(A + A^T) / 2`` on the last two axes.

    Args:
        A: ``(..., n, n)`` matrix.

    Returns:
        ``(..., n, n)`` symmetric matrix.
    """
    return 0.5 * (A + jnp.swapaxes(A, -1, -2))


def mixture_moments(weights, means, covariances):
    """Mean and covariance of a Gaussian mixture (moment matching), the covariance symmetrised.

    The IMMs' combination of their modes' estimates, and of their modes' innovations.

    Args:
        weights: ``(M,)`` mixture weights (summing to 1).
        means: ``(M, n)`` component means.
        covariances: ``(M, n, n)`` component covariances.

    Returns:
        ``(mean, covariance)``: ``(n,)`` and ``(n, n)``, the spread of the means included.
    """
    mean = weights @ means
    spread = means - mean
    covariance = symmetrise(
        jnp.einsum("j,jab->ab", weights, covariances)
        + jnp.einsum("j,ja,jb->ab", weights, spread, spread)
    )
    return mean, covariance


def is_positive_definite(A):
    """Whether LAPACK's Cholesky factor of ``A`` is finite (numerically positive definite).

    Args:
        A: ``(..., n, n)`` symmetric matrix.

    Returns:
        ``(...)`` bool.
    """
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
    """Relative position ``(3,)`` of a measurement and its covariance ``(3, 3)``.

    The covariance is ``J R J^T`` (``J`` the polar-to-Cartesian Jacobian at ``z``) with the
    :func:`vertical_floor`.

    Args:
        z: ``(3,)`` measurement ``[R, B, E]``.
        R: ``(3, 3)`` measurement noise.

    Returns:
        ``(r (3,), P (3, 3))``.
    """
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
    """Two-point initial state ``[(r2 - r1 + d_obs) / dt, r2]`` and its covariance.

    Args:
        r1: ``(3,)`` relative position at the first valid sample (m).
        P1: ``(3, 3)`` its covariance.
        r2: ``(3,)`` relative position at the second valid sample (m).
        P2: ``(3, 3)`` its covariance.
        observer_displacement: ``(3,)`` observer displacement between the two samples (m).
        dt: interval between them (s).

    Returns:
        ``(x (6,), P (6, 6))``: velocity first, then position; ``P`` symmetrised.
    """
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
    """Bookkeeping before the first sample.

    Args:
        dtype: floating dtype of the time and position leaves.

    Returns:
        :class:`TrackState` at stage 0 (finite placeholders).
    """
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
        time: the sample's time (scalar).
        z: ``(3,)`` measurement ``[R, B, E]`` (NaN = missing).
        observer: ``(3,)`` observer position at the sample.
        R: ``(3, 3)`` measurement noise (for the initial covariance).

    Returns:
        :class:`TrackStep`: the sample's classification and its two-point initialisation.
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
    """Bookkeeping after the sample.

    Args:
        track: :class:`TrackState` before the sample.
        step: :class:`TrackStep` of the sample (:func:`begin_track`).
        time: the sample's time (s), scalar.
        observer: ``(3,)`` observer position at the sample (m).

    Returns:
        :class:`TrackState` after the sample.
    """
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
    """Scan carry before the first sample: placeholder estimate, empty detector and track.

    Args:
        config: :class:`jaxtma.detect.FilterConfig` (sizes the detector's window).
        dtype: floating dtype of the carry.

    Returns:
        :class:`DetectorFilterState`.
    """
    return DetectorFilterState(
        x=jnp.array(PLACEHOLDER_STATE, dtype),
        P=jnp.eye(N, dtype=dtype),
        detector=detect.initial_detector(config, dtype),
        track=initial_track(dtype),
    )


def predict(x, P, dt, observer_displacement, sigma_w, q_multiplier):
    """Closed-form prediction over ``dt`` with process noise ``q_multiplier * Q``.

    The dynamics are linear, so this equals the unscented prediction exactly.

    Args:
        x: ``(6,)`` state (velocity, then relative position).
        P: ``(6, 6)`` covariance.
        dt: interval (s), scalar.
        observer_displacement: ``(3,)`` observer displacement over ``dt`` (m).
        sigma_w: white-acceleration standard deviation (m/s^2), scalar.
        q_multiplier: scalar factor on ``Q`` (the manoeuvre inflation, 1 when off).

    Returns:
        ``(x_pred (6,), P_pred (6, 6))``, ``P_pred`` symmetrised.
    """
    Phi = models.transition_matrix(dt)
    Q = models.process_noise(dt, sigma_w) * q_multiplier
    x_pred = models.predict_state(x, dt, observer_displacement)
    return x_pred, symmetrise(Phi @ P @ Phi.T + Q)


def measurement_noise(params):
    """``R`` of a params container with ``sigma_range``, ``sigma_bearing``, ``sigma_elevation``.

    Args:
        params: any params container with those three scalar leaves (m, rad, rad).

    Returns:
        ``(3, 3)`` diagonal measurement noise covariance.
    """
    return models.measurement_noise(
        params.sigma_range, params.sigma_bearing, params.sigma_elevation
    )


def detector_filter_step(
    update_fn, config: FilterConfig, params: FilterParams, state: DetectorFilterState, inputs,
    predict_fn=None,
):  # fmt: skip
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
        predict_fn: the prediction, signature of :func:`predict` (``None``: :func:`predict`,
            the CV model; :class:`jaxtma.filters.known_turn.KnownTurnUKF` passes its own).

    Returns:
        ``(state, (Estimates, StepInfo))`` of this sample.
    """
    predict_fn = predict if predict_fn is None else predict_fn
    time, z, observer = inputs[:3]
    external_gate = inputs[3] if len(inputs) > 3 else None
    dtype = state.x.dtype
    R = measurement_noise(params)
    tr = begin_track(state.track, time, z, observer, R)
    x_run = jnp.where(tr.running, state.x, jnp.array(PLACEHOLDER_STATE, dtype))
    P_run = jnp.where(tr.running, state.P, jnp.eye(N, dtype=dtype))

    q_mult = detect.process_noise_multiplier(state.detector.gate, params.fudge)
    x_pred, P_pred = predict_fn(x_run, P_run, tr.dt, tr.displacement, params.sigma_w, q_mult)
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
    """``(Estimates, StepInfo)`` of one sample, zeroed where not initialised / not fused.

    Args:
        initialised: bool, an estimate exists after this sample.
        fused: bool, this sample's measurement was fused.
        x: ``(6,)`` estimate after the sample.
        P: ``(6, 6)`` its covariance.
        nu: ``(3,)`` innovation (bearing wrapped).
        S: ``(3, 3)`` innovation covariance (R included).
        nis: the detector's NIS of this sample, scalar.
        statistic: the detector's window statistic, scalar.
        gate: the manoeuvre gate (0 or 1, or in between for a soft gate), scalar.
        repaired: bool, the Joseph form replaced the standard covariance update.

    Returns:
        ``(Estimates, StepInfo)`` of one sample (no leading axis).
    """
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
# The filter value


def run_detector_filter(
    update_fn, params, measurements: Measurements, config, gates=None, step_fn=None
):
    """Scan of :func:`detector_filter_step` with ``update_fn`` over one measurement sequence.

    Args:
        update_fn: the measurement update (see :func:`detector_filter_step`).
        params: :class:`jaxtma.params.FilterParams` (scalar leaves; cast to the dtype of
            ``measurements.z``).
        measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
        config: a :class:`jaxtma.detect.FilterConfig` (or a filter value with its fields).
        gates: optional ``(T,)`` external gate sequence; required when
            ``config.gate_source == "truth"``.
        step_fn: ``(params, state, inputs) -> (state, outputs)`` in place of
            :func:`detector_filter_step` with ``update_fn`` and ``config`` (a filter whose
            step differs, on the same carry; ``None``: that step).

    Returns:
        ``(Estimates, StepInfo)``, every leaf with leading axis ``T``.

    Raises:
        ValueError: for a bad configuration, bad measurements, or ``gate_source = "truth"``
            without ``gates``.
    """
    if not isinstance(config, FilterConfig):
        # Another filter's value would be read positionally as this config.
        raise ValueError(
            f"config must be a FilterConfig or a UKF/EKF value, got {type(config).__name__}"
        )
    if not isinstance(params, FilterParams):
        owner = type(config).__name__
        hint = "make_params(...)" if owner == "FilterConfig" else f"{owner}().make_params(...)"
        raise ValueError(
            f"params must be FilterParams for {owner}() ({hint}), got {type(params).__name__}"
        )
    config = FilterConfig(*config).validate()  # an unknown detector/gate must raise
    if config.gate_source == "truth" and gates is None:
        raise ValueError(
            "gate_source = 'truth' needs the gate sequence: pass gates= (see "
            "jaxtma.detect.clairvoyant_gates); summaries() builds it from the scenario"
        )
    validate_measurements(measurements)
    dtype = measurements.z.dtype
    params = drivers.cast_params(params, dtype)

    def step(state, inputs):
        if step_fn is not None:
            return step_fn(params, state, inputs)
        return detector_filter_step(update_fn, config, params, state, inputs)

    return drivers.scan_filter(step, initial_detector_state(config, dtype), measurements, gates)


class DetectorFilter(FilterConfig, drivers.ReferenceFilter):
    """A single-model Kalman filter with the sliding-window detector, as a filter value.

    A subclass sets ``kind`` and its measurement ``update`` (a static method, signature of
    :func:`detector_filter_step`'s ``update_fn``); everything else (validation, parameters and
    their derived threshold, ``init``, ``step``, ``run``, tuning metadata, batching by ``vmap``)
    is here. The configuration base comes first: its fields are not shadowed by the defaults of
    :class:`jaxtma.filters.drivers.ReferenceFilter`.
    """

    __slots__ = ()
    schema = params_lib.UKF_SCHEMA
    config_options = detect.CONFIG_OPTIONS
    #: Keys :func:`jaxtma.tune.optimise` tunes by default.
    tuned_names = ("fudge", "threshold")

    def validate(self):
        """Check every static field (:data:`jaxtma.detect.CONFIG_OPTIONS`); returns ``self``."""
        FilterConfig(*self).validate()
        return self

    def with_gate(self, gate: str):
        """The same filter with another gate form (checked by :meth:`validate`).

        Args:
            gate: a name of :data:`jaxtma.detect.GATES` (``"hard"``, ``"soft"``,
                ``"straight_through"``).

        Returns:
            A filter value of the same class.
        """
        return self._replace(gate=gate)

    @property
    def search_names(self) -> tuple[str, ...]:
        """Keys :func:`jaxtma.tune.search` searches: the inflation and the detector's leaves.

        ``fudge``, ``threshold`` and ``sigma_w``; the EWMA statistic adds its forgetting
        factor and two of its component weights (range and elevation).
        """
        if self.statistic == "ewma":
            return ("fudge", "threshold", "sigma_w", "forgetting", "weight_range",
                    "weight_elevation")  # fmt: skip
        return ("fudge", "threshold", "sigma_w")

    def user_defaults(self) -> dict:
        """Defaults that follow the configuration: the threshold of this detector.

        The chi-square 99 % quantile of the window's ``window * m`` dof
        (:func:`jaxtma.detect.default_threshold`), or of 3 dof for the EWMA statistic.

        Returns:
            ``{"threshold": value}`` in user units.
        """
        if self.statistic == "ewma":
            return {"threshold": detect.chi2_quantile(0.99, 3)}
        return {"threshold": detect.default_threshold(self.detector, 0.99, self.window)}

    def make_params(self, *, dtype=None, prefix: str = "", **values) -> FilterParams:
        """Validated :class:`FilterParams` from user keywords (``jaxtma.params.UKF_SCHEMA``).

        The threshold defaults to :meth:`user_defaults`.

        Args:
            dtype: floating dtype of the leaves (``None``: the default float).
            prefix: prepended to error messages.
            **values: user-unit values; a key left out (or ``None``) takes its default.

        Returns:
            :class:`FilterParams` with scalar leaves.

        Raises:
            ValueError: for an unknown key or a value out of range (naming the key).
        """
        self.validate()
        return params_lib.from_user(
            self.schema, values, defaults=self.user_defaults(), dtype=dtype, prefix=prefix
        )

    def init(self, params, dtype) -> DetectorFilterState:
        """The scan carry before the first sample (``params`` unused).

        Args:
            params: :class:`jaxtma.params.FilterParams` (unused; the signature of every filter).
            dtype: floating dtype of the carry (that of the measurements).

        Returns:
            :class:`DetectorFilterState`.
        """
        del params
        return initial_detector_state(self, dtype)

    def step(self, params, state, inputs):
        """One sample (:func:`detector_filter_step` with this filter's ``update``).

        Args:
            params: :class:`jaxtma.params.FilterParams` (scalar leaves, the measurements' dtype).
            state: :class:`DetectorFilterState` carry.
            inputs: ``(time, z (3,), observer (3,))``, optionally with the sample's external gate
                as a fourth entry.

        Returns:
            ``(state, (Estimates, StepInfo))`` of this sample.
        """
        return detector_filter_step(self.update, self, params, state, inputs)

    def run(self, params, measurements, gates=None) -> tuple[Estimates, StepInfo]:
        """One trajectory (:func:`run_detector_filter` with this filter's ``update``).

        This is ``UKF.run`` and ``EKF.run``: the measurements are validated before tracing
        (:func:`jaxtma.filters.base.validate_measurements`), the params cast to the dtype of
        ``measurements.z``, and :meth:`step` scanned over time from :meth:`init`. A sample with a
        missing (NaN) component is predicted through.

        Args:
            params: :class:`jaxtma.params.FilterParams` (scalar leaves; :meth:`make_params`).
            measurements: :class:`jaxtma.scenario.Measurements` of one trajectory: ``time (T,)``,
                ``z (T, 3)`` (range m, bearing and elevation rad; NaN = missing) and
                ``observer_position (T, 3)``.
            gates: optional ``(T,)`` gate sequence replacing the detector's decisions; required
                with ``gate_source = "truth"`` (:func:`jaxtma.filters.drivers.truth_gates`).

        Returns:
            ``(Estimates, StepInfo)``, every leaf with leading axis ``T``.

        Raises:
            ValueError: for bad params, measurements or configuration, or a missing ``gates``.
        """
        return run_detector_filter(self.update, params, measurements, self, gates)

    @staticmethod
    def update(x, P, z, params):
        """The measurement update ``(x_new, P_new, innovation, Pyy, repaired)``; a subclass's.

        Args:
            x: ``(6,)`` predicted state.
            P: ``(6, 6)`` predicted covariance.
            z: ``(3,)`` measurement ``[R, B, E]`` (finite: a missing one is replaced by the
            placeholder).
            params: :class:`jaxtma.params.FilterParams`.

        Returns:
            ``(x_new (6,), P_new (6, 6), innovation (3,), Pyy (3, 3), repaired)``.
        """
        raise NotImplementedError

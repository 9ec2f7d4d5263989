"""Coordinated-turn UKF: the CT motion model (7 states) on the detector scaffold (issue 16).

The state is the CV state and the horizontal turn rate, ``x = [v, r, omega]``, with the
coordinated-turn transition of :func:`jaxtma.models.ct_predict_state` and the process noise of
:func:`jaxtma.models.ct_process_noise` (white acceleration ``sigma_w`` on the Cartesian motion,
white turn acceleration ``sigma_omega`` on ``omega``). What differs from the UKF
(:mod:`jaxtma.filters.ukf`), and why:

* The prediction is nonlinear (``omega`` multiplies the velocity), so it is an unscented
  transform (:func:`unscented_predict`): sigma points of ``(x, P)`` through the transition,
  centred on the central point like the UKF's measurement statistics
  (``P = sum_{i>0} W_i d_i d_i^T + (beta - alpha^2) m m^T + Q``: positive semi-definite
  whenever ``beta >= alpha^2``, without the cancelling ``W_0`` terms), ``Q`` added after.
* The detector is the UKF's (:func:`jaxtma.detect.detector_step`, every detector, gate and
  statistic form, and the clairvoyant ``gates``): while a manoeuvre is declared the *whole* CT
  process noise is multiplied by ``1 + (fudge - 1) gate``, the ``omega`` row included.
* The measurement update is the UKF's (:func:`jaxtma.filters.ukf.update`) in 7 states; the
  measurement does not see ``omega``, it is learnt through its cross-covariance with the
  velocity and position.
* Initialisation is the shared two-point start with ``omega = 0`` and variance
  ``omega_prior_std^2``, uncorrelated with the rest.
* Outputs: :class:`jaxtma.filters.base.Estimates` in the 6-state frame (the first six states
  and their covariance block), so every metric, summary, the CLI and the track CSV see what
  they see of the UKF; the turn rate comes as :class:`TurnInfo` from :meth:`CTUKF.run_with_turn`.

Batching is the vmapped reference (:class:`jaxtma.filters.drivers.ReferenceFilter`); there is
no batch-last kernel.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxtma import detect, models
from jaxtma import params as params_lib
from jaxtma.filters import drivers, scaffold, ukf
from jaxtma.filters.base import Estimates, StepInfo, validate_measurements, value_semantics
from jaxtma.params import CTParams

if TYPE_CHECKING:
    from jaxtma.scenario import Measurements

# The UKF's update reads only the unscented-transform and measurement-noise leaves, which these
# params containers share with FilterParams (its annotation names FilterParams alone).
_update: Any = ukf.update

__all__ = [
    "CTUKF",
    "CTState",
    "TurnInfo",
    "PLACEHOLDER_STATE",
    "unscented_predict",
    "augment",
    "initial_ct_state",
    "ct_step",
    "run_ct_ukf",
]

N = models.CT_STATE_DIM
#: State used where no estimate exists yet: the CV placeholder, no turn.
PLACEHOLDER_STATE = (*scaffold.PLACEHOLDER_STATE, 0.0)


class CTState(NamedTuple):
    """Scan carry of the CT-UKF.

    Attributes:
        x: ``(7,)`` state estimate (placeholder until initialised); P: ``(7, 7)``.
        detector: :class:`jaxtma.detect.DetectorState`.
        track: :class:`jaxtma.filters.scaffold.TrackState`.
    """

    x: jax.Array
    P: jax.Array
    detector: detect.DetectorState
    track: scaffold.TrackState


class TurnInfo(NamedTuple):
    """Turn-rate diagnostics (leading axis ``T``; zero before initialisation).

    Attributes:
        omega: ``(T,)`` posterior turn rate (rad/s; positive: course increasing).
        omega_std: ``(T,)`` its posterior standard deviation (rad/s).
    """

    omega: jax.Array
    omega_std: jax.Array


def augment(x, P, omega, omega_var):
    """A 6-state ``(x, P)`` augmented with ``omega`` of variance ``omega_var``, uncorrelated.

    Args:
        x: ``(6,)`` state.
        P: ``(6, 6)`` covariance.
        omega: scalar turn rate (rad/s).
        omega_var: scalar variance of ``omega`` (rad^2/s^2).

    Returns:
        ``(x (7,), P (7, 7))``.
    """
    dtype = P.dtype
    x7 = jnp.concatenate([x, jnp.reshape(jnp.asarray(omega, dtype), (1,))])
    P7 = jnp.zeros((N, N), dtype).at[:6, :6].set(P).at[6, 6].set(jnp.asarray(omega_var, dtype))
    return x7, P7


def unscented_predict(x, P, dt, observer_displacement, Q, params):
    """Unscented prediction through the CT transition, centred on the central point.

    Args:
        x: ``(7,)`` state.
        P: ``(7, 7)`` covariance.
        dt: scalar interval (s).
        observer_displacement: ``(3,)`` observer displacement over the interval.
        Q: ``(7, 7)`` process noise (already inflated), added after the transform.
        params: ``alpha``, ``beta``, ``kappa`` of the scaled UT.

    Returns:
        ``(x_pred (7,), P_pred (7, 7))``.
    """
    scale, w, _, _ = ukf.sigma_weights(params, N)
    X = ukf.sigma_points(x, P, scale)
    Y = jax.vmap(lambda xi: models.ct_predict_state(xi, dt, observer_displacement))(X)
    d = Y[1:] - Y[0]
    m = w * jnp.sum(d, axis=0)
    P_pred = w * d.T @ d + (params.beta - params.alpha**2) * jnp.outer(m, m) + Q
    return Y[0] + m, scaffold.symmetrise(P_pred)


def initial_ct_state(config, dtype) -> CTState:
    """Scan carry before the first sample: placeholder estimate, empty detector and track.

    Args:
        config: the static detector configuration (a :class:`CTUKF` value).
        dtype: floating dtype of the carry.

    Returns:
        :class:`CTState` with ``x (7,)`` the placeholder, ``P (7, 7)`` the identity.
    """
    return CTState(
        x=jnp.array(PLACEHOLDER_STATE, dtype),
        P=jnp.eye(N, dtype=dtype),
        detector=detect.initial_detector(config, dtype),
        track=scaffold.initial_track(dtype),
    )


def ct_step(config, params: CTParams, state: CTState, inputs):
    """One sample of the CT-UKF: predict, update, detect.

    Args:
        config: the static detector configuration (a :class:`CTUKF` value).
        params: :class:`jaxtma.params.CTParams` (scalar leaves, dtype of the measurements).
        state: the carry.
        inputs: ``(time, z (3,), observer (3,))``, with the external gate as a fourth entry
            when given (see :func:`jaxtma.filters.scaffold.detector_filter_step`).

    Returns:
        ``(state, (Estimates, StepInfo, TurnInfo))`` of this sample; the estimates in the
        6-state frame.
    """
    time, z, observer = inputs[:3]
    external_gate = inputs[3] if len(inputs) > 3 else None
    dtype = state.x.dtype
    R = scaffold.measurement_noise(params)
    tr = scaffold.begin_track(state.track, time, z, observer, R)
    x_run = jnp.where(tr.running, state.x, jnp.array(PLACEHOLDER_STATE, dtype))
    P_run = jnp.where(tr.running, state.P, jnp.eye(N, dtype=dtype))

    q_mult = detect.process_noise_multiplier(state.detector.gate, params.fudge)
    Q = models.ct_process_noise(tr.dt, params.sigma_w, params.sigma_omega) * q_mult
    x_pred, P_pred = unscented_predict(x_run, P_run, tr.dt, tr.displacement, Q, params)
    x_upd, P_upd, nu, Pyy, repaired = _update(x_pred, P_pred, tr.safe_z, params)

    x_init, P_init = augment(tr.x_init, tr.P_init, 0.0, params.omega_prior_std**2)
    x_new = jnp.where(tr.fused, x_upd, x_pred)
    P_new = jnp.where(tr.fused, P_upd, P_pred)
    x_new = jnp.where(tr.initialising, x_init, jnp.where(tr.running, x_new, state.x))
    P_new = jnp.where(tr.initialising, P_init, jnp.where(tr.running, P_new, state.P))

    normalised = None
    if config.statistic == "ewma":
        sd = jnp.sqrt(jnp.diagonal(Pyy))
        normalised = tuple(nu[i] / sd[i] for i in range(3))
    det, sample_nis, statistic, gate = detect.detector_step(
        config, params, state.detector, detect.nis(nu, Pyy, config.detector), tr.fused,
        tr.running, external_gate, normalised,
    )  # fmt: skip
    track = scaffold.advance_track(state.track, tr, time, observer)
    initialised = track.stage == 2
    est, info = scaffold.step_outputs(
        initialised, tr.fused, x_new[:6], P_new[:6, :6], nu, Pyy, sample_nis, statistic, gate,
        tr.fused & repaired,
    )  # fmt: skip
    zero = jnp.zeros((), dtype)
    turn = TurnInfo(
        omega=jnp.where(initialised, x_new[6], zero),
        omega_std=jnp.where(initialised, jnp.sqrt(jnp.maximum(P_new[6, 6], 0.0)), zero),
    )
    return CTState(x_new, P_new, det, track), (est, info, turn)


def run_ct_ukf(params: CTParams, measurements: Measurements, config, gates=None):
    """The CT-UKF over one measurement sequence, with the turn-rate diagnostics.

    Args:
        params: :class:`jaxtma.params.CTParams` (cast to the dtype of ``measurements.z``).
        measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
        config: a :class:`CTUKF` value.
        gates: optional ``(T,)`` external gate sequence; required when
            ``config.gate_source == "truth"``.

    Returns:
        ``(Estimates, StepInfo, TurnInfo)``, leading axis ``T``; estimates in the 6-state frame.

    Raises:
        ValueError: for a bad configuration, params of another filter, bad measurements, or
            ``gate_source = "truth"`` without ``gates``.
    """
    config.validate()
    params_lib.check_pairing(config, params)
    if config.gate_source == "truth" and gates is None:
        raise ValueError(
            "gate_source = 'truth' needs the gate sequence: pass gates= (see "
            "jaxtma.detect.clairvoyant_gates); summaries() builds it from the scenario"
        )
    validate_measurements(measurements)
    dtype = measurements.z.dtype
    params = drivers.cast_params(params, dtype)

    def step(state, inputs):
        return ct_step(config, params, state, inputs)

    return drivers.scan_filter(step, initial_ct_state(config, dtype), measurements, gates)


@value_semantics
class CTUKF(scaffold.DetectorFilter):
    """Coordinated-turn UKF with the sliding-window detector, as a filter value.

    Fields (static): those of :class:`jaxtma.detect.FilterConfig` (detector, gate, window,
    min_on, statistic, gate source); parameters :class:`jaxtma.params.CTParams`. Batched
    methods ``vmap`` ``run`` (no batch-last kernel).
    """

    __slots__ = ()
    kind = "ct_ukf"
    schema = params_lib.CT_SCHEMA

    @property
    def search_names(self) -> tuple[str, ...]:
        """The UKF's search keys (:attr:`DetectorFilter.search_names`) and the turn rate's."""
        return (*super().search_names, "sigma_omega_deg_s2", "omega_prior_std_deg_s")

    def init(self, params, dtype):
        """The scan carry before the first sample (``params`` unused).

        Args:
            params: unused: the carry holds a placeholder until the track initialises from
                the measurements.
            dtype: floating dtype of the carry.

        Returns:
            :func:`initial_ct_state` of this filter.
        """
        del params
        return initial_ct_state(self, dtype)

    def step(self, params, state, inputs):
        """One sample: ``(state, (Estimates, StepInfo))`` (:func:`ct_step` without the turn).

        Args:
            params: :class:`jaxtma.params.CTParams` (scalar leaves, dtype of the measurements).
            state: the :class:`CTState` carry.
            inputs: ``(time, z (3,), observer (3,))``, optionally with the external gate.
        """
        state, (est, info, _) = ct_step(self, params, state, inputs)
        return state, (est, info)

    def run(self, params, measurements, gates=None) -> tuple[Estimates, StepInfo]:
        """One trajectory: ``(Estimates, StepInfo)`` in the 6-state frame.

        Args:
            params: :class:`jaxtma.params.CTParams` (cast to the dtype of ``measurements.z``).
            measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
            gates: optional ``(T,)`` external gate; required with ``gate_source = "truth"``.

        Returns:
            ``(Estimates, StepInfo)`` with leading axis ``T``.

        Raises:
            ValueError: as :func:`run_ct_ukf`.
        """
        est, info, _ = run_ct_ukf(params, measurements, self, gates)
        return est, info

    def run_with_turn(self, params, measurements, gates=None):
        """``run`` with the :class:`TurnInfo` diagnostics.

        Args:
            params: :class:`jaxtma.params.CTParams` (cast to the dtype of ``measurements.z``).
            measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
            gates: optional ``(T,)`` external gate; required with ``gate_source = "truth"``.

        Returns:
            ``(Estimates, StepInfo, TurnInfo)`` with leading axis ``T``.

        Raises:
            ValueError: as :func:`run_ct_ukf`.
        """
        return run_ct_ukf(params, measurements, self, gates)

    @staticmethod
    def update(x, P, z, params):
        """The UKF's measurement update (:func:`jaxtma.filters.ukf.update`), in 7 states.

        Args:
            x: ``(7,)`` predicted state.
            P: ``(7, 7)`` predicted covariance.
            z: ``(3,)`` measurement ``[R, B, E]``.
            params: :class:`jaxtma.params.CTParams`.

        Returns:
            ``(x_new (7,), P_new (7, 7), innovation (3,), Pyy (3, 3), repaired)``.
        """
        return _update(x, P, z, params)

"""Interacting multiple model (IMM) filter: constant-velocity models of different process noise.

The field's standard answer to a manoeuvring target. Model switching replaces the sliding-window
detector: each model ``j`` is a constant-velocity model (eqs. 1-2) with its own white
acceleration ``sigma_w[j]``; a continuous-time Markov chain with rates ``Lambda`` (``Lambda[i,
j]`` the rate from model ``i`` to ``j``, per second) links them, so the transition matrix over an
interval is ``Pi(dt) = expm(Lambda dt)`` and uneven sample intervals are handled exactly.
Model-conditioned updates are the UKF's (:func:`jaxtma.filters.ukf.update`) or the EKF's.

One cycle (Blom & Bar-Shalom), for a fused sample:

* Mixing: ``c_j = sum_i mu_i Pi[i, j]``; ``mu_{i|j} = mu_i Pi[i, j] / c_j``;
  ``x0_j = sum_i mu_{i|j} x_i``, ``P0_j = sum_i mu_{i|j} (P_i + (x_i - x0_j)(x_i - x0_j)^T)``.
* Model-matched prediction over ``dt`` with ``Q_j = sigma_w[j]^2 Gamma Gamma^T`` and update.
* Likelihood ``log L_j = -(nu_j^T S_j^-1 nu_j + log det S_j + 3 log 2 pi) / 2`` (full
  innovation, whatever the configured detector); ``mu_j ∝ c_j L_j``, normalised in log space.
* Output: the moment-matched mixture ``x = sum_j mu_j x_j``,
  ``P = sum_j mu_j (P_j + (x_j - x)(x_j - x)^T)``.

Choices where the paper is silent:

* :class:`IMM` is two models, quiet and high-noise, with parameters
  :class:`jaxtma.params.IMMParams` (every one a scalar leaf, so tunable and bankable): the two
  ``sigma_w``, the switching rates ``rate_up`` (quiet to high) and ``rate_down``, and the
  initial high-mode probability. The defaults are the UKF's quiet and inflated process noise
  (``sigma_w`` and ``sigma_w sqrt(10)``) and rates that give ``[[0.98, 0.02], [0.10, 0.90]]``
  at ``dt = 1 s`` (mean sojourns 50 and 10 samples). For two models ``expm`` is the closed
  form ``Pi = I + (1 - exp(-s dt)) / s * Lambda``, ``s = up + down``. :func:`run_modes` runs
  any number of models (:class:`Modes`), with ``jax.scipy.linalg.expm`` beyond two.
* Initialisation, NaN handling and uneven intervals are the shared scaffold (the same two-point
  start for every model). A sample that is not fused is predicted through with the mixing step
  and mode probabilities ``c`` (prediction only).
* ``StepInfo`` keeps its meaning: ``innovation`` and ``innovation_cov`` are the moment-matched
  mixture of the model-conditioned ones, weighted by the predicted mode probabilities ``c``
  (innovations are small, so a weighted mean of wrapped bearing innovations is safe); ``nis``
  is the configured detector's NIS of that mixture, ``statistic`` its window sum (reported, not
  used). **``gate`` is the posterior probability of not being in the first (quiet) model**, so
  detector-based summaries (gate fraction, detection delay and false alarms with
  ``gate > 0.5``) still mean something.
* Mode probabilities are returned by :func:`run_modes` as :class:`ModeInfo`; ``IMM.run`` drops
  them, to fit the filter protocol.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

from jaxtma import detect, models
from jaxtma import params as params_lib
from jaxtma._checks import Option, Options
from jaxtma.filters import drivers, ekf, scaffold, ukf
from jaxtma.filters.base import Estimates, StepInfo, validate_measurements, value_semantics
from jaxtma.params import IMMParams

if TYPE_CHECKING:
    from jaxtma.scenario import Measurements

__all__ = [
    "IMM",
    "IMMConfig",
    "CONFIG_OPTIONS",
    "Modes",
    "ModeInfo",
    "Estimates",
    "StepInfo",
    "modes_of",
    "transition_matrix",
    "run_modes",
]

N = models.STATE_DIM
_LOG_2PI = math.log(2.0 * math.pi)
UPDATES = {"ukf": ukf.update, "ekf": ekf.update}


class Modes(NamedTuple):
    """The model set of an IMM (array leaves; ``M`` models).

    Attributes:
        sigma_w: ``(M,)`` white-acceleration std of each constant-velocity model (m/s^2).
        rates: ``(M, M)`` switching rates per second, ``rates[i, j]`` from ``i`` to ``j``
            (the diagonal is ignored).
        initial_probabilities: ``(M,)`` mode probabilities at initialisation.
    """

    sigma_w: jax.Array
    rates: jax.Array
    initial_probabilities: jax.Array


class ModeInfo(NamedTuple):
    """IMM diagnostics (leading axis ``T``).

    Attributes:
        probabilities: ``(T, M)`` posterior mode probabilities after each sample.
        log_likelihood: ``(T, M)`` model-conditioned log-likelihoods (zero where not fused).
    """

    probabilities: jax.Array
    log_likelihood: jax.Array


class _IMMState(NamedTuple):
    x: jax.Array  # (M, 6)
    P: jax.Array  # (M, 6, 6)
    mu: jax.Array  # (M,)
    window: jax.Array
    num_fused: jax.Array
    track: scaffold.TrackState


def modes_of(params: IMMParams) -> Modes:
    """The two-model set of :class:`IMMParams` (quiet first).

    Args:
        params: :class:`jaxtma.params.IMMParams` (scalar leaves).

    Returns:
        :class:`Modes` with ``M = 2``: ``sigma_w (2,)``, ``rates (2, 2)``,
        ``initial_probabilities (2,)``.
    """
    zero = jnp.zeros_like(params.rate_up)
    p = params.initial_high_probability
    return Modes(
        sigma_w=jnp.stack([params.sigma_w, params.sigma_w_high]),
        rates=jnp.stack([jnp.stack([zero, params.rate_up]), jnp.stack([params.rate_down, zero])]),
        initial_probabilities=jnp.stack([1.0 - p, p]),
    )


def transition_matrix(rates, dt):
    """``Pi(dt) = expm(Lambda dt)``, ``Lambda`` the generator of ``rates``.

    Args:
        rates: ``(M, M)`` switching rates per second (the diagonal is ignored).
        dt: interval (s), scalar.

    Returns:
        ``(M, M)`` transition probabilities, ``[i, j]`` from ``i`` to ``j`` (rows sum to 1).
    """
    M = rates.shape[0]
    off = rates * (1.0 - jnp.eye(M, dtype=rates.dtype))
    generator = off - jnp.diag(jnp.sum(off, axis=1))
    if M == 2:
        s = off[0, 1] + off[1, 0]
        # (1 - exp(-s dt)) / s, continuous at s = 0 (value dt).
        safe = jnp.where(s > 0, s, 1.0)
        factor = jnp.where(s > 0, -jnp.expm1(-safe * dt) / safe, dt)
        # Clipped to [0, 1]: with one rate far above the other (1e-300 against 100 /s) the
        # diagonal 1 - factor * rate rounds below 0, and a negative "probability" made NaN.
        return jnp.clip(jnp.eye(2, dtype=rates.dtype) + factor * generator, 0.0, 1.0)
    return jax.scipy.linalg.expm(generator * dt)


def _full_nis_logdet(nu, S):
    chol = jnp.linalg.cholesky(S)
    white = jax.scipy.linalg.solve_triangular(chol, nu, lower=True)
    return jnp.sum(white**2), 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol)))


def _imm_step(params, modes: Modes, config, update_fn, state: _IMMState, inputs):
    time, z, observer = inputs
    dtype = state.x.dtype
    M = state.mu.shape[0]
    R = scaffold.measurement_noise(params)
    tr = scaffold.begin_track(state.track, time, z, observer, R)
    placeholder = jnp.broadcast_to(jnp.array(scaffold.PLACEHOLDER_STATE, dtype), (M, N))
    x_run = jnp.where(tr.running, state.x, placeholder)
    P_run = jnp.where(tr.running, state.P, jnp.broadcast_to(jnp.eye(N, dtype=dtype), (M, N, N)))

    # Mixing. The floor keeps a mode that cannot be reached from dividing by zero.
    tiny = jnp.finfo(dtype).tiny
    transition = transition_matrix(modes.rates, tr.dt)
    c = jnp.maximum(state.mu @ transition, tiny)
    w = state.mu[:, None] * transition / c[None, :]  # w[i, j] = mu_{i|j}
    x0 = w.T @ x_run
    dx = x_run[:, None, :] - x0[None, :, :]  # (i, j, n)
    P0 = jnp.einsum("ij,iab->jab", w, P_run) + jnp.einsum("ij,ija,ijb->jab", w, dx, dx)

    one = jnp.ones((), dtype)
    x_pred, P_pred = jax.vmap(
        lambda x, P, sw: scaffold.predict(x, P, tr.dt, tr.displacement, sw, one)
    )(x0, P0, modes.sigma_w)
    x_upd, P_upd, nu, S, repaired = jax.vmap(lambda x, P: update_fn(x, P, tr.safe_z, params))(
        x_pred, P_pred
    )
    nis_full, logdet = jax.vmap(_full_nis_logdet)(nu, S)
    loglik = -0.5 * (nis_full + logdet + 3.0 * _LOG_2PI)
    log_post = jnp.log(c) + loglik
    mu_post = jnp.exp(log_post - jax.scipy.special.logsumexp(log_post))
    mu_new = jnp.where(tr.fused, mu_post, c / jnp.sum(c))

    xs = jnp.where(tr.fused, x_upd, x_pred)
    Ps = jnp.where(tr.fused, P_upd, P_pred)
    xs = jnp.where(
        tr.initialising, jnp.broadcast_to(tr.x_init, (M, N)), jnp.where(tr.running, xs, state.x)
    )
    Ps = jnp.where(
        tr.initialising,
        jnp.broadcast_to(tr.P_init, (M, N, N)),
        jnp.where(tr.running, Ps, state.P),
    )
    mu = jnp.where(
        tr.initialising, modes.initial_probabilities, jnp.where(tr.running, mu_new, state.mu)
    )

    x_comb, P_comb = scaffold.mixture_moments(mu, xs, Ps)
    # Mixture of the model-conditioned innovations, weighted by the predicted probabilities.
    nu_mix, S_mix = scaffold.mixture_moments(c / jnp.sum(c), nu, S)
    sample_nis = jnp.where(
        tr.fused, detect.nis(nu_mix, S_mix, config.detector), jnp.zeros((), dtype)
    )
    window = detect.push_window(state.window, sample_nis, tr.fused)
    track = scaffold.advance_track(state.track, tr, time, observer)
    out = scaffold.step_outputs(
        track.stage == 2, tr.fused, x_comb, P_comb, nu_mix, S_mix, sample_nis,
        detect.window_sum(window), 1.0 - mu[0], tr.fused & jnp.any(repaired),
    )  # fmt: skip
    new_state = _IMMState(
        x=xs,
        P=Ps,
        mu=mu,
        window=window,
        num_fused=state.num_fused + tr.fused.astype(jnp.int32),
        track=track,
    )
    modes_out = ModeInfo(probabilities=mu, log_likelihood=jnp.where(tr.fused, loglik, 0.0))
    return new_state, (*out, modes_out)


def _initial_state(modes: Modes, window: int, dtype) -> _IMMState:
    M = modes.sigma_w.shape[0]
    return _IMMState(
        x=jnp.broadcast_to(jnp.array(scaffold.PLACEHOLDER_STATE, dtype), (M, N)),
        P=jnp.broadcast_to(jnp.eye(N, dtype=dtype), (M, N, N)),
        mu=modes.initial_probabilities,
        window=jnp.zeros((window,), dtype),
        num_fused=jnp.zeros((), jnp.int32),
        track=scaffold.initial_track(dtype),
    )


def run_modes(params, modes: Modes, measurements: Measurements, config=None):
    """Run an IMM with any model set over one measurement sequence.

    Args:
        params: measurement noise and unscented-transform fields (an :class:`IMMParams` or a
            :class:`jaxtma.params.FilterParams`).
        modes: the model set (:class:`Modes`).
        measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
        config: an :class:`IMM` value (detector of the reported NIS, window, update); default
            ``IMM()``.

    Returns:
        ``(Estimates, StepInfo, ModeInfo)`` with leading axis ``T``; ``StepInfo.gate`` is the
        probability of not being in the first model.
    """
    config = (IMM() if config is None else config).validate()
    validate_measurements(measurements)
    dtype = measurements.z.dtype
    params = drivers.cast_params(params, dtype)
    modes = drivers.cast_params(modes, dtype)
    update_fn = UPDATES[config.update]

    def step(state, inputs):
        return _imm_step(params, modes, config, update_fn, state, inputs)

    return drivers.scan_filter(step, _initial_state(modes, config.window, dtype), measurements)


#: The static fields of :class:`IMMConfig`: the detector rows are the UKF's
#: (:data:`jaxtma.detect.CONFIG_OPTIONS`), with what they mean here.
CONFIG_OPTIONS = Options(
    (
        detect.CONFIG_OPTIONS.option("detector")._replace(
            help="NIS form of the detector (the IMM: reported only)"
        ),
        detect.CONFIG_OPTIONS.option("window"),
        Option("update", "ukf", tuple(UPDATES), help="IMM: model-conditioned update"),
    )
)


def _default(name: str):
    return CONFIG_OPTIONS.option(name).default


class IMMConfig(NamedTuple):
    """Static configuration of the IMM (rows: :data:`CONFIG_OPTIONS`).

    Attributes:
        detector: the NIS form reported in ``StepInfo.nis`` (``"full"``, ``"bearing"``,
            ``"off"``); it drives nothing.
        window: window of the reported statistic (fused samples).
        update: model-conditioned update, ``"ukf"`` or ``"ekf"``.
    """

    detector: str = _default("detector")
    window: int = _default("window")
    update: str = _default("update")


@value_semantics
class IMM(IMMConfig, drivers.ReferenceFilter):
    """Two-model IMM (quiet and high-noise constant velocity) as a filter value.

    Parameters: :class:`jaxtma.params.IMMParams`; batched methods ``vmap`` ``run``; no gate
    form to relax (mode probabilities are smooth) and no clairvoyant gate.
    """

    __slots__ = ()
    kind = "imm"
    schema = params_lib.IMM_SCHEMA
    config_options = CONFIG_OPTIONS

    #: Keys :func:`jaxtma.tune.optimise` tunes by default.
    tuned_names = ("sigma_w_high", "rate_up")
    #: Keys :func:`jaxtma.tune.search` searches: both models' noises, both switching rates and
    #: the initial probability of the high-noise model.
    search_names = ("sigma_w", "sigma_w_high", "rate_up", "rate_down", "initial_high_probability")

    def init(self, params: IMMParams, dtype):
        """The scan carry before the first sample.

        Args:
            params: :class:`jaxtma.params.IMMParams` (scalar leaves).
            dtype: floating dtype of the carry (that of the measurements).

        Returns:
            The IMM's scan carry (placeholder estimates, initial mode probabilities).
        """
        return _initial_state(drivers.cast_params(modes_of(params), dtype), self.window, dtype)

    def step(self, params: IMMParams, state, inputs):
        """One sample: ``(state, (Estimates, StepInfo))``.

        Args:
            params: :class:`jaxtma.params.IMMParams` (scalar leaves, the measurements' dtype).
            state: the carry (:meth:`init`).
            inputs: ``(time, z (3,), observer (3,))`` of this sample.

        Returns:
            ``(state, (Estimates, StepInfo))``; ``StepInfo.gate`` is the high-noise mode
            probability.
        """
        state, out, _ = self._step(params, state, inputs)
        return state, out

    def _step(self, params, state, inputs):
        state, (est, info, modes) = _imm_step(
            params, modes_of(params), self, UPDATES[self.update], state, inputs
        )
        return state, (est, info), modes

    def run(self, params: IMMParams, measurements: Measurements, gates=None):
        """One trajectory: ``(Estimates, StepInfo)``.

        Args:
            params: :class:`jaxtma.params.IMMParams` (scalar leaves; :meth:`make_params`).
            measurements: :class:`jaxtma.scenario.Measurements` of one trajectory: ``time (T,)``,
                ``z (T, 3)`` (NaN = missing: predicted through) and ``observer_position (T, 3)``.
            gates: must be ``None``.

        Returns:
            ``(Estimates, StepInfo)`` with leading axis ``T``; ``StepInfo.gate`` is the high-noise
            mode probability.

        Raises:
            ValueError: for ``gates`` other than ``None`` (the IMM has no gate to replace), params
                of another filter or bad measurements.
        """
        if gates is not None:
            raise ValueError(
                "gates: the IMM has no gate to replace (its mode probabilities decide); "
                "allowed None"
            )
        params_lib.check_pairing(self, params)
        est, info, _ = self.run_with_modes(params, measurements)
        return est, info

    def run_with_modes(self, params: IMMParams, measurements: Measurements):
        """``run`` with the :class:`ModeInfo` diagnostics.

        Args:
            params: :class:`jaxtma.params.IMMParams` (scalar leaves).
            measurements: :class:`jaxtma.scenario.Measurements` of one trajectory (``(T, ...)``).

        Returns:
            ``(Estimates, StepInfo, ModeInfo)`` with leading axis ``T``.
        """
        dtype = measurements.z.dtype
        params = drivers.cast_params(params, dtype)
        return run_modes(params, modes_of(params), measurements, self)

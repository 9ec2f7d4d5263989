"""Interacting multiple model (IMM) baseline: constant-velocity models of different process noise.

The field's standard answer to a manoeuvring target. Model switching replaces the sliding-window
detector: each model ``j`` is a constant-velocity model (eqs. 1-2) with its own white
acceleration ``sigma_w[j]``; a Markov chain with transition matrix ``Pi`` (``Pi[i, j] = P(model
j at k+1 | model i at k)``) links them. Model-conditioned updates are the UKF's
(:func:`jaxtma.ukf.update`, or any update with its signature, e.g. :func:`jaxtma.ekf.update`).

One cycle (Blom & Bar-Shalom), for a fused sample:

* Mixing: ``c_j = sum_i mu_i Pi[i, j]``; ``mu_{i|j} = mu_i Pi[i, j] / c_j``;
  ``x0_j = sum_i mu_{i|j} x_i``, ``P0_j = sum_i mu_{i|j} (P_i + (x_i - x0_j)(x_i - x0_j)^T)``.
* Model-matched prediction over ``dt`` with ``Q_j = sigma_w[j]^2 Gamma Gamma^T`` and update.
* Likelihood ``log L_j = -(nu_j^T S_j^-1 nu_j + log det S_j + 3 log 2 pi) / 2`` (full
  innovation, whatever the configured detector); ``mu_j ∝ c_j L_j``, normalised in log space.
* Output: the moment-matched mixture ``x = sum_j mu_j x_j``,
  ``P = sum_j mu_j (P_j + (x_j - x)(x_j - x)^T)``.

Choices where the spec is silent:

* Default models (:func:`default_imm_params`): the UKF's quiet and inflated process noise,
  ``sigma_w`` and ``sigma_w sqrt(f)`` (``f`` the fudge factor), so the IMM and the detector-based
  UKF switch between the same two Q. Default transition matrix ``[[0.98, 0.02], [0.10, 0.90]]``
  per sample (mean sojourn 50 samples quiet, 10 samples manoeuvring, about the length of
  scenario 2's turn); initial mode probabilities ``[0.9, 0.1]``. ``Pi`` is per sample, not per
  second: with uneven intervals it is not rescaled.
* Initialisation, NaN handling and uneven intervals are the UKF's (the same two-point start for
  every model). A sample that is not fused is predicted through with the mixing step and mode
  probabilities ``c`` (prediction only).
* ``StepInfo`` keeps its meaning: ``innovation`` and ``innovation_cov`` are the moment-matched
  mixture of the model-conditioned ones, weighted by the predicted mode probabilities ``c``
  (innovations are small, so a weighted mean of wrapped bearing innovations is safe); ``nis``
  is the configured detector's NIS of that mixture, ``statistic`` its window sum (reported, not
  used). **``gate`` is the posterior probability of not being in the first (quiet) model** -
  for the default two models, the probability of the high-noise mode - so detector-based
  summaries (gate fraction, detection delay with ``gate > 0.5``, false alarms) still mean
  something. ``config.gate`` and ``config.min_on`` are ignored; ``config.detector`` only picks
  the reported NIS.
* Mode probabilities are returned by :func:`run_imm` as :class:`ModeInfo`;
  :func:`run_filter` drops them, to fit the filter-bank signature.
* An optional coordinated-turn model is not implemented.
* Importing this module registers :func:`run_filter` with the Monte Carlo engine as ``"imm"``
  (default models from each bank member's ``sigma_w`` and ``fudge``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma import detect, models, ukf
from jaxtma.params import FilterConfig, FilterParams
from jaxtma.scenario import Measurements

__all__ = [
    "IMMParams",
    "ModeInfo",
    "make_imm_params",
    "default_imm_params",
    "run_imm",
    "run_filter",
]

N = models.STATE_DIM
_LOG_2PI = math.log(2.0 * math.pi)
_DEFAULT_SIGMA_W = (0.04, 0.04 * math.sqrt(10.0))


class IMMParams(NamedTuple):
    """IMM parameters (array leaves; ``M`` models).

    Attributes:
        sigma_w: ``(M,)`` white-acceleration std of each constant-velocity model (m/s^2).
        transition: ``(M, M)`` Markov matrix per sample, rows sum to one.
        initial_probabilities: ``(M,)`` mode probabilities at initialisation.
    """

    sigma_w: jax.Array
    transition: jax.Array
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
    stage: jax.Array
    first_position: jax.Array
    first_cov: jax.Array
    first_time: jax.Array
    first_observer: jax.Array
    time: jax.Array
    observer: jax.Array


def make_imm_params(
    *,
    sigma_w=_DEFAULT_SIGMA_W,
    transition=((0.98, 0.02), (0.10, 0.90)),
    initial_probabilities=(0.9, 0.1),
    dtype=None,
) -> IMMParams:
    """Validated :class:`IMMParams`.

    Args:
        sigma_w: ``M`` positive white-acceleration stds (m/s^2), quiet model first.
        transition: ``(M, M)`` row-stochastic matrix (entries in [0, 1], rows summing to 1).
        initial_probabilities: ``M`` probabilities summing to 1.

    Raises:
        ValueError: naming the field and its allowed range.
    """
    sw = np.asarray(sigma_w, dtype=float)
    tr = np.asarray(transition, dtype=float)
    p0 = np.asarray(initial_probabilities, dtype=float)
    if sw.ndim != 1 or sw.size < 1:
        raise ValueError(f"sigma_w = {sigma_w!r}: allowed a non-empty 1-D sequence")
    m = sw.size
    if not np.all(np.isfinite(sw)) or np.any(sw <= 0) or np.any(sw > 1e3):
        raise ValueError(f"sigma_w = {sigma_w!r} is out of range: allowed (0, 1000] m/s^2 each")
    if tr.shape != (m, m):
        raise ValueError(f"transition has shape {tr.shape}: allowed ({m}, {m}) for {m} models")
    if not np.all(np.isfinite(tr)) or np.any(tr < 0) or np.any(tr > 1):
        raise ValueError("transition entries are out of range: allowed [0, 1]")
    if not np.allclose(tr.sum(axis=1), 1.0, atol=1e-9):
        raise ValueError(f"transition rows sum to {tr.sum(axis=1)}: allowed 1 each")
    if p0.shape != (m,) or np.any(p0 < 0) or not math.isclose(p0.sum(), 1.0, abs_tol=1e-9):
        raise ValueError(
            f"initial_probabilities = {initial_probabilities!r}: allowed {m} values in [0, 1] "
            "summing to 1"
        )
    dtype = dtype or jnp.result_type(float)
    return IMMParams(jnp.asarray(sw, dtype), jnp.asarray(tr, dtype), jnp.asarray(p0, dtype))


def default_imm_params(
    params: FilterParams, transition=((0.98, 0.02), (0.10, 0.90)), initial_probabilities=(0.9, 0.1)
) -> IMMParams:
    """Two models, ``sigma_w`` and ``sigma_w sqrt(fudge)``: the UKF's quiet and inflated Q.

    Traceable in ``params`` (no validation of traced values); the transition matrix and the
    initial probabilities are validated.
    """
    base = make_imm_params(transition=transition, initial_probabilities=initial_probabilities)
    sw = jnp.asarray(params.sigma_w)
    sigma_w = jnp.stack([sw, sw * jnp.sqrt(jnp.asarray(params.fudge, sw.dtype))])
    return IMMParams(
        sigma_w, base.transition.astype(sw.dtype), base.initial_probabilities.astype(sw.dtype)
    )


def _full_nis_logdet(nu, S):
    chol = jnp.linalg.cholesky(S)
    white = jax.scipy.linalg.solve_triangular(chol, nu, lower=True)
    return jnp.sum(white**2), 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol)))


def _imm_step(params, imm, config, update_fn, state: _IMMState, inputs):
    time, z, observer = inputs
    dtype = state.x.dtype
    M = state.mu.shape[0]
    valid = jnp.all(jnp.isfinite(z))
    running = state.stage == 2
    fused = valid & running

    safe_z = jnp.where(valid, z, jnp.array([1.0, 0.0, 1.0], dtype))
    placeholder_x = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0], dtype), (M, N))
    eye = jnp.broadcast_to(jnp.eye(N, dtype=dtype), (M, N, N))
    x_run = jnp.where(running, state.x, placeholder_x)
    P_run = jnp.where(running, state.P, eye)
    dt = jnp.where(running, time - state.time, jnp.ones((), dtype))

    # Mixing. The floor keeps a mode that cannot be reached from dividing by zero.
    tiny = jnp.finfo(dtype).tiny
    c = jnp.maximum(state.mu @ imm.transition, tiny)
    w = state.mu[:, None] * imm.transition / c[None, :]  # w[i, j] = mu_{i|j}
    x0 = w.T @ x_run
    dx = x_run[:, None, :] - x0[None, :, :]  # (i, j, n)
    P0 = jnp.einsum("ij,iab->jab", w, P_run) + jnp.einsum("ij,ija,ijb->jab", w, dx, dx)

    disp = observer - state.observer
    x_pred, P_pred = jax.vmap(
        lambda x, P, sw: ukf.predict(x, P, dt, disp, sw, jnp.ones((), dtype))
    )(x0, P0, imm.sigma_w)
    x_upd, P_upd, nu, S, repaired = jax.vmap(lambda x, P: update_fn(x, P, safe_z, params))(
        x_pred, P_pred
    )
    nis_full, logdet = jax.vmap(_full_nis_logdet)(nu, S)
    loglik = -0.5 * (nis_full + logdet + 3.0 * _LOG_2PI)
    log_post = jnp.log(c) + loglik
    mu_post = jnp.exp(log_post - jax.scipy.special.logsumexp(log_post))
    mu_new = jnp.where(fused, mu_post, c / jnp.sum(c))

    # Initialisation branch (second valid sample): every model starts from the two-point state.
    R = models.measurement_noise(params.sigma_range, params.sigma_bearing, params.sigma_elevation)
    r_now, P_now = ukf._cartesian_with_cov(safe_z, R)
    init_dt = jnp.where(state.stage == 1, time - state.first_time, jnp.ones((), dtype))
    x_init, P_init = ukf._two_point(
        state.first_position,
        state.first_cov,
        r_now,
        P_now,
        observer - state.first_observer,
        init_dt,
    )
    initialising = valid & (state.stage == 1)

    xs = jnp.where(fused, x_upd, x_pred)
    Ps = jnp.where(fused, P_upd, P_pred)
    xs = jnp.where(initialising, jnp.broadcast_to(x_init, (M, N)), jnp.where(running, xs, state.x))
    Ps = jnp.where(
        initialising, jnp.broadcast_to(P_init, (M, N, N)), jnp.where(running, Ps, state.P)
    )
    mu = jnp.where(initialising, imm.initial_probabilities, jnp.where(running, mu_new, state.mu))

    x_comb = mu @ xs
    dxc = xs - x_comb
    P_comb = jnp.einsum("j,jab->ab", mu, Ps) + jnp.einsum("j,ja,jb->ab", mu, dxc, dxc)
    P_comb = 0.5 * (P_comb + P_comb.T)

    # Mixture of the model-conditioned innovations, weighted by the predicted probabilities.
    cn = c / jnp.sum(c)
    nu_mix = cn @ nu
    dnu = nu - nu_mix
    S_mix = jnp.einsum("j,jab->ab", cn, S) + jnp.einsum("j,ja,jb->ab", cn, dnu, dnu)
    S_mix = 0.5 * (S_mix + S_mix.T)
    sample_nis = jnp.where(fused, detect.nis(nu_mix, S_mix, config.detector), jnp.zeros((), dtype))
    window = detect.push_window(state.window, sample_nis, fused)
    num_fused = state.num_fused + fused.astype(jnp.int32)
    statistic = jnp.sum(window)
    gate = 1.0 - mu[0]

    storing = valid & (state.stage == 0)
    stage = state.stage + (valid & (state.stage < 2)).astype(jnp.int32)
    new_state = _IMMState(
        x=xs,
        P=Ps,
        mu=mu,
        window=window,
        num_fused=num_fused,
        stage=stage,
        first_position=jnp.where(storing, r_now, state.first_position),
        first_cov=jnp.where(storing, P_now, state.first_cov),
        first_time=jnp.where(storing, time, state.first_time),
        first_observer=jnp.where(storing, observer, state.first_observer),
        time=jnp.where(running | initialising, time, state.time),
        observer=jnp.where(running | initialising, observer, state.observer),
    )
    initialised = stage == 2
    info = ukf.StepInfo(
        innovation=jnp.where(fused, nu_mix, jnp.zeros_like(nu_mix)),
        innovation_cov=jnp.where(fused, S_mix, jnp.eye(3, dtype=dtype)),
        nis=sample_nis,
        statistic=statistic,
        gate=gate,
        fused=fused,
        initialised=initialised,
        repaired=fused & jnp.any(repaired),
    )
    estimate = ukf.Estimates(
        x=jnp.where(initialised, x_comb, jnp.zeros_like(x_comb)),
        P=jnp.where(initialised, P_comb, jnp.zeros_like(P_comb)),
    )
    modes = ModeInfo(probabilities=mu, log_likelihood=jnp.where(fused, loglik, 0.0))
    return new_state, (estimate, info, modes)


def run_imm(
    params: FilterParams,
    measurements: Measurements,
    config: FilterConfig = FilterConfig(),
    imm_params: IMMParams | None = None,
    update_fn=ukf.update,
) -> tuple[ukf.Estimates, ukf.StepInfo, ModeInfo]:
    """Run the IMM over one measurement sequence.

    Args:
        params: filter parameters; ``sigma_w`` and ``fudge`` only feed the default models,
            the measurement noise and ``alpha, beta, kappa`` feed the model-conditioned UKFs.
        measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
        config: static; only ``detector`` (reported NIS) and ``window`` are used.
        imm_params: :class:`IMMParams`; ``None`` = :func:`default_imm_params` of ``params``.
        update_fn: model-conditioned update with the signature of :func:`jaxtma.ukf.update`
            (static; e.g. :func:`jaxtma.ekf.update`).

    Returns:
        ``(Estimates, StepInfo, ModeInfo)`` with leading axis ``T``; ``StepInfo.gate`` is the
        probability of not being in the quiet model.
    """
    dtype = measurements.z.dtype
    params = jax.tree_util.tree_map(lambda p: jnp.asarray(p, dtype), params)
    if imm_params is None:
        imm_params = default_imm_params(params)
    imm_params = jax.tree_util.tree_map(lambda p: jnp.asarray(p, dtype), imm_params)
    M = imm_params.sigma_w.shape[0]
    zero = jnp.zeros((), dtype)
    carry = _IMMState(
        x=jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0], dtype), (M, N)),
        P=jnp.broadcast_to(jnp.eye(N, dtype=dtype), (M, N, N)),
        mu=imm_params.initial_probabilities,
        window=jnp.zeros((config.window,), dtype),
        num_fused=jnp.zeros((), jnp.int32),
        stage=jnp.zeros((), jnp.int32),
        first_position=jnp.ones((3,), dtype),
        first_cov=jnp.eye(3, dtype=dtype),
        first_time=zero,
        first_observer=jnp.zeros((3,), dtype),
        time=zero,
        observer=jnp.zeros((3,), dtype),
    )

    def step(state, inputs):
        return _imm_step(params, imm_params, config, update_fn, state, inputs)

    _, (estimates, info, modes) = jax.lax.scan(
        step,
        carry,
        (
            measurements.time.astype(dtype),
            measurements.z,
            measurements.observer_position.astype(dtype),
        ),
    )
    return estimates, info, modes


def run_filter(
    params: FilterParams,
    measurements: Measurements,
    config: FilterConfig = FilterConfig(),
    imm_params: IMMParams | None = None,
) -> tuple[ukf.Estimates, ukf.StepInfo]:
    """:func:`run_imm` without the mode diagnostics: the filter-bank signature."""
    estimates, info, _ = run_imm(params, measurements, config, imm_params)
    return estimates, info


def _register():
    # The Monte Carlo engine's reference backend looks filters up by name (``filter="imm"``),
    # with the default models of the bank member's ``sigma_w`` and ``fudge``.
    from jaxtma import montecarlo

    if hasattr(montecarlo, "register_filter"):
        montecarlo.register_filter("imm", run_filter)


_register()

"""IMM of mixed state dimensions: constant velocity (6 states) and coordinated turn (7 states).

The modes (static: ``modes = 2`` or ``3``): 0 the quiet CV model (white acceleration
``sigma_w``), 1 the CT model of :mod:`jaxtma.filters.ct_ukf` (``sigma_w_ct`` on the Cartesian
motion, ``sigma_omega`` on the turn rate), and with ``modes = 3`` 2 a high-noise CV model
(``sigma_w_high``). Switching as in :mod:`jaxtma.filters.imm`: rates per second ``Lambda``,
``Pi(dt) = expm(Lambda dt)`` (:func:`jaxtma.filters.imm.transition_matrix`). Each mode keeps its
estimate in its own dimension.

Mixing between dimensions (:func:`mix`), the augmentation scheme: before mixing, every CV
estimate is augmented with the turn rate ``omega = 0`` of variance ``omega_augment_std^2``,
uncorrelated with its other states, so that all modes live in the 7-state space; the standard
IMM mixing (Blom & Bar-Shalom) is done there,
``x0_j = sum_i mu_{i|j} x_i``, ``P0_j = sum_i mu_{i|j} (P_i + (x_i - x0_j)(x_i - x0_j)^T)``;
and a CV mode's mixed estimate is projected back onto its 6 states (the first six entries and
their covariance block: the marginal). A CV mode's mixed estimate therefore does not depend on
the augmentation at all; only the CT mode's mixed ``omega`` variance and its cross-covariances
do. This is the state-augmentation approach to unequal-dimension IMM mixing discussed by
Granstrom, Willett and Bar-Shalom, "Systematic approach to IMM mixing for unequal dimension
states", IEEE Trans. Aerospace and Electronic Systems 51(4), 2015, in its simplest form
(a fixed augmentation mean and variance, as in Yuan, Han et al. 2012, "Mixing for IMM with
models of different dimensions"); the variants in which the missing states are filled from
the larger model's own estimate are not implemented.

One cycle, for a fused sample: mixing; model-matched prediction (closed form for the CV
modes, :func:`jaxtma.filters.scaffold.predict`; unscented for the CT mode,
:func:`jaxtma.filters.ct_ukf.unscented_predict`) and the UKF update
(:func:`jaxtma.filters.ukf.update`) in each mode's own dimension; likelihoods
``log L_j = -(nu_j^T S_j^-1 nu_j + log det S_j + 3 log 2 pi) / 2`` (all modes see the same
3-dimensional measurement, so they compare directly); ``mu_j ∝ c_j L_j``. A sample that is not
fused is predicted through with probabilities ``c``. Initialisation: the shared two-point start
for every mode, the CT mode's ``omega = 0`` with variance ``omega_prior_std^2``.

Outputs: :class:`jaxtma.filters.base.Estimates` in the 6-state frame, the moment-matched
mixture of every mode's first six states, so every metric, the CLI and the track CSV work
unchanged; ``StepInfo`` as the CV/CV IMM's (``gate`` the posterior probability of not being
in the quiet CV mode); :meth:`MixedIMM.run_with_modes` adds :class:`jaxtma.filters.imm.ModeInfo`
and :class:`MixedTurnInfo` (the CT mode's turn rate and the mixture's). Batching is the
vmapped reference.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxtma import detect, models
from jaxtma import params as params_lib
from jaxtma._checks import Option, Options
from jaxtma.filters import ct_ukf, drivers, scaffold, ukf
from jaxtma.filters.base import validate_measurements, value_semantics
from jaxtma.filters.imm import ModeInfo, transition_matrix
from jaxtma.params import MixedIMMParams

if TYPE_CHECKING:
    from jaxtma.scenario import Measurements

# The UKF's update reads only the unscented-transform and measurement-noise leaves, which these
# params containers share with FilterParams (its annotation names FilterParams alone).
_update: Any = ukf.update

__all__ = [
    "MixedIMM",
    "MixedIMMConfig",
    "CONFIG_OPTIONS",
    "MixedTurnInfo",
    "mode_dims",
    "rates_of",
    "initial_probabilities_of",
    "mix",
    "run_mixed",
]

_LOG_2PI = math.log(2.0 * math.pi)
_CV, _CT = models.STATE_DIM, models.CT_STATE_DIM


class MixedTurnInfo(NamedTuple):
    """Turn-rate diagnostics of the mixed IMM (leading axis ``T``; zero before initialisation).

    Attributes:
        omega_ct: ``(T,)`` the CT mode's posterior turn rate (rad/s).
        omega: ``(T,)`` the turn rate of the moment-matched mixture, the CV modes counting as
            ``omega = 0`` (rad/s).
    """

    omega_ct: jax.Array
    omega: jax.Array


class _MixedState(NamedTuple):
    x: tuple  # per mode: (6,) or (7,)
    P: tuple  # per mode: (6, 6) or (7, 7)
    mu: jax.Array  # (M,)
    window: jax.Array
    track: scaffold.TrackState


def mode_dims(num_modes: int) -> tuple[int, ...]:
    """State dimension of each mode: ``(6, 7)`` or ``(6, 7, 6)``.

    Args:
        num_modes: 2 or 3 (``MixedIMM.modes``).
    """
    return (_CV, _CT, _CV)[:num_modes]


def rates_of(params: MixedIMMParams, num_modes: int):
    """The ``(M, M)`` switching rates (1/s) of ``params``; the diagonal is zero.

    Args:
        params: :class:`jaxtma.params.MixedIMMParams` (scalar leaves).
        num_modes: ``M``, 2 or 3; with 2 the third mode's rates are not read.
    """
    z = jnp.zeros_like(params.rate_cv_ct)
    if num_modes == 2:
        return jnp.stack([jnp.stack([z, params.rate_cv_ct]), jnp.stack([params.rate_ct_cv, z])])
    return jnp.stack(
        [
            jnp.stack([z, params.rate_cv_ct, params.rate_cv_high]),
            jnp.stack([params.rate_ct_cv, z, params.rate_ct_high]),
            jnp.stack([params.rate_high_cv, params.rate_high_ct, z]),
        ]
    )


def initial_probabilities_of(params: MixedIMMParams, num_modes: int):
    """``(M,)`` mode probabilities at initialisation (the quiet CV mode takes the rest).

    Args:
        params: :class:`jaxtma.params.MixedIMMParams` (scalar leaves).
        num_modes: ``M``, 2 or 3; with 2 ``initial_high_probability`` is not read.
    """
    p_ct = params.initial_ct_probability
    if num_modes == 2:
        return jnp.stack([1.0 - p_ct, p_ct])
    p_high = params.initial_high_probability
    return jnp.stack([1.0 - p_ct - p_high, p_ct, p_high])


def mix(mu, transition, xs, Ps, omega_augment_var):
    """IMM mixing of modes of different dimensions by augmentation (module docstring).

    Args:
        mu: ``(M,)`` mode probabilities.
        transition: ``(M, M)`` ``Pi``, ``Pi[i, j]`` the probability of switching from ``i``
            to ``j``.
        xs: per mode a ``(6,)`` (CV) or ``(7,)`` (CT) estimate.
        Ps: the matching covariances.
        omega_augment_var: variance of the ``omega = 0`` a CV estimate is augmented with.

    Returns:
        ``(c, x0s, P0s)``: ``c`` ``(M,)`` the predicted mode probabilities (floored at the
        dtype's ``tiny``), and per mode the mixed estimate in its own dimension.
    """
    dtype = mu.dtype
    aug = [
        (x, P) if x.shape[-1] == _CT else ct_ukf.augment(x, P, 0.0, omega_augment_var)
        for x, P in zip(xs, Ps, strict=True)
    ]
    X = jnp.stack([a[0] for a in aug])
    PP = jnp.stack([a[1] for a in aug])
    # The floor keeps a mode that cannot be reached from dividing by zero.
    c = jnp.maximum(mu @ transition, jnp.finfo(dtype).tiny)
    w = mu[:, None] * transition / c[None, :]  # w[i, j] = mu_{i|j}
    x0 = w.T @ X
    dx = X[:, None, :] - x0[None, :, :]
    P0 = jnp.einsum("ij,iab->jab", w, PP) + jnp.einsum("ij,ija,ijb->jab", w, dx, dx)
    x0s = tuple(x0[j, : x.shape[-1]] for j, x in enumerate(xs))
    P0s = tuple(scaffold.symmetrise(P0[j, : x.shape[-1], : x.shape[-1]]) for j, x in enumerate(xs))
    return c, x0s, P0s


def _full_nis_logdet(nu, S):
    chol = jnp.linalg.cholesky(S)
    white = jax.scipy.linalg.solve_triangular(chol, nu, lower=True)
    return jnp.sum(white**2), 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol)))


def _mixed_step(params: MixedIMMParams, config, state: _MixedState, inputs):
    time, z, observer = inputs
    dtype = state.mu.dtype
    M = config.modes
    dims = mode_dims(M)
    R = scaffold.measurement_noise(params)
    tr = scaffold.begin_track(state.track, time, z, observer, R)
    placeholder = jnp.array(ct_ukf.PLACEHOLDER_STATE, dtype)
    x_run = tuple(
        jnp.where(tr.running, x, placeholder[:n]) for x, n in zip(state.x, dims, strict=True)
    )
    P_run = tuple(
        jnp.where(tr.running, P, jnp.eye(n, dtype=dtype))
        for P, n in zip(state.P, dims, strict=True)
    )

    transition = transition_matrix(rates_of(params, M), tr.dt)
    c, x0s, P0s = mix(state.mu, transition, x_run, P_run, params.omega_augment_std**2)

    one = jnp.ones((), dtype)
    sigma_cv = (params.sigma_w, None, params.sigma_w_high)
    preds = []
    for j, n in enumerate(dims):
        if n == _CT:
            Q = models.ct_process_noise(tr.dt, params.sigma_w_ct, params.sigma_omega)
            preds.append(
                ct_ukf.unscented_predict(x0s[j], P0s[j], tr.dt, tr.displacement, Q, params)
            )
        else:
            preds.append(scaffold.predict(x0s[j], P0s[j], tr.dt, tr.displacement, sigma_cv[j], one))
    upds = [_update(x, P, tr.safe_z, params) for x, P in preds]
    nu = jnp.stack([u[2] for u in upds])
    S = jnp.stack([u[3] for u in upds])
    repaired = jnp.stack([u[4] for u in upds])
    nis_full, logdet = jax.vmap(_full_nis_logdet)(nu, S)
    loglik = -0.5 * (nis_full + logdet + 3.0 * _LOG_2PI)
    log_post = jnp.log(c) + loglik
    mu_post = jnp.exp(log_post - jax.scipy.special.logsumexp(log_post))
    mu_new = jnp.where(tr.fused, mu_post, c / jnp.sum(c))

    omega_var0 = (params.omega_prior_std**2, params.omega_augment_std**2)
    xs, Ps = [], []
    for j, n in enumerate(dims):
        x_j = jnp.where(tr.fused, upds[j][0], preds[j][0])
        P_j = jnp.where(tr.fused, upds[j][1], preds[j][1])
        if n == _CT:
            x_init, P_init = ct_ukf.augment(tr.x_init, tr.P_init, 0.0, omega_var0[0])
        else:
            x_init, P_init = tr.x_init, tr.P_init
        xs.append(jnp.where(tr.initialising, x_init, jnp.where(tr.running, x_j, state.x[j])))
        Ps.append(jnp.where(tr.initialising, P_init, jnp.where(tr.running, P_j, state.P[j])))
    initial_mu = initial_probabilities_of(params, M)
    mu = jnp.where(tr.initialising, initial_mu, jnp.where(tr.running, mu_new, state.mu))

    x6 = jnp.stack([x[:_CV] for x in xs])
    P6 = jnp.stack([P[:_CV, :_CV] for P in Ps])
    x_comb, P_comb = scaffold.mixture_moments(mu, x6, P6)
    nu_mix, S_mix = scaffold.mixture_moments(c / jnp.sum(c), nu, S)
    sample_nis = jnp.where(
        tr.fused, detect.nis(nu_mix, S_mix, config.detector), jnp.zeros((), dtype)
    )
    window = detect.push_window(state.window, sample_nis, tr.fused)
    track = scaffold.advance_track(state.track, tr, time, observer)
    initialised = track.stage == 2
    out = scaffold.step_outputs(
        initialised, tr.fused, x_comb, P_comb, nu_mix, S_mix, sample_nis,
        detect.window_sum(window), 1.0 - mu[0], tr.fused & jnp.any(repaired),
    )  # fmt: skip
    zero = jnp.zeros((), dtype)
    turn = MixedTurnInfo(
        omega_ct=jnp.where(initialised, xs[1][6], zero),
        omega=jnp.where(initialised, mu[1] * xs[1][6], zero),
    )
    modes_out = ModeInfo(probabilities=mu, log_likelihood=jnp.where(tr.fused, loglik, 0.0))
    new_state = _MixedState(x=tuple(xs), P=tuple(Ps), mu=mu, window=window, track=track)
    return new_state, (*out, modes_out, turn)


def _initial_state(params: MixedIMMParams, config, dtype) -> _MixedState:
    dims = mode_dims(config.modes)
    placeholder = jnp.array(ct_ukf.PLACEHOLDER_STATE, dtype)
    return _MixedState(
        x=tuple(placeholder[:n] for n in dims),
        P=tuple(jnp.eye(n, dtype=dtype) for n in dims),
        mu=initial_probabilities_of(params, config.modes).astype(dtype),
        window=jnp.zeros((config.window,), dtype),
        track=scaffold.initial_track(dtype),
    )


def run_mixed(params: MixedIMMParams, measurements: Measurements, config=None):
    """The mixed IMM over one measurement sequence, with its diagnostics.

    Args:
        params: :class:`jaxtma.params.MixedIMMParams` (cast to the dtype of
            ``measurements.z``).
        measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
        config: a :class:`MixedIMM` value (default ``MixedIMM()``).

    Returns:
        ``(Estimates, StepInfo, ModeInfo, MixedTurnInfo)`` with leading axis ``T``.

    Raises:
        ValueError: for a bad configuration, params of another filter or bad measurements.
    """
    config = (MixedIMM() if config is None else config).validate()
    params_lib.check_pairing(config, params)
    validate_measurements(measurements)
    dtype = measurements.z.dtype
    params = drivers.cast_params(params, dtype)

    def step(state, inputs):
        return _mixed_step(params, config, state, inputs)

    return drivers.scan_filter(step, _initial_state(params, config, dtype), measurements)


#: The static fields of :class:`MixedIMMConfig`.
CONFIG_OPTIONS = Options(
    (
        detect.CONFIG_OPTIONS.option("detector")._replace(
            help="NIS form of the detector (the IMM: reported only)"
        ),
        detect.CONFIG_OPTIONS.option("window"),
        Option("modes", 2, low=2, high=3,
               help="mixed IMM: 2 = CV and CT, 3 = CV, CT and a high-noise CV"),
    )
)  # fmt: skip


def _default(name: str):
    return CONFIG_OPTIONS.option(name).default


class MixedIMMConfig(NamedTuple):
    """Static configuration of the mixed IMM (rows: :data:`CONFIG_OPTIONS`).

    Attributes:
        detector: the NIS form reported in ``StepInfo.nis``; it drives nothing.
        window: window of the reported statistic (fused samples).
        modes: 2 (CV, CT) or 3 (CV, CT, high-noise CV).
    """

    detector: str = _default("detector")
    window: int = _default("window")
    modes: int = _default("modes")


_THIRD_MODE = ("sigma_w_high", "rate_cv_high", "rate_high_cv", "rate_ct_high", "rate_high_ct",
               "initial_high_probability")  # fmt: skip


@value_semantics
class MixedIMM(MixedIMMConfig, drivers.ReferenceFilter):
    """The mixed-dimension IMM (CV and CT, optionally a high-noise CV) as a filter value.

    Parameters: :class:`jaxtma.params.MixedIMMParams`; batched methods ``vmap`` ``run``; no
    gate form to relax and no clairvoyant gate.
    """

    __slots__ = ()
    kind = "mixed_imm"
    schema = params_lib.MIXED_IMM_SCHEMA
    config_options = CONFIG_OPTIONS

    @property
    def search_names(self) -> tuple[str, ...]:
        """The motion model's and the switching's keys, with the third mode's if ``modes = 3``.

        The process noises, the switching rates, the initial probabilities and the turn-rate
        stds; not the unscented spread nor the assumed measurement noise, which the other
        filters' searches leave at the sensor's values too (a setting tuned on one family's
        sensor noise would carry it to every other).
        """
        names = (
            "sigma_w",
            "sigma_w_ct",
            "sigma_omega_ct_deg_s2",
            "rate_cv_ct",
            "rate_ct_cv",
            "initial_ct_probability",
            "omega_prior_std_deg_s",
            "omega_augment_std_deg_s",
        )
        if self.modes == 3:
            return names + _THIRD_MODE
        return names  # fmt: skip

    def make_params(self, *, dtype=None, prefix: str = "", **values) -> MixedIMMParams:
        """Validated :class:`MixedIMMParams` from user keywords (``MIXED_IMM_SCHEMA``).

        Args:
            dtype: floating dtype of the leaves (``None``: the default float).
            prefix: prepended to error messages.
            **values: user-unit values by key; a key left out (or ``None``) takes its default.

        Returns:
            :class:`MixedIMMParams` with scalar leaves.

        Raises:
            ValueError: for an unknown key or a value out of range (naming the key), or, with
                ``modes = 3``, initial CT and high-noise probabilities that sum to 1 or more.
        """
        params = super().make_params(dtype=dtype, prefix=prefix, **values)
        if self.modes == 3:
            total = float(params.initial_ct_probability) + float(params.initial_high_probability)
            if not total < 1.0:
                raise ValueError(
                    f"{prefix}initial_ct_probability + initial_high_probability = {total:g}: "
                    "allowed below 1 with modes = 3 (the quiet CV mode takes the rest)"
                )
        return params

    def init(self, params: MixedIMMParams, dtype):
        """The scan carry before the first sample.

        Args:
            params: :class:`jaxtma.params.MixedIMMParams` (cast to ``dtype``).
            dtype: floating dtype of the carry.
        """
        return _initial_state(drivers.cast_params(params, dtype), self, dtype)

    def step(self, params: MixedIMMParams, state, inputs):
        """One sample: ``(state, (Estimates, StepInfo))``.

        Args:
            params: :class:`jaxtma.params.MixedIMMParams` (scalar leaves, dtype of the
                measurements).
            state: the scan carry (:meth:`init`).
            inputs: ``(time, z (3,), observer (3,))``; no external gate.
        """
        state, (est, info, _, _) = _mixed_step(params, self, state, inputs)
        return state, (est, info)

    def run(self, params: MixedIMMParams, measurements: Measurements, gates=None):
        """One trajectory: ``(Estimates, StepInfo)`` in the 6-state frame.

        Args:
            params: :class:`jaxtma.params.MixedIMMParams` (cast to the dtype of
                ``measurements.z``).
            measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
            gates: must be ``None``.

        Returns:
            ``(Estimates, StepInfo)`` with leading axis ``T``.

        Raises:
            ValueError: for ``gates`` other than ``None``: the IMM has no gate to replace.
        """
        if gates is not None:
            raise ValueError(
                "gates: the mixed IMM has no gate to replace (its mode probabilities decide); "
                "allowed None"
            )
        est, info, _, _ = run_mixed(params, measurements, self)
        return est, info

    def run_with_modes(self, params: MixedIMMParams, measurements: Measurements):
        """``run`` with the :class:`ModeInfo` and :class:`MixedTurnInfo` diagnostics.

        Args:
            params: :class:`jaxtma.params.MixedIMMParams` (cast to the dtype of
                ``measurements.z``).
            measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.

        Returns:
            ``(Estimates, StepInfo, ModeInfo, MixedTurnInfo)`` with leading axis ``T``.

        Raises:
            ValueError: as :func:`run_mixed`.
        """
        return run_mixed(params, measurements, self)

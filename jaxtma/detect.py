"""Manoeuvre detection by normalised squared innovations over a sliding window (section 2.1).

Glossary: ``nu`` the wrapped innovation ``z - y_hat``; ``S`` (``Pyy``) its covariance;
``eps = nu^T S^-1 nu`` the NIS of one sample; ``W`` the window (5, static); ``c`` the threshold;
``f`` the fudge factor; ``g`` the gate in [0, 1].

Definitions:

* Full detector (default): ``eps = nu^T S^-1 nu`` (3 dof). Bearing-only (paper eq. 20):
  ``eps_B = nu_B^2 / S[B, B]`` (1 dof), the bearing variance of ``S``, not an element of its
  inverse.
* Statistic at sample k: the sum of ``eps`` over the last ``W`` fused samples, k-W+1 .. k
  (paper eq. 22). Under no manoeuvre, for a consistent filter, it is chi-square with ``W * m``
  dof (m = 3 full, 1 bearing-only). Until ``W`` fused samples exist the gate stays off.
* Default threshold: the 99 % chi-square quantile of ``W * m`` dof (``scipy.stats.chi2``):
  30.578 for 15 dof, 15.086 for 5 dof.
* **Timing**: the statistic computed after the update at sample k decides the process noise
  of the prediction from k to k+1: ``Q(k) = Q * (1 + (f - 1) g)`` (the paper: ``f Q`` while
  the statistic exceeds ``c``). A sample that is not fused (a missing measurement) leaves the
  window, hence the gate, as it was.
* Hard gate ``g = [stat > c]``; soft gate ``g = sigmoid((stat - c) / tau)`` (tends to the
  hard one as tau -> 0); straight-through: the hard value forward, the soft gradient backward.
* Optional minimum on-time (``min_on`` samples, static, default 0 = the paper's behaviour,
  no hysteresis): once the hard gate opens it stays open for at least that many samples.
* Quickest-change statistic (``statistic="ewma"``; the multivariate EWMA of Lowry et al.
  1992): a turn biases the innovations with a consistent sign (the constant-velocity
  prediction lags the turning target), which squaring throws away. With the normalised
  innovation components ``y_i = nu_i / sqrt(S_ii)`` (range, bearing, elevation) and
  ``e_i <- lambda e_i + (1 - lambda) y_i`` over fused samples (``e = 0`` at the start), the
  statistic is ``(1 + lambda) / (1 - lambda) * sum_i w_i e_i^2``: each term is chi-square(1)
  under no manoeuvre, and a persistent bias adds up over about ``1 / (1 - lambda)`` samples.
  ``lambda`` (``forgetting``) and the weights ``w`` are array leaves (tunable, a turn shows
  mostly in bearing); the default threshold is the chi-square(3) 99 % quantile (11.34). It is
  kept because it closes part of the gap to the clairvoyant bound (README, tuning section);
  a CUSUM of the NIS was tried and did no better than the window.
* External gates: ``detector_step(..., external_gate=g)`` takes the gate from an input
  sequence instead of the statistic (the statistic is still computed and reported). Feeding a
  run's own hard gates back reproduces it bitwise; the clairvoyant schedule built from the
  truth (:func:`clairvoyant_gates`) bounds what any detector driving Q inflation can reach.

The detector's static configuration is :class:`FilterConfig` (the fields of the UKF and EKF
values), its rows (defaults, allowed values, help) :data:`CONFIG_OPTIONS`.

:func:`detector_step` is the one implementation of a detector step: the readable reference
filters call it on scalars with the window as a ``(W,)`` array, and the batch-last fast kernel
calls it on ``(B,)`` vectors with the window as a tuple of ``W`` vectors.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, Protocol

import jax
import jax.numpy as jnp
from scipy.special import gammaincinv

from jaxtma._checks import Option, Options, check_int

if TYPE_CHECKING:
    from jaxtyping import Array, ArrayLike, Bool, Float

__all__ = [
    "DETECTORS",
    "GATES",
    "STATISTICS",
    "GATE_SOURCES",
    "CONFIG_OPTIONS",
    "FilterConfig",
    "DetectorParams",
    "SPEC_QUANTILES",
    "DetectorState",
    "chi2_quantile",
    "default_threshold",
    "clairvoyant_gates",
    "detector_dof",
    "nis",
    "push_window",
    "window_sum",
    "gate_value",
    "process_noise_multiplier",
    "initial_detector",
    "detector_step",
]

#: Detector forms, gate forms, detector statistics and gate sources of :class:`FilterConfig`.
DETECTORS = ("full", "bearing", "off")
GATES = ("hard", "soft", "straight_through")
STATISTICS = ("window", "ewma")
GATE_SOURCES = ("detector", "truth")

#: The static fields of :class:`FilterConfig`: defaults, allowed values and help (the CLI's
#: ``--detector``, ``--gate``, ... flags are generated from these rows).
CONFIG_OPTIONS = Options(
    (
        Option("detector", "full", DETECTORS, help="NIS form of the detector"),
        Option("gate", "hard", GATES, help="gate form"),
        Option("window", 5, low=1, high=1000, help="detector window, fused samples"),
        Option("min_on", 0, low=0, high=10000,
               help="minimum on-time of the hard gate, samples"),
        Option("statistic", "window", STATISTICS,
               help="detector statistic: NIS window sum or EWMA of normalised innovations"),
        Option("gate_source", "detector", GATE_SOURCES,
               help="who opens the gate: the detector or the true manoeuvre (clairvoyant)"),
        Option("truth_margin", 0, low=0, high=10000,
               help="samples the clairvoyant gate stays on after the turn"),
    )
)  # fmt: skip


class DetectorParams(Protocol):
    """The leaves a detector step reads (:class:`jaxtma.params.FilterParams` has them)."""

    @property
    def threshold(self) -> jax.Array:
        """Scalar chi-square threshold ``c`` on the detector statistic."""

    @property
    def gate_temperature(self) -> jax.Array:
        """Scalar ``tau`` of the soft gate (statistic units)."""

    @property
    def forgetting(self) -> jax.Array:
        """Scalar EWMA forgetting factor ``lambda`` (``statistic="ewma"`` only)."""

    @property
    def weight_range(self) -> jax.Array:
        """Scalar weight of the range innovation in the EWMA statistic."""

    @property
    def weight_bearing(self) -> jax.Array:
        """Scalar weight of the bearing innovation in the EWMA statistic."""

    @property
    def weight_elevation(self) -> jax.Array:
        """Scalar weight of the elevation innovation in the EWMA statistic."""


def _default(name: str):
    return CONFIG_OPTIONS.option(name).default


class FilterConfig(NamedTuple):
    """Static detector configuration of the UKF and the EKF (hashable; never traced).

    :class:`jaxtma.filters.UKF` and :class:`jaxtma.filters.EKF` are filter values with these
    fields (through :class:`jaxtma.filters.scaffold.DetectorFilter`); ``FilterConfig`` itself is
    what the per-trajectory ``run_filter`` functions take. Defaults, allowed values and help of
    every field are the rows of :data:`CONFIG_OPTIONS`.

    Attributes:
        detector: NIS form: ``"full"`` (3-component NIS, default), ``"bearing"`` (paper eq. 20)
            or ``"off"`` (no inflation; NIS still reported).
        gate: ``"hard"`` (paper), ``"soft"`` (sigmoid) or ``"straight_through"``.
        window: sliding-window length in fused samples (paper: 5); also the warm-up of every
            statistic (the gate stays off until ``window`` samples have been fused).
        min_on: minimum number of samples the gate stays open once opened (0 = paper).
        statistic: ``"window"`` (the paper: the sum of the last ``window`` NIS) or ``"ewma"``
            (a multivariate exponentially weighted mean of the signed, normalised innovations,
            a quickest-change statistic for the bias a turn puts into them).
        gate_source: ``"detector"`` (the statistic decides) or ``"truth"``: the clairvoyant
            schedule of the true manoeuvre (on for the predictions into samples onset + 1 ..
            end + ``truth_margin``), a bound for detectors that drive Q inflation; it needs the
            scenario, so it exists only in ``summaries`` (``run`` takes explicit ``gates``).
        truth_margin: samples the clairvoyant gate stays on after the end of the turn.
    """

    detector: str = _default("detector")
    gate: str = _default("gate")
    window: int = _default("window")
    min_on: int = _default("min_on")
    statistic: str = _default("statistic")
    gate_source: str = _default("gate_source")
    truth_margin: int = _default("truth_margin")

    def validate(self):
        """Check every field (:data:`CONFIG_OPTIONS`); returns ``self``.

        Raises:
            ValueError: naming the field and what is allowed.
        """
        CONFIG_OPTIONS.check(self)
        return self


def chi2_quantile(probability: float, dof: int) -> float:
    """Quantile of the chi-square distribution (``scipy.stats.chi2.ppf``, before tracing).

    Args:
        probability: in (0, 1), e.g. 0.99.
        dof: degrees of freedom (positive integer).

    Raises:
        ValueError: naming the argument and its allowed range.
    """
    if isinstance(probability, bool) or not isinstance(probability, (int, float)):
        raise ValueError(f"probability = {probability!r}: must be a number in (0, 1)")
    if not 0.0 < float(probability) < 1.0:
        raise ValueError(f"probability = {probability!r} is out of range: allowed (0, 1)")
    dof = check_int("dof", dof, 1)
    # scipy.stats.chi2.ppf's own formula (bit for bit); scipy.stats takes 0.8 s to import.
    return float(2.0 * gammaincinv(dof / 2.0, float(probability)))


def detector_dof(detector: str) -> int:
    """Degrees of freedom of one sample's NIS for a detector.

    Args:
        detector: a name of :data:`DETECTORS`: ``"bearing"`` has 1, the others 3.

    Returns:
        The dof.

    Raises:
        ValueError: for an unknown detector.
    """
    if detector not in DETECTORS:
        raise ValueError(f"detector = {detector!r}: allowed {DETECTORS}")
    return 1 if detector == "bearing" else 3


def default_threshold(detector: str = "full", probability: float = 0.99, window: int = 5):
    """Threshold ``c``: the chi-square quantile of ``window * m`` dof (30.578 full, 99 %).

    Args:
        detector: ``"full"`` or ``"bearing"`` (sets ``m``).
        probability: the quantile's probability.
        window: the detector's window in samples, [1, 1000].

    Returns:
        The threshold (float).

    Raises:
        ValueError: for an unknown detector or a window out of range.
    """
    window = check_int("window", window, 1, 1000)
    return chi2_quantile(probability, window * detector_dof(detector))


def clairvoyant_gates(
    onset: ArrayLike, end: ArrayLike, num_samples: int, margin: int, dtype=None
) -> Float[Array, " T"]:
    """The clairvoyant gate sequence ``(T,)`` of a manoeuvre ``onset .. end`` (sample numbers).

    On at samples ``onset .. end + margin - 1``: the gate decided after sample k drives the
    prediction into k + 1, so Q is inflated for the predictions into samples
    ``onset + 1 .. end + margin`` (scenario 2: 301 .. 312 + margin). All off without a
    manoeuvre (``onset`` = ``NO_MANEUVER``).

    Args:
        onset: the manoeuvre's first sample (scalar int).
        end: its end sample (:func:`jaxtma.scenario.maneuver_window`).
        num_samples: ``T`` (static).
        margin: samples the gate stays on after ``end``.
        dtype: floating dtype of the gates (``None``: the default float).

    Returns:
        ``(T,)`` gates, 1 on and 0 off.
    """
    k = jnp.arange(1, num_samples + 1, dtype=jnp.int32)
    on = (k >= onset) & (k < end + margin)
    return on.astype(dtype or jnp.result_type(float))


def nis(
    innovation: Float[Array, " 3"], innovation_cov: Float[Array, "3 3"], detector: str
) -> Float[Array, ""]:
    """NIS of one sample.

    Args:
        innovation: ``(3,)`` wrapped innovation ``[nu_R, nu_B, nu_E]``.
        innovation_cov: ``(3, 3)`` innovation covariance ``S``.
        detector: ``"full"``, ``"bearing"`` or ``"off"`` (static).

    Returns:
        Scalar NIS (for ``"off"`` the full form, reported but not used).
    """
    if detector == "bearing":
        return innovation[1] ** 2 / innovation_cov[1, 1]
    chol = jnp.linalg.cholesky(innovation_cov)
    white = jax.scipy.linalg.solve_triangular(chol, innovation, lower=True)
    return jnp.sum(white**2)


def push_window(window, value, fused):
    """Shift ``value`` into the NIS window where ``fused``; elsewhere unchanged.

    Args:
        window: ``(W,)`` array (oldest first), or a tuple of ``W`` arrays of one shape.
        value: the new NIS, scalar (or of the tuple entries' shape).
        fused: bool of the same shape as ``value``.
    """
    if isinstance(window, tuple):
        return tuple(
            jnp.where(fused, new, old)
            for new, old in zip(window[1:] + (value,), window, strict=True)
        )
    shifted = jnp.concatenate([window[1:], value[None]])
    return jnp.where(fused, shifted, window)


def window_sum(window):
    """The window statistic: the sum of the window (a ``(W,)`` array or a tuple).

    Args:
        window: the detector's window (:attr:`DetectorState.window`).

    Returns:
        The sum (scalar, or the batch shape of the tuple's arrays).
    """
    if isinstance(window, tuple):
        total = window[0]
        for v in window[1:]:
            total = total + v
        return total
    return jnp.sum(window)


def gate_value(
    statistic: Float[Array, "*shape"],
    full: Bool[Array, "*shape"],
    threshold: Float[ArrayLike, ""],
    temperature: Float[ArrayLike, ""],
    gate: str,
) -> Float[Array, "*shape"]:
    """Gate ``g`` in [0, 1] from the window statistic.

    Args:
        statistic: window statistic (any shape).
        full: bool, whether ``W`` fused samples exist.
        threshold: ``c``.
        temperature: ``tau`` of the soft gate.
        gate: ``"hard"``, ``"soft"`` or ``"straight_through"`` (static).
    """
    dtype = jnp.result_type(statistic)
    hard = (statistic > threshold).astype(dtype)
    if gate == "hard":
        g = hard
    else:
        soft = jax.nn.sigmoid((statistic - threshold) / temperature)
        # Parenthesised so that the forward value is exactly ``hard``: (s - s) is 0 exactly.
        g = soft if gate == "soft" else hard + (soft - jax.lax.stop_gradient(soft))
    return jnp.where(full, g, jnp.zeros_like(g))


def process_noise_multiplier(
    gate: Float[Array, "*shape"], fudge: Float[ArrayLike, ""]
) -> Float[Array, "*shape"]:
    """``1 + (f - 1) g``: Q is multiplied by the fudge factor while the gate is on.

    Args:
        gate: gates in [0, 1], any shape.
        fudge: the fudge factor ``f`` (scalar).

    Returns:
        The multipliers, the shape of ``gate``.
    """
    return jnp.asarray(1.0 + (fudge - 1.0) * gate)


class DetectorState(NamedTuple):
    """Carry of the detector.

    Attributes:
        window: NIS of the last ``W`` fused samples, oldest first: a ``(W,)`` array (reference
            filters) or a tuple of ``W`` arrays (the batch-last kernel).
        num_fused: int32 count of fused updates so far.
        gate: gate decided at the last sample, used by the next prediction.
        hold: int32 samples left of the minimum on-time.
        ewma: the three exponentially weighted means of the normalised innovations (zeros
            unless ``statistic="ewma"``).
    """

    window: jax.Array | tuple
    num_fused: jax.Array
    gate: jax.Array
    hold: jax.Array
    ewma: tuple


def initial_detector(config: FilterConfig, dtype, batch_shape: tuple = ()) -> DetectorState:
    """Detector carry before the first sample (``batch_shape`` () for the reference).

    Args:
        config: :class:`FilterConfig` (window length, statistic).
        dtype: floating dtype of the carry.
        batch_shape: leading shape of every leaf (the batch-last kernel's ``(B,)``).

    Returns:
        :class:`DetectorState`.
    """
    zero = jnp.zeros(batch_shape, dtype)
    izero = jnp.zeros(batch_shape, jnp.int32)
    window = (zero,) * config.window if batch_shape else jnp.zeros((config.window,), dtype)
    return DetectorState(window=window, num_fused=izero, gate=zero, hold=izero, ewma=(zero,) * 3)


def detector_step(
    config: FilterConfig,
    params: DetectorParams,
    state: DetectorState,
    nis_value,
    fused,
    running,
    external_gate=None,
    normalised=None,
):
    """One detector step after the update of a sample.

    Args:
        config: static detector configuration.
        params: ``threshold``, ``gate_temperature``, and for ``"ewma"`` ``forgetting`` and the
            weights (scalar leaves).
        state: the carry.
        nis_value: NIS of this sample (any value where not fused: it is zeroed).
        fused: bool, the sample was fused.
        running: bool, the filter was running before this sample.
        external_gate: if given, the gate of this sample (the statistic is still computed
            and reported, but decides nothing).
        normalised: ``(nu_R / sqrt(S_RR), nu_B / sqrt(S_BB), nu_E / sqrt(S_EE))``, the
            innovation components over their standard deviations (``statistic="ewma"``).

    Returns:
        ``(state, nis, statistic, gate)``: the new carry, the NIS as reported (zero where not
        fused), the statistic and the gate that drives the next prediction.
    """
    dtype = jnp.result_type(nis_value)
    sample_nis = jnp.where(fused, nis_value, jnp.zeros((), dtype))
    window = push_window(state.window, sample_nis, fused)
    num_fused = state.num_fused + fused.astype(jnp.int32)
    ewma = state.ewma
    if config.statistic == "ewma":
        lam = params.forgetting
        ewma = tuple(
            jnp.where(fused, lam * e + (1.0 - lam) * y, e)
            for e, y in zip(ewma, normalised, strict=True)
        )
        weights = (params.weight_range, params.weight_bearing, params.weight_elevation)
        scale = (1.0 + lam) / (1.0 - lam)  # makes each term chi2(1) under no manoeuvre
        statistic = scale * (
            weights[0] * ewma[0] ** 2 + weights[1] * ewma[1] ** 2 + weights[2] * ewma[2] ** 2
        )
    else:
        statistic = window_sum(window)
    full = num_fused >= config.window
    hold = state.hold
    if external_gate is not None:
        gate = jnp.asarray(external_gate, dtype)
    elif config.detector == "off":
        gate = jnp.zeros_like(statistic)
    else:
        gate = gate_value(statistic, full, params.threshold, params.gate_temperature, config.gate)
        if config.min_on > 0:
            opened = full & (statistic > params.threshold)
            hold = jnp.where(opened, config.min_on, jnp.maximum(state.hold - 1, 0))
            gate = jnp.maximum(gate, (hold > 0).astype(dtype))
    if external_gate is None:
        # A sample that was not fused leaves the window, hence the gate, as it was.
        gate = jnp.where(fused | ~running, gate, state.gate)
    return DetectorState(window, num_fused, gate, hold, ewma), sample_nis, statistic, gate


# Tabulated for the docs and tests: chi-square quantiles quoted in the README.
SPEC_QUANTILES = {
    (15, 0.90): 22.307,
    (15, 0.95): 24.996,
    (15, 0.99): 30.578,
    (15, 0.9999): 44.263,
    (5, 0.95): 11.070,
    (5, 0.99): 15.086,
    (5, 0.9999): 25.745,
}

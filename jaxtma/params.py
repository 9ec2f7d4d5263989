"""Filter parameters: one user-unit schema per filter, from which everything else is derived.

Two kinds of settings:

* **Tunable parameters** are scalar array leaves of a params container (:class:`FilterParams`
  for the UKF and the EKF, :class:`IMMParams` for the IMM), in SI units and radians. They can
  be differentiated and stacked into a filter bank (leaves with a leading axis ``F``).
* **Static configuration** (detector form, gate form, window, minimum on-time) fixes the
  structure of the computation. It lives in the filter value (:mod:`jaxtma.filters`), never in
  a traced leaf; its fields are described by the :class:`jaxtma._checks.Option` rows of each
  filter class's ``config_options`` (the detector's: :data:`jaxtma.detect.CONFIG_OPTIONS`).

Every tunable field is described once, by a :class:`Field` of a :class:`Schema`: its leaf name,
its user-unit key (JSON files, CLI flags, ``--bank`` grids), its default, its allowed range,
its unit and whether the user value is in degrees. :func:`from_user` (validated construction),
:func:`to_user`, :func:`check` (validation of leaves, bank or not, without a round trip through
user units), :func:`make_bank`, the params JSON of :mod:`jaxtma.io` and the command-line flags
of :mod:`jaxtma.cli` are all derived from the schemas.

Defaults and why:

* ``sigma_w`` (white-acceleration std) = 0.04 m/s^2. The paper's scenarios are deterministic,
  so any Q > 0 is a tuning choice; this value, with the default detector (full innovation,
  chi-square 99 % threshold, fudge 10), puts the Monte Carlo medians of the total convergence
  sample near the paper's Tables 3 and 5 (README, "Reproducing the paper").
* ``alpha, beta, kappa`` = 0.5, 2, 0 (scaled unscented transform). ``beta = 2`` is optimal for
  Gaussian priors; ``alpha = 0.5`` keeps the sigma points within about 1.2 standard deviations,
  and ``beta >= alpha^2`` keeps the centred innovation covariance positive semi-definite.
* ``fudge`` = 10 (paper); ``threshold``: the chi-square 99 % quantile of ``window * m`` dof for
  the filter's own detector (30.578 for the full detector, 15.086 bearing-only), so the
  default threshold always follows the filter's configuration; ``gate_temperature`` = 1.0
  (statistic units, used only by the soft and straight-through gates).
* Measurement noise: the paper's 10 m, 0.33 deg, 0.33 deg, stored in radians.
* Lower bounds that are physical rather than zero: assumed measurement noise at least 1 cm and
  0.001 deg, ``alpha`` at least 0.01. Below them the filters' covariances span too many
  decades for floating point and the tracks went NaN (measured over pairs of extreme
  settings, issue 10).
* IMM: the quiet model's ``sigma_w`` = 0.04 m/s^2 and the high-noise model's
  ``sigma_w_high`` = 0.04 sqrt(10) m/s^2 (the UKF's quiet and inflated Q); switching *rates*
  per second, ``rate_up`` (quiet to high) = 0.021305 /s and ``rate_down`` = 0.10653 /s, which
  at ``dt = 1 s`` give the transition matrix ``[[0.98, 0.02], [0.10, 0.90]]`` per sample
  (mean sojourns 50 and 10 samples); initial high-mode probability 0.1.

* Turn model (issue 16; untuned, chosen by hand, not yet searched): the CT-UKF keeps every
  UKF default and adds a white turn acceleration ``sigma_omega`` = 0.1 deg/s^2 (so ``omega``
  drifts by about 0.1 deg/s per second while quiet, and by ``sqrt(fudge)`` times that while a
  manoeuvre is declared) and a prior ``omega_prior_std`` = 1 deg/s at the two-point start (the
  families turn at 2-4 deg/s). The mixed IMM (CV and CT, optionally a high-noise CV) has the
  CV/CV IMM's quiet noise and switching rates between CV and CT, a CT mode with
  ``sigma_omega`` = 0.3 deg/s^2, and ``omega_augment_std`` = 1 deg/s, the variance of the
  ``omega = 0`` a CV mode is augmented with before mixing.

``None`` for a value means "the default", as ``null`` does in a params JSON.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma import detect
from jaxtma._checks import float_dtype, short

__all__ = [
    "DEFAULT_SIGMA_W",
    "Field",
    "Schema",
    "FilterParams",
    "IMMParams",
    "UKF_SCHEMA",
    "IMM_SCHEMA",
    "make_params",
    "from_user",
    "to_user",
    "check",
    "bank_size",
    "member",
    "stack",
    "stack_broadcast",
    "Parametrised",
    "make_bank",
    "check_pairing",
    "two_state_rates",
    "CTParams",
    "MixedIMMParams",
    "CT_SCHEMA",
    "MIXED_IMM_SCHEMA",
]

DEFAULT_SIGMA_W = 0.04

# --------------------------------------------------------------------------------------------
# Containers


class FilterParams(NamedTuple):
    """Tunable parameters of the UKF and the EKF; every field a scalar array leaf.

    Attributes:
        fudge: process-noise multiplier ``f`` while a manoeuvre is declared (paper: 10).
        threshold: chi-square threshold ``c`` on the window statistic.
        sigma_w: white-acceleration standard deviation (m/s^2) of the process noise.
        gate_temperature: ``tau`` of the soft gate (statistic units).
        alpha: unscented-transform spread.
        beta: unscented-transform prior-distribution parameter.
        kappa: unscented-transform secondary scaling.
        sigma_range: assumed range noise std (m).
        sigma_bearing: assumed bearing noise std (rad).
        sigma_elevation: assumed elevation noise std (rad).
        forgetting: ``lambda`` of the exponentially weighted mean of the normalised
            innovations (``statistic="ewma"`` only).
        weight_range, weight_bearing, weight_elevation: per-component weights of the EWMA
            statistic (``statistic="ewma"`` only).
    """

    fudge: jax.Array
    threshold: jax.Array
    sigma_w: jax.Array
    gate_temperature: jax.Array
    alpha: jax.Array
    beta: jax.Array
    kappa: jax.Array
    sigma_range: jax.Array
    sigma_bearing: jax.Array
    sigma_elevation: jax.Array
    forgetting: jax.Array
    weight_range: jax.Array
    weight_bearing: jax.Array
    weight_elevation: jax.Array


class IMMParams(NamedTuple):
    """Tunable parameters of the two-model IMM; every field a scalar array leaf.

    Attributes:
        sigma_w: white-acceleration std of the quiet constant-velocity model (m/s^2).
        sigma_w_high: white-acceleration std of the high-noise model (m/s^2).
        rate_up: switching rate quiet -> high (1/s).
        rate_down: switching rate high -> quiet (1/s). The transition matrix over an interval
            ``dt`` is ``Pi = expm(Lambda dt)`` with ``Lambda = [[-up, up], [down, -down]]``.
        initial_high_probability: probability of the high-noise model at initialisation.
        alpha, beta, kappa: unscented-transform parameters of the model-conditioned UKFs.
        sigma_range, sigma_bearing, sigma_elevation: assumed measurement noise (m, rad, rad).
    """

    sigma_w: jax.Array
    sigma_w_high: jax.Array
    rate_up: jax.Array
    rate_down: jax.Array
    initial_high_probability: jax.Array
    alpha: jax.Array
    beta: jax.Array
    kappa: jax.Array
    sigma_range: jax.Array
    sigma_bearing: jax.Array
    sigma_elevation: jax.Array


class CTParams(NamedTuple):
    """Tunable parameters of the coordinated-turn UKF: :class:`FilterParams` and two more.

    Attributes:
        fudge ... weight_elevation: as in :class:`FilterParams` (same order); ``sigma_w`` is the
            white acceleration of the CT model's Cartesian motion (m/s^2), and the detector's
            inflation multiplies the whole CT process noise, ``omega`` row included.
        sigma_omega: white turn-acceleration std (rad/s^2) of the turn rate ``omega``.
        omega_prior_std: std of ``omega`` at the two-point start (rad/s; its mean is 0).
    """

    fudge: jax.Array
    threshold: jax.Array
    sigma_w: jax.Array
    gate_temperature: jax.Array
    alpha: jax.Array
    beta: jax.Array
    kappa: jax.Array
    sigma_range: jax.Array
    sigma_bearing: jax.Array
    sigma_elevation: jax.Array
    forgetting: jax.Array
    weight_range: jax.Array
    weight_bearing: jax.Array
    weight_elevation: jax.Array
    sigma_omega: jax.Array
    omega_prior_std: jax.Array


class MixedIMMParams(NamedTuple):
    """Tunable parameters of the mixed-dimension IMM (CV, CT and optionally a high-noise CV).

    Modes in order: 0 the quiet CV model (6 states), 1 the CT model (7 states), 2 the
    high-noise CV model (6 states; only with ``modes = 3``, else its fields are unused).

    Attributes:
        sigma_w: white-acceleration std of the quiet CV model (m/s^2).
        sigma_w_ct: white-acceleration std of the CT model's Cartesian motion (m/s^2).
        sigma_omega: white turn-acceleration std of the CT model (rad/s^2).
        sigma_w_high: white-acceleration std of the high-noise CV model (m/s^2).
        rate_cv_ct, rate_ct_cv: switching rates CV -> CT and CT -> CV (1/s).
        rate_cv_high, rate_high_cv, rate_ct_high, rate_high_ct: rates to and from the
            high-noise CV model (1/s). The transition matrix over ``dt`` is
            ``Pi = expm(Lambda dt)``.
        initial_ct_probability: probability of the CT model at initialisation.
        initial_high_probability: probability of the high-noise CV model at initialisation.
        omega_prior_std: std of the CT model's ``omega`` at initialisation (rad/s; mean 0).
        omega_augment_std: std of the ``omega = 0`` with which a CV model's estimate is
            augmented before mixing (rad/s).
        alpha, beta, kappa: unscented-transform parameters.
        sigma_range, sigma_bearing, sigma_elevation: assumed measurement noise (m, rad, rad).
    """

    sigma_w: jax.Array
    sigma_w_ct: jax.Array
    sigma_omega: jax.Array
    sigma_w_high: jax.Array
    rate_cv_ct: jax.Array
    rate_ct_cv: jax.Array
    rate_cv_high: jax.Array
    rate_high_cv: jax.Array
    rate_ct_high: jax.Array
    rate_high_ct: jax.Array
    initial_ct_probability: jax.Array
    initial_high_probability: jax.Array
    omega_prior_std: jax.Array
    omega_augment_std: jax.Array
    alpha: jax.Array
    beta: jax.Array
    kappa: jax.Array
    sigma_range: jax.Array
    sigma_bearing: jax.Array
    sigma_elevation: jax.Array


# --------------------------------------------------------------------------------------------
# Schema


class Field(NamedTuple):
    """One tunable parameter, described in user units.

    Attributes:
        name: leaf name in the params container (internal units: SI, radians).
        key: user-unit key (JSON, CLI flag ``--key-with-dashes``, ``--bank`` grids).
        default: default in user units; ``None`` when the filter derives it (the threshold).
        low, high: allowed range in user units.
        unit: unit of the user value, for messages and help.
        low_open, high_open: whether the bound itself is excluded.
        degrees: the user value is in degrees and the leaf in radians.
        scale: ``"log"`` where the parameter spans decades (search axes, the unconstrained
            transform of tuning), else ``"linear"``.
        search: default search range in user units (the full useful range, for tuning).
        help: one line for ``--help`` and the README.
        process_noise: the field is a process-noise standard deviation (``Q`` scales with its
            square): the tuner's selection tries each finalist with these scaled up
            (:func:`jaxtma.tune.inflate_process_noise`).
    """

    name: str
    key: str
    default: float | None
    low: float
    high: float
    unit: str = ""
    low_open: bool = False
    high_open: bool = False
    degrees: bool = False
    scale: str = "linear"
    search: tuple[float, float] | None = None
    help: str = ""
    process_noise: bool = False

    def allowed(self) -> str:
        """The allowed range as text, e.g. ``[1, 1e+06]`` or ``(0, 1000] m/s^2``."""
        lb = "(" if self.low_open else "["
        hb = ")" if self.high_open else "]"
        return f"{lb}{self.low:g}, {self.high:g}{hb} {self.unit}".rstrip()

    def check(self, value, prefix: str = "") -> float:
        """``value`` (user units) as a float within range, else ``ValueError`` naming the key.

        Args:
            value: a real number (not a bool or a string).
            prefix: prepended to the key in the message (e.g. ``"bank member 3: "``).
        """
        if isinstance(value, (bool, np.bool_)) or not isinstance(
            value, (int, float, np.integer, np.floating)
        ):
            raise ValueError(
                f"{prefix}{self.key} = {short(value)}: must be a number, allowed {self.allowed()}"
            )
        try:
            v = float(value)
        except OverflowError:
            v = math.inf
        low_bad = v <= self.low if self.low_open else v < self.low
        high_bad = v >= self.high if self.high_open else v > self.high
        if not math.isfinite(v) or low_bad or high_bad:
            raise ValueError(
                f"{prefix}{self.key} = {short(value)} is out of range: allowed {self.allowed()}"
            )
        return v

    def to_internal(self, user: float) -> float:
        """The leaf value of user value ``user`` (degrees to radians where ``degrees``).

        Args:
            user: the value in user units.

        Returns:
            The leaf value (radians for an angle).
        """
        return math.radians(user) if self.degrees else user

    def to_user(self, internal: float) -> float:
        """The user value of leaf value ``internal`` (radians to degrees where ``degrees``).

        Args:
            internal: the leaf value.

        Returns:
            The value in user units (degrees for an angle).
        """
        return math.degrees(internal) if self.degrees else internal


class Schema(NamedTuple):
    """The tunable fields of one params container, in leaf order."""

    container: type
    fields: tuple[Field, ...]

    def keys(self) -> tuple[str, ...]:
        """User-unit keys, in leaf order."""
        return tuple(f.key for f in self.fields)

    def field(self, key: str) -> Field:
        """The field with user key (or leaf name) ``key``.

        Args:
            key: a user key (``sigma_bearing_deg``) or a leaf name (``sigma_bearing``).

        Returns:
            The :class:`Field`.

        Raises:
            ValueError: for an unknown key, naming the allowed ones.
        """
        for f in self.fields:
            if key in (f.key, f.name):
                return f
        raise ValueError(f"unknown parameter {short(key)}; allowed: {', '.join(self.keys())}")


def _measurement_fields() -> tuple[Field, ...]:
    return (
        Field("sigma_range", "sigma_range_m", 10.0, 0.01, 1e4, "m", scale="log",
              search=(1.0, 100.0), help="assumed range noise std"),
        Field("sigma_bearing", "sigma_bearing_deg", 0.33, 0.001, 30.0, "deg", degrees=True,
              scale="log", search=(0.03, 3.0), help="assumed bearing noise std"),
        Field("sigma_elevation", "sigma_elevation_deg", 0.33, 0.001, 30.0, "deg", degrees=True,
              scale="log", search=(0.03, 3.0), help="assumed elevation noise std"),
    )  # fmt: skip


def _unscented_fields() -> tuple[Field, ...]:
    return (
        Field("alpha", "alpha", 0.5, 0.01, 10.0, scale="log",
              search=(0.05, 1.0), help="unscented-transform spread"),
        Field("beta", "beta", 2.0, 0.0, 100.0, help="unscented-transform prior parameter"),
        Field("kappa", "kappa", 0.0, -5.0, 100.0, low_open=True,
              help="unscented-transform secondary scaling (n + kappa > 1)"),
    )  # fmt: skip


#: Schema of :class:`FilterParams` (UKF and EKF).
UKF_SCHEMA = Schema(
    FilterParams,
    (
        Field("fudge", "fudge", 10.0, 1.0, 1e9, scale="log", search=(1.0, 1e8),
              help="Q multiplier while a manoeuvre is declared (1e6 and up: in effect a "
              "reset of the velocity covariance)"),
        Field("threshold", "threshold", None, 0.0, 1e6, low_open=True, scale="log",
              search=(5.0, 500.0), help="threshold c on the window statistic "
              "(default: chi-square 99 % quantile of the detector)"),
        Field("sigma_w", "sigma_w", DEFAULT_SIGMA_W, 0.0, 1e3, "m/s^2", low_open=True,
              scale="log", search=(0.005, 0.2), help="white-acceleration std of Q",
              process_noise=True),
        Field("gate_temperature", "gate_temperature", 1.0, 0.0, 1e6, low_open=True,
              scale="log", help="soft-gate temperature tau (statistic units)"),
        *_unscented_fields(),
        *_measurement_fields(),
        Field("forgetting", "forgetting", 0.8, 0.0, 1.0, low_open=True, high_open=True,
              search=(0.3, 0.97), help="EWMA forgetting factor lambda of the normalised "
              "innovations"),
        Field("weight_range", "weight_range", 1.0, 0.0, 1e3, scale="log", search=(0.01, 10.0),
              help="EWMA statistic weight of the range component"),
        Field("weight_bearing", "weight_bearing", 1.0, 0.0, 1e3, scale="log",
              search=(0.01, 10.0), help="EWMA statistic weight of the bearing component"),
        Field("weight_elevation", "weight_elevation", 1.0, 0.0, 1e3, scale="log",
              search=(0.01, 10.0), help="EWMA statistic weight of the elevation component"),
    ),
)  # fmt: skip

#: Rates of the default IMM: ``Pi(1 s) = [[0.98, 0.02], [0.10, 0.90]]`` exactly (see
#: :func:`two_state_rates`).
_IMM_P_UP, _IMM_P_DOWN = 0.02, 0.10


def two_state_rates(p_up: float, p_down: float, dt: float = 1.0) -> tuple[float, float]:
    """Rates ``(up, down)`` per second whose two-state chain has these switch probabilities.

    Inverts ``P_up = up / s (1 - exp(-s dt))`` and ``P_down = down / s (1 - exp(-s dt))``,
    ``s = up + down``.

    Args:
        p_up: probability of switching quiet -> high-noise over ``dt``.
        p_down: probability of switching high-noise -> quiet over ``dt``.
        dt: the interval (s).

    Returns:
        ``(up, down)`` rates (1/s).

    Raises:
        ValueError: unless both probabilities are positive with a sum below 1.
    """
    total = p_up + p_down
    if not (0.0 < p_up and 0.0 < p_down and total < 1.0):
        raise ValueError(f"switch probabilities {p_up}, {p_down}: allowed > 0 with sum < 1")
    s = -math.log1p(-total) / dt
    return p_up / total * s, p_down / total * s


_DEFAULT_UP, _DEFAULT_DOWN = two_state_rates(_IMM_P_UP, _IMM_P_DOWN)

#: Schema of :class:`IMMParams`.
IMM_SCHEMA = Schema(
    IMMParams,
    (
        Field("sigma_w", "sigma_w", DEFAULT_SIGMA_W, 0.0, 1e3, "m/s^2", low_open=True,
              scale="log", search=(0.005, 0.2), help="white-acceleration std, quiet model",
              process_noise=True),
        Field("sigma_w_high", "sigma_w_high", DEFAULT_SIGMA_W * math.sqrt(10.0), 0.0, 1e3,
              "m/s^2", low_open=True, scale="log", search=(0.05, 20.0),
              help="white-acceleration std, high-noise model", process_noise=True),
        Field("rate_up", "rate_up", _DEFAULT_UP, 0.0, 100.0, "1/s", low_open=True,
              scale="log", search=(1e-7, 0.1), help="switching rate quiet -> high"),
        Field("rate_down", "rate_down", _DEFAULT_DOWN, 0.0, 100.0, "1/s", low_open=True,
              scale="log", search=(1e-3, 1.0), help="switching rate high -> quiet"),
        Field("initial_high_probability", "initial_high_probability", 0.1, 0.0, 1.0,
              low_open=True, high_open=True, search=(1e-3, 0.5),
              help="probability of the high-noise model at initialisation"),
        *_unscented_fields(),
        *_measurement_fields(),
    ),
)  # fmt: skip


def _omega_fields() -> tuple[Field, ...]:
    return (
        Field("omega_prior_std", "omega_prior_std_deg_s", 1.0, 0.0, 180.0, "deg/s",
              low_open=True, degrees=True, scale="log", search=(0.1, 10.0),
              help="std of the turn rate at the two-point start (mean 0)"),
    )  # fmt: skip


def _sigma_omega_field(key: str, default: float, help: str) -> Field:
    return Field("sigma_omega", key, default, 0.0, 180.0, "deg/s^2", low_open=True,
                 degrees=True, scale="log", search=(0.001, 3.0), help=help,
                 process_noise=True)  # fmt: skip


#: Schema of :class:`CTParams`: the UKF's fields, in order, then the turn rate's.
CT_SCHEMA = Schema(
    CTParams,
    (
        *UKF_SCHEMA.fields,
        _sigma_omega_field("sigma_omega_deg_s2", 0.1, "white turn-acceleration std of omega"),
        *_omega_fields(),
    ),
)


def _rate_field(name: str, default: float, search: tuple[float, float], what: str) -> Field:
    return Field(name, name, default, 0.0, 100.0, "1/s", low_open=True, scale="log",
                 search=search, help=f"switching rate {what}")  # fmt: skip


#: Schema of :class:`MixedIMMParams`.
MIXED_IMM_SCHEMA = Schema(
    MixedIMMParams,
    (
        Field("sigma_w", "sigma_w", DEFAULT_SIGMA_W, 0.0, 1e3, "m/s^2", low_open=True,
              scale="log", search=(0.005, 0.2), help="white-acceleration std, quiet CV model",
              process_noise=True),
        Field("sigma_w_ct", "sigma_w_ct", DEFAULT_SIGMA_W, 0.0, 1e3, "m/s^2", low_open=True,
              scale="log", search=(0.005, 2.0), help="white-acceleration std, CT model",
              process_noise=True),
        _sigma_omega_field("sigma_omega_ct_deg_s2", 0.3,
                           "white turn-acceleration std of omega, CT model"),
        Field("sigma_w_high", "sigma_w_high", DEFAULT_SIGMA_W * math.sqrt(10.0), 0.0, 1e3,
              "m/s^2", low_open=True, scale="log", search=(0.05, 20.0),
              help="white-acceleration std, high-noise CV model (modes = 3)",
              process_noise=True),
        _rate_field("rate_cv_ct", _DEFAULT_UP, (1e-7, 0.1), "CV -> CT"),
        _rate_field("rate_ct_cv", _DEFAULT_DOWN, (1e-3, 1.0), "CT -> CV"),
        _rate_field("rate_cv_high", 0.01, (1e-7, 0.1), "CV -> high (modes = 3)"),
        _rate_field("rate_high_cv", 0.1, (1e-3, 1.0), "high -> CV (modes = 3)"),
        _rate_field("rate_ct_high", 0.01, (1e-7, 0.1), "CT -> high (modes = 3)"),
        _rate_field("rate_high_ct", 0.01, (1e-3, 1.0), "high -> CT (modes = 3)"),
        Field("initial_ct_probability", "initial_ct_probability", 0.1, 0.0, 1.0,
              low_open=True, high_open=True, search=(1e-3, 0.5),
              help="probability of the CT model at initialisation"),
        Field("initial_high_probability", "initial_high_probability", 0.05, 0.0, 1.0,
              low_open=True, high_open=True, search=(1e-3, 0.5),
              help="probability of the high-noise CV model at initialisation (modes = 3)"),
        *_omega_fields(),
        Field("omega_augment_std", "omega_augment_std_deg_s", 1.0, 0.0, 180.0, "deg/s",
              low_open=True, degrees=True, scale="log", search=(0.1, 10.0),
              help="std of the omega = 0 a CV model is augmented with before mixing"),
        *_unscented_fields(),
        *_measurement_fields(),
    ),
)  # fmt: skip


# --------------------------------------------------------------------------------------------
# Construction and validation


def from_user(
    schema: Schema,
    values: Mapping[str, Any] | None = None,
    *,
    defaults: Mapping[str, float] | None = None,
    dtype=None,
    prefix: str = "",
):
    """Validated params container from user-unit values.

    Args:
        schema: the filter's schema.
        values: ``{key: value}`` in user units; missing keys and ``None`` take the default.
        defaults: user-unit defaults that override the schema's (e.g. the threshold derived
            from a filter's detector); required for fields whose schema default is ``None``.
        dtype: floating leaf dtype (default: the JAX default float).
        prefix: prepended to messages.

    Raises:
        ValueError: naming the key and its allowed range (unknown keys too).
    """
    dt = float_dtype(dtype)
    values = dict(values or {})
    unknown = [k for k in values if k not in schema.keys()]
    if unknown:
        raise ValueError(
            f"{prefix}unknown parameter {short(unknown[0])}; allowed: {', '.join(schema.keys())}"
        )
    defaults = dict(defaults or {})
    leaves = {}
    for f in schema.fields:
        value = values.get(f.key)
        if value is None:
            value = defaults.get(f.key, f.default)
        if value is None:
            raise ValueError(f"{prefix}{f.key}: no value and no default")
        leaves[f.name] = jnp.asarray(f.to_internal(f.check(value, prefix)), dtype=dt)
    return schema.container(**leaves)


def to_user(schema: Schema, params, index: int | None = None) -> dict[str, float]:
    """User-unit dict of one setting.

    Args:
        schema: the filter's schema.
        params: scalar leaves, or ``(F,)`` leaves with ``index`` choosing the member.
        index: the member of ``(F,)`` leaves to convert (``None`` for a setting); scalar
            leaves are taken as they are.

    Returns:
        ``{key: value}`` in user units (degrees for angles), in schema order.
    """
    out = {}
    for f in schema.fields:
        v = np.asarray(getattr(params, f.name), dtype=np.float64)
        if index is not None and v.ndim:
            v = v[index]
        out[f.key] = f.to_user(float(v))
    return out


def check(schema: Schema, params, prefix: str = "") -> int:
    """Validate every value of a setting or a bank (``(F,)`` leaves); returns ``F``.

    Values are checked numerically, vectorised over the members, in user units; nothing is
    rebuilt. The message names the first bad member.

    Args:
        schema: the filter's :class:`Schema`.
        params: its container, scalar or ``(F,)`` leaves.
        prefix: prepended to error messages.

    Returns:
        ``F``, the number of members (1 for scalar leaves).

    Raises:
        ValueError: naming the member, the key and the allowed range.
    """
    if not isinstance(params, schema.container):
        raise ValueError(
            f"{prefix}params must be {schema.container.__name__}, got {type(params).__name__}"
        )
    F = bank_size(params)
    for f in schema.fields:
        v = np.broadcast_to(np.asarray(getattr(params, f.name), dtype=np.float64), (F,))
        v = np.degrees(v) if f.degrees else v
        low_ok = v > f.low if f.low_open else v >= f.low
        high_ok = v < f.high if f.high_open else v <= f.high
        bad = ~(np.isfinite(v) & low_ok & high_ok)
        if bad.any():
            i = int(np.argmax(bad))
            f.check(float(v[i]), f"{prefix}bank member {i}: " if F > 1 else prefix)
    return F


def bank_size(params) -> int:
    """Number of members ``F`` of a bank (1 for scalar leaves).

    Args:
        params: a params container, scalar or ``(F,)`` leaves.

    Returns:
        ``F``.

    Raises:
        ValueError: if leaves are not scalars or ``(F,)`` of one common ``F``.
    """
    sizes = set()
    for name in params._fields:
        shape = np.shape(getattr(params, name))
        if len(shape) > 1:
            raise ValueError(f"bank.{name} has shape {shape}: allowed scalar or (F,)")
        if len(shape) == 1:
            sizes.add(shape[0])
    if len(sizes) > 1:
        raise ValueError(f"bank leaves have different lengths {sorted(sizes)}: need one F")
    size = sizes.pop() if sizes else 1
    if size < 1:
        raise ValueError("bank is empty: need at least one filter setting")
    return size


def stack_broadcast(params, F: int, dtype=None):
    """Bank with every leaf broadcast to ``(F,)`` (and cast to ``dtype`` if given).

    Args:
        params: a params container (scalar or ``(F,)`` leaves).
        F: the bank size.
        dtype: optional leaf dtype.

    Returns:
        The container with ``(F,)`` leaves.
    """
    return jax.tree_util.tree_map(lambda v: jnp.broadcast_to(jnp.asarray(v, dtype), (F,)), params)


def member(bank, index: int):
    """Member ``index`` of a bank, as scalar leaves.

    Args:
        bank: a params container with ``(F,)`` leaves (scalar leaves are kept).
        index: the member, in ``[0, F)``.

    Returns:
        The container with scalar leaves.
    """
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v)[index] if jnp.ndim(v) else v, bank)


def stack(members: Sequence):
    """Bank (``(F,)`` leaves) from settings with scalar leaves.

    Args:
        members: ``F >= 1`` containers of one type with scalar leaves.

    Returns:
        The container with ``(F,)`` leaves, in the given order.
    """
    if not members:
        raise ValueError("bank is empty: need at least one filter setting")
    return jax.tree_util.tree_map(lambda *v: jnp.stack([jnp.asarray(x) for x in v]), *members)


class Parametrised(Protocol):
    """What :func:`make_bank` needs of a filter: its schema and its validated constructor."""

    schema: Schema

    def validate(self) -> Any:
        """Check the filter's static fields; returns the filter."""

    def make_params(self, *, dtype=None, prefix: str = "", **values) -> Any:
        """A validated params container from user-unit keywords (keys of ``schema``).

        Args:
            dtype: floating dtype of the leaves (``None``: the default float).
            prefix: prepended to error messages.
            **values: user-unit values by key; a key left out takes its default.

        Returns:
            The filter's params container (scalar leaves).
        """


def check_pairing(filter, params, *, name: str = "params", hint: str | None = None) -> None:
    """Check that ``filter`` is a filter value and ``params`` is its params container.

    Called first by every public entry point that takes both (``filter.run``, ``make_bank``,
    ``montecarlo.run``, ``io.save_params``), so a mix-up is a message, not an
    ``AttributeError`` deep inside, nor fields read positionally as another filter's.

    Args:
        filter: the filter value (anything with a ``schema``).
        params: the value that must be ``filter.schema.container``.
        name: the argument's name in the message.
        hint: how to build the right value (default ``Filter().make_params(...)``).

    Raises:
        ValueError: naming the argument, the expected type and the type given.
    """
    check_filter(filter)
    container = filter.schema.container
    if not isinstance(params, container):
        owner = type(filter).__name__
        hint = hint or f"{owner}().make_params(...)"
        raise ValueError(
            f"{name} must be {container.__name__} for {owner}() ({hint}), "
            f"got {type(params).__name__}"
        )


def check_filter(filter, name: str = "filter") -> None:
    """``ValueError`` unless ``filter`` is a filter value (it has a parameter ``schema``).

    Args:
        filter: the object to check.
        name: what the message calls it.

    Raises:
        ValueError: naming ``name`` and the type given.
    """
    if not isinstance(getattr(filter, "schema", None), Schema):
        raise ValueError(
            f"{name} must be a filter value (jaxtma.filters.UKF(), EKF(), IMM()), got "
            f"{short(filter)}"
        )


def make_bank(filter: Parametrised, settings=None, *, base=None, dtype=None):
    """Validated filter bank for ``filter``: its params container with ``(F,)`` leaves.

    Args:
        filter: the filter value (its schema and its derived defaults, e.g. the threshold).
        settings: ``None`` (one default member); a grid ``{key: [values...]}`` (Cartesian
            product, last key varying fastest); or a list of dicts ``[{key: value}, ...]``.
            Keys are the filter schema's user-unit keys (degrees for angle noise); ``None``
            for a value means the base's value.
        base: values for the keys a member does not give: a user-unit dict (built with the
            filter's own defaults, as ``filter.make_params``) or a params container with
            scalar leaves (e.g. a tuned setting), whose leaves a member replaces as they are:
            no round trip through user units, so a member that gives nothing is ``base``
            bit for bit.
        dtype: leaf dtype (default: ``base``'s, else the default float).

    Raises:
        ValueError: naming the member and the key, for unknown keys or bad values.
    """
    check_filter(filter)
    schema = filter.schema
    leaves = None
    if base is None:
        base = {}
    elif isinstance(base, schema.container):
        if dtype is None:
            dtype = jnp.asarray(getattr(base, schema.fields[0].name)).dtype
        given: Any = base
        if bank_size(given) != 1 or any(np.ndim(v) for v in given):
            raise ValueError("base must have scalar leaves (one setting), not a bank")
        filter.validate()
        check(schema, base, "base: ")
        dt = float_dtype(dtype)
        leaves = {name: jnp.asarray(v, dt) for name, v in given._asdict().items()}
    elif not isinstance(base, Mapping):
        raise ValueError(
            f"base must be a dict or {schema.container.__name__}, got {type(base).__name__}"
        )
    members = _members(settings)
    out = []
    for i, m in enumerate(members):
        if not isinstance(m, Mapping):
            raise ValueError(f"bank member {i} must be a dict, got {type(m).__name__}")
        prefix = f"bank member {i}: "
        if leaves is None:
            out.append(filter.make_params(dtype=dtype, prefix=prefix, **{**base, **m}))
        else:
            out.append(_replace_leaves(schema, leaves, m, float_dtype(dtype), prefix))
    return stack(out)


def _members(settings) -> list:
    """The member dicts of bank ``settings`` (see :func:`make_bank`)."""
    if settings is None:
        return [{}]
    if isinstance(settings, Mapping):
        grid = {}
        for name, values in settings.items():
            if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
                values = [values]
            grid[name] = list(values)
            if not grid[name]:
                raise ValueError(f"bank field {short(name)} has no values")
        names = list(grid)
        return [
            dict(zip(names, combo, strict=True))
            for combo in itertools.product(*(grid[n] for n in names))
        ]
    if isinstance(settings, (list, tuple)):
        if not settings:
            raise ValueError("bank is empty: need at least one filter setting")
        return list(settings)
    raise ValueError(
        f"bank settings must be a dict (grid) or a list of dicts, got {type(settings).__name__}"
    )


def _replace_leaves(schema: Schema, leaves: dict, values: Mapping, dtype, prefix: str):
    """``leaves`` (internal units) with the user-unit ``values`` given replacing theirs."""
    unknown = [k for k in values if k not in schema.keys()]
    if unknown:
        raise ValueError(
            f"{prefix}unknown parameter {short(unknown[0])}; allowed: {', '.join(schema.keys())}"
        )
    out = dict(leaves)
    for key, value in values.items():
        if value is not None:
            f = schema.field(key)
            out[f.name] = jnp.asarray(f.to_internal(f.check(value, prefix)), dtype=dtype)
    return schema.container(**out)


def make_params(
    *,
    threshold_probability: float = 0.99,
    detector: str | None = None,
    window: int | None = None,
    dtype=None,
    filter=None,
    **values,
) -> FilterParams:
    """Validated :class:`FilterParams` from user units (degrees for angle noise).

    Keyword values are the keys of :data:`UKF_SCHEMA` (``fudge``, ``threshold``, ``sigma_w``,
    ..., ``sigma_bearing_deg``, ...); a key not given, or ``None``, takes the schema's default.
    ``threshold`` defaults to the ``threshold_probability`` chi-square quantile of
    ``window * m`` dof for the detector (m = 3 full, 1 bearing-only): that of ``filter`` (a
    UKF or EKF value, or a :class:`jaxtma.detect.FilterConfig`) if given, else of ``detector``
    and ``window`` (defaults: those of ``FilterConfig``). The threshold is a number in the
    result: params built for one detector and run with another keep it, so build them for the
    filter that runs them (``make_params(filter=f)``, or ``f.make_params(...)``, whose
    threshold follows ``f``).

    Args:
        threshold_probability: chi-square probability of the default threshold.
        detector: ``"full"``, ``"bearing"`` or ``"off"`` (without ``filter``).
        window: the detector's window in samples (without ``filter``).
        dtype: floating dtype of the leaves (``None``: the default float).
        filter: a UKF/EKF value or :class:`jaxtma.detect.FilterConfig` whose detector sets
            the default threshold.
        **values: user-unit values by key of :data:`UKF_SCHEMA`.

    Returns:
        :class:`FilterParams` with scalar leaves.

    Raises:
        ValueError: naming the field and its allowed range (unknown keys too); or if
            ``detector`` or ``window`` is given with a ``filter`` whose own differs.
    """
    if filter is not None:
        if not isinstance(filter, detect.FilterConfig):
            raise ValueError(
                f"filter = {type(filter).__name__}: allowed a UKF or EKF value or a FilterConfig "
                "(the IMM has no threshold: IMM().make_params)"
            )
        for name, given in (("detector", detector), ("window", window)):
            own = getattr(filter, name)
            if given is not None and given != own:
                raise ValueError(
                    f"{name} = {short(given)} contradicts filter.{name} = {own!r}: give one of them"
                )
        detector, window = filter.detector, filter.window
    defaults = detect.FilterConfig()
    config = detect.FilterConfig(
        detector=defaults.detector if detector is None else detector,
        window=defaults.window if window is None else window,
    ).validate()
    derived = {}
    if values.get("threshold") is None:
        try:
            derived["threshold"] = detect.default_threshold(
                config.detector, threshold_probability, config.window
            )
        except ValueError as err:
            raise ValueError(f"threshold_{err}") from None
    return from_user(UKF_SCHEMA, values, defaults=derived, dtype=dtype)

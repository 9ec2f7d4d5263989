"""Filter parameters (traced, tunable) and filter configuration (static).

:class:`FilterParams` holds every value one may want to differentiate or put in a filter bank
as an array leaf. :class:`FilterConfig` holds the choices that change the computation's
structure or shapes (detector form, gate form, window size); it is hashable and passed as a
static argument.

Defaults and why:

* ``sigma_w`` (white-acceleration std) = 0.04 m/s^2. The paper's scenarios are deterministic, so
  any Q > 0 is a tuning choice; this value, with the default detector (full innovation,
  chi-square 99 % threshold, fudge 10), puts the Monte Carlo medians of the total convergence
  sample near the paper's Tables 3 and 5 (README, "Reproducing the paper").
* ``alpha, beta, kappa`` = 0.5, 2, 0 (scaled unscented transform). ``beta = 2`` is optimal for
  Gaussian priors; ``alpha = 0.5`` keeps the sigma points within about 1.2 standard deviations,
  and ``beta >= alpha^2`` keeps the centred innovation covariance positive semi-definite.
* ``fudge`` = 10 (paper), ``threshold`` = 30.578 (chi-square 99 % of 15 dof, full detector),
  ``gate_temperature`` = 1.0 (used only by the soft and straight-through gates).
* Measurement noise: the paper's 10 m, 0.33 deg, 0.33 deg, stored in radians.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtma import detect

__all__ = ["FilterParams", "FilterConfig", "make_params", "DEFAULT_SIGMA_W"]

DEFAULT_SIGMA_W = 0.04


class FilterParams(NamedTuple):
    """Tunable filter parameters; every field a scalar array leaf.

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


class FilterConfig(NamedTuple):
    """Static filter choices (hashable; pass as a static argument).

    Attributes:
        detector: ``"full"`` (3-component NIS, default), ``"bearing"`` (paper eq. 20) or
            ``"off"`` (no inflation; NIS still reported).
        gate: ``"hard"`` (paper), ``"soft"`` (sigmoid) or ``"straight_through"``.
        window: sliding-window length in fused samples (paper: 5).
        min_on: minimum number of samples the hard gate stays open once opened (0 = paper).
    """

    detector: str = "full"
    gate: str = "hard"
    window: int = 5
    min_on: int = 0

    def validate(self) -> FilterConfig:
        if self.detector not in detect.DETECTORS:
            raise ValueError(f"detector = {self.detector!r}: allowed {detect.DETECTORS}")
        if self.gate not in detect.GATES:
            raise ValueError(f"gate = {self.gate!r}: allowed {detect.GATES}")
        if not (isinstance(self.window, int) and 1 <= self.window <= 1000):
            raise ValueError(f"window = {self.window!r} is out of range: allowed integer [1, 1000]")
        if not (isinstance(self.min_on, int) and 0 <= self.min_on <= 10000):
            raise ValueError(
                f"min_on = {self.min_on!r} is out of range: allowed integer [0, 10000]"
            )
        return self


def _positive(name, value, high=math.inf, unit=""):
    v = float(value)
    if not (math.isfinite(v) and 0.0 < v <= high):
        raise ValueError(f"{name} = {value!r} is out of range: allowed (0, {high}] {unit}".rstrip())
    return v


def make_params(
    *,
    fudge: float = 10.0,
    threshold: float | None = None,
    threshold_probability: float = 0.99,
    detector: str = "full",
    window: int = 5,
    sigma_w: float = DEFAULT_SIGMA_W,
    gate_temperature: float = 1.0,
    alpha: float = 0.5,
    beta: float = 2.0,
    kappa: float = 0.0,
    sigma_range_m: float = 10.0,
    sigma_bearing_deg: float = 0.33,
    sigma_elevation_deg: float = 0.33,
    dtype=None,
) -> FilterParams:
    """Validated :class:`FilterParams` from user units (degrees for angle noise).

    ``threshold`` defaults to the ``threshold_probability`` chi-square quantile of
    ``window * m`` dof for ``detector`` (m = 3 full, 1 bearing-only).

    Raises:
        ValueError: naming the field and its allowed range.
    """
    if float(fudge) < 1.0 or not math.isfinite(float(fudge)) or float(fudge) > 1e6:
        raise ValueError(f"fudge = {fudge!r} is out of range: allowed [1, 1e6]")
    if threshold is None:
        threshold = detect.default_threshold(detector, threshold_probability, window)
    _positive("threshold", threshold, 1e6)
    _positive("sigma_w", sigma_w, 1e3, "m/s^2")
    _positive("gate_temperature", gate_temperature, 1e6)
    _positive("alpha", alpha, 10.0)
    if not (math.isfinite(float(beta)) and 0.0 <= float(beta) <= 100.0):
        raise ValueError(f"beta = {beta!r} is out of range: allowed [0, 100]")
    if not (math.isfinite(float(kappa)) and -5.0 < float(kappa) <= 100.0):
        raise ValueError(f"kappa = {kappa!r} is out of range: allowed (-5, 100] (n + kappa > 1)")
    _positive("sigma_range_m", sigma_range_m, 1e4, "m")
    _positive("sigma_bearing_deg", sigma_bearing_deg, 30.0, "deg")
    _positive("sigma_elevation_deg", sigma_elevation_deg, 30.0, "deg")
    dtype = dtype or jnp.result_type(float)

    def f(v):
        return jnp.asarray(v, dtype=dtype)

    return FilterParams(
        fudge=f(fudge),
        threshold=f(threshold),
        sigma_w=f(sigma_w),
        gate_temperature=f(gate_temperature),
        alpha=f(alpha),
        beta=f(beta),
        kappa=f(kappa),
        sigma_range=f(sigma_range_m),
        sigma_bearing=f(math.radians(sigma_bearing_deg)),
        sigma_elevation=f(math.radians(sigma_elevation_deg)),
    )

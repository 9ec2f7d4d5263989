"""Manoeuvre detection by normalised squared innovations over a sliding window (section 2.1).

Glossary: ``nu`` the wrapped innovation ``z - y_hat``; ``S`` (``Pyy``) its covariance;
``eps = nu^T S^-1 nu`` the NIS of one sample; ``W`` the window (5, static); ``c`` the threshold;
``f`` the fudge factor; ``g`` the gate in [0, 1].

Definitions (``shared/spec.md``):

* Full detector (default): ``eps = nu^T S^-1 nu`` (3 dof). Bearing-only (paper eq. 20):
  ``eps_B = nu_B^2 / S[B, B]`` (1 dof) - the bearing variance of ``S``, not an element of its
  inverse.
* Statistic at sample k: the sum of ``eps`` over the last ``W`` fused samples. Under no
  manoeuvre it is chi-square with ``W * m`` dof. Until ``W`` fused samples exist the gate is off.
* The statistic after the update at sample k decides the process noise of the prediction from
  k to k+1: ``Q(k) = Q * (1 + (f - 1) g)``.
* Hard gate ``g = [stat > c]``; soft gate ``g = sigmoid((stat - c) / tau)`` (tends to the hard
  one as tau -> 0); straight-through: hard forward, soft gradient.
* Optional minimum on-time (``min_on`` samples, static, default 0 = the paper's behaviour):
  once the hard gate opens it stays open for at least that many samples.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "DETECTORS",
    "GATES",
    "chi2_quantile",
    "default_threshold",
    "detector_dof",
    "nis",
    "push_window",
    "gate_value",
    "process_noise_multiplier",
]

DETECTORS = ("full", "bearing", "off")
GATES = ("hard", "soft", "straight_through")


def _chi2_cdf(x: float, dof: int) -> float:
    """Chi-square CDF via the regularised lower incomplete gamma function (series/CF)."""
    a, x2 = 0.5 * dof, 0.5 * x
    if x2 <= 0:
        return 0.0
    from math import exp, lgamma, log

    if x2 < a + 1.0:
        term = total = 1.0 / a
        n = a
        for _ in range(10000):
            n += 1.0
            term *= x2 / n
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return total * exp(-x2 + a * log(x2) - lgamma(a))
    # Lentz continued fraction for the upper tail.
    tiny = 1e-300
    b = x2 + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 10000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return 1.0 - exp(-x2 + a * log(x2) - lgamma(a)) * h


def chi2_quantile(probability: float, dof: int) -> float:
    """Quantile of the chi-square distribution (pure Python, computed before tracing).

    Args:
        probability: in (0, 1), e.g. 0.99.
        dof: degrees of freedom (positive integer).

    Returns:
        ``x`` with ``P(chi2_dof <= x) = probability`` (to about 1e-12 relative).
    """
    if not 0.0 < float(probability) < 1.0:
        raise ValueError(f"probability = {probability!r} is out of range: allowed (0, 1)")
    if int(dof) < 1:
        raise ValueError(f"dof = {dof!r} is out of range: allowed >= 1")
    lo, hi = 0.0, max(10.0, 10.0 * dof)
    while _chi2_cdf(hi, dof) < probability:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _chi2_cdf(mid, dof) < probability:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-13 * hi:
            break
    return 0.5 * (lo + hi)


def detector_dof(detector: str) -> int:
    """Degrees of freedom of one sample's NIS for a detector."""
    if detector not in DETECTORS:
        raise ValueError(f"detector = {detector!r}: allowed {DETECTORS}")
    return 1 if detector == "bearing" else 3


def default_threshold(detector: str = "full", probability: float = 0.99, window: int = 5):
    """Threshold ``c``: the chi-square quantile of ``window * m`` dof (30.578 full, 99 %)."""
    return chi2_quantile(probability, window * detector_dof(detector))


def nis(innovation, innovation_cov, detector: str):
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
    """Shift ``value`` into the NIS ring ``window`` ``(W,)`` if ``fused``; else unchanged."""
    shifted = jnp.concatenate([window[1:], value[None]])
    return jnp.where(fused, shifted, window)


def gate_value(statistic, full, threshold, temperature, gate: str):
    """Gate ``g`` in [0, 1] from the window statistic.

    Args:
        statistic: scalar window statistic.
        full: bool, whether ``W`` fused samples exist.
        threshold: scalar ``c``.
        temperature: scalar ``tau`` of the soft gate.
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


def process_noise_multiplier(gate, fudge):
    """``1 + (f - 1) g``: Q is multiplied by the fudge factor while the gate is on."""
    return 1.0 + (fudge - 1.0) * gate


# Tabulated for the docs and tests: the spec's quantiles.
SPEC_QUANTILES = {
    (15, 0.90): 22.307,
    (15, 0.95): 24.996,
    (15, 0.99): 30.578,
    (15, 0.9999): 44.263,
    (5, 0.95): 11.070,
    (5, 0.99): 15.086,
    (5, 0.9999): 25.745,
}

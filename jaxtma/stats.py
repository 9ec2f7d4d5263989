"""Statistics of Monte Carlo results: censored percentiles, bank summaries, paired comparisons.

Kept apart from the engine (:mod:`jaxtma.montecarlo`), which only produces per-trajectory
summaries. Censoring: a run that has not converged by its last sample is right-censored; it
counts as ``+inf`` in percentiles, and a percentile that falls among censored runs is unknown
(``None``, JSON ``null``), never a number.
"""

from __future__ import annotations

import math

import numpy as np

from jaxtma import params as params_lib
from jaxtma import summary

__all__ = [
    "QUANTITIES",
    "censored_percentile",
    "summarise_bank",
    "compare_summaries",
    "gap_closed",
    "MIN_GAP",
]

#: Smallest default-to-bound gap, relative to the default's mean delay, for which
#: :func:`gap_closed` is defined: below it the bound is no better than the default, and the
#: ratio would only divide noise by noise (scenario 1: both converge at the same sample).
MIN_GAP = 0.05

#: Quantities of ``TrajectorySummary.convergence_sample`` (last axis), in order.
QUANTITIES = ("course", "speed", "elevation", "total")


def censored_percentile(samples, converged, q):
    """Percentile ``q`` (0..100) of right-censored samples; ``None`` where it is censored.

    Censored runs (``converged`` False) count as ``+inf``. The percentile interpolates
    linearly between order statistics (numpy's default); if an order statistic it uses is
    censored, the percentile is unknown and ``None`` is returned. ``None`` for no samples.

    Args:
        samples: ``(n,)`` values (those of censored runs are ignored).
        converged: ``(n,)`` bool.
        q: percentile in [0, 100].

    Returns:
        float or ``None``.
    """
    if not 0.0 <= float(q) <= 100.0:
        raise ValueError(f"q = {q!r} is out of range: allowed [0, 100]")
    samples = np.asarray(samples, dtype=float).reshape(-1)
    converged = np.asarray(converged, dtype=bool).reshape(-1)
    if samples.shape != converged.shape:
        raise ValueError(f"samples {samples.shape} and converged {converged.shape} differ")
    n = samples.size
    if n == 0:
        return None
    values = np.sort(np.where(converged, samples, np.inf))
    pos = float(q) / 100.0 * (n - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, n - 1)
    frac = pos - lo
    if not np.isfinite(values[lo]) or (frac > 0 and not np.isfinite(values[hi])):
        return None
    if frac == 0:
        return float(values[lo])
    return float(values[lo] + frac * (values[hi] - values[lo]))


def _percentiles(samples, converged, prefix):
    return {
        f"{prefix}_{name}": censored_percentile(samples, converged, q)
        for name, q in (("p10", 10), ("median", 50), ("p90", 90))
    }


def _mean(x):
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if x.size else None


def summarise_bank(result) -> list[dict]:
    """Statistics per bank member (JSON-ready: floats, ints, ``None``).

    Args:
        result: a :class:`jaxtma.montecarlo.BankResult`.

    Per member: ``params`` (user units) and, for each quantity ``q`` of :data:`QUANTITIES`,
    ``q`` -> ``{sample_p10, sample_median, sample_p90, delay_p10, delay_median, delay_p90,
    fraction_converged, soft_mean}`` (censored runs as +inf: a percentile among them is
    ``None``; delay = sample - k0); ``position_rmse_mean`` (m), ``velocity_rmse_mean`` (m/s),
    ``mean_nis`` (means over trajectories of the per-trajectory values, non-finite values
    left out), ``gate_fraction``; ``maneuvering_runs``, ``fraction_detected`` (among
    manoeuvring runs, ``None`` if none), ``detection_delay_median``/``_p90`` (among detected
    runs); ``false_alarm_rate`` (pooled: sum of alarms / sum of counted samples);
    ``repairs`` (total), ``runs_with_repairs``; ``nonfinite`` (total count), ``runs_nonfinite``.
    """
    s = result.summary
    man = np.asarray(result.maneuvering, bool)
    out = []
    F = params_lib.bank_size(result.bank)
    for f in range(F):
        entry: dict = {"params": params_lib.to_user(result.filter.schema, result.bank, f)}
        samples = np.asarray(s.convergence_sample[f])
        conv = np.asarray(s.converged[f])
        k0 = np.asarray(s.k0[f])
        soft = np.asarray(s.soft_convergence[f])
        for qi, name in enumerate(QUANTITIES):
            d = {"fraction_converged": float(np.mean(conv[:, qi]))}
            d.update(_percentiles(samples[:, qi], conv[:, qi], "sample"))
            d.update(_percentiles(samples[:, qi] - k0, conv[:, qi], "delay"))
            d["soft_mean"] = _mean(soft[:, qi])
            entry[name] = d
        detected = np.asarray(s.detected[f]) & man
        delays = np.asarray(s.detection_delay[f])[detected]
        fa = int(np.sum(s.false_alarms[f]))
        fa_n = int(np.sum(s.false_alarm_samples[f]))
        entry.update(
            position_rmse_mean=_mean(s.position_rmse[f]),
            velocity_rmse_mean=_mean(s.velocity_rmse[f]),
            mean_nis=_mean(s.mean_nis[f]),
            gate_fraction=_mean(s.gate_fraction[f]),
            maneuvering_runs=int(man.sum()),
            fraction_detected=float(detected.sum() / man.sum()) if man.any() else None,
            detection_delay_median=float(np.median(delays)) if delays.size else None,
            detection_delay_p90=float(np.percentile(delays, 90)) if delays.size else None,
            false_alarms=fa,
            false_alarm_samples=fa_n,
            false_alarm_rate=fa / fa_n if fa_n else None,
            repairs=int(np.sum(s.repairs[f])),
            runs_with_repairs=int(np.sum(np.asarray(s.repairs[f]) > 0)),
            nonfinite=int(np.sum(s.nonfinite[f])),
            runs_nonfinite=int(np.sum(np.asarray(s.nonfinite[f]) > 0)),
        )
        out.append(entry)
    return out


_DISCRETE = (
    "convergence_sample",
    "converged",
    "k0",
    "detection_delay",
    "detected",
    "false_alarms",
    "false_alarm_samples",
    "repairs",
    "nonfinite",
)
_GATE_FIELDS = ("detection_delay", "detected", "false_alarms")


def compare_summaries(a: summary.TrajectorySummary, b: summary.TrajectorySummary) -> dict:
    """Compare two summaries of the same trajectories (leaves ``(..., N, ...)``).

    A trajectory (per member) has a *gate-decision difference* if its ``gate_fraction`` or
    any gate-driven count (detection delay, detected, false alarms) differs; its float
    fields can then legitimately differ by much more than rounding, so the relative
    difference is taken over the other trajectories only.

    Returns:
        dict: ``gate_differences`` (count of member-trajectory pairs), ``discrete_differences``
        (pairs with any integer/bool field different, gate differences excluded),
        ``max_rel_diff`` (largest ``|a - b| / max(|a|, |b|, tiny)`` of float fields over
        pairs without a gate difference), ``pairs``.
    """
    ga, gb = np.asarray(a.gate_fraction), np.asarray(b.gate_fraction)
    gate = ga != gb
    for field in _GATE_FIELDS:
        gate = gate | (np.asarray(getattr(a, field)) != np.asarray(getattr(b, field)))
    discrete = np.zeros_like(gate)
    max_rel = 0.0
    for field in summary.TrajectorySummary._fields:
        x, y = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
        extra = x.ndim - gate.ndim
        g = gate.reshape(gate.shape + (1,) * extra)
        if field in _DISCRETE:
            diff = x != y
            discrete = discrete | np.any(diff & ~g, axis=tuple(range(gate.ndim, x.ndim)))
            continue
        x, y = x.astype(float), y.astype(float)
        both_nan = np.isnan(x) & np.isnan(y)
        scale = np.maximum(np.maximum(np.abs(x), np.abs(y)), 1e-300)
        rel = np.where(both_nan | g, 0.0, np.abs(x - y) / scale)
        rel = np.where(np.isnan(rel), np.inf, rel)
        if rel.size:
            max_rel = max(max_rel, float(np.max(rel)))
    return {
        "gate_differences": int(np.sum(gate)),
        "discrete_differences": int(np.sum(discrete)),
        "max_rel_diff": max_rel,
        "pairs": int(gate.size),
    }


def gap_closed(default: float, bound: float, value: float, min_gap: float = MIN_GAP):
    """Fraction of the gap from ``default`` to ``bound`` (mean delays) that ``value`` closes.

    ``(default - value) / (default - bound)``: 0 at the default, 1 at the bound, negative when
    worse than the default. ``None`` when the bound is less than ``min_gap`` (relative) better
    than the default: there is then no gap to close.
    """
    if any(v is None or not math.isfinite(v) for v in (default, bound, value)):
        return None
    if default - bound <= min_gap * abs(default):
        return None
    return (default - value) / (default - bound)

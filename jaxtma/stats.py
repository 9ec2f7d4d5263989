"""Statistics of Monte Carlo results: censored percentiles, per-member metrics, paired comparisons.

Kept apart from the engine (:mod:`jaxtma.montecarlo`), which only produces per-trajectory
summaries. Censoring: a run that has not converged by its last sample is right-censored; it
counts as ``+inf`` in percentiles, and a percentile that falls among censored runs is unknown
(``None``, JSON ``null``), never a number.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import numpy as np

from jaxtma import params as params_lib
from jaxtma import summary

__all__ = [
    "QUANTITIES",
    "censored_percentile",
    "Convergence",
    "Delays",
    "MemberMetrics",
    "CONSISTENCY_FIELDS",
    "summary_metrics",
    "member_metrics",
    "bank_metrics",
    "as_dict",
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


class Convergence(NamedTuple):
    """Convergence of one quantity over a member's runs.

    Censored runs (never converged) count as ``+inf`` in percentiles, so a percentile that falls
    among them is ``None``; in means they count at their bound, ``T + 1``.

    Attributes:
        fraction_converged: share of runs converged by their last sample.
        sample_p10, sample_median, sample_p90: censored percentiles of the convergence sample.
        sample_mean: mean convergence sample (a lower bound where runs are censored).
        delay_p10, delay_median, delay_p90: the same of the delay (sample - ``k0``).
        delay_mean: mean delay.
        soft_mean: mean soft convergence sample (non-finite values left out).
    """

    fraction_converged: float | None = None
    sample_p10: float | None = None
    sample_median: float | None = None
    sample_p90: float | None = None
    sample_mean: float | None = None
    delay_p10: float | None = None
    delay_median: float | None = None
    delay_p90: float | None = None
    delay_mean: float | None = None
    soft_mean: float | None = None


class Delays(NamedTuple):
    """Total-convergence delay (samples after ``k0``) over a subset of a member's runs.

    Attributes:
        n: runs in the subset.
        mean: mean delay, censored runs at their bound (a lower bound); ``None`` if ``n == 0``.
        mean_se: its standard error ``std / sqrt(n)``; ``None`` if ``n < 2``.
        median, p90: censored percentiles (``None`` where they fall among censored runs).
        p90_at_bound: numpy's 90th percentile with censored runs at their bound (always a number
            where ``n > 0``: what a constraint can compare).
        fraction_converged: share converged; ``None`` if ``n == 0``.
    """

    n: int = 0
    mean: float | None = None
    mean_se: float | None = None
    median: float | None = None
    p90: float | None = None
    p90_at_bound: float | None = None
    fraction_converged: float | None = None


class MemberMetrics(NamedTuple):
    """Hard metrics of one filter setting over its runs.

    This is the one set that the Monte Carlo summary, the tuning objective, the study's
    evaluation and the comparison all read.

    Every field defaults to ``None`` (unknown; the groups to groups of unknowns), so a field
    added here is optional for every consumer until it reads it. Empty counts give ``None``,
    never ``0``: a false-alarm rate without counted samples, a detected fraction without
    manoeuvring runs, a delay statistic of an empty subset.

    Attributes:
        course, speed, elevation, total: :class:`Convergence` per quantity of :data:`QUANTITIES`.
        delays, straight, maneuvering: :class:`Delays` of the total delay over all runs, the
            straight runs and the manoeuvring ones.
        position_rmse_mean, velocity_rmse_mean, mean_nis, gate_fraction: means over runs of
            the per-trajectory values (m, m/s; non-finite values left out).
        maneuvering_runs: runs whose target manoeuvres.
        fraction_detected: detected among the manoeuvring runs.
        detection_delay_median, detection_delay_p90: among the detected runs.
        false_alarms, false_alarm_samples: totals (alarms on straight-motion samples, samples
            counted).
        false_alarm_rate: pooled, ``false_alarms / false_alarm_samples``.
        repairs, runs_with_repairs: covariance repairs (total, runs with any).
        nonfinite, runs_nonfinite: non-finite values (total, runs with any).
        anees_straight, anees_maneuvering: pooled ANEES of the straight and the manoeuvring
            runs, ``sum(nees_sum) / sum(nees_count)`` (6 for a consistent filter; ``None``
            without counted samples).
        nees_outlier_fraction: pooled over all runs, counted samples whose NEES exceeds
            :data:`jaxtma.summary.NEES_OUTLIER` (chi-square(6) 99.5 %: 0.005 for a consistent
            filter), ``sum(nees_outliers) / sum(nees_count)``.
        nees_outlier_fraction_straight, nees_outlier_fraction_maneuvering: the same over the
            straight and the manoeuvring runs.
        nees_peak_p99: 99th percentile (numpy's linear rule) over the manoeuvring runs of the
            per-run ``nees_peak`` (the largest NEES during and after the turn); ``None``
            without manoeuvring runs.
    """

    course: Convergence = Convergence()
    speed: Convergence = Convergence()
    elevation: Convergence = Convergence()
    total: Convergence = Convergence()
    delays: Delays = Delays()
    straight: Delays = Delays()
    maneuvering: Delays = Delays()
    position_rmse_mean: float | None = None
    velocity_rmse_mean: float | None = None
    mean_nis: float | None = None
    gate_fraction: float | None = None
    maneuvering_runs: int | None = None
    fraction_detected: float | None = None
    detection_delay_median: float | None = None
    detection_delay_p90: float | None = None
    false_alarms: int | None = None
    false_alarm_samples: int | None = None
    false_alarm_rate: float | None = None
    repairs: int | None = None
    runs_with_repairs: int | None = None
    nonfinite: int | None = None
    runs_nonfinite: int | None = None
    anees_straight: float | None = None
    anees_maneuvering: float | None = None
    nees_outlier_fraction: float | None = None
    nees_outlier_fraction_straight: float | None = None
    nees_outlier_fraction_maneuvering: float | None = None
    nees_peak_p99: float | None = None


#: The consistency fields of :class:`MemberMetrics`, in order (tables and JSON rows).
CONSISTENCY_FIELDS = (
    "anees_straight",
    "anees_maneuvering",
    "nees_outlier_fraction",
    "nees_outlier_fraction_straight",
    "nees_outlier_fraction_maneuvering",
    "nees_peak_p99",
)


def _mean(x):
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if x.size else None


def _ratio(num, den):
    """``sum(num) / sum(den)`` as a float; ``None`` when ``sum(den) == 0``."""
    n = float(np.sum(np.asarray(num, dtype=float)))
    d = float(np.sum(np.asarray(den, dtype=float)))
    return n / d if d > 0 else None


def _consistency(s, man) -> dict[str, Any]:
    """The consistency fields of :class:`MemberMetrics` from a numpy summary."""
    peaks = np.asarray(s.nees_peak, dtype=float)[man]
    peaks = peaks[np.isfinite(peaks)]
    return dict(
        anees_straight=_ratio(s.nees_sum[~man], s.nees_count[~man]),
        anees_maneuvering=_ratio(s.nees_sum[man], s.nees_count[man]),
        nees_outlier_fraction=_ratio(s.nees_outliers, s.nees_count),
        nees_outlier_fraction_straight=_ratio(s.nees_outliers[~man], s.nees_count[~man]),
        nees_outlier_fraction_maneuvering=_ratio(s.nees_outliers[man], s.nees_count[man]),
        nees_peak_p99=float(np.percentile(peaks, 99)) if peaks.size else None,
    )


def _convergence(samples, converged, k0, soft) -> Convergence:
    delay = samples - k0
    pct = {
        f"{prefix}_{name}": censored_percentile(values, converged, q)
        for prefix, values in (("sample", samples), ("delay", delay))
        for name, q in (("p10", 10), ("median", 50), ("p90", 90))
    }
    return Convergence(
        fraction_converged=float(np.mean(converged)),
        sample_mean=float(np.mean(samples.astype(float))),
        delay_mean=float(np.mean(delay.astype(float))),
        soft_mean=_mean(soft),
        **pct,
    )


def _delays(delay, converged) -> Delays:
    n = delay.size
    if n == 0:
        return Delays(n=0)
    return Delays(
        n=int(n),
        mean=float(delay.mean()),
        mean_se=float(delay.std(ddof=1) / math.sqrt(n)) if n > 1 else None,
        median=censored_percentile(delay, converged, 50.0),
        p90=censored_percentile(delay, converged, 90.0),
        p90_at_bound=float(np.percentile(delay, 90)),
        fraction_converged=float(converged.mean()),
    )


def summary_metrics(s: summary.TrajectorySummary, maneuvering) -> MemberMetrics:
    """:class:`MemberMetrics` of one setting's runs.

    Args:
        s: :class:`jaxtma.summary.TrajectorySummary` with leaves ``(N, ...)`` (numpy or JAX).
        maneuvering: ``(N,)`` bool, the run's target manoeuvres.

    Returns:
        :class:`MemberMetrics` (Python floats, ints and ``None``).
    """
    s = jax.tree_util.tree_map(np.asarray, s)
    man = np.asarray(maneuvering, bool)
    quantities: dict[str, Any] = {
        name: _convergence(
            s.convergence_sample[:, qi], s.converged[:, qi], s.k0, s.soft_convergence[:, qi]
        )
        for qi, name in enumerate(QUANTITIES)
    }
    delay = (s.convergence_sample[:, 3] - s.k0).astype(float)
    conv = s.converged[:, 3].astype(bool)
    detected = s.detected.astype(bool) & man
    delays = s.detection_delay[detected]
    fa = int(np.sum(s.false_alarms))
    fa_n = int(np.sum(s.false_alarm_samples))
    return MemberMetrics(
        **quantities,
        delays=_delays(delay, conv),
        straight=_delays(delay[~man], conv[~man]),
        maneuvering=_delays(delay[man], conv[man]),
        position_rmse_mean=_mean(s.position_rmse),
        velocity_rmse_mean=_mean(s.velocity_rmse),
        mean_nis=_mean(s.mean_nis),
        gate_fraction=_mean(s.gate_fraction),
        maneuvering_runs=int(man.sum()),
        fraction_detected=float(detected.sum() / man.sum()) if man.any() else None,
        detection_delay_median=float(np.median(delays)) if delays.size else None,
        detection_delay_p90=float(np.percentile(delays, 90)) if delays.size else None,
        false_alarms=fa,
        false_alarm_samples=fa_n,
        false_alarm_rate=fa / fa_n if fa_n else None,
        repairs=int(np.sum(s.repairs)),
        runs_with_repairs=int(np.sum(s.repairs > 0)),
        nonfinite=int(np.sum(s.nonfinite)),
        runs_nonfinite=int(np.sum(s.nonfinite > 0)),
        **_consistency(s, man),
    )


def member_metrics(result, member: int) -> MemberMetrics:
    """:class:`MemberMetrics` of one member of a :class:`jaxtma.montecarlo.BankResult`.

    Args:
        result: a :class:`jaxtma.montecarlo.BankResult`.
        member: index of the bank member.

    Returns:
        :func:`summary_metrics` of that member's runs.
    """
    one = jax.tree_util.tree_map(lambda v: np.asarray(v)[member], result.summary)
    return summary_metrics(one, result.maneuvering)


def bank_metrics(result) -> list[MemberMetrics]:
    """:func:`member_metrics` of every member of a :class:`jaxtma.montecarlo.BankResult`.

    Args:
        result: the :class:`jaxtma.montecarlo.BankResult` (summaries with leaves ``(F, N, ...)``).

    Returns:
        One :class:`MemberMetrics` per member, in bank order.
    """
    return [member_metrics(result, f) for f in range(params_lib.bank_size(result.bank))]


def as_dict(value):
    """A NamedTuple (nested ones too) as plain dicts, JSON-ready where its leaves are.

    Args:
        value: a NamedTuple, list, tuple, dict or leaf.

    Returns:
        The same structure with every NamedTuple replaced by a dict of its fields.
    """
    if isinstance(value, tuple) and hasattr(value, "_asdict"):
        return {k: as_dict(v) for k, v in value._asdict().items()}
    return value


def summarise_bank(result) -> list[dict]:
    """Statistics per bank member, JSON-ready (floats, ints, ``None``).

    This is what ``jaxtma mc`` prints and writes.

    Args:
        result: a :class:`jaxtma.montecarlo.BankResult`.

    Returns:
        Per member, ``params`` (user units) and the fields of its :class:`MemberMetrics`
        (:func:`member_metrics`), nested NamedTuples as dicts.
    """
    return [
        {"params": params_lib.to_user(result.filter.schema, result.bank, f), **as_dict(m)}
        for f, m in enumerate(bank_metrics(result))
    ]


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

    Args:
        a: :class:`jaxtma.summary.TrajectorySummary` of one path (e.g. the fast kernel).
        b: :class:`jaxtma.summary.TrajectorySummary` of the other, same shapes.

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
    worse than the default.

    Args:
        default: the default setting's mean convergence (sample or delay).
        bound: the clairvoyant bound's mean.
        value: the row's mean.
        min_gap: smallest relative improvement of the bound over the default that counts as
            a gap.

    Returns:
        The fraction, or ``None`` when the bound is less than ``min_gap`` (relative) better
        than the default: there is then no gap to close.
    """
    if any(v is None or not math.isfinite(v) for v in (default, bound, value)):
        return None
    if default - bound <= min_gap * abs(default):
        return None
    return (default - value) / (default - bound)

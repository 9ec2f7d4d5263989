"""Filter consistency over Monte Carlo runs: NEES, NIS, ANEES/ANIS with chi-square bands.

Definitions (Bar-Shalom, Li & Kirubarajan, ch. 5.4):

* NEES of one run at one sample: ``e^T P^-1 e``, ``e = x_hat - x`` (6 dof for a consistent
  filter); NIS: ``nu^T S^-1 nu`` of the full innovation (3 dof), whatever detector the filter
  used (``StepInfo.nis`` is the detector's statistic, 1 dof for the bearing-only one).
* Averages over runs per sample, ANEES and ANIS. For ``N`` runs, ``N * mean`` is chi-square with
  ``N * n`` dof, so the two-sided 95 % band of the average is
  ``[chi2_{0.025}(N n) / N, chi2_{0.975}(N n) / N]``. Runs are counted per sample (only
  initialised samples for NEES, only fused samples for NIS), so the band may vary by sample.
* Judged by the fraction of counted samples outside the band (about 5 % expected), never by
  every sample inside. "% outside" has one definition in the project: the share of the samples
  numbered from :data:`BAND_START` (or the last sample, for a shorter run) with runs counted
  whose average lies outside its 95 % band. ``jaxtma compare``'s tables, JSON and figures all
  read :attr:`Consistency.nees_outside`, and the start they used is
  :attr:`Consistency.first_sample`.

The per-run histories (:func:`nees_history`, :func:`nis_history`) are jnp and jit/vmap
friendly; the bands and :func:`summarise` are computed outside tracing (the quantiles are pure
Python, ``scipy.stats.chi2``). The figures are in :mod:`jaxtma.plots`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma import metrics
from jaxtma.detect import chi2_quantile

__all__ = [
    "BAND_START",
    "Consistency",
    "nees_history",
    "nis_history",
    "run_average",
    "chi2_band",
    "fraction_outside",
    "summarise",
]


#: First sample counted in the fraction of samples outside the band (and in ``jaxtma compare``'s
#: ANEES/ANIS averages): the start-up transient of the first samples is not judged. Distinct from
#: :data:`jaxtma.summary.NEES_START` (10), the start of the per-run NEES outlier counts of the
#: tuning study, a different quantity (single NEES values above the chi2(6) 99.5 % point).
BAND_START = 50


class Consistency(NamedTuple):
    """Per-sample consistency summary (numpy arrays, leading axis ``T``).

    Attributes:
        anees: ``(T,)`` average NEES over the runs counted at each sample (0 where none).
        nees_band: ``(T, 2)`` lower and upper 95 % bounds of ``anees`` (NaN where none).
        nees_count: ``(T,)`` runs counted.
        anis: ``(T,)`` average full NIS (3 dof).
        nis_band: ``(T, 2)``.
        nis_count: ``(T,)``.
        nees_outside: fraction of counted samples (from ``first_sample``) with ANEES outside
            its band ("% outside").
        nis_outside: same for ANIS.
        first_sample: first sample number counted in the fractions (:data:`BAND_START`, or
            the run length for a shorter run).
        probability: band probability (0.95).
    """

    anees: np.ndarray
    nees_band: np.ndarray
    nees_count: np.ndarray
    anis: np.ndarray
    nis_band: np.ndarray
    nis_count: np.ndarray
    nees_outside: float
    nis_outside: float
    first_sample: int
    probability: float


def nees_history(true_state, estimates, valid):
    """NEES of one run per sample.

    Args:
        true_state: ``(T, 6)`` true states.
        estimates: :class:`jaxtma.ukf.Estimates` ``(T, ...)``.
        valid: ``(T,)`` bool, samples with an estimate (``StepInfo.initialised``).

    Returns:
        ``(T,)`` NEES, zero where not valid (finite everywhere).
    """
    eye = jnp.eye(estimates.P.shape[-1], dtype=estimates.P.dtype)
    P = jnp.where(valid[:, None, None], estimates.P, eye)
    x = jnp.where(valid[:, None], estimates.x, true_state)
    return jnp.where(valid, metrics.nees(true_state, x, P), 0.0)


def nis_history(info):
    """Full-innovation NIS (3 dof) of one run per sample, zero where not fused.

    Args:
        info: :class:`jaxtma.ukf.StepInfo` ``(T, ...)``.
    """
    chol = jnp.linalg.cholesky(info.innovation_cov)
    white = jax.scipy.linalg.solve_triangular(chol, info.innovation[..., None], lower=True)
    nis = jnp.sum(white[..., 0] ** 2, axis=-1)
    return jnp.where(info.fused, nis, 0.0)


def run_average(values, mask):
    """Average over runs per sample.

    Args:
        values: ``(N, T)`` per-run values.
        mask: ``(N, T)`` bool, the entries counted.

    Returns:
        ``(mean (T,), count (T,))`` as numpy; mean 0 where nothing is counted.
    """
    values, mask = np.asarray(values, dtype=float), np.asarray(mask, dtype=bool)
    count = mask.sum(axis=0)
    total = np.where(mask, values, 0.0).sum(axis=0)
    return total / np.maximum(count, 1), count


def chi2_band(count, dof: int, probability: float = 0.95):
    """Two-sided band of the average of ``count`` chi-square(``dof``) variables.

    Args:
        count: integer or array of run counts.
        dof: degrees of freedom of one variable (6 NEES, 3 NIS).
        probability: central probability of the band.

    Returns:
        ``(..., 2)`` numpy array ``[lower, upper]``; NaN where ``count`` is 0.
    """
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability = {probability!r} is out of range: allowed (0, 1)")
    count = np.asarray(count, dtype=int)
    tail = 0.5 * (1.0 - probability)
    out = np.full(count.shape + (2,), np.nan)
    for c in np.unique(count):
        if c <= 0:
            continue
        band = (chi2_quantile(tail, int(c) * dof) / c, chi2_quantile(1.0 - tail, int(c) * dof) / c)
        out[count == c] = band
    return out


def fraction_outside(average, band, count, first_sample: int = BAND_START):
    """Fraction of samples (numbers from ``first_sample``, with runs counted) outside the band.

    Args:
        average: ``(T,)`` per-sample average (ANEES or ANIS).
        band: ``(T, 2)`` its lower and upper bounds (:func:`chi2_band`).
        count: ``(T,)`` runs counted per sample (samples with none are not judged).
        first_sample: first sample number judged (1-based).

    Returns:
        The fraction in [0, 1]; NaN when no sample is judged.
    """
    average, band, count = np.asarray(average), np.asarray(band), np.asarray(count)
    samples = np.arange(1, average.shape[-1] + 1)
    use = (samples >= first_sample) & (count > 0)
    if not np.any(use):
        return float("nan")
    out = (average < band[..., 0]) | (average > band[..., 1])
    return float(np.mean(out[use]))


def summarise(
    nees, nees_mask, nis, nis_mask, first_sample: int | None = None, probability: float = 0.95
) -> Consistency:
    """ANEES and ANIS with their bands from per-run histories.

    Args:
        nees: ``(N, T)`` per-run NEES (:func:`nees_history`, vmapped).
        nees_mask: ``(N, T)`` bool, the NEES entries counted.
        nis: ``(N, T)`` per-run full NIS (:func:`nis_history`).
        nis_mask: ``(N, T)`` bool, the NIS entries counted (the samples that fused a
            measurement).
        first_sample: first sample number counted in the outside fractions (default
            :data:`BAND_START`, or the last sample where the run is shorter).
        probability: band probability.

    Returns:
        :class:`Consistency`.
    """
    if first_sample is None:
        first_sample = min(BAND_START, np.shape(nees)[-1])
    anees, n_count = run_average(nees, nees_mask)
    anis, s_count = run_average(nis, nis_mask)
    nees_band = chi2_band(n_count, 6, probability)
    nis_band = chi2_band(s_count, 3, probability)
    return Consistency(
        anees=anees,
        nees_band=nees_band,
        nees_count=n_count,
        anis=anis,
        nis_band=nis_band,
        nis_count=s_count,
        nees_outside=fraction_outside(anees, nees_band, n_count, first_sample),
        nis_outside=fraction_outside(anis, nis_band, s_count, first_sample),
        first_sample=int(first_sample),
        probability=float(probability),
    )

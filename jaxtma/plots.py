"""Matplotlib figures (the paper's Figures 5-12 and their Monte Carlo counterparts).

Figures take plain numpy arrays (degrees and metres, as shown to a person) and return the
``Figure``; :func:`save` writes a PNG. The Agg backend is selected so that figures render on a
machine without a display.
"""

from __future__ import annotations

import os

import matplotlib

if os.environ.get("MPLBACKEND") is None:
    matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["paths_figure", "error_figure", "save"]


def paths_figure(true_target, estimated_target, observer, title, onset_index=None):
    """Plan view (east, north) of the true and estimated target paths and the observer path.

    Args:
        true_target: ``(T, 3)`` true target positions (m).
        estimated_target: ``(T, 3)`` estimated target positions (m), NaN where not initialised.
        observer: ``(T, 3)`` observer positions (m).
        title: figure title.
        onset_index: optional index of the manoeuvre onset, marked on the true path.
    """
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    ax.plot(true_target[:, 0], true_target[:, 1], "k-", lw=2, label="true target")
    ax.plot(estimated_target[:, 0], estimated_target[:, 1], "C1.", ms=2.5, label="estimated target")
    ax.plot(observer[:, 0], observer[:, 1], "C0--", lw=1.5, label="observer")
    ax.plot(true_target[0, 0], true_target[0, 1], "ko", ms=6)
    ax.plot(observer[0, 0], observer[0, 1], "C0o", ms=6)
    if onset_index is not None:
        ax.plot(
            true_target[onset_index, 0],
            true_target[onset_index, 1],
            "r^",
            ms=9,
            label=f"manoeuvre onset (sample {onset_index + 1})",
        )
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return fig


def error_figure(
    single,
    mc_median,
    mc_low,
    mc_high,
    bound,
    ylabel,
    title,
    *,
    k0=None,
    onset=None,
    band_label="Monte Carlo 5-95 %",
    runs=None,
):
    """Absolute error against sample number, on a log scale, with the acceptance bound.

    Args:
        single: ``(T,)`` the single run's error.
        mc_median, mc_low, mc_high: ``(T,)`` Monte Carlo median and band.
        bound: the acceptance bound (same unit).
        ylabel, title: labels.
        k0: first counted sample (drawn as a dotted line).
        onset: manoeuvre onset sample (drawn as a red line).
        runs: number of Monte Carlo runs, for the legend.
    """
    samples = np.arange(1, single.shape[0] + 1)
    fig, ax = plt.subplots(figsize=(7.2, 4.2))
    floor = bound * 1e-3
    ax.fill_between(
        samples,
        np.maximum(mc_low, floor),
        np.maximum(mc_high, floor),
        color="C0",
        alpha=0.25,
        lw=0,
        label=band_label,
    )
    ax.plot(
        samples,
        np.maximum(mc_median, floor),
        "C0-",
        lw=1.5,
        label="Monte Carlo median" + (f" ({runs} runs)" if runs else ""),
    )
    ax.plot(samples, np.maximum(single, floor), "k-", lw=0.8, label="single run")
    ax.axhline(bound, color="C3", ls="--", lw=1.2, label=f"acceptance bound ({bound:g})")
    if onset is not None:
        ax.axvline(onset, color="r", lw=1.0, alpha=0.7, label=f"manoeuvre onset ({onset})")
    elif k0 is not None:
        ax.axvline(k0, color="0.4", ls=":", lw=1.0)
    ax.set_yscale("log")
    ax.set_ylim(bound * 5e-3, None)
    ax.set_xlim(1, samples[-1])
    ax.set_xlabel("sample")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def save(fig, path):
    """Write ``fig`` to ``path`` as PNG and close it."""
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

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

__all__ = [
    "paths_figure",
    "error_figure",
    "consistency_figure",
    "rmse_bound_figure",
    "gate_figure",
    "comparison_figures",
    "save",
]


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


def _figure(rows, width=8.0, height=2.8):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height * rows), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, [fig.add_subplot(rows, 1, i + 1) for i in range(rows)]


def consistency_figure(result, title: str = "", path=None):
    """ANEES and ANIS per sample with their 95 % bands.

    Args:
        result: :class:`jaxtma.consistency.Consistency`.
        title: figure title.
        path: optional file to write (PNG, SVG, ... by extension).

    Returns:
        ``matplotlib.figure.Figure``.
    """
    fig, (ax1, ax2) = _figure(2)
    samples = np.arange(1, result.anees.shape[0] + 1)
    pct = int(round(100 * result.probability))
    for ax, avg, band, count, name, dof, frac in (
        (ax1, result.anees, result.nees_band, result.nees_count, "ANEES", 6, result.nees_outside),
        (ax2, result.anis, result.nis_band, result.nis_count, "ANIS", 3, result.nis_outside),
    ):
        use = count > 0
        ax.plot(samples[use], avg[use], lw=0.8, label=name)
        ax.fill_between(
            samples[use], band[use, 0], band[use, 1], alpha=0.25, color="C1", label=f"{pct} % band"
        )
        ax.axhline(dof, color="k", lw=0.5, ls="--")
        ax.set_ylabel(f"{name} ({dof} dof)")
        ax.set_yscale("log")
        ax.set_title(f"{name}: {100 * frac:.1f} % of samples outside", fontsize=9)
        ax.legend(fontsize=8, loc="upper right")
    ax2.set_xlabel("sample")
    if title:
        fig.suptitle(title)
    if path is not None:
        _write(fig, path, 120)
    return fig


def rmse_bound_figure(rmse, bound, title: str = "", path=None):
    """Position and velocity RMSE of each filter per sample against ``sqrt`` of the bound.

    Args:
        rmse: ``{name: (position (T,), velocity (T,))}``.
        bound: :class:`jaxtma.crlb.Bound` (``position``, ``velocity``, ``defined``).
        title: figure title.
        path: optional output file.

    Returns:
        ``matplotlib.figure.Figure``.
    """
    fig, (ax1, ax2) = _figure(2)
    defined = np.asarray(bound.defined)
    samples = np.arange(1, defined.shape[0] + 1)
    for i, (name, (pos, vel)) in enumerate(rmse.items()):
        ax1.plot(samples[2:], np.asarray(pos)[2:], lw=0.8, color=f"C{i}", label=name)
        ax2.plot(samples[2:], np.asarray(vel)[2:], lw=0.8, color=f"C{i}", label=name)
    ax1.plot(
        samples[defined], np.asarray(bound.position)[defined], "k--", lw=1.0, label="sqrt(PCRLB)"
    )
    ax2.plot(
        samples[defined], np.asarray(bound.velocity)[defined], "k--", lw=1.0, label="sqrt(PCRLB)"
    )
    ax1.set_ylabel("position RMSE (m)")
    ax2.set_ylabel("velocity RMSE (m/s)")
    ax2.set_xlabel("sample")
    for ax in (ax1, ax2):
        ax.set_yscale("log")
        ax.legend(fontsize=7, ncol=3, loc="upper right")
    if title:
        fig.suptitle(title)
    if path is not None:
        _write(fig, path, 120)
    return fig


def gate_figure(mean_gates, title: str = "", path=None):
    """Mean gate per sample of several filters (the IMM's: its high-noise mode probability).

    Args:
        mean_gates: ``{name: (T,) mean gate}``.
        title: figure title.
        path: optional output file.
    """
    fig, (ax,) = _figure(1, height=3.0)
    for i, (name, gate) in enumerate(mean_gates.items()):
        gate = np.asarray(gate)
        ax.plot(np.arange(1, gate.size + 1), gate, lw=0.8, color=f"C{i}", label=name)
    ax.set_xlabel("sample")
    ax.set_ylabel("mean gate / P(high-noise mode)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    if path is not None:
        _write(fig, path, 120)
    return fig


def comparison_figures(comparison, out_dir) -> list:
    """The figures of a :class:`jaxtma.experiments.compare.Comparison`, written into ``out_dir``
    (created if missing; files replaced): per case ``rmse_bound_<case>.png`` (every row's RMSE
    against ``sqrt`` of the bound), per row of the matched case
    ``consistency_matched_<row>.png``, and for scenario 2 ``gate_scenario2.png``.

    Returns:
        The paths written.
    """
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, case in comparison.cases.items():
        path = out / f"rmse_bound_{name}.png"
        rmse = {n: (r.position_rmse, r.velocity_rmse) for n, r in case.rows.items()}
        rmse_bound_figure(rmse, case.bound, f"{case.label}: RMSE vs sqrt(PCRLB)", path)
        paths.append(path)
        if name == "matched":
            for n, r in case.rows.items():
                path = out / f"consistency_{name}_{n}.png"
                consistency_figure(r.consistency, f"{case.label}: {n}", path)
                paths.append(path)
        if name == "scenario2":
            path = out / "gate_scenario2.png"
            gates = {n: r.mean_gate for n, r in case.rows.items()}
            title = "scenario 2: mean gate (UKF/EKF) and high-noise mode probability (IMM)"
            gate_figure(gates, title, path)
            paths.append(path)
    return paths


def _write(fig, path, dpi, fmt=None):
    """``fig.savefig`` through :func:`jaxtma.io.atomic_writer` (format from the extension)."""
    from jaxtma import io

    fmt = fmt or (os.path.splitext(os.fspath(path))[1][1:].lower() or "png")
    with io.atomic_writer(path, binary=True) as fh:
        fig.savefig(fh, format=fmt, dpi=dpi)


def save(fig, path):
    """Write ``fig`` to ``path`` as PNG (atomically) and close it."""
    try:
        _write(fig, path, 110, "png")
    finally:
        plt.close(fig)
    return path

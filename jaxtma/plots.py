"""Matplotlib figures (the paper's Figures 5-12 and their Monte Carlo counterparts).

Figures take plain numpy arrays (degrees and metres, as shown to a person) and return the
``Figure``; :func:`save` writes a PNG. Each figure is a ``matplotlib.figure.Figure`` on its own
Agg canvas, never pyplot's: figures render on a machine without a display, on any thread, and
the caller's pyplot backend is left alone.
"""

from __future__ import annotations

import os
import sys

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = [
    "paths_figure",
    "error_figure",
    "consistency_figure",
    "rmse_bound_figure",
    "gate_figure",
    "comparison_figures",
    "track_figure",
    "TRACK_BOUNDS",
    "save",
]


def _agg_figure(figsize, **kwargs) -> Figure:
    """A figure on an Agg canvas of its own.

    Not pyplot's: no global state and no backend switch, so figures can be drawn on a worker
    thread (``jaxtma paper`` does) and the caller's backend is left alone.

    Args:
        figsize: ``(width, height)`` in inches.
        **kwargs: passed to :class:`matplotlib.figure.Figure` (e.g. ``layout``).
    """
    fig = Figure(figsize=figsize, **kwargs)
    FigureCanvasAgg(fig)
    return fig


def paths_figure(true_target, estimated_target, observer, title, onset_index=None):
    """Plan view (east, north) and depth against sample of the target paths and the observer.

    Left: plan view of the true and estimated target paths and the observer path; right: the
    depth (z down) of the three against sample number, so that the target's depth below the
    observer is seen. The start markers and the onset are in the legend.

    Args:
        true_target: ``(T, 3)`` true target positions (m).
        estimated_target: ``(T, 3)`` estimated target positions (m), NaN where not initialised.
        observer: ``(T, 3)`` observer positions (m).
        title: figure title.
        onset_index: optional index of the manoeuvre onset, marked on the true path.
    """
    true_target, estimated_target, observer = (
        np.asarray(a, dtype=np.float64) for a in (true_target, estimated_target, observer)
    )
    fig = _agg_figure((11.0, 5.0))
    ax, ax_z = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.25, 1]})
    samples = np.arange(1, true_target.shape[0] + 1)
    for a, xs in ((ax, None), (ax_z, samples)):

        def xy(p, a=a, xs=xs):
            return (p[..., 0], p[..., 1]) if a is ax else (xs, p[..., 2])

        a.plot(*xy(true_target), "k-", lw=2, label="true target")
        a.plot(*xy(estimated_target), "C1.", ms=2.5, label="estimated target")
        a.plot(*xy(observer), "C0--", lw=1.5, label="observer")
        if a is ax:
            a.plot(true_target[0, 0], true_target[0, 1], "ko", ms=6, label="target start")
            a.plot(observer[0, 0], observer[0, 1], "C0o", ms=6, label="observer start")
        else:
            a.plot(1, true_target[0, 2], "ko", ms=6, label="target start")
            a.plot(1, observer[0, 2], "C0o", ms=6, label="observer start")
        if onset_index is not None:
            px, py = xy(true_target[onset_index])
            if a is ax_z:
                px = onset_index + 1
            a.plot(px, py, "r^", ms=9, label=f"manoeuvre onset (sample {onset_index + 1})")
        a.grid(True, alpha=0.3)
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("plan view", fontsize=9)
    ax_z.set_xlabel("sample")
    ax_z.set_ylabel("depth z (m, down)")
    ax_z.invert_yaxis()
    ax_z.set_title("depth", fontsize=9)
    ax_z.legend(loc="best", fontsize=8)
    fig.suptitle(title)
    _fix_layout(fig)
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
        mc_median: ``(T,)`` Monte Carlo median.
        mc_low: ``(T,)`` lower edge of the Monte Carlo band.
        mc_high: ``(T,)`` upper edge of the Monte Carlo band.
        bound: the acceptance bound (same unit).
        ylabel: the y-axis label (with its unit).
        title: the figure title.
        k0: first counted sample (drawn as a dotted line).
        onset: manoeuvre onset sample (drawn as a red line).
        band_label: the legend entry of the Monte Carlo band.
        runs: number of Monte Carlo runs, for the legend.
    """
    samples = np.arange(1, single.shape[0] + 1)
    fig = _agg_figure((7.2, 4.2))
    ax = fig.subplots()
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
        ax.axvline(k0, color="0.4", ls=":", lw=1.0, label=f"first counted sample ({k0})")
    ax.set_yscale("log")
    _plain_log_axis(ax)
    ax.set_ylim(bound * 5e-3, None)
    ax.set_xlim(1, samples[-1])
    ax.set_xlabel("sample")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(loc="upper right", fontsize=8)
    _fix_layout(fig)
    return fig


def _fix_layout(fig):
    """``tight_layout`` once, then no layout engine: ``savefig`` would draw twice for it."""
    fig.tight_layout()
    fig.set_layout_engine("none")


def _figure(rows, width=8.0, height=2.8):
    fig = _agg_figure((width, height * rows), layout="constrained")
    return fig, [fig.add_subplot(rows, 1, i + 1) for i in range(rows)]


def consistency_figure(result, title: str = "", path=None):
    """ANEES and ANIS per sample with their 95 % bands and the share of samples outside.

    Each panel's title states "% outside" as :mod:`jaxtma.consistency` defines it (the share of
    the samples from ``result.first_sample`` on outside the band: the same number as the
    tables and JSON of ``jaxtma compare``); a dotted line marks that first counted sample.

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
        ax.axhline(dof, color="k", lw=0.5, ls="--", label=f"expected value ({dof})")
        first = int(result.first_sample)
        ax.axvline(first, color="0.3", lw=0.8, ls=":", label=f"counted from sample {first}")
        ax.set_ylabel(f"{name} ({dof} dof)")
        ax.set_yscale("log")
        _plain_log_axis(ax)
        ax.set_title(
            f"{name}: {100 * frac:.1f} % outside (share of the samples from {first} on outside "
            f"the {pct} % band)",
            fontsize=9,
        )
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
    names = list(rmse)
    for k, ax in enumerate((ax1, ax2)):
        curves = {n: np.asarray(rmse[n][k], dtype=np.float64) for n in names}
        _draw_curves(ax, samples, curves, start=2)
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
        _plain_log_axis(ax)
        ax.legend(fontsize=7, ncol=2, loc="upper right")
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
    curves = {n: np.asarray(g, dtype=np.float64) for n, g in mean_gates.items()}
    size = next(iter(curves.values())).size if curves else 0
    _draw_curves(ax, np.arange(1, size + 1), curves)
    ax.set_xlabel("sample")
    ax.set_ylabel("mean gate / P(high-noise mode)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    if path is not None:
        _write(fig, path, 120)
    return fig


def comparison_figures(comparison, out_dir) -> list:
    """Draw a :class:`jaxtma.experiments.compare.Comparison` into ``out_dir``.

    ``out_dir`` is created if missing and files are replaced: per case
    ``rmse_bound_<case>.png`` (every row's RMSE against ``sqrt`` of the bound), per row of the
    matched case ``consistency_matched_<row>.png`` (its title states "% outside", the same
    number as the tables), and for scenario 2 ``gate_scenario2.png``.

    Args:
        comparison: the :class:`jaxtma.experiments.compare.Comparison`.
        out_dir: the folder (path-like).

    Returns:
        The paths written (``pathlib.Path``).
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


_STYLES = ("-", "--", "-.", ":")
_MARKERS = ("o", "s", "^", "v", "D", "x", "+", "*")


def _identical_to(curves):
    """``{name: earlier name}`` for each curve equal to an earlier one (NaN equal to NaN)."""
    names, same = list(curves), {}
    for j, b in enumerate(names):
        for a in names[:j]:
            x, y = curves[a], curves[b]
            if (
                a not in same
                and x.shape == y.shape
                and np.allclose(x, y, rtol=1e-9, equal_nan=True)
            ):
                same[b] = a
                break
    return same


def _draw_curves(ax, x, curves, start=0):
    """Draw ``{name: (T,)}`` so that every curve stays visible where they coincide.

    Each has its own colour, line style and marker (every ~T/12 samples, offset per curve);
    the first is drawn thickest and underneath, later ones thinner on top; a curve equal to an
    earlier one says so in its legend entry ("= ukf").
    """
    same = _identical_to(curves)
    count = max(len(curves), 1)
    for i, (name, y) in enumerate(curves.items()):
        n = max(y.size - start, 1)
        every = max(n // 12, count)  # at least one offset per curve
        label = name + (f" (identical to {same[name]})" if name in same else "")
        ax.plot(
            x[start:],
            y[start:],
            color=f"C{i}",
            ls=_STYLES[i % len(_STYLES)],
            lw=0.8 + 1.4 * (count - 1 - i) / max(count - 1, 1),
            marker=_MARKERS[i % len(_MARKERS)],
            ms=4,
            markevery=(min(i * every // count, n - 1), every),
            label=label,
            zorder=2 + i,
        )


def _write(fig, path, dpi, fmt=None):
    """``fig.savefig`` through :func:`jaxtma.io.atomic_writer` (format from the extension)."""
    from jaxtma import io

    fmt = fmt or (os.path.splitext(os.fspath(path))[1][1:].lower() or "png")
    with io.atomic_writer(path, binary=True) as fh:
        fig.savefig(fh, format=fmt, dpi=dpi)


def save(fig, path):
    """Write ``fig`` to ``path`` as PNG (atomically) and close it.

    Args:
        fig: a ``Figure`` (of these functions, or of pyplot).
        path: the PNG file to write.

    Returns:
        ``path``.
    """
    try:
        _write(fig, path, 110, "png")
    finally:
        # These functions' figures are pyplot's only if a caller made them so; pyplot's
        # registry then holds them until closed.
        pyplot = sys.modules.get("matplotlib.pyplot")
        if pyplot is not None:
            pyplot.close(fig)
    return path


# --------------------------------------------------------------------------------------------
# The track picture (``jaxtma track --plot``, ``jaxtma plot``)

#: Acceptance bounds drawn on the truth-error panels: course (deg), speed (m/s), elevation (deg).
TRACK_BOUNDS = (3.0, 1.0, 1.0)


def _as_track(track):
    """``{column: (n,) float64}`` of a track CSV path, a mapping or a ``(n, 28)`` table."""
    from jaxtma.io import tracks

    if isinstance(track, (str, os.PathLike)):
        return tracks.read_track(track)
    if isinstance(track, np.ndarray):
        if track.ndim != 2 or track.shape[1] != len(tracks.TRACK_COLUMNS):
            raise ValueError(
                f"track: a table of shape (n, {len(tracks.TRACK_COLUMNS)}) expected "
                f"(jaxtma.io.track_table), got {track.shape}"
            )
        return {c: track[:, j] for j, c in enumerate(tracks.TRACK_COLUMNS)}
    return {c: np.asarray(v, dtype=np.float64) for c, v in track.items()}


def _truth_on_track(track_time, truth):
    """Truth quantities at the track's rows: ``(state (n, 6), have (n,) bool)`` (NaN: none)."""
    from jaxtma.io import tracks

    if isinstance(truth, (str, os.PathLike)):
        truth = tracks.read_truth(truth)
    t = np.asarray(truth["time_s"], dtype=np.float64)
    state = np.column_stack(
        [np.asarray(truth[c], dtype=np.float64) for c in tracks.TRUTH_COLUMNS[1:]]
    )
    # Rows are matched on time (to 1 us, relative to the time's size): no interpolation.
    idx = np.clip(np.searchsorted(t, track_time), 0, t.size - 1)
    left = np.clip(idx - 1, 0, t.size - 1)
    nearest = np.where(np.abs(t[left] - track_time) < np.abs(t[idx] - track_time), left, idx)
    tol = 1e-6 * np.maximum(1.0, np.abs(track_time))
    have = np.abs(t[nearest] - track_time) <= tol
    out = np.where(have[:, None], state[nearest], np.nan)
    if not have.any():
        raise ValueError(
            "truth: no truth row has a time_s of the track (rows are matched on time, to 1e-6 "
            "relative)"
        )
    return out, have


def _quantities(v, r):
    """Course [0, 360), speed, elevation (deg, from the vertical) of ``v, r (n, 3)``."""
    course = np.rad2deg(np.arctan2(v[:, 0], v[:, 1])) % 360.0
    speed = np.linalg.norm(v, axis=1)
    elevation = np.rad2deg(np.arctan2(np.hypot(r[:, 0], r[:, 1]), r[:, 2]))
    return course, speed, elevation


def _unwrap_deg(a):
    """Course unwrapped through 0/360 (NaN kept) so that a line does not jump across the axis."""
    out = np.array(a, dtype=np.float64)
    ok = np.isfinite(out)
    if ok.any():
        out[ok] = np.rad2deg(np.unwrap(np.deg2rad(out[ok])))
    return out


def _mark_missing(ax, t, missing, label=None):
    """A rug of ticks on the axis bottom at the rows that were not fused."""
    if missing.any():
        ax.plot(
            t[missing],
            np.full(int(missing.sum()), 0.02),
            "|",
            color="C3",
            ms=7,
            mew=0.8,
            transform=ax.get_xaxis_transform(),
            label=label,
        )


def track_figure(
    track,
    truth=None,
    *,
    threshold=None,
    threshold_label=None,
    title: str = "",
    path=None,
):
    """The picture of one track: paths, course/speed/elevation with 3-sigma bands, detector.

    Panels: the relative path (target minus observer) in plan view and in depth (relative depth
    against horizontal range, down is deeper); course, speed and elevation against time with
    their +-3 sigma bands (:func:`jaxtma.io.track_sigmas`, first order from the covariance);
    the window statistic against the detector threshold with the manoeuvre gate (for the IMM,
    the high-noise mode probability) on a second axis; with ``truth``, the true values on every
    panel and the estimate's errors against the acceptance bounds (:data:`TRACK_BOUNDS`) with
    the 3-sigma band. Rows that were not fused (a missing measurement: predicted through) are
    marked with red ticks on every time axis and as open circles on the paths.

    Args:
        track: a track CSV path, ``{column: (n,)}`` (:func:`jaxtma.io.read_track`) or the
            ``(n, 28)`` table of :func:`jaxtma.io.track_table`.
        truth: optional truth file path or ``{column: (m,)}`` (:func:`jaxtma.io.read_truth`);
            its rows are matched to the track's on ``time_s``.
        threshold: the detector threshold on the window statistic, or ``None`` for none drawn
            (the IMM has none).
        threshold_label: legend text of the threshold (default ``"threshold c = ..."``).
        title: figure title (default: the number of rows and the time span).
        path: optional file to write (PNG, SVG, ... by extension).

    Returns:
        ``matplotlib.figure.Figure``.

    Raises:
        ValueError: a malformed track or truth, or a track with no estimate at all.
    """
    from jaxtma.io import tracks

    tr = _as_track(track)
    time = tr["time_s"]
    n = time.size
    init = np.isfinite(tr["vx_mps"])
    if not init.any():
        raise ValueError("track: no row has an estimate (the filter never initialised)")
    t = time - time[0]
    fused = tr["fused"] > 0.5
    first = int(np.argmax(init))
    # Not fused after the first estimate (which is formed from two rows, not an update).
    missing = init & ~fused & (np.arange(n) > first)
    sig = tracks.track_sigmas(tr)
    r = np.column_stack([tr[c] for c in ("rx_m", "ry_m", "rz_m")])
    true_state = have = None
    if truth is not None:
        true_state, have = _truth_on_track(time, truth)

    fig = _agg_figure((11.0, 13.0 if truth is not None else 11.0), layout="constrained")
    rows = 5
    gs = fig.add_gridspec(rows, 2, height_ratios=[1.5, 1, 1, 1, 1])
    ax_plan, ax_depth = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1])
    if truth is not None:
        ax_q = [fig.add_subplot(gs[1 + i, 0]) for i in range(3)]
        ax_e = [fig.add_subplot(gs[1 + i, 1], sharex=ax_q[0]) for i in range(3)]
    else:
        ax_q = [fig.add_subplot(gs[1 + i, :]) for i in range(3)]
        ax_e = []
    for ax in ax_q[1:]:
        ax.sharex(ax_q[0])
    ax_det = fig.add_subplot(gs[4, :], sharex=ax_q[0])

    # Paths. Truth first and thick, so that a coinciding estimate stays visible on top of it.
    horizontal = np.hypot(r[:, 0], r[:, 1])
    if true_state is not None:
        tr_r = true_state[:, 3:]
        ax_plan.plot(tr_r[:, 0], tr_r[:, 1], "-", color="0.55", lw=3.0, label="truth")
        ax_depth.plot(
            np.hypot(tr_r[:, 0], tr_r[:, 1]), tr_r[:, 2], "-", color="0.55", lw=3.0, label="truth"
        )
    ax_plan.plot(r[:, 0], r[:, 1], "-", color="C0", lw=1.2, label="estimate")
    ax_depth.plot(horizontal, r[:, 2], "-", color="C0", lw=1.2, label="estimate")
    for ax, xs, ys in ((ax_plan, r[:, 0], r[:, 1]), (ax_depth, horizontal, r[:, 2])):
        ax.plot(xs[first], ys[first], "o", color="C2", ms=7, label="first estimate")
        ax.plot(xs[-1], ys[-1], "s", color="C3", ms=6, label="last row")
        if missing.any():
            ax.plot(
                xs[missing],
                ys[missing],
                "o",
                mfc="none",
                mec="C3",
                ms=4,
                mew=0.8,
                label="not fused (predicted)",
            )
        ax.grid(True, alpha=0.3)
    ax_plan.plot(0.0, 0.0, "k+", ms=10, mew=1.5, label="observer (origin)")
    ax_plan.set_aspect("equal", adjustable="datalim")
    ax_plan.set_xlabel("relative east x (m)")
    ax_plan.set_ylabel("relative north y (m)")
    ax_plan.set_title("relative path, plan view (target - observer)", fontsize=9)
    ax_plan.legend(fontsize=7, loc="best")
    ax_depth.axhline(0.0, color="k", lw=0.6, ls=":")
    ax_depth.invert_yaxis()
    ax_depth.set_xlabel("horizontal range (m)")
    ax_depth.set_ylabel("relative depth z (m, down)")
    ax_depth.set_title("relative path in depth (dotted: observer's depth)", fontsize=9)
    ax_depth.legend(fontsize=7, loc="best")

    # Course, speed, elevation with 3-sigma bands.
    course, speed, elevation = (tr["course_deg"], tr["speed_mps"], tr["elevation_deg"])
    course_plot = _unwrap_deg(course)
    values = (course_plot, speed, elevation)
    sigmas = (sig.course_deg, sig.speed_mps, sig.elevation_deg)
    labels = ("course (deg)", "speed (m/s)", "elevation (deg, from vertical)")
    band_note = "" if sig.full_covariance else " (variances only: file without cov_* columns)"
    truths = None
    if true_state is not None:
        truths = _quantities(true_state[:, :3], true_state[:, 3:])
    for i, (ax, val, s, label) in enumerate(zip(ax_q, values, sigmas, labels, strict=True)):
        ax.fill_between(
            t, val - 3 * s, val + 3 * s, color="C0", alpha=0.2, lw=0, label="+-3 sigma" + band_note
        )
        if truths is not None:
            true_val = truths[i]
            if i == 0:  # the true course on the estimate's branch of the unwrapped angle
                true_val = course_plot + ((true_val - course + 180.0) % 360.0 - 180.0)
            ax.plot(t, true_val, "-", color="0.55", lw=2.5, label="truth")
        ax.plot(t, val, "-", color="C0", lw=1.0, label="estimate")
        # The band can be huge at start-up: limit the view to the estimates' span plus margin.
        ok = np.isfinite(val)
        lo, hi = np.nanpercentile(val[ok], [0.5, 99.5])
        pad = max(0.15 * (hi - lo), 3 * float(np.nanmedian(s[ok])), 1e-6)
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        _mark_missing(ax, t, missing, "not fused" if i == 0 else None)
        ax.legend(fontsize=7, loc="upper right", ncol=4)
        ax.tick_params(labelbottom=False)

    # Errors against the acceptance bounds.
    if truths is not None:
        wrap = ((course - truths[0] + 180.0) % 360.0) - 180.0
        errors = (wrap, speed - truths[1], elevation - truths[2])
        names = ("course error (deg)", "speed error (m/s)", "elevation error (deg)")
        for ax, err, s, bound, name in zip(ax_e, errors, sigmas, TRACK_BOUNDS, names, strict=True):
            ax.fill_between(t, -3 * s, 3 * s, color="C0", alpha=0.2, lw=0, label="+-3 sigma")
            ax.plot(t, err, "-", color="k", lw=0.9, label="estimate - truth")
            ax.axhline(bound, color="C3", ls="--", lw=1.0, label=f"acceptance +-{bound:g}")
            ax.axhline(-bound, color="C3", ls="--", lw=1.0)
            ok = np.isfinite(err)
            late = ok & (t >= t[ok][0] + 0.1 * (t[-1] - t[ok][0]))
            span = max(3.0 * bound, float(np.nanmax(np.abs(err[late]))) * 1.2 if late.any() else 0)
            ax.set_ylim(-span, span)
            ax.set_ylabel(name)
            ax.grid(True, alpha=0.3)
            _mark_missing(ax, t, missing)
            outside = ok & (np.abs(err) > bound)
            ax.set_title(
                f"{100 * outside.sum() / max(ok.sum(), 1):.0f} % of rows outside the bound "
                f"(last outside at t = {t[outside][-1]:.0f} s)"
                if outside.any()
                else "inside the bound on every row",
                fontsize=8,
            )
            ax.legend(fontsize=7, loc="upper right", ncol=3)
            ax.tick_params(labelbottom=False)

    # Detector: the window statistic against its threshold, the gate on a second axis.
    stat = tr["window_statistic"]
    gate = tr["maneuver"]
    soft = bool(np.any((gate > 0.0) & (gate < 1.0)))
    ax_det.plot(t, stat, "-", color="C0", lw=0.9, label="window statistic")
    if threshold is not None:
        ax_det.axhline(
            float(threshold),
            color="C3",
            ls="--",
            lw=1.0,
            label=threshold_label or f"threshold c = {float(threshold):.4g}",
        )
    positive = stat[np.isfinite(stat) & (stat > 0)]
    if positive.size:
        ax_det.set_yscale("log")
        _plain_log_axis(ax_det, "y")
    ax_det.set_ylabel("window statistic")
    ax_det.set_xlabel(f"time from the first row (s; first row at time_s = {time[0]:.10g})")
    ax_det.grid(True, alpha=0.3)
    ax_gate = ax_det.twinx()
    gate_name = "P(high-noise mode) / soft gate" if soft else "manoeuvre flag"
    ax_gate.fill_between(
        t, 0, np.nan_to_num(gate), step="post", color="C1", alpha=0.3, lw=0, label=gate_name
    )
    ax_gate.set_ylim(0, 1.05)
    ax_gate.set_ylabel(gate_name + " (0-1)")
    _mark_missing(ax_det, t, missing, "not fused")
    handles, texts = ax_det.get_legend_handles_labels()
    h2, t2 = ax_gate.get_legend_handles_labels()
    ax_det.legend([*handles, *h2], [*texts, *t2], fontsize=7, loc="upper left", ncol=4)
    on = int(np.sum(np.nan_to_num(gate) > 0.5))
    ax_det.set_title(
        f"detector: gate on {on} of {n} rows; {int(missing.sum())} rows not fused (red ticks)",
        fontsize=9,
    )
    fig.suptitle(
        title or f"track: {n} rows over {t[-1]:.0f} s, first estimate at row {first + 1}",
        fontsize=11,
    )
    if path is not None:
        _write(fig, path, 90)
    return fig


def _plain_log_axis(ax, which="y"):
    """Label a log axis with plain numbers (``60``, ``0.5``), not ``6 x 10^1``."""
    from matplotlib.ticker import FuncFormatter, LogLocator

    def plain(value, _pos):
        if value <= 0 or not np.isfinite(value):
            return ""
        return f"{value:g}"

    axis = ax.yaxis if which == "y" else ax.xaxis
    axis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(FuncFormatter(plain))
    axis.set_minor_formatter(FuncFormatter(lambda v, p: ""))

"""Figures of jaxtma.plots: every figure type is drawn and its structure checked (Agg).

Structure: the axes, their labels, the legend entries (every drawn line is in a legend), no
empty axes, the number of lines, and two identical curves both visible (distinct styles and
markers, an "identical to" note), log axes labelled with plain numbers.
"""

from types import SimpleNamespace as NS

import jax
import numpy as np
import pytest
from matplotlib.collections import PolyCollection

from jaxtma import consistency, io, plots, scenario


def _legend_texts(ax):
    legend = ax.get_legend()
    assert legend is not None, ax.get_title()
    return [t.get_text() for t in legend.get_texts()]


def _check_axes(fig):
    """Every axes has labels and something drawn; every labelled artist is in its legend."""
    for ax in fig.axes:
        assert ax.lines or ax.collections or ax.patches, f"empty axes {ax.get_title()!r}"
        assert ax.get_xlabel() or ax.get_ylabel() or not ax.get_visible()
        if ax.get_legend() is not None:
            texts = _legend_texts(ax)
            for line in ax.lines:
                label = line.get_label()
                if label and not label.startswith("_"):
                    assert label in texts, (label, texts)


def _plain_log_labels(fig, ax):
    fig.canvas.draw()
    labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
    assert labels and not any("10^" in t or "\\times" in t or "{" in t for t in labels), labels


def _cons():
    rng = np.random.default_rng(3)
    nees, nis = rng.chisquare(6, size=(10, 30)), rng.chisquare(3, size=(10, 30))
    mask = np.ones_like(nees, dtype=bool)
    return consistency.summarise(nees, mask, nis, mask)


def test_consistency_figure(tmp_path):
    cons = _cons()
    fig = plots.consistency_figure(cons, "chi-square draws", tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000
    assert len(fig.axes) == 2
    _check_axes(fig)
    for ax, frac in zip(fig.axes, (cons.nees_outside, cons.nis_outside), strict=True):
        # the average, its band, the expected value, the first counted sample
        assert len(_legend_texts(ax)) == 4
        assert f"counted from sample {cons.first_sample}" in _legend_texts(ax)
        # The title states "% outside" and its definition (from which sample, which band).
        title = ax.get_title()
        assert f"{100 * frac:.1f} % outside" in title, title
        assert f"from {cons.first_sample} on outside the 95 % band" in title, title
        _plain_log_labels(fig, ax)


def test_rmse_figure_keeps_two_identical_curves_visible(tmp_path):
    bound = NS(position=np.linspace(10, 1, 30), velocity=np.linspace(1, 0.1, 30),
               defined=np.arange(30) >= 1)  # fmt: skip
    pos, vel = np.linspace(12, 2, 30), np.linspace(2, 0.2, 30)
    rmse = {"ukf": (pos, vel), "ekf": (pos.copy(), vel.copy()), "imm": (1.5 * pos, 1.5 * vel)}
    fig = plots.rmse_bound_figure(rmse, bound, "rmse", tmp_path / "r.png")
    assert (tmp_path / "r.png").stat().st_size > 1000
    _check_axes(fig)
    for ax in fig.axes:
        assert len(ax.lines) == 4  # three filters and the bound
        assert _legend_texts(ax) == ["ukf", "ekf (identical to ukf)", "imm", "sqrt(PCRLB)"]
        ukf, ekf = ax.lines[0], ax.lines[1]
        # Both visible: different style and marker, the later one thinner and on top.
        assert ukf.get_linestyle() != ekf.get_linestyle()
        assert ukf.get_marker() != ekf.get_marker()
        assert ekf.get_zorder() > ukf.get_zorder() and ekf.get_linewidth() < ukf.get_linewidth()
        assert ukf.get_markevery() != ekf.get_markevery()  # markers not on top of each other
        _plain_log_labels(fig, ax)


def test_gate_figure(tmp_path):
    gates = {"ukf": np.linspace(0, 1, 50), "ekf": np.linspace(0, 1, 50), "imm": np.full(50, 0.2)}
    fig = plots.gate_figure(gates, "g", tmp_path / "g.png")
    assert (tmp_path / "g.png").stat().st_size > 1000 and len(fig.axes[0].lines) == 3
    assert "ekf (identical to ukf)" in _legend_texts(fig.axes[0])
    _check_axes(fig)


def test_paths_figure_has_a_depth_view_and_the_starts_in_the_legend(tmp_path):
    t = np.linspace(0, 1, 20)[:, None] * np.array([[100.0, 50.0, 0.0]]) + [0, 0, 2000.0]
    fig = plots.paths_figure(t, t + 1.0, 0.5 * t * [1, 1, 0], "paths", onset_index=5)
    plan, depth = fig.axes
    assert len(plan.lines) == 6 and len(depth.lines) == 6
    assert depth.get_ylabel() == "depth z (m, down)" and depth.yaxis_inverted()
    for ax in (plan, depth):
        texts = _legend_texts(ax)
        assert "target start" in texts and "observer start" in texts
        assert "manoeuvre onset (sample 6)" in texts
    _check_axes(fig)
    plots.save(fig, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_error_figure(tmp_path):
    e = np.linspace(5.0, 0.1, 20)
    fig = plots.error_figure(e, e, 0.5 * e, 2 * e, 1.0, "err", "title", k0=3, runs=10)
    (ax,) = fig.axes
    assert len(ax.lines) == 4  # median, single run, bound, k0
    assert "first counted sample (3)" in _legend_texts(ax)
    _check_axes(fig)
    _plain_log_labels(fig, ax)
    plots.save(fig, tmp_path / "e.png")
    assert (tmp_path / "e.png").stat().st_size > 1000


def test_comparison_figures_one_file_per_case_row_and_gate(tmp_path):
    cons = _cons()
    bound = NS(position=np.linspace(10, 1, 30), velocity=np.linspace(1, 0.1, 30),
               defined=np.arange(30) >= 1)  # fmt: skip

    def row():
        return NS(position_rmse=np.linspace(12, 2, 30), velocity_rmse=np.linspace(2, 0.2, 30),
                  consistency=cons, mean_gate=np.linspace(0, 1, 30))  # fmt: skip

    cases = {c: NS(label=c, bound=bound, rows={"ukf-full": row(), "imm": row()})
             for c in ("scenario2", "matched")}  # fmt: skip
    paths = plots.comparison_figures(NS(cases=cases), tmp_path / "new")
    names = sorted(p.name for p in (tmp_path / "new").iterdir())
    assert names == sorted(p.name for p in paths) == [
        "consistency_matched_imm.png", "consistency_matched_ukf-full.png",
        "gate_scenario2.png", "rmse_bound_matched.png", "rmse_bound_scenario2.png",
    ]  # fmt: skip


# --------------------------------------------------------------------------------------------
# The track figure


@pytest.fixture(scope="module")
def track_files(tmp_path_factory):
    """A filtered scenario 1 log with a dropout (rows 30-39) and its truth file."""
    from jaxtma.filters import UKF

    jax.config.update("jax_enable_x64", True)
    d = tmp_path_factory.mktemp("track")
    truth, m = scenario.simulate(jax.random.PRNGKey(5), scenario.scenario1(), 100)
    z = np.array(m.z)
    z[30:40] = np.nan
    io.write_log(d / "log.csv", m._replace(z=z))
    io.write_truth(d / "truth.csv", truth.time, truth.state)
    filt = UKF()
    io.track_log(d / "log.csv", d / "track.csv", filt, filt.default_params(), dtype=np.float64)
    return d


def test_track_figure_with_missing_rows(track_files, tmp_path):
    track = io.read_track(track_files / "track.csv")
    fig = plots.track_figure(track, threshold=30.578, path=tmp_path / "t.png")
    assert (tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"
    _check_axes(fig)
    plan, depth, course, speed, elevation, detector, gate = fig.axes
    assert plan.get_xlabel() == "relative east x (m)" and depth.yaxis_inverted()
    assert course.get_ylabel() == "course (deg)" and speed.get_ylabel() == "speed (m/s)"
    assert elevation.get_ylabel().startswith("elevation (deg")
    for ax in (course, speed, elevation):
        assert any(isinstance(c, PolyCollection) for c in ax.collections)  # the 3-sigma band
        assert "+-3 sigma" in _legend_texts(ax)
    # The missing rows are marked: 10 ticks at their times (the dropout, rows 31-40).
    (ticks,) = [ln for ln in course.lines if ln.get_marker() == "|"]
    t = track["time_s"] - track["time_s"][0]
    np.testing.assert_array_equal(ticks.get_xdata(), t[30:40])
    assert "not fused (predicted)" in _legend_texts(plan)
    texts = _legend_texts(detector)
    assert "window statistic" in texts and "threshold c = 30.58" in texts
    assert "manoeuvre flag" in texts and "not fused" in texts
    assert gate.get_ylabel() == "manoeuvre flag (0-1)"


def test_track_figure_with_truth_draws_errors_against_the_bounds(track_files):
    fig = plots.track_figure(track_files / "track.csv", track_files / "truth.csv")
    _check_axes(fig)
    assert len(fig.axes) == 2 + 3 + 3 + 2
    errors = fig.axes[5:8]
    for ax, bound, name in zip(errors, plots.TRACK_BOUNDS, ("course", "speed", "elevation"),
                               strict=True):  # fmt: skip
        assert ax.get_ylabel().startswith(f"{name} error (")
        levels = sorted(ln.get_ydata()[0] for ln in ax.lines if ln.get_linestyle() == "--")
        assert levels == [-bound, bound]
        assert f"acceptance +-{bound:g}" in _legend_texts(ax)
    # The truth is drawn under the estimate, both visible.
    course = fig.axes[2]
    labels = [ln.get_label() for ln in course.lines]
    assert labels.index("truth") < labels.index("estimate")
    truth_line = course.lines[labels.index("truth")]
    assert truth_line.get_linewidth() > course.lines[labels.index("estimate")].get_linewidth()


def test_track_figure_refuses_bad_input(track_files, tmp_path):
    track = io.read_track(track_files / "track.csv")
    empty = {k: np.where(np.isfinite(track["vx_mps"]), np.nan, v) if k != "time_s" else v
             for k, v in track.items()}  # fmt: skip
    with pytest.raises(ValueError, match="no row has an estimate"):
        plots.track_figure(empty)
    shifted = dict(io.read_truth(track_files / "truth.csv"))
    shifted["time_s"] = shifted["time_s"] + 0.5
    with pytest.raises(ValueError, match="no truth row has a time_s of the track"):
        plots.track_figure(track, shifted)
    with pytest.raises(ValueError, match=r"shape \(n, 28\)"):
        plots.track_figure(np.zeros((3, 4)))

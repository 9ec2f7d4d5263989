"""Figures of jaxtma.plots: every figure renders and writes a file (Agg, no display)."""

import numpy as np

from jaxtma import consistency, plots


def test_consistency_and_rmse_figures_write_files(tmp_path):
    rng = np.random.default_rng(3)
    nees = rng.chisquare(6, size=(10, 30))
    nis = rng.chisquare(3, size=(10, 30))
    mask = np.ones_like(nees, dtype=bool)
    c = consistency.summarise(nees, mask, nis, mask)
    fig = plots.consistency_figure(c, "chi-square draws", tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000
    assert len(fig.axes) == 2

    class B:  # duck-typed Bound
        position = np.linspace(10, 1, 30)
        velocity = np.linspace(1, 0.1, 30)
        defined = np.arange(30) >= 1

    plots.rmse_bound_figure(
        {"a": (np.linspace(12, 2, 30), np.linspace(2, 0.2, 30))}, B, "rmse", tmp_path / "r.png"
    )
    assert (tmp_path / "r.png").stat().st_size > 1000


def test_gate_paths_and_error_figures(tmp_path):
    fig = plots.gate_figure({"ukf": np.linspace(0, 1, 50), "imm": np.full(50, 0.2)}, "g",
                            tmp_path / "g.png")  # fmt: skip
    assert (tmp_path / "g.png").stat().st_size > 1000 and len(fig.axes[0].lines) == 2
    t = np.linspace(0, 1, 20)[:, None] * np.array([[100.0, 50.0, 0.0]])
    fig = plots.paths_figure(t, t + 1.0, 0.5 * t, "paths", onset_index=5)
    assert len(fig.axes[0].lines) == 6
    plots.save(fig, tmp_path / "p.png")
    e = np.linspace(5.0, 0.1, 20)
    fig = plots.error_figure(e, e, 0.5 * e, 2 * e, 1.0, "err", "title", k0=3, runs=10)
    plots.save(fig, tmp_path / "e.png")
    assert (tmp_path / "p.png").stat().st_size > 1000 and (tmp_path / "e.png").stat().st_size > 1000


def test_comparison_figures_one_file_per_case_row_and_gate(tmp_path):
    from types import SimpleNamespace as NS

    rng = np.random.default_rng(4)
    nees = rng.chisquare(6, size=(5, 30))
    nis = rng.chisquare(3, size=(5, 30))
    mask = np.ones_like(nees, dtype=bool)
    cons = consistency.summarise(nees, mask, nis, mask)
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

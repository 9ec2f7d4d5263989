"""Tests of jaxtma.tuning_study: grids as banks, held-out evaluation, paired comparisons, the
study and ``jaxtma tune`` end to end (small sizes)."""

import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import families, tune, tuning_study
from jaxtma.filters import IMM, UKF
from jaxtma.params import make_params

T = 48
FAMILY = families.mixed(0.5, T)
SMOOTH = tune.LossSettings(temperature_scale=10.0, gate_temperature=3.0, horizon=None)


def test_spearman_against_closed_forms():
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert tuning_study.spearman(x, x**3) == pytest.approx(1.0)
    assert tuning_study.spearman(x, -x) == pytest.approx(-1.0)
    # 1 - 6 sum d^2 / (n (n^2 - 1)) with ranks [1,2,3,4,5] vs [2,1,4,3,5]: d^2 sum = 4.
    assert tuning_study.spearman(x, [2, 1, 4, 3, 5]) == pytest.approx(1 - 6 * 4 / (5 * 24))


def test_grid_axes_follow_the_schema():
    g = tuning_study.grid_axes(UKF(), 4)
    assert list(g) == ["fudge", "threshold"]
    np.testing.assert_allclose(g["fudge"], np.geomspace(1.0, 1e6, 4))
    gi = tuning_study.grid_axes(IMM(), 3)
    assert list(gi) == ["sigma_w_high", "rate_up"]
    with pytest.raises(ValueError, match="grid size"):
        tuning_study.grid_axes(UKF(), 1)


@pytest.mark.slow
def test_grid_and_evaluation_plumbing():
    base = make_params()
    grid = tuning_study.grid_search(
        UKF(),
        jax.random.PRNGKey(1),
        FAMILY,
        base,
        {"fudge": [1.0, 10.0], "threshold": [25.0, 35.0]},
        num_runs=4,
        num_samples=T,
        settings=SMOOTH,
        progress=False,
    )
    chex.assert_shape(grid.hard, (2, 2))
    assert np.all(np.isfinite(grid.soft)) and np.all(np.isfinite(grid.hard))
    assert np.isnan(grid.spearman) or -1.0 <= grid.spearman <= 1.0
    assert grid.best["fudge"] in (1.0, 10.0) and grid.best["threshold"] in (25.0, 35.0)
    assert grid.trajectory_steps == 4 * 4 * T
    imm = IMM()
    settings = {
        "default": (UKF(), base),
        "other": (UKF(), base._replace(fudge=jnp.asarray(3.0))),
        "imm": (imm, imm.default_params()),
    }
    ev = tuning_study.evaluate(jax.random.PRNGKey(2), FAMILY, settings, num_runs=8,
                               num_samples=T, progress=False)  # fmt: skip
    a = ev["default"]["all"]
    assert a["n"] == 8 and 0.0 <= a["fraction_converged"] <= 1.0
    assert ev["default"]["straight"]["n"] + ev["default"]["maneuvering"]["n"] == 8
    d = np.asarray(ev["default"]["delays"])
    assert a["mean"] == pytest.approx(d.mean())
    # The same held-out trajectories for every filter: the manoeuvre masks agree.
    assert ev["imm"]["maneuvering_mask"] == ev["default"]["maneuvering_mask"]
    c = tuning_study.compare(ev, "other", "default")
    assert c["mean_diff"] == pytest.approx(np.mean(np.asarray(ev["other"]["delays"]) - d))
    table = tuning_study.format_table(ev)
    assert "default" in table and "imm" in table


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ukf", "imm"])
def test_cli_tune_end_to_end(tmp_path, kind):
    from jaxtma import cli, io

    out, js = tmp_path / "tuned.json", tmp_path / "eval.json"
    rc = cli.main(
        ["tune", "--filter", kind, "--runs", "2", "--steps", "2", "--samples", str(T), "--grid",
         "2", "--eval-runs", "4", "--params-out", str(out), "--json", str(js), "--quiet"]
    )  # fmt: skip
    assert rc == 0
    filt, params = io.load_params(out)
    assert filt.kind == kind
    data = json.loads(out.read_text())
    assert set(data["evaluation"]["table"]) == {"default", "tuned", "grid"}
    assert "spearman_soft_vs_hard" in json.loads(js.read_text())["grid"]
    assert cli.main(["tune", "--runs", "0"]) == 2

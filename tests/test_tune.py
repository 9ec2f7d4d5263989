"""Tests of jaxtma.tune: parametrisation, gradients against finite differences, the optax loop,
grid and evaluation plumbing, and the CLI (small sizes, reference kernel)."""

import json
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import families, montecarlo, tune
from jaxtma.params import FilterConfig, make_params

T = 48  # short runs: the mixed family puts the onset at samples 20..28
FAMILY = families.mixed(0.5, T)
KEYS = montecarlo.trajectory_keys(jax.random.PRNGKey(3), 0, 3)
SMOOTH = tune.LossSettings(temperature_scale=10.0, gate_temperature=3.0, horizon=None)


def _loss(names, settings=SMOOTH, base=None):
    base = base or make_params()
    loss = tune.make_loss(
        FAMILY, base, names=names, num_samples=T, settings=settings, backend="reference"
    )
    args = (
        KEYS,
        tune.violation_temperatures(settings.temperature_scale),
        jnp.asarray(settings.gate_temperature),
    )
    return loss, tune.to_unconstrained(base, names), args


def test_parametrisation_round_trip_and_bounds():
    base = make_params(fudge=7.0, threshold=25.0, sigma_w=0.1, alpha=0.8)
    theta = tune.to_unconstrained(base, tune.TUNABLE)
    back = tune.from_unconstrained(theta, make_params(), tune.TUNABLE)
    for n, v in (("fudge", 7.0), ("threshold", 25.0), ("sigma_w", 0.1), ("alpha", 0.8)):
        np.testing.assert_allclose(float(getattr(back, n)), v, rtol=1e-12)
    # Extreme theta stays inside the documented ranges: f > 1, 0 < alpha < sqrt(beta).
    p = tune.from_unconstrained(jnp.array([-50.0, 0.0, 0.0, 50.0]), base, tune.TUNABLE)
    assert float(p.fudge) >= 1.0 and float(p.alpha) <= math.sqrt(2.0)
    with pytest.raises(ValueError, match="tuned names"):
        tune.to_unconstrained(base, ("fudge", "beta"))


def test_gradients_match_central_differences_float64():
    names = ("fudge", "threshold")
    loss, theta, args = _loss(names)
    f = jax.jit(loss)
    v_fwd, g_fwd = jax.jit(tune.value_and_grad(loss, "forward"))(theta, *args)
    v_rev, g_rev = jax.jit(tune.value_and_grad(loss, "reverse"))(theta, *args)
    h = 1e-5
    fd = np.array(
        [(f(theta + h * e, *args) - f(theta - h * e, *args)) / (2 * h) for e in np.eye(len(names))]
    )
    assert np.all(np.abs(fd) > 1e-3), fd  # the check is not vacuous
    np.testing.assert_allclose(float(v_fwd), float(f(theta, *args)), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g_fwd), fd, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(g_rev), fd, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(g_fwd), np.asarray(g_rev), rtol=1e-8)
    assert float(v_rev) == pytest.approx(float(v_fwd), rel=1e-12)


@pytest.mark.slow
def test_straight_through_is_hard_forward_with_soft_backward():
    st = SMOOTH._replace(gate="straight_through")
    names = ("fudge", "threshold")
    loss_st, theta, args = _loss(names, st)
    loss_soft, _, _ = _loss(names, SMOOTH)
    v_st, g_st = jax.jit(tune.value_and_grad(loss_st, "forward"))(theta, *args)
    _, g_soft = jax.jit(tune.value_and_grad(loss_soft, "forward"))(theta, *args)
    # Forward value: the hard-gate filter's soft metric.
    params = tune.from_unconstrained(theta, make_params(), names)
    s, _ = tune.simulate_summaries(
        KEYS, FAMILY, params, FilterConfig(gate="hard"), T, args[1], None, "reference"
    )
    hard_value = float(jnp.mean(s.soft_convergence[:, 3] - s.k0))
    np.testing.assert_allclose(float(v_st), hard_value, rtol=1e-10)
    assert np.all(np.isfinite(np.asarray(g_st))) and float(jnp.linalg.norm(g_st)) > 0
    # Same soft backward rule, different forward trajectory: gradients differ but are close
    # in direction on these runs.
    assert not np.allclose(np.asarray(g_st), np.asarray(g_soft))


def test_validation_errors():
    with pytest.raises(ValueError, match="mode"):
        tune.optimise(make_params(), FAMILY, mode="sideways")
    with pytest.raises(ValueError, match="runs"):
        tune.optimise(make_params(), FAMILY, runs=0)
    with pytest.raises(ValueError, match="kind"):
        tune.LossSettings(kind="median").validate()
    with pytest.raises(ValueError, match="horizon"):
        tune.LossSettings(horizon=0).validate()
    with pytest.raises(ValueError, match="grid size"):
        tune.grid_axes(1)


@pytest.mark.slow
def test_gradients_four_parameters_match_central_differences():
    names = tune.TUNABLE
    loss, theta, args = _loss(names)
    f = jax.jit(loss)
    _, g = jax.jit(tune.value_and_grad(loss, "forward"))(theta, *args)
    h = 1e-5
    fd = np.array(
        [(f(theta + h * e, *args) - f(theta - h * e, *args)) / (2 * h) for e in np.eye(len(names))]
    )
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-3, atol=1e-6 * np.abs(fd).max())


@pytest.mark.slow
def test_optimise_loop_crn_and_validation(capsys):
    res = tune.optimise(
        make_params(),
        FAMILY,
        num_samples=T,
        runs=3,
        steps=3,
        key=jax.random.PRNGKey(0),
        fresh_batches=False,
        settings=SMOOTH,
        backend="reference",
        grad_cost=2.0,
        progress=True,
    )
    assert res.theta_path.shape == (4, 2) and res.loss.shape == (3,)
    assert np.all(np.isfinite(res.loss)) and res.path["fudge"][0] == pytest.approx(10.0)
    assert res.trajectory_steps == pytest.approx(3 * 3 * T * 2.0)
    assert not np.allclose(res.theta_path[0], res.theta_path[-1])  # it moved
    assert "tune step 3/3" in capsys.readouterr().err
    with pytest.raises(ValueError, match="mode"):
        tune.optimise(make_params(), FAMILY, mode="sideways")
    with pytest.raises(ValueError, match="runs"):
        tune.optimise(make_params(), FAMILY, runs=0)
    with pytest.raises(ValueError, match="kind"):
        tune.LossSettings(kind="median").validate()


@pytest.mark.slow
def test_loss_kinds_and_float32_smoke():
    base32 = make_params(dtype=jnp.float32)
    fam32 = families.mixed(0.5, T, jnp.float32)
    for kind in ("mean", "quantile", "post_maneuver"):
        settings = SMOOTH._replace(kind=kind, censor_penalty=1.0)
        loss = tune.make_loss(fam32, base32, num_samples=T, settings=settings, backend="reference")
        theta = tune.to_unconstrained(base32)
        v = jax.jit(loss)(
            theta, KEYS, tune.violation_temperatures(10.0, jnp.float32), jnp.float32(3.0)
        )
        assert v.dtype == jnp.float32 and np.isfinite(float(v))


def test_spearman_against_closed_forms():
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert tune.spearman(x, x**3) == pytest.approx(1.0)
    assert tune.spearman(x, -x) == pytest.approx(-1.0)
    # 1 - 6 sum d^2 / (n (n^2 - 1)) with ranks [1,2,3,4,5] vs [2,1,4,3,5]: d^2 sum = 4.
    assert tune.spearman(x, [2, 1, 4, 3, 5]) == pytest.approx(1 - 6 * 4 / (5 * 24))


@pytest.mark.slow
def test_grid_and_evaluation_plumbing():
    base = make_params()
    grid = tune.grid_search(
        jax.random.PRNGKey(1),
        FAMILY,
        base,
        [1.0, 10.0],
        [25.0, 35.0],
        num_runs=4,
        num_samples=T,
        settings=SMOOTH,
        backend="reference",
        progress=False,
    )
    chex.assert_shape(grid.hard, (2, 2))
    assert np.all(np.isfinite(grid.soft)) and np.all(np.isfinite(grid.hard))
    assert np.isnan(grid.spearman) or -1.0 <= grid.spearman <= 1.0
    assert grid.best in [(f, c) for f in (1.0, 10.0) for c in (25.0, 35.0)]
    assert grid.trajectory_steps == 4 * 4 * T
    settings = {"default": base, "other": base._replace(fudge=jnp.asarray(3.0))}
    ev = tune.evaluate(
        jax.random.PRNGKey(2),
        FAMILY,
        settings,
        num_runs=8,
        num_samples=T,
        backend="reference",
        progress=False,
    )
    a = ev["default"]["all"]
    assert a["n"] == 8 and 0.0 <= a["fraction_converged"] <= 1.0
    assert ev["default"]["straight"]["n"] + ev["default"]["maneuvering"]["n"] == 8
    d = np.asarray(ev["default"]["delays"])
    assert a["mean"] == pytest.approx(d.mean())
    c = tune.compare(ev, "other", "default")
    assert c["mean_diff"] == pytest.approx(np.mean(np.asarray(ev["other"]["delays"]) - d))
    assert "default" in tune.format_table(ev)


@pytest.mark.slow
def test_cli_tune_end_to_end(tmp_path):
    from jaxtma import cli, io

    out, js = tmp_path / "tuned.json", tmp_path / "eval.json"
    rc = cli.main(
        [
            "tune",
            "--runs",
            "2",
            "--steps",
            "2",
            "--samples",
            str(T),
            "--grid",
            "2",
            "--eval-runs",
            "4",
            "--backend",
            "reference",
            "--params-out",
            str(out),
            "--json",
            str(js),
            "--quiet",
        ]
    )
    assert rc == 0
    params, config = io.load_params(out)
    assert float(params.fudge) > 1.0 and config.gate == "hard"
    data = json.loads(out.read_text())
    assert set(data["evaluation"]["table"]) == {"default", "tuned", "grid"}
    assert "spearman_soft_vs_hard" in json.loads(js.read_text())["grid"]
    assert cli.main(["tune", "--runs", "0"]) == 2

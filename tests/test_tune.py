"""Tests of jaxtma.tune: parametrisation from the schemas, gradients against central finite
differences for the UKF, the EKF and the IMM, the optax loop (small sizes, reference kernel)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxtma import families, montecarlo, stats, summary, tune
from jaxtma.filters import EKF, IMM, UKF, Vmapped
from jaxtma.params import IMM_SCHEMA, UKF_SCHEMA, make_params

T = 48  # short runs: the mixed family puts the onset at samples 20..28
FAMILY = families.mixed(0.5, T)
KEYS = montecarlo.trajectory_keys(jax.random.PRNGKey(3), 0, 3)
SMOOTH = tune.LossSettings(temperature_scale=10.0, gate_temperature=3.0, horizon=None)
REF = Vmapped(UKF())
ALL_UKF = ("fudge", "threshold", "sigma_w", "alpha")


def _loss(names, settings=SMOOTH, base=None, filt=REF):
    base = base if base is not None else filt.default_params()
    loss = tune.make_loss(filt, FAMILY, base, names=names, num_samples=T, settings=settings)
    args = (
        KEYS,
        tune.violation_temperatures(settings.temperature_scale),
        jnp.asarray(settings.gate_temperature),
    )
    return loss, tune.to_unconstrained(filt.schema, base, names), args


def _central_differences(loss, theta, args, h=1e-5):
    f = jax.jit(loss)
    return np.array(
        [(f(theta + h * e, *args) - f(theta - h * e, *args)) / (2 * h) for e in np.eye(len(theta))]
    )


def test_parametrisation_round_trip_and_bounds():
    base = make_params(fudge=7.0, threshold=25.0, sigma_w=0.1, alpha=0.8)
    theta = tune.to_unconstrained(UKF_SCHEMA, base, ALL_UKF)
    alpha_logit = math.log(0.8 / (math.sqrt(2) - 0.8))
    expected = [math.log(6.0), math.log(25.0), math.log(0.1), alpha_logit]
    np.testing.assert_allclose(np.asarray(theta), expected, rtol=1e-12)
    back = tune.from_unconstrained(UKF_SCHEMA, theta, make_params(), ALL_UKF)
    for n, v in (("fudge", 7.0), ("threshold", 25.0), ("sigma_w", 0.1), ("alpha", 0.8)):
        np.testing.assert_allclose(float(getattr(back, n)), v, rtol=1e-12)
    # Extreme theta stays inside the documented ranges: f > 1, 0 < alpha < sqrt(beta).
    p = tune.from_unconstrained(UKF_SCHEMA, jnp.array([-50.0, 0.0, 0.0, 50.0]), base, ALL_UKF)
    assert float(p.fudge) >= 1.0 and float(p.alpha) <= math.sqrt(2.0)
    with pytest.raises(ValueError, match="tuned name 'fudge_factor'"):
        tune.to_unconstrained(UKF_SCHEMA, base, ("fudge_factor",))
    # The IMM: rates in log space, the initial probability as a logit in (0, 1).
    imm_base = IMM().make_params(rate_up=1e-4, initial_high_probability=0.25)
    names = ("rate_up", "initial_high_probability", "sigma_w_high")
    th = tune.to_unconstrained(IMM_SCHEMA, imm_base, names)
    np.testing.assert_allclose(float(th[0]), math.log(1e-4), rtol=1e-12)
    np.testing.assert_allclose(float(th[1]), math.log(0.25 / 0.75), rtol=1e-12)
    back = tune.from_unconstrained(IMM_SCHEMA, th, IMM().default_params(), names)
    np.testing.assert_allclose(float(back.rate_up), 1e-4, rtol=1e-12)
    np.testing.assert_allclose(float(back.initial_high_probability), 0.25, rtol=1e-12)


def test_gradients_match_central_differences_float64():
    # Forward mode, what the tuner uses; reverse mode is checked in the slow run (below).
    names = ("fudge", "threshold")
    loss, theta, args = _loss(names)
    f = jax.jit(loss)
    v_fwd, g_fwd = jax.jit(tune.value_and_grad(loss, "forward"))(theta, *args)
    fd = _central_differences(loss, theta, args)
    assert np.all(np.abs(fd) > 1e-3), fd  # the check is not vacuous
    np.testing.assert_allclose(float(v_fwd), float(f(theta, *args)), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g_fwd), fd, rtol=1e-3)


@pytest.mark.slow  # reverse mode's compilation, ~30 s: the default run stays under 10 min
def test_reverse_mode_gradients_match_forward_mode_and_central_differences():
    names = ("fudge", "threshold")
    loss, theta, args = _loss(names)
    v_fwd, g_fwd = jax.jit(tune.value_and_grad(loss, "forward"))(theta, *args)
    v_rev, g_rev = jax.jit(tune.value_and_grad(loss, "reverse"))(theta, *args)
    fd = _central_differences(loss, theta, args)
    np.testing.assert_allclose(np.asarray(g_rev), fd, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(g_fwd), np.asarray(g_rev), rtol=1e-8)
    assert float(v_rev) == pytest.approx(float(v_fwd), rel=1e-12)


@pytest.mark.slow  # over 30 s on 2 cores: the default run stays under 10 min
def test_imm_gradients_match_central_differences():
    """Every IMM leaf that the schema makes tunable has a correct forward-mode gradient."""
    names = ("sigma_w", "sigma_w_high", "rate_up", "rate_down", "initial_high_probability")
    filt = IMM()
    loss, theta, args = _loss(names, filt=filt)
    _, g = jax.jit(tune.value_and_grad(loss, "forward"))(theta, *args)
    fd = _central_differences(loss, theta, args)
    assert np.all(np.isfinite(fd)) and np.abs(fd).max() > 1e-3, fd
    np.testing.assert_allclose(np.asarray(g), fd, rtol=2e-3, atol=1e-6 * np.abs(fd).max())


@pytest.mark.slow
def test_ekf_gradients_match_central_differences():
    names = ("fudge", "threshold", "sigma_w")
    loss, theta, args = _loss(names, filt=EKF())
    _, g = jax.jit(tune.value_and_grad(loss, "forward"))(theta, *args)
    fd = _central_differences(loss, theta, args)
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-3, atol=1e-6 * np.abs(fd).max())


@pytest.mark.slow
def test_straight_through_is_hard_forward_with_soft_backward():
    st = SMOOTH._replace(gate="straight_through")
    names = ("fudge", "threshold")
    loss_st, theta, args = _loss(names, st)
    loss_soft, _, _ = _loss(names, SMOOTH)
    v_st, g_st = jax.jit(tune.value_and_grad(loss_st, "forward"))(theta, *args)
    _, g_soft = jax.jit(tune.value_and_grad(loss_soft, "forward"))(theta, *args)
    # Forward value: the hard-gate filter's soft metric.
    params = tune.from_unconstrained(UKF_SCHEMA, theta, make_params(), names)
    s, _ = tune.batch_summaries(REF, KEYS, FAMILY, params, T, args[1], None)
    hard_value = float(jnp.mean(s.soft_convergence[:, 3] - s.k0))
    np.testing.assert_allclose(float(v_st), hard_value, rtol=1e-10)
    assert np.all(np.isfinite(np.asarray(g_st))) and float(jnp.linalg.norm(g_st)) > 0
    assert not np.allclose(np.asarray(g_st), np.asarray(g_soft))


def test_validation_errors():
    with pytest.raises(ValueError, match="mode"):
        tune.optimise(REF, FAMILY, mode="sideways")
    with pytest.raises(ValueError, match="runs"):
        tune.optimise(REF, FAMILY, runs=0)
    with pytest.raises(ValueError, match="kind"):
        tune.LossSettings(kind="median").validate()
    with pytest.raises(ValueError, match="horizon"):
        tune.LossSettings(horizon=0).validate()
    with pytest.raises(ValueError, match="tuned name 'fudge'"):
        tune.optimise(IMM(), FAMILY, names=("fudge",))
    with pytest.raises(ValueError, match="learning_rate"):
        tune.default_optimizer(-1.0)


@pytest.mark.slow
def test_gradients_four_parameters_match_central_differences():
    loss, theta, args = _loss(ALL_UKF)
    _, g = jax.jit(tune.value_and_grad(loss, "forward"))(theta, *args)
    fd = _central_differences(loss, theta, args)
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-3, atol=1e-6 * np.abs(fd).max())


@pytest.mark.slow
def test_optimise_loop_crn_and_a_custom_optax_transformation():
    res = tune.optimise(
        REF,
        FAMILY,
        num_samples=T,
        runs=3,
        steps=3,
        key=jax.random.PRNGKey(0),
        fresh_batches=False,
        settings=SMOOTH,
        grad_cost=2.0,
        progress=False,
    )
    assert res.theta_path.shape == (4, 2) and res.loss.shape == (3,)
    assert np.all(np.isfinite(res.loss)) and res.path["fudge"][0] == pytest.approx(10.0)
    assert res.trajectory_steps == pytest.approx(3 * 3 * T * 2.0)
    assert not np.allclose(res.theta_path[0], res.theta_path[-1])  # it moved
    assert res.filter == REF
    # Any GradientTransformation: plain SGD with a tiny step barely moves theta.
    sgd = tune.optimise(
        REF, FAMILY, num_samples=T, runs=3, steps=2, fresh_batches=False, settings=SMOOTH,
        optimizer=optax.sgd(1e-9), grad_cost=2.0, progress=False,
    )  # fmt: skip
    np.testing.assert_allclose(sgd.theta_path[-1], sgd.theta_path[0], atol=1e-6)
    # The IMM by the same loop.
    imm = tune.optimise(
        IMM(), FAMILY, num_samples=T, runs=3, steps=2, settings=SMOOTH, grad_cost=2.0,
        progress=False,
    )  # fmt: skip
    assert set(imm.path) == {"sigma_w_high", "rate_up"} and np.all(np.isfinite(imm.loss))


@pytest.mark.slow
def test_loss_kinds_and_float32_smoke():
    base32 = make_params(dtype=jnp.float32)
    fam32 = families.mixed(0.5, T, jnp.float32)
    for kind in ("mean", "quantile", "post_maneuver"):
        settings = SMOOTH._replace(kind=kind, censor_penalty=1.0)
        loss = tune.make_loss(REF, fam32, base32, num_samples=T, settings=settings)
        theta = tune.to_unconstrained(UKF_SCHEMA, base32, ("fudge", "threshold"))
        v = jax.jit(loss)(
            theta, KEYS, tune.violation_temperatures(10.0, jnp.float32), jnp.float32(3.0)
        )
        assert v.dtype == jnp.float32 and np.isfinite(float(v))


# ------------------------------------------------------------------------- the global search


def test_search_coordinates_are_log10_on_log_axes():
    axes = (tune.Axis("x", 1e-3, 1e3, True), tune.Axis("y", -1.0, 1.0, False))
    z = tune.search_coordinates(axes, np.array([[1e-3, -1.0], [100.0, 0.25]]))
    np.testing.assert_allclose(z, [[-3.0, -1.0], [2.0, 0.25]], rtol=1e-12)


def test_sobol_points_cover_log_axes():
    axes = (tune.Axis("fudge", 1.0, 1e8, True), tune.Axis("p", 0.1, 0.5, False))
    pts = tune.sobol_points(axes, 256, seed=0)
    assert pts.shape == (256, 2)
    assert pts[:, 0].min() >= 1.0 and pts[:, 0].max() <= 1e8
    # Log-uniform: every decade of the fudge axis holds about 1/8 of the points.
    counts = np.histogram(np.log10(pts[:, 0]), bins=8, range=(0, 8))[0]
    assert counts.min() >= 24 and counts.max() <= 40
    assert np.all((pts[:, 1] >= 0.1) & (pts[:, 1] <= 0.5))


def test_search_axes():
    axes = tune.search_axes(UKF(statistic="ewma"))
    assert [a.key for a in axes] == list(UKF(statistic="ewma").search_names)
    assert [a.key for a in tune.search_axes(Vmapped(EKF()))] == ["fudge", "threshold", "sigma_w"]
    # Every filter's default tuned and searched keys are keys of its own schema.
    for filt in (UKF(), UKF(statistic="ewma"), EKF(), IMM(), Vmapped(UKF())):
        keys = {f.key for f in filt.schema.fields}
        assert set(filt.tuned_names) <= keys and set(filt.search_names) <= keys
    assert axes[0] == tune.Axis("fudge", 1.0, 1e8, True)
    assert [a.key for a in tune.search_axes(IMM())][2] == "rate_up"
    with pytest.raises(ValueError, match="fudge"):
        tune.search_axes(UKF(), ranges={"fudge": (0.5, 10.0)})


def _metrics(mean, straight_p90, false_alarm_rate, nonfinite=0):
    return stats.MemberMetrics(
        delays=stats.Delays(n=10, mean=mean),
        straight=stats.Delays(n=5, p90_at_bound=straight_p90),
        false_alarm_rate=false_alarm_rate,
        nonfinite=nonfinite,
    )


def test_objective_penalties_closed_forms():
    ref = _metrics(40.0, 28.0, 0.005)
    c = tune.Constraints()
    assert tune.objective(_metrics(30.0, 29.0, 0.009), ref, c) == 30.0  # 29 / 28 < 1.05
    # p90 31 / 28 = 1.107: 1000 * (1.107 - 1.05); false alarms 0.02: 1000 * 100 * 0.01.
    assert tune.objective(_metrics(30.0, 31.0, 0.009), ref, c) == pytest.approx(
        30.0 + 1000.0 * (31.0 / 28.0 - 1.05)
    )
    assert tune.objective(_metrics(30.0, 29.0, 0.02), ref, c) == pytest.approx(1030.0)
    assert tune.objective(_metrics(30.0, 29.0, 0.009, nonfinite=3), ref, c) == 1030.0
    # Empty counts are None: no counted samples, no straight runs -> nothing to exceed.
    assert tune.objective(_metrics(30.0, None, None), _metrics(40.0, None, None), c) == 30.0


def test_nees_outlier_constraint_excludes_a_violating_setting():
    ref = _metrics(40.0, 28.0, 0.005)._replace(nees_outlier_fraction=0.04, nees_peak_p99=100.0)
    good = _metrics(30.0, 28.0, 0.005)._replace(nees_outlier_fraction=0.04, nees_peak_p99=300.0)
    # Faster, but 5 % more outliers than the reference: loses against a slower feasible one.
    bad = _metrics(10.0, 28.0, 0.005)._replace(nees_outlier_fraction=0.042, nees_peak_p99=50.0)
    c = tune.Constraints()
    assert tune.objective(good, ref, c) == 30.0
    assert tune.objective(bad, ref, c) == pytest.approx(10.0 + 1000.0 * (1.0 + 0.05))
    assert tune.objective(bad, ref, c) > tune.objective(good, ref, c)
    assert tune.objective(bad, ref, c._replace(nees_outlier_ratio=None)) == 10.0  # off
    assert tune.objective(bad, ref, c._replace(nees_outlier_ratio=1.1)) == 10.0
    # The optional peak constraint: 300 / 100 = 3 > 2.
    peak = c._replace(nees_peak_ratio=2.0)
    assert tune.objective(good, ref, peak) == pytest.approx(30.0 + 1000.0 * (1.0 + 1.0))
    assert tune.objective(bad, ref, peak) == pytest.approx(10.0 + 1000.0 * 1.05)
    # A reference without outliers: any outlier is a (unit) violation; no samples: nothing.
    clean = ref._replace(nees_outlier_fraction=0.0)
    assert tune.objective(good, clean, c) == pytest.approx(30.0 + 2000.0)
    assert tune.objective(good._replace(nees_outlier_fraction=None), ref, c) == 30.0
    for bad_c in (
        c._replace(nees_outlier_ratio=0.0),
        c._replace(nees_peak_ratio=float("nan")),
        c._replace(nees_outlier_floor=1.0),
        c._replace(nees_outlier_floor=-0.1),
    ):
        with pytest.raises(ValueError, match="nees_"):
            bad_c.validate()


def test_nees_outlier_floor_passes_a_consistent_setting():
    # The reference below the nominal 0.5 % tail: with a floor at the nominal tail, a setting at
    # 0.49 % passes and one at 0.6 % (over both the floor and the reference) fails.
    assert tune.Constraints().nees_outlier_floor is None  # off by default since 0.4.2
    ref = _metrics(40.0, 28.0, 0.005)._replace(nees_outlier_fraction=0.0042)
    c = tune.Constraints(nees_outlier_floor=1 - summary.NEES_OUTLIER_PROBABILITY)
    consistent = _metrics(30.0, 28.0, 0.005)._replace(nees_outlier_fraction=0.0049)
    over = _metrics(30.0, 28.0, 0.005)._replace(nees_outlier_fraction=0.006)
    assert tune.objective(consistent, ref, c) == 30.0
    assert tune.objective(over, ref, c) == pytest.approx(30.0 + 1000.0 * (1.0 + 0.006 / 0.0042 - 1))
    # Without the floor (the default) the same setting is a (small) violation.
    assert tune.objective(consistent, ref, tune.Constraints()) == pytest.approx(
        30.0 + 1000.0 * (1.0 + 0.0049 / 0.0042 - 1)
    )
    # The floor never loosens a reference above it: 4 % against 4.2 % is judged by the ratio.
    high = ref._replace(nees_outlier_fraction=0.04)
    assert tune.objective(over._replace(nees_outlier_fraction=0.042), high, c) > 1000.0


def test_inflate_process_noise_scales_only_the_process_noise():
    # Every process-noise std times the factor (capped at its allowed maximum), every other
    # leaf bit for bit; scalar and bank leaves alike, dtype kept.
    from jaxtma.filters import MixedIMM

    for filt in (UKF(), IMM(), MixedIMM(modes=3)):
        p = filt.make_params(dtype=jnp.float32)
        out = tune.inflate_process_noise(filt, p, 2.0)
        marked = {f.name for f in filt.schema.fields if f.process_noise}
        assert "sigma_w" in marked
        for f in filt.schema.fields:
            a, b = getattr(p, f.name), getattr(out, f.name)
            assert b.dtype == a.dtype
            if f.name in marked:
                np.testing.assert_allclose(b, 2.0 * np.asarray(a), rtol=1e-7)
            else:
                assert np.array_equal(a, b), f.name
    bank = UKF().make_params(sigma_w=900.0)
    assert float(tune.inflate_process_noise(UKF(), bank, 3.0).sigma_w) == 1e3  # the cap
    imm = set(f.key for f in IMM_SCHEMA.fields if f.process_noise)
    assert imm == {"sigma_w", "sigma_w_high"}
    with pytest.raises(ValueError, match="factor"):
        tune.inflate_process_noise(UKF(), bank, 0.0)


@pytest.mark.slow  # over 30 s on 2 cores: the default run stays under 10 min
def test_ewma_parameters_gradients_match_central_differences():
    names = ("forgetting", "weight_range", "weight_bearing", "threshold")
    filt = Vmapped(UKF(statistic="ewma"))
    base = filt.make_params(threshold=6.0)
    loss, theta, args = _loss(names, base=base, filt=filt)
    _, g = jax.jit(tune.value_and_grad(loss, "forward"))(theta, *args)
    fd = _central_differences(loss, theta, args)
    assert np.abs(fd).max() > 1e-3, fd
    np.testing.assert_allclose(np.asarray(g), fd, rtol=2e-3, atol=1e-6 * np.abs(fd).max())


@pytest.mark.slow
def test_search_end_to_end_tiny():
    res = tune.search(
        [UKF(min_on=2), IMM()], FAMILY, num_samples=T, points=6, global_runs=4, top=1, steps=2,
        refine_runs=2, selection_runs=4, progress=False,
    )  # fmt: skip
    assert len(res.landscape) == 2 and res.landscape[0]["points"].shape == (6, 3)
    # A global start and its refinement per structure, each also with its process noise
    # scaled by every factor of DEFAULT_INFLATIONS.
    assert len(res.candidates) == 4 * (1 + len(tune.DEFAULT_INFLATIONS))
    stages = sorted((c.stage, c.inflation) for c in res.candidates if c.filter == UKF(min_on=2))
    assert stages == sorted((s, m) for s in ("global", "refined")
                            for m in (1.0, *tune.DEFAULT_INFLATIONS))  # fmt: skip
    refined = {c.inflation: c.params for c in res.candidates
               if c.filter == IMM() and c.stage == "refined"}  # fmt: skip
    np.testing.assert_allclose(refined[2.0].sigma_w_high, 2.0 * refined[1.0].sigma_w_high,
                               rtol=1e-12)  # fmt: skip
    np.testing.assert_array_equal(refined[2.0].rate_up, refined[1.0].rate_up)
    objs = [c.objective for c in res.candidates]
    assert objs == sorted(objs) and res.best is res.candidates[0]
    assert res.cost["global"] == 2 * 6 * 4 * T and res.cost["refine"] > 0
    assert res.grid_equivalent > 0 and res.seconds["total"] > 0


def test_parse_budget_forms_and_refusals():
    assert tune.parse_budget("5m") == ("minutes", 5.0)
    assert tune.parse_budget(" 90s ") == ("minutes", 1.5)
    assert tune.parse_budget("1.5h") == ("minutes", 90.0)
    assert tune.parse_budget("10min") == ("minutes", 10.0)
    assert tune.parse_budget("2e9") == ("steps", 2e9)
    for bad in ("", "m", "5x", "-3m", "0", "inf", "nan", "five minutes"):
        with pytest.raises(ValueError, match="budget"):
            tune.parse_budget(bad)


from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@given(st.text(max_size=12))
def test_parse_budget_never_returns_a_non_positive_value(text):
    try:
        kind, value = tune.parse_budget(text)
    except ValueError as err:
        assert "budget" in str(err)
        return
    assert kind in ("minutes", "steps") and math.isfinite(value) and value > 0

"""The batch-last fast kernels against the single-trajectory reference (ukf + summary)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import montecarlo, scenario, summary
from jaxtma.detect import FilterConfig
from jaxtma.filters import UKF, Vmapped, ukf
from jaxtma.filters import fast_ukf as fast
from jaxtma.params import FilterParams, make_params
from jaxtma.scenario import Measurements

T = 320  # covers scenario 2's turn (onset 300, end 312)


def _stack(scenarios):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *scenarios)


def _geometries(dtype=None):
    """Scenarios 1 and 2 and awkward geometries (one trajectory each)."""
    return [
        scenario.scenario1(dtype=dtype),
        scenario.scenario2(dtype=dtype),
        # Passes almost directly below the observer near sample 50 (1.7 m horizontal offset).
        scenario.make_scenario(
            range_m=583.1,
            bearing_deg=89.8,
            elevation_deg=59.04,
            course_deg=270.0,
            speed_mps=5.0,
            dtype=dtype,
        ),
        # Bearings across north, turning.
        scenario.make_scenario(
            range_m=2000.0,
            bearing_deg=358.0,
            elevation_deg=80.0,
            course_deg=90.0,
            speed_mps=8.0,
            maneuver_onset=150,
            next_course_deg=10.0,
            turn_rate_deg_s=2.0,
            dtype=dtype,
        ),
        # Long range, shallow, slow target; observer turning.
        scenario.make_scenario(
            range_m=20000.0,
            bearing_deg=200.0,
            elevation_deg=95.0,
            course_deg=30.0,
            speed_mps=3.0,
            observer_turn_onset=100,
            observer_next_course_deg=180.0,
            observer_turn_rate_deg_s=1.0,
            dtype=dtype,
        ),
        # Close, deep, fast, matched random acceleration.
        scenario.make_scenario(
            range_m=300.0,
            bearing_deg=120.0,
            elevation_deg=20.0,
            course_deg=300.0,
            speed_mps=15.0,
            sigma_accel_mps2=0.05,
            dtype=dtype,
        ),
    ]


def _batch(reps, dtype=None, seed=0):
    geoms = _geometries(dtype)
    scen = _stack([g for g in geoms for _ in range(reps)])
    keys = montecarlo.trajectory_keys(jax.random.PRNGKey(seed), 0, len(geoms) * reps)
    return keys, scen


def _reference(
    keys, scen, params, config, num_samples, temperatures=summary.DEFAULT_TEMPERATURES, horizon=None
):
    # The batched reference is a filter value too: Vmapped(UKF(...)).
    filt = Vmapped(UKF(*config))
    fn = jax.jit(lambda k, s, p, t: filt.summaries(k, s, p, num_samples, t, horizon))
    return fn(keys, scen, params, jnp.asarray(temperatures))


def _fast(
    keys, scen, params, config, num_samples, temperatures=summary.DEFAULT_TEMPERATURES, horizon=None
):
    filt = UKF(*config)
    fn = jax.jit(lambda k, s, p, t: filt.summaries(k, s, p, num_samples, t, horizon))
    return fn(keys, scen, params, jnp.asarray(temperatures))


def _assert_summaries_equal(a, b, rtol):
    for name in summary.TrajectorySummary._fields:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.shape == y.shape and x.dtype == y.dtype, name
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=rtol, atol=0, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


def test_atan2_accuracy_and_quadrants():
    rng = np.random.default_rng(1)
    n = 100_000
    y = rng.normal(size=n) * np.exp(3 * rng.normal(size=n))
    x = rng.normal(size=n) * np.exp(3 * rng.normal(size=n))
    special_y = np.array([0.0, 0.0, -0.0, 1.0, -1.0, 1.0, -1.0, 1e-300, 3.0])
    special_x = np.array([0.0, -1.0, -1.0, 0.0, 0.0, 1.0, -1.0, 1.0, 3.0])
    y, x = np.concatenate([special_y, y]), np.concatenate([special_x, x])
    for dtype, tol in ((np.float64, 4e-16), (np.float32, 4e-7)):
        yd, xd = y.astype(dtype), x.astype(dtype)
        got = np.asarray(fast.atan2(jnp.asarray(yd), jnp.asarray(xd))).astype(np.float64)
        want = np.arctan2(yd, xd).astype(np.float64)
        err = np.abs(got - want) / np.maximum(np.abs(want), np.finfo(dtype).tiny)
        assert err.max() < tol, (dtype, err.max())
    # Exact derivative, finite at the origin.
    g = jax.grad(lambda v: fast.atan2(v[0], v[1]))(jnp.array([0.3, -0.7]))
    np.testing.assert_allclose(g, [-0.7 / 0.58, -0.3 / 0.58], rtol=1e-14)
    assert np.all(np.isfinite(jax.grad(lambda v: fast.atan2(v[0], v[1]))(jnp.zeros(2))))


@pytest.mark.slow  # ~25 s: the default run stays under 10 minutes on 2 cores
def test_summaries_match_reference_soft_gate():
    keys, scen = _batch(4)
    params = make_params()
    config = FilterConfig(gate="soft")
    a = _fast(keys, scen, params, config, T)
    b = _reference(keys, scen, params, config, T)
    chex.assert_tree_shape_prefix(a, (keys.shape[0],))
    _assert_summaries_equal(a, b, rtol=1e-9)
    # The soft gate actually switches (the comparison is not trivial).
    assert float(jnp.max(a.gate_fraction)) > 0.01


@pytest.mark.slow  # over 30 s on 2 cores: the default run stays under 10 min
def test_summaries_match_reference_detector_off_with_horizon():
    keys, scen = _batch(3, seed=3)
    params = make_params(sigma_w=0.1)
    config = FilterConfig(detector="off")
    temps = jnp.array([0.01, 0.2, 0.005])
    a = _fast(keys, scen, params, config, T, temps, horizon=50)
    b = _reference(keys, scen, params, config, T, temps, horizon=50)
    _assert_summaries_equal(a, b, rtol=1e-9)


_HARD = {}


def _hard_batch(dtype=None):
    n = 300
    keys = montecarlo.trajectory_keys(jax.random.PRNGKey(7), 0, n)
    return keys, _stack([scenario.scenario2(dtype=dtype)] * n)


def _hard_fast64():
    if "fast" not in _HARD:
        keys, scen = _hard_batch()
        _HARD["fast"] = _fast(keys, scen, make_params(), FilterConfig(), T)
    return _HARD["fast"]


@pytest.mark.slow
def test_hard_gate_decisions_rarely_differ():
    keys, scen = _hard_batch()
    params = make_params()
    config = FilterConfig()
    a = _hard_fast64()
    b = _reference(keys, scen, params, config, T)
    assert float(jnp.mean(a.gate_fraction)) > 0.005  # the gate does come on
    # A trajectory differs if any gate decision differs (shows in these counts).
    differ = (
        (np.asarray(a.false_alarms) != np.asarray(b.false_alarms))
        | (np.abs(np.asarray(a.gate_fraction) - np.asarray(b.gate_fraction)) > 0)
        | (np.asarray(a.detection_delay) != np.asarray(b.detection_delay))
    )
    assert differ.sum() <= 1, differ.sum()
    same = ~differ
    np.testing.assert_allclose(
        np.asarray(a.position_rmse)[same], np.asarray(b.position_rmse)[same], rtol=1e-9
    )
    np.testing.assert_array_equal(
        np.asarray(a.convergence_sample)[same], np.asarray(b.convergence_sample)[same]
    )


def test_histories_with_missing_samples_and_uneven_dt():
    keys, scen = _batch(2, seed=11)
    _, meas = jax.vmap(scenario.simulate, in_axes=(0, 0, None))(keys, scen, 300)
    B = meas.z.shape[0]
    rng = np.random.default_rng(5)
    z = np.array(meas.z)
    z[rng.random(z.shape[:2]) < 0.08, rng.integers(0, 3)] = np.nan  # a component missing
    z[:, 0, :] = np.nan  # first sample missing everywhere: initialisation waits
    z[0, :5, :] = np.nan
    dt = 0.5 + rng.random((B, 300))
    time = np.cumsum(dt, axis=1) - dt[:, :1]
    meas = meas._replace(z=jnp.asarray(z), time=jnp.asarray(time))
    params = make_params()
    config = FilterConfig(gate="soft", detector="bearing", min_on=3)
    est_f, info_f = jax.jit(lambda p, m: fast.filter_batch(p, m, config))(params, meas)
    est_r, info_r = jax.jit(jax.vmap(lambda p, m: ukf.run_filter(p, m, config), in_axes=(None, 0)))(
        params, meas
    )
    for name in ("fused", "initialised", "repaired"):
        np.testing.assert_array_equal(getattr(info_f, name), getattr(info_r, name), name)
    assert not np.asarray(info_f.fused).all() and np.asarray(info_f.fused).any()

    def close(a, b, name):
        a, b = np.asarray(a), np.asarray(b)
        assert np.all(np.isfinite(a)), name
        scale = np.max(np.abs(b), axis=1, keepdims=True) + 1e-300  # per trajectory, component
        worst = float(np.max(np.abs(a - b) / scale))
        assert worst <= 1e-9, (name, worst)

    close(est_f.x, est_r.x, "x")
    close(est_f.P, est_r.P, "P")
    for name in ("innovation", "innovation_cov", "nis", "statistic", "gate"):
        close(getattr(info_f, name), getattr(info_r, name), name)


@pytest.mark.slow  # ~25 s: the default run stays under 10 minutes on 2 cores
def test_joseph_repairs_match_reference():
    # A strongly negative beta (central covariance weight) makes the standard update lose
    # positive definiteness at some steps: the Joseph branch runs (and its operands, passed
    # to the cond as tuples of vectors, are the right ones) exactly where the reference's does.
    keys, scen = _batch(1, seed=3)
    _, meas = jax.vmap(scenario.simulate, in_axes=(0, 0, None))(keys, scen, 120)
    params = make_params()._replace(beta=jnp.asarray(-8.0))
    config = FilterConfig()
    est_f, info_f = jax.jit(lambda p, m: fast.filter_batch(p, m, config))(params, meas)
    est_r, info_r = jax.jit(jax.vmap(lambda p, m: ukf.run_filter(p, m, config), in_axes=(None, 0)))(
        params, meas
    )
    repaired = np.asarray(info_f.repaired)
    np.testing.assert_array_equal(repaired, np.asarray(info_r.repaired))
    assert repaired.sum() >= 2, repaired.sum(axis=1)  # the branch is exercised
    for a, b, name in ((est_f.x, est_r.x, "x"), (est_f.P, est_r.P, "P")):
        a, b = np.asarray(a), np.asarray(b)
        chex.assert_tree_all_finite(a)
        scale = np.max(np.abs(b), axis=1, keepdims=True) + 1e-300  # per trajectory, component
        worst = float(np.max(np.abs(a - b) / scale))
        assert worst <= 1e-9, (name, worst)


def test_float32_smoke():
    keys, scen32 = _hard_batch(jnp.float32)
    a = _fast(keys, scen32, make_params(dtype=jnp.float32), FilterConfig(), T)
    b = _hard_fast64()
    assert a.soft_convergence.dtype == jnp.float32
    assert int(jnp.sum(a.nonfinite)) == 0
    for leaf in jax.tree_util.tree_leaves(a):
        assert np.all(np.isfinite(np.asarray(leaf, dtype=np.float64)))
    # float32 draws other noise than float64: compare the distributions.
    for name in ("position_rmse", "velocity_rmse", "mean_nis", "gate_fraction"):
        ma, mb = float(jnp.mean(getattr(a, name))), float(jnp.mean(getattr(b, name)))
        assert abs(ma - mb) <= 0.05 * abs(mb), (name, ma, mb)
    total_a = np.asarray(a.convergence_sample[:, 3])
    total_b = np.asarray(b.convergence_sample[:, 3])
    assert abs(np.median(total_a) - np.median(total_b)) <= 5


def _soft_loss(run, keys, scen, config):
    def loss(fudge, threshold):
        params = make_params()._replace(fudge=fudge, threshold=threshold)
        s = run(keys, scen, params)
        return jnp.mean(s.soft_convergence[:, 3] - s.k0)

    return loss


@pytest.mark.slow  # ~30 s; tuning differentiates the reference: default run under 10 min
def test_gradients_match_reference():
    keys, scen = _batch(1, seed=4)
    config = FilterConfig(gate="soft")
    loss_f = _soft_loss(lambda k, s, p: fast.run_summaries(k, s, p, config, T), keys, scen, config)
    loss_r = _soft_loss(
        lambda k, s, p: Vmapped(UKF(*config)).summaries(k, s, p, T), keys, scen, config
    )
    primals = (jnp.asarray(10.0), jnp.asarray(30.578))
    tangents = (jnp.asarray(1.0), jnp.asarray(-0.5))
    val_f, jvp_f = jax.jit(lambda p, t: jax.jvp(loss_f, p, t))(primals, tangents)
    val_r, jvp_r = jax.jit(lambda p, t: jax.jvp(loss_r, p, t))(primals, tangents)
    np.testing.assert_allclose(val_f, val_r, rtol=1e-9)
    np.testing.assert_allclose(jvp_f, jvp_r, rtol=1e-7)
    assert abs(float(jvp_f)) > 0


@pytest.mark.slow
def test_reverse_mode_gradient_is_finite_and_matches_jvp():
    keys, scen = _batch(1, seed=4)
    config = FilterConfig(gate="straight_through")
    loss_f = _soft_loss(lambda k, s, p: fast.run_summaries(k, s, p, config, T), keys, scen, config)
    primals = (jnp.asarray(10.0), jnp.asarray(30.578))
    tangents = (jnp.asarray(1.0), jnp.asarray(-0.5))
    _, jvp_f = jax.jit(lambda p, t: jax.jvp(loss_f, p, t))(primals, tangents)
    g = jax.jit(jax.grad(loss_f, argnums=(0, 1)))(*primals)
    assert all(np.isfinite(np.asarray(v)) for v in g)
    np.testing.assert_allclose(g[0] * tangents[0] + g[1] * tangents[1], jvp_f, rtol=1e-7)


@pytest.mark.slow
def test_straight_through_gate_and_filter_bank_vmap():
    keys, scen = _batch(2, seed=9)
    config = FilterConfig(gate="straight_through", min_on=2)
    bank = make_params()._replace(fudge=jnp.array([5.0, 10.0, 20.0]))
    axes = FilterParams(*[0 if n == "fudge" else None for n in FilterParams._fields])
    a = jax.jit(jax.vmap(lambda p: fast.run_summaries(keys, scen, p, config, T), in_axes=(axes,)))(
        bank
    )
    for f in range(3):
        b = _reference(keys, scen, make_params()._replace(fudge=bank.fudge[f]), config, T)
        member = jax.tree_util.tree_map(lambda v, f=f: v[f], a)
        _assert_summaries_equal(member, b, rtol=1e-9)


@pytest.mark.slow  # over 30 s on 2 cores: the default run stays under 10 min
def test_ewma_and_clairvoyant_match_reference():
    keys, scen = _batch(1, seed=12)
    params = make_params(forgetting=0.9, threshold=15.0, fudge=1e6, weight_range=0.2)
    for config in (
        FilterConfig(statistic="ewma", min_on=2),
        FilterConfig(gate_source="truth", truth_margin=2),
    ):
        a = _fast(keys, scen, params, config, T)
        b = _reference(keys, scen, params, config, T)
        _assert_summaries_equal(a, b, rtol=1e-9)


def test_atan2_signed_zeros_as_arctan2():
    z = np.array([0.0, -0.0, 0.0, -0.0, 1.0, -1.0, 0.0, -0.0])
    x = np.array([0.0, 0.0, -0.0, -0.0, -0.0, -0.0, -2.0, 2.0])
    for dtype in (np.float64, np.float32):
        got = np.asarray(fast.atan2(jnp.asarray(z, dtype), jnp.asarray(x, dtype)))
        want = np.arctan2(z.astype(dtype), x.astype(dtype))
        np.testing.assert_array_equal(got, want)  # atan2(+-0, -0) = +-pi, not 0
        np.testing.assert_array_equal(np.signbit(got), np.signbit(want))


_T_SHORT = 60
_fast_short = jax.jit(lambda k, s, p: UKF().summaries(k, s, p, _T_SHORT))
_ref_short = jax.jit(lambda k, s, p: Vmapped(UKF()).summaries(k, s, p, _T_SHORT))


@pytest.mark.slow  # ~25 s: the default run stays under 10 minutes on 2 cores
def test_nonfinite_estimates_are_censored_online():
    # Estimates forced NaN (a NaN process noise, bypassing validation): every run must be
    # censored, in the online kernel as in the reference (issue 10, item 1).
    keys, scen = _batch(1)
    params = make_params()
    params = params._replace(sigma_w=jnp.full((), jnp.nan, params.sigma_w.dtype))  # no retrace
    for fn in (_fast_short, _ref_short):
        s = fn(keys, scen, params)
        assert np.all(np.asarray(s.nonfinite) > 0)
        assert not np.any(np.asarray(s.converged))


def test_onset_after_the_last_sample_is_censored_online():
    keys, scen = _batch(1)
    B = keys.shape[0]
    dtype = scen.turn_rate.dtype
    late = scen._replace(  # every run turns, from sample 100 > T = 60 (same avals: no retrace)
        maneuver_onset=jnp.full((B,), 100, scen.maneuver_onset.dtype),
        next_course=(scen.target_course + 0.5).astype(dtype),
        turn_rate=jnp.full((B,), 0.05, dtype),
    )
    assert np.all(np.asarray(jax.vmap(scenario.has_maneuver)(late)))
    for fn in (_fast_short, _ref_short):
        s = fn(keys, late, make_params())
        assert not np.any(np.asarray(s.converged))
        np.testing.assert_array_equal(np.asarray(s.detected), False)
    # The same runs without the late onset do converge: the check is not trivial.
    assert np.asarray(_fast_short(keys, scen, make_params()).converged)[:, 3].any()


def test_start_directly_below_or_above_matches_reference_and_is_finite():
    # The two-point P0 has an exact zero there (elevations exactly 0 or 180 in the log, one
    # bearing reported throughout); the floor (filters.base.vertical_floor) is in both kernels
    # (issue 10, item 3).
    T = 80
    t = np.arange(T, dtype=np.float64)
    rng = np.random.default_rng(4)
    obs = t[:, None] * np.array([5.0, 0.0, 0.0])
    metas = []
    for depth, elevation in ((500.0, 0.0), (300.0, np.pi), (800.0, 0.0)):
        z = np.column_stack(
            [abs(depth) + 10 * rng.standard_normal(T), np.full(T, 0.3), np.full(T, elevation)]
        )  # fmt: skip
        metas.append(Measurements(jnp.asarray(t), jnp.asarray(z), jnp.asarray(obs)))
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *metas)
    params = make_params()
    est_f, info_f = jax.jit(fast.filter_batch)(params, batch)
    est_r, info_r = jax.jit(Vmapped(UKF()).histories)(params, batch)
    assert np.all(np.isfinite(np.asarray(est_f.x))) and np.all(np.isfinite(np.asarray(est_f.P)))
    # The initial state and covariance (the floor) agree to rounding; later, this geometry's
    # conditioning amplifies the kernels' different rounding orders (4e-6 m after 80 samples).
    for a, b in ((est_f.x, est_r.x), (est_f.P, est_r.P)):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(a[:, :4], b[:, :4], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)


def test_carry_tie_is_an_exact_zero_with_the_params_tangent():
    # The initial carry is tied to the params so that jvp/vmap of the scan settle on their
    # first pass (fast_ukf docstring); the tie must not move a value, even for inf/NaN params.
    params = make_params(dtype=jnp.float64)._replace(
        threshold=jnp.float64(np.inf), fudge=jnp.float64(np.nan)
    )
    carry = (jnp.array([1.5, 0.0, -2.0]), jnp.array([3, 4], jnp.int32), jnp.float32(7.25))
    tied = fast._tied_to(params, carry)
    for a, b in zip(tied, carry, strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The floating leaves carry the params' tangent: jvp gives them a (zero) tangent rather
    # than none, and their value under a tangent of ones is still exactly 0.
    ones = jax.tree_util.tree_map(jnp.ones_like, params)
    _, tangent = jax.jvp(lambda p: fast._tied_to(p, carry), (params,), (ones,))
    np.testing.assert_array_equal(np.asarray(tangent[0]), np.zeros(3))
    assert tangent[1].dtype == jax.dtypes.float0  # integer leaves: untouched
    closed = jax.make_jaxpr(lambda p, t: jax.jvp(lambda q: fast._tied_to(q, carry), (p,), (t,)))(
        params, ones
    )
    jaxpr = closed.jaxpr
    tangent_inputs = set(jaxpr.invars[len(jaxpr.invars) // 2 :])
    producers = {v: e for e in jaxpr.eqns for v in e.outvars}

    def depends_on_tangents(var) -> bool:
        if var in tangent_inputs:
            return True
        eqn = producers.get(var)
        return eqn is not None and any(
            depends_on_tangents(v) for v in eqn.invars if not hasattr(v, "val")
        )

    # Outputs: 3 primals, then 3 tangents. The floating leaves' tangents are computed from the
    # params' tangents (what makes the scan's fixed point immediate), not a constant zero.
    assert depends_on_tangents(jaxpr.outvars[3])
    assert depends_on_tangents(jaxpr.outvars[5])


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_carry_tie_changes_no_value_nor_gradient(monkeypatch, dtype):
    # The kernel with and without the tie: summaries, histories and the loss bit for bit; the
    # forward-mode gradient (what the tie is for) to rounding, as its tangent program is laid
    # out differently (it differed in the last bit here, in both dtypes).
    keys, scen = _batch(1, dtype, seed=3)
    _, meas = jax.vmap(scenario.simulate, in_axes=(0, 0, None))(keys, scen, T)
    filt = UKF(gate="soft")
    base = make_params(dtype=dtype)

    def outputs():
        def loss(sigma_w):
            s = fast.run_summaries(keys, scen, base._replace(sigma_w=sigma_w), filt, T)
            return jnp.mean(s.soft_convergence[:, 3])

        summaries = fast.run_summaries(keys, scen, base, filt, T)
        est, _ = fast.filter_batch(base, meas, filt)
        value, tangent = jax.jvp(loss, (base.sigma_w,), (jnp.ones((), dtype),))
        return jax.tree_util.tree_leaves((summaries, est, value)), tangent

    tied, tied_tangent = outputs()
    monkeypatch.setattr(fast, "_tied_to", lambda params, carry: carry)
    untied, untied_tangent = outputs()
    assert len(tied) == len(untied)
    for a, b in zip(tied, untied, strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    tol = 1e-12 if dtype == jnp.float64 else 1e-5
    chex.assert_trees_all_close(tied_tangent, untied_tangent, rtol=tol, atol=0.0)
    assert np.isfinite(np.asarray(tied_tangent)) and np.asarray(tied_tangent) != 0.0

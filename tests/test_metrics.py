"""Tests of jaxtma.metrics: errors, hard/soft convergence closed cases, RMSE and NEES."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import metrics, scenario
from jaxtma.detect import FilterConfig
from jaxtma.filters import ukf
from jaxtma.params import make_params

DEG = math.pi / 180.0
BIG = 1e6  # logit magnitude that makes a soft violation exactly 0 or 1 in float64


def _state(course_deg, speed, elev_deg, r=1000.0, pitch_deg=90.0, bearing_deg=30.0):
    c, p, e, b = (np.radians(v) for v in (course_deg, pitch_deg, elev_deg, bearing_deg))
    v = speed * np.array([np.sin(c) * np.sin(p), np.cos(c) * np.sin(p), np.cos(p)])
    pos = r * np.array([np.sin(e) * np.sin(b), np.sin(e) * np.cos(b), np.cos(e)])
    return np.concatenate([v, pos])


def test_errors_closed_forms():
    true = np.stack(
        [
            _state(0.0, 10.0, 45.0),
            _state(359.0, 10.0, 89.5),
            _state(180.0, 5.0, 1.0),
            _state(90.0, 10.0, 100.0),
        ]
    )
    est = np.stack(
        [
            _state(2.0, 11.0, 45.5),
            _state(1.0, 9.5, 90.5),
            _state(-179.0, 5.0, 0.5),
            _state(90.0, 10.0, 100.0, r=2000.0, pitch_deg=80.0),
        ]
    )
    err = metrics.errors(jnp.asarray(true), jnp.asarray(est))
    np.testing.assert_allclose(np.asarray(err.course) / DEG, [2.0, 2.0, 1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(np.asarray(err.speed), [1.0, 0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(err.elevation) / DEG, [0.5, 1.0, 0.5, 0.0], atol=1e-9)
    for e in err:
        chex.assert_shape(e, (4,))
        assert np.all(np.asarray(e) >= 0)


def test_violations_and_bounds():
    assert metrics.BOUNDS == pytest.approx((3 * DEG, 1.0, 1 * DEG))
    assert metrics.QUANTITIES == ("course", "speed", "elevation")
    err = metrics.Errors(
        jnp.array([4 * DEG, 2 * DEG, 0.0]),
        jnp.array([0.5, 1.5, 1.0]),
        jnp.array([0.0, 0.0, 1.01 * DEG]),
    )
    v = np.asarray(metrics.violations(err))
    np.testing.assert_array_equal(
        v, [[True, False, False], [False, True, False], [False, False, True]]
    )  # speed 1.0 is within (<=)


def _conv(viol, k0):
    s, c = metrics.convergence_sample(jnp.asarray(viol, bool), k0)
    return int(s), bool(c)


def test_convergence_sample_closed_cases():
    K = 20
    none = np.zeros(K, bool)
    assert _conv(none, 3) == (3, True)  # no violation -> k0
    assert _conv(none, 7) == (7, True)
    v = none.copy()
    v[[0, 1, 4, 9]] = True  # samples 1, 2, 5, 10
    assert _conv(v, 3) == (11, True)  # last violation L = 10 -> L + 1
    assert _conv(v, 11) == (11, True)  # violations before k0 are not counted
    assert _conv(v, 10) == (11, True)
    v2 = none.copy()
    v2[K - 1] = True  # violating at K
    s, c = _conv(v2, 3)
    assert not c and s == K + 1  # censored
    v3 = none.copy()
    v3[K - 2] = True
    assert _conv(v3, 3) == (K, True)  # converged exactly at K
    assert _conv(np.ones(K, bool), 3) == (K + 1, False)


def test_convergence_total_is_union_and_k0():
    T = 50
    samples = np.arange(1, T + 1)
    course = np.where(samples <= 10, 5 * DEG, 0.0)
    speed = np.where((samples <= 20) & (samples % 2 == 0), 2.0, 0.1)
    elev = np.where(samples == 5, 2 * DEG, 0.0)
    err = metrics.Errors(jnp.asarray(course), jnp.asarray(speed), jnp.asarray(elev))
    conv = metrics.convergence(err, 3)
    np.testing.assert_array_equal(np.asarray(conv.sample), [11, 21, 6, 21])
    assert bool(jnp.all(conv.converged))
    assert conv.sample.dtype == jnp.int32
    # k0 later than some violations.
    conv = metrics.convergence(err, 15)
    np.testing.assert_array_equal(np.asarray(conv.sample), [15, 21, 15, 21])
    # Union: quantities violating at different samples make the total later than each.
    speed2 = np.where(samples == 30, 2.0, 0.1)
    err2 = metrics.Errors(jnp.asarray(course), jnp.asarray(speed2), jnp.asarray(elev))
    conv = metrics.convergence(err2, 3)
    np.testing.assert_array_equal(np.asarray(conv.sample), [11, 31, 6, 31])
    # A violation at K censors that quantity and the total only.
    elev3 = elev.copy()
    elev3[-1] = 2 * DEG
    conv = metrics.convergence(
        metrics.Errors(jnp.asarray(course), jnp.asarray(speed2), jnp.asarray(elev3)), 3
    )
    np.testing.assert_array_equal(np.asarray(conv.converged), [True, True, False, False])
    np.testing.assert_array_equal(np.asarray(conv.sample), [11, 31, T + 1, T + 1])


def test_convergence_jit_vmap_traced_k0():
    rng = np.random.default_rng(0)
    V = rng.random((8, 40)) < 0.1
    k0s = rng.integers(1, 40, 8)

    def numpy_ref(v, k0):
        idx = np.flatnonzero(v[k0 - 1 :]) + k0
        return (idx.max() + 1 if idx.size else k0), not v[-1]

    s, c = jax.jit(jax.vmap(metrics.convergence_sample))(jnp.asarray(V), jnp.asarray(k0s))
    chex.assert_shape([s, c], (8,))
    for i in range(8):
        assert (int(s[i]), bool(c[i])) == numpy_ref(V[i], int(k0s[i]))


def _logits_from(viol):
    return np.where(viol, BIG, -BIG)


def test_soft_convergence_equals_hard_on_01_violations():
    rng = np.random.default_rng(1)
    soft_fn = jax.jit(metrics.soft_convergence_sample)
    hard_fn = jax.jit(metrics.convergence_sample)
    for trial in range(30):
        T = 60
        p_v = [0.0, 0.05, 0.3, 1.0][trial % 4]
        v = rng.random(T) < p_v
        if trial % 5 == 0:
            v[-1] = False
        k0 = int(rng.integers(1, T))
        # log-survival 0 (no violation) or -inf (certain violation).
        log_surv = jnp.asarray(np.where(v, -np.inf, 0.0))
        soft = float(soft_fn(log_surv, k0))
        hard, _ = hard_fn(jnp.asarray(v), k0)
        assert soft == float(hard), (trial, soft, int(hard))
    # Through soft_convergence with +-large logits: per quantity and the total, exactly.
    T = 80
    samples = np.arange(1, T + 1)
    b = metrics.BOUNDS
    err = metrics.Errors(
        jnp.asarray(np.where(samples <= 25, 2 * b[0], 0.5 * b[0])),
        jnp.asarray(np.where(samples % 7 == 0, 2 * b[1], 0.5 * b[1])),
        jnp.asarray(np.where(samples <= 4, 2 * b[2], 0.5 * b[2])),
    )
    temps = tuple(bb / BIG for bb in b)  # logits of +-1e6 * 0.5 or more
    soft = np.asarray(metrics.soft_convergence(err, 3, jnp.asarray(temps)))
    hard = metrics.convergence(err, 3)
    np.testing.assert_array_equal(soft, np.asarray(hard.sample, float))
    np.testing.assert_array_equal(np.asarray(hard.sample), [26, 78, 5, 78])


def test_soft_convergence_closed_form_constant_p_and_horizon():
    T, k0, p = 50, 5, 0.2
    log_surv = jnp.full((T,), math.log1p(-p))
    soft = float(metrics.soft_convergence_sample(log_surv, k0))
    K = T
    expected = k0 + sum(1 - (1 - p) ** (K - k + 1) for k in range(k0, K + 1))
    assert soft == pytest.approx(expected, rel=1e-12)
    # Horizon H counts samples k0 .. k0 + H - 1 only.
    H = 10
    soft_h = float(metrics.soft_convergence_sample(log_surv, k0, horizon=H))
    last = k0 + H - 1
    expected_h = k0 + sum(1 - (1 - p) ** (last - k + 1) for k in range(k0, last + 1))
    assert soft_h == pytest.approx(expected_h, rel=1e-12)
    # Violations beyond the horizon are ignored; within it they count as in the hard metric.
    v = np.zeros(T, bool)
    v[[8, 40]] = True  # samples 9 and 41
    ls = jnp.asarray(np.where(v, -np.inf, 0.0))
    assert float(metrics.soft_convergence_sample(ls, k0, horizon=H)) == 10.0
    assert float(metrics.soft_convergence_sample(ls, k0)) == 42.0
    # A horizon longer than the run changes nothing.
    assert float(metrics.soft_convergence_sample(ls, k0, horizon=10 * T)) == 42.0


def test_soft_convergence_bias_upwards_with_residual_tail():
    # Spec: with a residual p_tail after convergence at L the soft time is biased upwards by
    # about p_tail (K - L)^2 / 2 (for small p_tail (K - L)).
    T, k0, L, p_tail = 400, 3, 50, 1e-5
    v = np.where(np.arange(1, T + 1) < L, -np.inf, math.log1p(-p_tail))
    soft = float(metrics.soft_convergence_sample(jnp.asarray(v), k0))
    bias = soft - L
    assert bias == pytest.approx(p_tail * (T - L + 1) ** 2 / 2, rel=0.02)


@pytest.fixture(scope="module")
def real_errors():
    truth, meas = jax.jit(scenario.simulate, static_argnums=2)(
        jax.random.PRNGKey(3), scenario.scenario2(), 600
    )
    est, _ = jax.jit(ukf.run_filter, static_argnums=2)(make_params(), meas, FilterConfig())
    return truth, est, metrics.errors(truth.state, est.x)


def test_soft_tends_to_hard_on_real_errors(real_errors):
    _, _, err = real_errors
    k0 = 300
    hard = np.asarray(metrics.convergence(err, k0).sample, float)
    # The total needs a margin: no error may sit within temperature * 40 of its bound.
    f = jax.jit(lambda s: metrics.soft_convergence(err, k0, s * jnp.asarray(metrics.BOUNDS)))
    gaps = []
    for scale in (1e-1, 1e-2, 1e-4, 1e-8):
        soft = np.asarray(f(scale))
        gaps.append(np.max(np.abs(soft - hard)))
        assert np.all(soft >= hard - 1e-9)  # soft convergence is never earlier than hard
    assert gaps[-1] < 1e-6, gaps
    assert gaps[0] > gaps[-1]
    # And for k0 = 3 with the horizon bounding the tail.
    hard3 = np.asarray(metrics.convergence(err, 3).sample, float)
    soft3 = np.asarray(
        metrics.soft_convergence(err, 3, 1e-8 * jnp.asarray(metrics.BOUNDS), horizon=600)
    )
    np.testing.assert_allclose(soft3, hard3, atol=1e-6)


def test_soft_convergence_gradient_finite(real_errors):
    _, _, err = real_errors

    def f(temps, scale):
        e = metrics.Errors(err.course * scale, err.speed * scale, err.elevation * scale)
        return metrics.soft_convergence(e, 300, temps)[3]

    g_t, g_s = jax.jit(jax.grad(f, argnums=(0, 1)))(
        jnp.asarray(metrics.BOUNDS) / 10, jnp.asarray(1.0)
    )
    chex.assert_tree_all_finite((g_t, g_s))
    assert float(g_s) > 0  # larger errors -> later convergence


def test_rmse_against_numpy(real_errors):
    truth, est, _ = real_errors
    rng = np.random.default_rng(2)
    mask = rng.random(600) < 0.7
    pos, vel = metrics.rmse(truth.state, est.x, jnp.asarray(mask))
    dt = np.asarray(est.x) - np.asarray(truth.state)
    assert float(pos) == pytest.approx(np.sqrt(np.mean(np.sum(dt[mask, 3:] ** 2, 1))), rel=1e-12)
    assert float(vel) == pytest.approx(np.sqrt(np.mean(np.sum(dt[mask, :3] ** 2, 1))), rel=1e-12)
    pos_all, _ = metrics.rmse(truth.state, est.x)
    assert float(pos_all) == pytest.approx(np.sqrt(np.mean(np.sum(dt[:, 3:] ** 2, 1))), rel=1e-12)
    # Over a batch axis: per-sample RMSE across runs.
    X = jnp.asarray(rng.normal(size=(5, 7, 6)))
    Y = jnp.zeros((5, 7, 6))
    p, v = metrics.rmse(Y, X, axis=0)
    chex.assert_shape([p, v], (7,))
    np.testing.assert_allclose(
        np.asarray(v), np.sqrt(np.mean(np.sum(np.asarray(X)[..., :3] ** 2, -1), 0)), rtol=1e-12
    )


def test_nees_against_numpy():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(10, 6, 6))
    P = A @ np.swapaxes(A, 1, 2) + np.eye(6)
    e = rng.normal(size=(10, 6))
    truth = rng.normal(size=(10, 6))
    out = metrics.nees(jnp.asarray(truth), jnp.asarray(truth + e), jnp.asarray(P))
    chex.assert_shape(out, (10,))
    ref = np.array([e[i] @ np.linalg.solve(P[i], e[i]) for i in range(10)])
    np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-10)


def test_metrics_float32_and_jit():
    rng = np.random.default_rng(4)
    s_true = jnp.asarray(rng.normal(size=(30, 6)) + [5, 5, 0, 1000, 1000, 100], jnp.float32)
    s_est = s_true + jnp.asarray(rng.normal(size=(30, 6)) * 0.1, jnp.float32)
    err = jax.jit(metrics.errors)(s_true, s_est)
    for e in err:
        assert e.dtype == jnp.float32
    temps = jnp.asarray(metrics.BOUNDS, jnp.float32) / 10
    soft = jax.jit(metrics.soft_convergence, static_argnums=(4,))(
        err, 3, temps, metrics.BOUNDS, None
    )
    assert soft.dtype == jnp.float32
    chex.assert_shape(soft, (4,))
    chex.assert_tree_all_finite(soft)
    conv = jax.jit(metrics.convergence)(err, 3)
    chex.assert_shape([conv.sample, conv.converged], (4,))
    assert conv.sample.dtype == jnp.int32 and conv.converged.dtype == jnp.bool_
    p, v = metrics.rmse(s_true, s_est)
    assert p.dtype == jnp.float32


def test_convergence_no_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(err, k0):
        return metrics.convergence(err, k0), metrics.soft_convergence(err, k0, jnp.ones(3))

    for k0 in (3, 10, 20):
        e = metrics.Errors(
            jnp.linspace(0.1, 0.0, 30), jnp.linspace(2.0, 0.0, 30), jnp.zeros(30) + 0.001 * k0
        )
        f(e, jnp.asarray(k0, jnp.int32))


def test_nonfinite_error_is_a_violation_and_censors():
    # NaN > bound is False: a NaN estimate must still count as violating (issue 10, item 1).
    err = metrics.Errors(
        jnp.array([0.0, jnp.nan, 0.0, jnp.inf]),
        jnp.array([jnp.nan, 0.0, 0.0, 0.0]),
        jnp.array([0.0, 0.0, jnp.inf, 0.0]),
    )
    np.testing.assert_array_equal(
        np.asarray(metrics.violations(err)),
        [[False, True, False], [True, False, False], [False, False, True], [True, False, False]],
    )
    # Estimates NaN from sample 100 on: censored, not "converged at 18".
    T = 300
    samples = np.arange(1, T + 1)
    course = np.where(samples < 18, 5 * DEG, 0.0)
    course = np.where(samples >= 100, np.nan, course)
    e = metrics.Errors(jnp.asarray(course), jnp.zeros(T), jnp.zeros(T))
    conv = metrics.convergence(e, 3)
    np.testing.assert_array_equal(np.asarray(conv.converged), [False, True, True, False])


def test_no_counted_sample_is_censored():
    # A manoeuvre onset after the last sample: nothing is counted, so nothing converged
    # (it used to report "converged at the onset", past the run, with delay 0).
    K = 200
    none = np.zeros(K, bool)
    assert _conv(none, 300) == (300, False)
    assert _conv(none, K + 1) == (K + 1, False)
    assert _conv(none, K) == (K, True)  # one counted sample, in bounds
    err = metrics.Errors(jnp.zeros(K), jnp.zeros(K), jnp.zeros(K))
    conv = jax.jit(metrics.convergence)(err, jnp.int32(300))
    assert not np.any(np.asarray(conv.converged))

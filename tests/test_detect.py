"""Tests of jaxtma.detect: chi-square quantiles, NIS forms, window, gates."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import detect
from jaxtma.detect import FilterConfig

SPEC_TABLE = [
    (15, 0.90, 22.307),
    (15, 0.95, 24.996),
    (15, 0.99, 30.578),
    (15, 0.9999, 44.263),
    (5, 0.95, 11.070),
    (5, 0.99, 15.086),
    (5, 0.9999, 25.745),
]


@pytest.mark.parametrize("dof,prob,value", SPEC_TABLE)
def test_chi2_quantile_spec_table(dof, prob, value):
    assert detect.chi2_quantile(prob, dof) == pytest.approx(value, abs=1e-3)
    assert detect.SPEC_QUANTILES[(dof, prob)] == value


@pytest.mark.parametrize("prob", [0.001, 0.05, 0.5, 0.9, 0.99, 0.999999])
def test_chi2_quantile_closed_forms(prob):
    # 2 dof: exponential, x = -2 log(1 - p). 1 dof: x = (Phi^-1((1 + p) / 2))^2; check it
    # through the CDF identity P(chi2_1 <= x) = erf(sqrt(x / 2)).
    assert detect.chi2_quantile(prob, 2) == pytest.approx(-2.0 * math.log1p(-prob), rel=1e-10)
    x1 = detect.chi2_quantile(prob, 1)
    assert math.erf(math.sqrt(x1 / 2.0)) == pytest.approx(prob, rel=1e-10)
    # 4 dof: CDF 1 - exp(-x/2) (1 + x/2).
    x4 = detect.chi2_quantile(prob, 4)
    assert 1.0 - math.exp(-x4 / 2) * (1 + x4 / 2) == pytest.approx(prob, rel=1e-9)


def test_chi2_quantile_large_dof_against_wilson_hilferty():
    # Band of a mean of N chi2(3) uses chi2(3N); Wilson-Hilferty is accurate to ~1e-3 there.
    z = {0.025: -1.959963984540054, 0.975: 1.959963984540054}
    for dof in (60, 120, 300):
        for p, zp in z.items():
            wh = dof * (1 - 2 / (9 * dof) + zp * math.sqrt(2 / (9 * dof))) ** 3
            assert detect.chi2_quantile(p, dof) == pytest.approx(wh, rel=2e-3)


def test_chi2_quantile_against_scipy():
    stats = pytest.importorskip("scipy.stats")
    for dof in (1, 3, 5, 15, 30, 150):
        for p in (0.01, 0.025, 0.5, 0.975, 0.99):
            assert detect.chi2_quantile(p, dof) == pytest.approx(stats.chi2.ppf(p, dof), rel=1e-9)


def test_chi2_quantile_validation():
    for p in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="probability"):
            detect.chi2_quantile(p, 3)
    with pytest.raises(ValueError, match="dof"):
        detect.chi2_quantile(0.5, 0)


def test_default_threshold_and_dof():
    assert detect.detector_dof("full") == 3
    assert detect.detector_dof("bearing") == 1
    assert detect.detector_dof("off") == 3
    with pytest.raises(ValueError, match="detector"):
        detect.detector_dof("x")
    assert detect.default_threshold() == pytest.approx(30.578, abs=1e-3)
    assert detect.default_threshold("bearing") == pytest.approx(15.086, abs=1e-3)
    assert detect.default_threshold("full", 0.95, 5) == pytest.approx(24.996, abs=1e-3)
    assert detect.default_threshold("full", 0.99, 1) == pytest.approx(11.3449, abs=1e-3)


def _random_spd(rng, n=3):
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.diag(rng.uniform(0.1, 2.0, n))


def test_nis_full_and_bearing_forms():
    rng = np.random.default_rng(0)
    for _ in range(10):
        S = _random_spd(rng)
        S[0, 1] = S[1, 0] = 0.7 * math.sqrt(S[0, 0] * S[1, 1])  # strong correlation
        S = S + 0.5 * np.eye(3)
        nu = rng.normal(size=3)
        full = float(detect.nis(jnp.asarray(nu), jnp.asarray(S), "full"))
        assert full == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-12)
        assert float(detect.nis(jnp.asarray(nu), jnp.asarray(S), "off")) == pytest.approx(full)
        bearing = float(detect.nis(jnp.asarray(nu), jnp.asarray(S), "bearing"))
        # Paper eq. 20: nu_B^2 / S[B, B] - the bearing variance, not the inverse's element.
        assert bearing == pytest.approx(nu[1] ** 2 / S[1, 1], rel=1e-14)
        assert bearing != pytest.approx(nu[1] ** 2 * np.linalg.inv(S)[1, 1], rel=1e-3)


def test_push_window():
    w = jnp.array([1.0, 2.0, 3.0, 4.0, 5.0])
    np.testing.assert_array_equal(
        np.asarray(detect.push_window(w, jnp.array(9.0), True)), [2.0, 3.0, 4.0, 5.0, 9.0]
    )
    np.testing.assert_array_equal(
        np.asarray(detect.push_window(w, jnp.array(9.0), False)), np.asarray(w)
    )
    # A sequence: the window holds the last W fused values, oldest first.
    vals = np.arange(1.0, 13.0)
    fused = np.array([1, 0, 1, 1, 0, 1, 1, 1, 0, 1, 1, 0], bool)
    w = jnp.zeros(5)
    for v, f in zip(vals, fused, strict=True):
        w = detect.push_window(w, jnp.asarray(v), jnp.asarray(f))
    np.testing.assert_array_equal(np.asarray(w), vals[fused][-5:])


def test_gate_hard():
    thr, tau = jnp.array(30.0), jnp.array(1.0)
    g = jax.vmap(lambda s: detect.gate_value(s, True, thr, tau, "hard"))(
        jnp.array([0.0, 29.9, 30.0, 30.1, 100.0])
    )
    np.testing.assert_array_equal(np.asarray(g), [0, 0, 0, 1, 1])  # strictly greater
    assert float(detect.gate_value(jnp.array(100.0), False, thr, tau, "hard")) == 0.0
    for gate in detect.GATES:
        assert float(detect.gate_value(jnp.array(100.0), False, thr, tau, gate)) == 0.0


def test_gate_soft_tends_to_hard():
    thr = jnp.array(30.578)
    stats = jnp.asarray(np.concatenate([np.linspace(0, 29.5, 50), np.linspace(31.6, 80, 50)]))
    hard = jax.vmap(lambda s: detect.gate_value(s, True, thr, 1.0, "hard"))(stats)
    prev = None
    for tau in (3.0, 1.0, 0.3, 0.1, 0.01, 1e-4):
        soft = jax.vmap(lambda s, tau=tau: detect.gate_value(s, True, thr, jnp.array(tau), "soft"))(
            stats
        )
        err = float(jnp.max(jnp.abs(soft - hard)))
        if prev is not None:
            assert err <= prev + 1e-15
        prev = err
        # Closed form.
        x = (np.asarray(stats) - 30.578) / tau
        ex = np.exp(-np.abs(x))  # stable logistic, no overflow
        ref = np.where(x >= 0, 1 / (1 + ex), ex / (1 + ex))
        np.testing.assert_allclose(np.asarray(soft), ref, rtol=1e-12, atol=1e-300)
    assert prev < 1e-12
    # At the threshold the soft gate is one half.
    assert float(detect.gate_value(thr, True, thr, jnp.array(0.5), "soft")) == 0.5


def test_gate_straight_through_forward_hard_backward_soft():
    thr = jnp.array(30.0)
    for s in (25.0, 29.0, 30.5, 33.0):
        for tau in (0.5, 2.0):
            stat, t = jnp.array(s), jnp.array(tau)
            st = detect.gate_value(stat, True, thr, t, "straight_through")
            hard = detect.gate_value(stat, True, thr, t, "hard")
            assert float(st) == float(hard)

            def f(stat, thr, t, gate):
                return detect.gate_value(stat, True, thr, t, gate)

            g_st = jax.grad(f, argnums=(0, 1, 2))(stat, thr, t, "straight_through")
            g_soft = jax.grad(f, argnums=(0, 1, 2))(stat, thr, t, "soft")
            chex.assert_trees_all_close(g_st, g_soft, rtol=1e-12)
            sig = 1 / (1 + math.exp(-(s - 30.0) / tau))
            assert float(g_soft[0]) == pytest.approx(sig * (1 - sig) / tau, rel=1e-10)
            assert float(g_soft[1]) == pytest.approx(-sig * (1 - sig) / tau, rel=1e-10)
            # Hard has zero gradient everywhere.
            g_hard = jax.grad(f)(stat, thr, t, "hard")
            assert float(g_hard) == 0.0
    # Gate off until the window is full: zero value and zero gradient.
    g = jax.grad(lambda s: detect.gate_value(s, False, thr, 1.0, "straight_through"))(
        jnp.array(31.0)
    )
    assert float(g) == 0.0


def test_process_noise_multiplier():
    f = jnp.array(10.0)
    assert float(detect.process_noise_multiplier(jnp.array(0.0), f)) == 1.0
    assert float(detect.process_noise_multiplier(jnp.array(1.0), f)) == 10.0
    assert float(detect.process_noise_multiplier(jnp.array(0.25), f)) == pytest.approx(3.25)
    assert float(jax.grad(detect.process_noise_multiplier)(jnp.array(0.3), f)) == 9.0


def test_detect_shapes_jit_vmap_float32():
    rng = np.random.default_rng(1)
    nu = jnp.asarray(rng.normal(size=(4, 3)))
    S = jnp.asarray(np.stack([_random_spd(rng) for _ in range(4)]))
    for det in ("full", "bearing"):
        out = jax.vmap(lambda a, b, det=det: detect.nis(a, b, det))(nu, S)
        chex.assert_shape(out, (4,))
        jout = jax.jit(jax.vmap(lambda a, b, det=det: detect.nis(a, b, det)))(nu, S)
        chex.assert_trees_all_close(jout, out, rtol=1e-12)
        o32 = detect.nis(nu[0].astype(jnp.float32), S[0].astype(jnp.float32), det)
        assert o32.dtype == jnp.float32
        chex.assert_trees_all_close(o32, out[0].astype(jnp.float32), rtol=1e-4)
    w = jnp.zeros((4, 5))
    pw = jax.jit(jax.vmap(detect.push_window))(w, jnp.arange(4.0), jnp.array([1, 0, 1, 0], bool))
    chex.assert_shape(pw, (4, 5))
    np.testing.assert_array_equal(np.asarray(pw[:, -1]), [0.0, 0.0, 2.0, 0.0])
    for gate in detect.GATES:
        g = jax.jit(jax.vmap(lambda s, gate=gate: detect.gate_value(s, True, 30.0, 1.0, gate)))(
            jnp.array([10.0, 40.0], jnp.float32)
        )
        chex.assert_shape(g, (2,))
        assert g.dtype == jnp.float32
        chex.assert_tree_all_finite(g)


def test_gate_no_retrace_over_values():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(stat, thr, tau):
        return detect.gate_value(stat, True, thr, tau, "soft")

    for thr in (10.0, 20.0, 30.0):
        f(jnp.array(25.0), jnp.array(thr), jnp.array(0.5))


# ------------------------------------------------------------- EWMA statistic, external gates


def _numpy_ewma(y, fused, lam, weights, threshold, window):
    """Independent numpy re-implementation of the EWMA statistic and its hard gate."""
    e = np.zeros(3)
    n = 0
    stats, gates = [], []
    for yk, fk in zip(y, fused, strict=True):
        if fk:
            e = lam * e + (1 - lam) * yk
            n += 1
        s = (1 + lam) / (1 - lam) * float(np.sum(np.asarray(weights) * e**2))
        stats.append(s)
        gates.append(float(s > threshold and n >= window))
    return np.array(stats), np.array(gates)


def _run_detector(config, params, y, fused, nis):
    state = detect.initial_detector(config, jnp.float64)
    stats, gates = [], []
    for yk, fk, nk in zip(y, fused, nis, strict=True):
        state, _, s, g = detect.detector_step(
            config, params, state, jnp.asarray(nk), jnp.asarray(fk), jnp.asarray(True),
            normalised=tuple(jnp.asarray(v) for v in yk),
        )  # fmt: skip
        stats.append(float(s))
        gates.append(float(g))
    return np.array(stats), np.array(gates)


def test_ewma_statistic_matches_numpy_reference():
    from jaxtma.detect import FilterConfig
    from jaxtma.params import make_params

    rng = np.random.default_rng(5)
    y = rng.standard_normal((60, 3))
    y[30:45, 1] += 1.5  # a turn biases the bearing innovations
    fused = rng.uniform(size=60) > 0.1
    nis = np.sum(y**2, axis=1)
    weights = (0.3, 1.0, 0.05)
    params = make_params(forgetting=0.85, weight_range=0.3, weight_elevation=0.05,
                         threshold=9.0)  # fmt: skip
    config = FilterConfig(statistic="ewma")
    got_s, got_g = _run_detector(config, params, y, fused, nis)
    ref_s, ref_g = _numpy_ewma(y, fused, 0.85, weights, 9.0, 5)
    np.testing.assert_allclose(got_s, ref_s, rtol=1e-12)
    np.testing.assert_array_equal(got_g, ref_g)
    assert got_g[30:50].sum() > 0 and got_g[:30].sum() == 0  # the bias is detected
    # Unit weights, no bias: each term is chi2(1), so the statistic averages about 3.
    y0 = rng.standard_normal((20000, 3))
    s0, _ = _numpy_ewma(y0, np.ones(20000, bool), 0.8, (1, 1, 1), 1e9, 5)
    assert abs(np.mean(s0[100:]) - 3.0) < 0.15


def test_ewma_soft_gate_tends_to_hard():
    from jaxtma.detect import FilterConfig
    from jaxtma.params import make_params

    rng = np.random.default_rng(6)
    y = rng.standard_normal((40, 3)) + np.array([0.0, 0.8, 0.0])
    fused = np.ones(40, bool)
    nis = np.sum(y**2, axis=1)
    hard_s, hard_g = _run_detector(
        FilterConfig(statistic="ewma"), make_params(threshold=6.0), y, fused, nis
    )
    assert np.min(np.abs(hard_s[5:] - 6.0)) > 1e-6  # no near-ties
    _, soft_g = _run_detector(
        FilterConfig(statistic="ewma", gate="soft"),
        make_params(threshold=6.0, gate_temperature=1e-9), y, fused, nis,
    )  # fmt: skip
    np.testing.assert_allclose(soft_g, hard_g, atol=1e-12)
    _, warm = _run_detector(
        FilterConfig(statistic="ewma", gate="soft"),
        make_params(threshold=6.0, gate_temperature=2.0), y, fused, nis,
    )  # fmt: skip
    assert np.any((warm > 0.01) & (warm < 0.99))


def test_clairvoyant_gates_scenario2():
    from jaxtma import scenario

    onset, end = scenario.maneuver_window(scenario.scenario2())
    assert (int(onset), int(end)) == (300, 312)
    for m in (0, 3):
        g = np.asarray(detect.clairvoyant_gates(onset, end, 600, m))
        # On after samples 300 .. 311 + m: the predictions into samples 301 .. 312 + m.
        on = np.flatnonzero(g) + 1
        np.testing.assert_array_equal(on, np.arange(300, 312 + m))
    none = detect.clairvoyant_gates(*scenario.maneuver_window(scenario.scenario1()), 600, 2)
    assert float(jnp.sum(none)) == 0.0


def test_external_gate_replaces_the_decision():
    from jaxtma.detect import FilterConfig
    from jaxtma.params import make_params

    config, params = FilterConfig(), make_params()
    state = detect.initial_detector(config, jnp.float64)
    state, _, stat, gate = detect.detector_step(
        config, params, state, jnp.asarray(100.0), jnp.asarray(True), jnp.asarray(True),
        external_gate=jnp.asarray(0.25),
    )  # fmt: skip
    assert float(gate) == 0.25 and float(stat) == 100.0 and float(state.gate) == 0.25


def test_filter_config_defaults_and_validation():
    # The NamedTuple's defaults are the option rows'.
    assert tuple(FilterConfig()) == tuple(o.default for o in detect.CONFIG_OPTIONS.options)
    assert FilterConfig._fields == detect.CONFIG_OPTIONS.names()
    c = FilterConfig()
    assert (c.detector, c.gate, c.window, c.min_on) == ("full", "hard", 5, 0)
    assert c.validate() is c
    hash(c)  # static argument: must be hashable
    assert FilterConfig(detector="bearing", gate="soft") == FilterConfig("bearing", "soft")
    for kwargs, field in (
        (dict(detector="both"), "detector"),
        (dict(gate="sigmoid"), "gate"),
        (dict(window=0), "window"),
        (dict(window=2.5), "window"),
        (dict(min_on=-1), "min_on"),
    ):
        with pytest.raises(ValueError, match=field):
            FilterConfig(**kwargs).validate()
    for ok in (
        dict(detector="off"),
        dict(gate="straight_through"),
        dict(window=1),
        dict(min_on=10),
    ):
        FilterConfig(**ok).validate()

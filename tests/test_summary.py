"""Tests of jaxtma.summary on hand-made histories with known answers."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import metrics, scenario, summary
from jaxtma.filters.base import Estimates, StepInfo
from jaxtma.scenario import Truth

DEG = math.pi / 180.0
T = 400

# One compile per (dtype, horizon); eager summaries are slower than compiling once.
_jit_summarise = jax.jit(summary.summarise, static_argnames="horizon")


def _summarise(truth, est, info, scen, temperatures=summary.DEFAULT_TEMPERATURES, horizon=None):
    temps = jnp.asarray(temperatures, est.x.dtype)  # one signature for every call
    return _jit_summarise(truth, est, info, scen, temps, horizon=horizon)


def _rot(v, deg):
    c, s = math.cos(deg * DEG), math.sin(deg * DEG)
    return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])


def _ranges(*spans):
    """Boolean (T,) array, True on the inclusive sample-number spans (1-based)."""
    m = np.zeros(T, bool)
    for a, b in spans:
        m[a - 1 : b] = True
    return m


def _history(gate_spans, course_until=320, speed_until=305, elev_until=330):
    samples = np.arange(1, T + 1)
    v = np.array([0.0, 10.0, 0.0])
    r = np.array([300.0, 800.0, 200.0])
    state = np.tile(np.concatenate([v, r]), (T, 1))
    est = state.copy()
    for k in samples:
        i = k - 1
        if k <= course_until:
            est[i, :3] = _rot(v, 5.0)  # 5 deg course error, speed unchanged
        if k <= speed_until:
            est[i, :3] *= 1.2  # +2 m/s
        if k <= elev_until:
            # Move the position vertically so the elevation changes by 2 degrees.
            h = math.hypot(r[0], r[1])
            e = math.atan2(h, r[2]) + 2 * DEG
            est[i, 5] = h / math.tan(e)
    P = np.tile(np.eye(6), (T, 1, 1))
    P[99, 0, 0] = np.nan
    P[100, 1, 1] = np.inf
    fused = samples >= 3
    fused[49] = False
    nis = np.where(fused, 0.01 * samples, 0.0)
    gate = _ranges(*gate_spans).astype(float)
    repaired = np.zeros(T, bool)
    repaired[[5, 77, 200]] = True
    truth = Truth(
        time=jnp.asarray(samples - 1.0),
        target_position=jnp.zeros((T, 3)),
        target_velocity=jnp.asarray(state[:, :3]),
        observer_position=jnp.zeros((T, 3)),
        observer_velocity=jnp.zeros((T, 3)),
        state=jnp.asarray(state),
        polar=jnp.zeros((T, 3)),
    )
    estimates = Estimates(x=jnp.asarray(est), P=jnp.asarray(P))
    info = StepInfo(
        innovation=jnp.zeros((T, 3)),
        innovation_cov=jnp.asarray(np.tile(np.eye(3), (T, 1, 1))),
        nis=jnp.asarray(nis),
        statistic=jnp.zeros(T),
        gate=jnp.asarray(gate),
        fused=jnp.asarray(fused),
        initialised=jnp.asarray(samples >= 2),
        repaired=jnp.asarray(repaired),
    )
    return truth, estimates, info


GATES = [(10, 12), (30, 31), (100, 104), (310, 320), (340, 345), (362, 363)]


def test_summarise_manoeuvring_hand_made():
    truth, est, info = _history(GATES)
    scen = scenario.scenario2()
    s = _summarise(truth, est, info, scen)
    assert isinstance(s, summary.TrajectorySummary)
    assert int(s.k0) == 300
    np.testing.assert_array_equal(np.asarray(s.convergence_sample), [321, 306, 331, 331])
    assert bool(jnp.all(s.converged))
    # Detection: onset 300, first gate-on at or after it 310.
    assert bool(s.detected) and int(s.detection_delay) == 10
    # False alarms: samples >= 21, before 300 or >= 312 + 50: 30-31, 100-104, 362-363.
    assert int(s.false_alarms) == 2 + 5 + 2
    assert int(s.false_alarm_samples) == (299 - 21 + 1) + (T - 362 + 1)
    assert float(s.gate_fraction) == pytest.approx(29 / T)
    assert int(s.repairs) == 3
    assert int(s.nonfinite) == 2
    samples = np.arange(1, T + 1)
    fused = np.asarray(info.fused)
    assert float(s.mean_nis) == pytest.approx(np.mean(0.01 * samples[fused]), rel=1e-12)
    # RMSE over initialised samples from 3 on.
    d = np.asarray(est.x - truth.state)[2:]
    assert float(s.position_rmse) == pytest.approx(np.sqrt(np.mean(np.sum(d[:, 3:] ** 2, 1))))
    assert float(s.velocity_rmse) == pytest.approx(np.sqrt(np.mean(np.sum(d[:, :3] ** 2, 1))))
    # Soft convergence: the metrics definition, and the hard one with tiny temperatures.
    err = jax.jit(metrics.errors)(truth.state, est.x)
    ref = jax.jit(metrics.soft_convergence)(err, 300, jnp.asarray(summary.DEFAULT_TEMPERATURES))
    chex.assert_trees_all_close(s.soft_convergence, ref, rtol=1e-12)
    tiny = jnp.asarray(metrics.BOUNDS) * 1e-9
    s0 = _summarise(truth, est, info, scen, tiny)
    np.testing.assert_allclose(np.asarray(s0.soft_convergence), [321, 306, 331, 331], atol=1e-9)
    # With a horizon of 20 samples from k0 (300 .. 319) later violations are not counted: a
    # quantity still violating at 319 gets 320, the end of the horizon.
    sh = _summarise(truth, est, info, scen, tiny, horizon=20)
    np.testing.assert_allclose(np.asarray(sh.soft_convergence), [320, 306, 320, 320], atol=1e-9)


def test_summarise_censored_and_undetected():
    truth, est, info = _history([(10, 12), (250, 260)], course_until=T)
    s = _summarise(truth, est, info, scenario.scenario2())
    np.testing.assert_array_equal(np.asarray(s.converged), [False, True, True, False])
    assert int(s.convergence_sample[0]) == T + 1 and int(s.convergence_sample[3]) == T + 1
    assert not bool(s.detected) and int(s.detection_delay) == 0
    assert int(s.false_alarms) == 11
    # Gate on exactly at the onset: delay 0, detected.
    truth, est, info = _history([(300, 305)])
    s = _summarise(truth, est, info, scenario.scenario2())
    assert bool(s.detected) and int(s.detection_delay) == 0
    # A gate that came on before the onset and stays on: delay 0 (first on at or after onset).
    truth, est, info = _history([(290, 320)])
    s = _summarise(truth, est, info, scenario.scenario2())
    assert bool(s.detected) and int(s.detection_delay) == 0
    assert int(s.false_alarms) == 10  # 290 .. 299


def test_summarise_straight_run():
    truth, est, info = _history(GATES, course_until=20, speed_until=2, elev_until=0)
    s = _summarise(truth, est, info, scenario.scenario1())
    assert int(s.k0) == 3
    np.testing.assert_array_equal(np.asarray(s.convergence_sample), [21, 3, 3, 21])
    assert not bool(s.detected) and int(s.detection_delay) == 0
    assert int(s.false_alarm_samples) == T - 21 + 1
    assert int(s.false_alarms) == 2 + 5 + 11 + 6 + 2  # everything from sample 21 on


def test_false_alarm_mask_and_k0():
    m2 = np.asarray(summary.false_alarm_mask(scenario.scenario2(), T))
    samples = np.arange(1, T + 1)
    np.testing.assert_array_equal(m2, (samples >= 21) & ((samples < 300) | (samples >= 362)))
    m1 = np.asarray(summary.false_alarm_mask(scenario.scenario1(), T))
    np.testing.assert_array_equal(m1, samples >= 21)
    assert summary.FALSE_ALARM_START == 21 and summary.FALSE_ALARM_SETTLE == 50
    assert int(summary.first_counted_sample(scenario.scenario1())) == 3
    assert int(summary.first_counted_sample(scenario.scenario2())) == 300
    assert int(summary.first_counted_sample(scenario.scenario2(maneuver_onset=150))) == 150
    assert summary.DEFAULT_TEMPERATURES == pytest.approx(tuple(b / 50 for b in metrics.BOUNDS))


def test_summary_dtypes_jit_vmap():
    truth, est, info = _history(GATES)
    scen = scenario.scenario2()
    s = _summarise(truth, est, info, scen)
    chex.assert_shape([s.convergence_sample, s.converged, s.soft_convergence], (4,))
    for name in (
        "k0",
        "position_rmse",
        "velocity_rmse",
        "mean_nis",
        "gate_fraction",
        "detection_delay",
        "detected",
        "false_alarms",
        "false_alarm_samples",
        "repairs",
        "nonfinite",
    ):
        chex.assert_shape(getattr(s, name), ())
    for name in (
        "convergence_sample",
        "k0",
        "detection_delay",
        "false_alarms",
        "false_alarm_samples",
        "repairs",
        "nonfinite",
    ):
        assert getattr(s, name).dtype == jnp.int32, name
    for name in ("converged", "detected"):
        assert getattr(s, name).dtype == jnp.bool_, name
    for name in ("soft_convergence", "position_rmse", "velocity_rmse", "mean_nis", "gate_fraction"):
        assert getattr(s, name).dtype == jnp.float64, name
    # vmap over trajectories and scenarios: rows equal the single summaries.
    truth2, est2, info2 = _history([(301, 305)], course_until=310)
    scen2 = scenario.scenario2(maneuver_onset=290)
    stack = jax.tree.map(
        lambda a, b: jnp.stack([a, b]), (truth, est, info, scen), (truth2, est2, info2, scen2)
    )
    sb = jax.jit(jax.vmap(summary.summarise))(*stack)
    chex.assert_shape(sb.convergence_sample, (2, 4))
    chex.assert_trees_all_close(jax.tree.map(lambda a: a[0], sb), s)
    s2 = _summarise(truth2, est2, info2, scen2)
    chex.assert_trees_all_close(jax.tree.map(lambda a: a[1], sb), s2)
    assert int(s2.k0) == 290 and int(s2.detection_delay) == 11


def test_summary_float32():
    truth, est, info = jax.tree.map(
        lambda a: a.astype(jnp.float32) if a.dtype == jnp.float64 else a, _history(GATES)
    )
    s = _summarise(truth, est, info, scenario.scenario2(dtype=jnp.float32))
    for name in ("soft_convergence", "position_rmse", "mean_nis", "gate_fraction"):
        assert getattr(s, name).dtype == jnp.float32, name
    np.testing.assert_array_equal(np.asarray(s.convergence_sample), [321, 306, 331, 331])
    assert int(s.false_alarms) == 9 and int(s.detection_delay) == 10


def test_nees_diagnostics_against_numpy():
    """NEES sum, count, outliers and peak against a numpy computation of e^T P^-1 e."""
    truth, est, info = _history(GATES)
    rng = np.random.default_rng(5)
    # Random SPD covariances with a spread of NEES values, the two non-finite samples kept.
    A = rng.normal(size=(T, 6, 6)) * rng.uniform(0.05, 3.0, size=(T, 1, 1))
    P = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(6)
    P[99, 0, 0], P[100, 1, 1] = np.nan, np.inf
    P[150] = -np.eye(6)  # not positive definite: skipped
    est = est._replace(P=jnp.asarray(P))
    scen = scenario.scenario2()
    s = _summarise(truth, est, info, scen)

    e = np.asarray(est.x) - np.asarray(truth.state)
    samples = np.arange(1, T + 1)
    counted = np.asarray(info.initialised) & (samples >= summary.NEES_START)
    counted[[99, 100, 150]] = False
    nees = np.array([e[i] @ np.linalg.solve(P[i], e[i]) if counted[i] else 0.0 for i in range(T)])
    assert summary.NEES_OUTLIER == pytest.approx(18.5475841785, rel=1e-9)  # chi2(6) at 99.5 %
    np.testing.assert_allclose(float(s.nees_sum), nees.sum(), rtol=1e-10)
    assert int(s.nees_count) == counted.sum()
    assert 0 < int(s.nees_outliers) < counted.sum()
    assert int(s.nees_outliers) == int(np.sum(nees > summary.NEES_OUTLIER))
    k0 = int(s.k0)
    np.testing.assert_allclose(float(s.nees_peak), nees[samples >= k0].max(), rtol=1e-10)
    assert s.nees_sum.dtype == est.x.dtype and s.nees_count.dtype == jnp.int32

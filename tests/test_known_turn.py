"""The known-turn UKF (the clairvoyant turn bound) and the scenario's true turn rates."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import families, models, montecarlo, scenario, stats
from jaxtma.filters import UKF, drivers
from jaxtma.filters.known_turn import KnownTurnUKF, known_turn_predict, known_turn_transition

T = 600
# One compiled simulator for the tests (eager, every small op would compile on its own).
_simulate = jax.jit(scenario.simulate, static_argnames=("num_samples", "random_acceleration"))


def test_transition_is_the_ct_model_on_the_cv_state_and_cv_at_zero():
    rng = np.random.default_rng(0)
    dt = 1.0
    for omega in (0.0, 1e-4, -0.03, 0.05, 0.4):
        x = rng.normal(size=6) * np.array([5, 5, 1, 1e3, 1e3, 1e2])
        d = rng.normal(size=3)
        ct = models.ct_predict_state(jnp.concatenate([x, jnp.array([omega])]), dt, d)
        F = known_turn_transition(omega, dt)
        got = F @ x - np.concatenate([np.zeros(3), d])
        np.testing.assert_allclose(got, ct[:6], rtol=1e-13, atol=1e-10)
        # A closed form: the velocity turns by omega dt, clockwise (the course increases).
        a = omega * dt
        rot = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
        np.testing.assert_allclose(np.asarray(F)[:2, :2], rot, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(known_turn_transition(0.0, 2.0), models.transition_matrix(2.0),
                               rtol=0, atol=1e-15)  # fmt: skip


def test_prediction_with_the_true_turn_rate_follows_the_true_velocity():
    scen = scenario.scenario2()
    truth, _ = _simulate(jax.random.PRNGKey(0), scen, num_samples=T, random_acceleration=False)
    omega = scenario.turn_rates(scen, T)
    state = np.asarray(truth.state)
    disp = np.diff(np.asarray(truth.observer_position), axis=0)
    P = jnp.eye(6)
    predict = jax.jit(known_turn_predict)
    for k in range(295, 320):  # the turn: samples 301..312 (index k is sample k + 1)
        x_pred, _ = predict(jnp.asarray(state[k - 1]), P, 1.0, jnp.asarray(disp[k - 1]), omega[k],
                            0.01, 1.0)  # fmt: skip
        np.testing.assert_allclose(x_pred[:3], state[k, :3], atol=1e-12)


@pytest.mark.slow  # two filters compiled: the default run stays under 10 minutes
def test_without_turn_and_gate_it_is_the_ukf():
    scen = scenario.scenario1()
    _, meas = scenario.simulate(jax.random.PRNGKey(3), scen, 200)
    kt = KnownTurnUKF()
    inputs = kt.truth_inputs(scen, 200, meas.z.dtype)
    chex.assert_shape(inputs, (200, 2))
    assert np.all(np.asarray(inputs) == 0)
    params = kt.default_params()
    est, info = kt.run(params, meas, inputs)
    ref, ref_info = UKF().run(UKF().default_params(), meas)
    np.testing.assert_allclose(est.x, ref.x, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(est.P, ref.P, rtol=1e-9, atol=1e-8)
    np.testing.assert_array_equal(info.gate, ref_info.gate)


@pytest.mark.slow  # two Monte Carlo compilations: the default run stays under 10 minutes
def test_knowing_the_turn_converges_sooner_than_knowing_only_when():
    fam = families.scenario2
    key = jax.random.PRNGKey(11)
    kt = KnownTurnUKF(gate_source="truth", truth_margin=2)
    inflation = UKF(gate_source="truth", truth_margin=2)
    res_kt = montecarlo.run(key, fam, kt, kt.make_params(fudge=10.0, sigma_w=0.015), T, 24,
                            progress=False)  # fmt: skip
    res_inf = montecarlo.run(key, fam, inflation, inflation.make_params(fudge=1e3, sigma_w=0.015),
                             T, 24, progress=False)  # fmt: skip
    kt_delay = stats.member_metrics(res_kt, 0).delays
    inf_delay = stats.member_metrics(res_inf, 0).delays
    assert kt_delay.mean is not None and inf_delay.mean is not None
    assert kt_delay.mean < inf_delay.mean - 10, (kt_delay.mean, inf_delay.mean)


def test_truth_inputs_reach_the_filter_through_the_drivers():
    scen = scenario.scenario2()
    kt = KnownTurnUKF(gate_source="truth", truth_margin=1)
    inputs = drivers.truth_gates(kt, scen, T, jnp.float64)
    onset, end = (int(v) for v in scenario.maneuver_window(scen))
    gate = np.asarray(inputs[:, 0])
    assert gate.sum() == end + 1 - onset and gate[onset - 1] == 1 and gate[onset - 2] == 0
    np.testing.assert_array_equal(inputs[:, 1], scenario.turn_rates(scen, T))
    assert kt.uses_truth and not UKF().uses_truth and UKF(gate_source="truth").uses_truth


def test_missing_or_misshapen_truth_inputs_are_refused():
    n = 50  # refused before anything is traced: any measurements of the right shapes
    meas = scenario.Measurements(time=jnp.arange(n, dtype=float), z=jnp.ones((n, 3)),
                                 observer_position=jnp.zeros((n, 3)))  # fmt: skip
    kt = KnownTurnUKF()
    with pytest.raises(ValueError, match=r"truth inputs.*\(T, 2\)"):
        kt.run(kt.default_params(), meas)
    with pytest.raises(ValueError, match=r"gates: shape \(50,\), allowed \(50, 2\)"):
        kt.run(kt.default_params(), meas, jnp.zeros(50))


def test_float32_smoke():
    scen = scenario.scenario2(dtype=jnp.float32)
    _, meas = _simulate(jax.random.PRNGKey(0), scen, num_samples=T)
    kt = KnownTurnUKF(gate_source="truth")
    est, info = kt.run(kt.default_params(jnp.float32), meas, kt.truth_inputs(scen, T, jnp.float32))
    assert est.x.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(est.x)))
    assert int(info.initialised.sum()) == T - 1

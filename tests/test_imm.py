"""IMM: identical models reduce to a single UKF; mode probabilities on scenario 2; the
transition matrix from switching rates against scipy's expm; validation; the engine runs it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxtma import families, montecarlo, scenario
from jaxtma.detect import FilterConfig
from jaxtma.filters import IMM, imm, ukf
from jaxtma.params import make_params

T = 340


@pytest.fixture(scope="module")
def runs():
    scen = scenario.scenario2()
    truth, meas = scenario.simulate(jax.random.PRNGKey(7), scen, T)
    # Samples 60-62 missing: predicted through.
    meas = meas._replace(z=meas.z.at[59:62].set(jnp.nan))
    params = make_params()
    # Rates 0.1 up and 0.3 down: stationary distribution [0.75, 0.25].
    same = imm.Modes(
        sigma_w=jnp.array([0.04, 0.04]),
        rates=jnp.array([[0.0, 0.1], [0.3, 0.0]]),
        initial_probabilities=jnp.array([0.6, 0.4]),
    )
    filt = IMM(detector="off")
    default = IMM()
    return dict(
        truth=truth,
        meas=meas,
        same=jax.jit(lambda p, m: imm.run_modes(p, same, m, filt))(params, meas),
        default=jax.jit(default.run_with_modes)(default.default_params(), meas),
        ukf=jax.jit(ukf.run_filter, static_argnums=2)(params, meas, FilterConfig(detector="off")),
    )


def test_identical_models_equal_single_filter(runs):
    (est, info, modes), (ref_est, ref_info) = runs["same"], runs["ukf"]
    np.testing.assert_allclose(np.asarray(est.x), np.asarray(ref_est.x), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(est.P), np.asarray(ref_est.P), rtol=1e-8, atol=1e-9)
    for field in ("innovation", "innovation_cov", "nis", "statistic"):
        np.testing.assert_allclose(
            np.asarray(getattr(info, field)),
            np.asarray(getattr(ref_info, field)),
            rtol=1e-7,
            atol=1e-9,
        )
    for field in ("fused", "initialised"):
        np.testing.assert_array_equal(
            np.asarray(getattr(info, field)), np.asarray(getattr(ref_info, field))
        )
    # Identical likelihoods: the mode probabilities follow the Markov chain alone.
    mu = np.asarray(modes.probabilities)
    np.testing.assert_allclose(mu[-1], [0.75, 0.25], atol=1e-9)
    np.testing.assert_allclose(np.asarray(info.gate), 1.0 - mu[:, 0], atol=0)


def test_default_imm_mode_probabilities_on_scenario2(runs):
    est, info, modes = runs["default"]
    mu = np.asarray(modes.probabilities)
    assert np.all(np.isfinite(np.asarray(est.x))) and np.all(np.isfinite(mu))
    np.testing.assert_allclose(mu.sum(axis=1), 1.0, atol=1e-12)
    assert np.all((mu >= 0) & (mu <= 1))
    # Straight motion: mostly the quiet model; the turn (samples 300-312) wakes the high one.
    assert np.mean(mu[99:290, 1]) < 0.3
    assert np.max(mu[300:330, 1]) > 0.6
    # Not fused (missing samples): probabilities follow the Markov prediction, no likelihood.
    fused = np.asarray(info.fused)
    assert not fused[59:62].any()
    np.testing.assert_array_equal(np.asarray(modes.log_likelihood)[59:62], 0.0)
    # The default rates give the per-sample matrix [[0.98, 0.02], [0.10, 0.90]] at dt = 1 s.
    pred = mu[58] @ np.array([[0.98, 0.02], [0.10, 0.90]])
    np.testing.assert_allclose(mu[59], pred, rtol=1e-10)
    # Moment-matched output covariance is positive definite.
    assert np.all(np.linalg.eigvalsh(np.asarray(est.P)[1:]) > 0)
    # run() is run_with_modes() without the mode diagnostics.
    e2, i2 = IMM().run(IMM().default_params(), runs["meas"])
    np.testing.assert_array_equal(np.asarray(e2.x), np.asarray(est.x))


@pytest.mark.parametrize("M", [2, 3])
def test_transition_matrix_is_expm_of_the_generator(M):
    rng = np.random.default_rng(M)
    rates = rng.uniform(1e-4, 0.5, (M, M))
    np.fill_diagonal(rates, 0.0)
    generator = rates - np.diag(rates.sum(axis=1))
    for dt in (0.3, 1.0, 7.5):
        got = np.asarray(imm.transition_matrix(jnp.asarray(rates), dt))
        np.testing.assert_allclose(got, scipy.linalg.expm(generator * dt), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(got.sum(axis=1), 1.0, atol=1e-14)
    # Uneven intervals compose exactly: Pi(a) Pi(b) = Pi(a + b).
    a = np.asarray(imm.transition_matrix(jnp.asarray(rates), 0.4))
    b = np.asarray(imm.transition_matrix(jnp.asarray(rates), 1.1))
    ab = np.asarray(imm.transition_matrix(jnp.asarray(rates), 1.5))
    np.testing.assert_allclose(a @ b, ab, rtol=1e-12)


def test_default_rates_reproduce_the_per_sample_matrix():
    p = IMM().default_params()
    Pi = np.asarray(imm.transition_matrix(imm.modes_of(p).rates, 1.0))
    np.testing.assert_allclose(Pi, [[0.98, 0.02], [0.10, 0.90]], rtol=1e-13)


def test_params_and_config_validation():
    with pytest.raises(ValueError, match="sigma_w_high"):
        IMM().make_params(sigma_w_high=-1.0)
    with pytest.raises(ValueError, match="rate_up"):
        IMM().make_params(rate_up=0.0)
    with pytest.raises(ValueError, match="initial_high_probability"):
        IMM().make_params(initial_high_probability=1.0)
    with pytest.raises(ValueError, match="unknown parameter 'fudge'"):
        IMM().make_params(fudge=10.0)
    for bad, field in (
        (IMM(detector="both"), "detector"),
        (IMM(window=0), "window"),
        (IMM(window=2.5), "window"),
        (IMM(update="kf"), "update"),
    ):
        with pytest.raises(ValueError, match=field):
            bad.validate()
    p = IMM().make_params(sigma_w=0.02, sigma_w_high=2.0, rate_up=1e-4)
    assert float(p.sigma_w_high) == 2.0 and float(p.rate_up) == 1e-4


def test_float32_smoke():
    scen = scenario.scenario1(dtype=jnp.float32)
    _, meas = scenario.simulate(jax.random.PRNGKey(3), scen, 40)
    filt = IMM()
    est, info = jax.jit(filt.run)(filt.default_params(jnp.float32), meas)
    assert est.x.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(est.x))) and bool(jnp.all(jnp.isfinite(info.gate)))


def test_ekf_conditioned_update_runs():
    _, meas = scenario.simulate(jax.random.PRNGKey(4), scenario.scenario2(), 320)
    filt = IMM(update="ekf")
    est, info = jax.jit(filt.run)(filt.default_params(), meas)
    ref, _ = jax.jit(IMM().run)(IMM().default_params(), meas)
    assert bool(jnp.all(jnp.isfinite(est.x)))
    # Range is measured: the EKF- and UKF-conditioned IMMs agree closely.
    np.testing.assert_allclose(np.asarray(est.x)[10:], np.asarray(ref.x)[10:], rtol=0, atol=0.05)


@pytest.mark.slow
def test_monte_carlo_engine_runs_the_imm():
    res = montecarlo.run(
        jax.random.PRNGKey(0), families.scenario1, IMM(), None, num_samples=60, num_runs=4,
        progress=False,
    )  # fmt: skip
    assert np.asarray(res.summary.converged)[..., 3].all()
    assert res.filter == IMM()


def test_with_gate_refuses_a_bogus_gate():
    assert IMM().with_gate("soft") == IMM()
    with pytest.raises(ValueError, match="gate = 'bogus'"):
        IMM().with_gate("bogus")


def test_ukf_params_to_the_imm_is_a_message():
    from jaxtma import scenario

    _, meas = scenario.simulate(jax.random.PRNGKey(0), scenario.scenario1(), 20)
    with pytest.raises(
        ValueError, match=r"params must be IMMParams for IMM\(\) .*got FilterParams"
    ):
        IMM().run(make_params(), meas)

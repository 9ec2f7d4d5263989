"""IMM baseline: identical models reduce to a single UKF; mode probabilities on scenario 2."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import imm, scenario, ukf
from jaxtma.params import FilterConfig, make_params

T = 340


@pytest.fixture(scope="module")
def runs():
    scen = scenario.scenario2()
    truth, meas = scenario.simulate(jax.random.PRNGKey(7), scen, T)
    # Samples 60-62 missing: predicted through.
    meas = meas._replace(z=meas.z.at[59:62].set(jnp.nan))
    params = make_params()
    config = FilterConfig(detector="off")
    same = imm.make_imm_params(
        sigma_w=(0.04, 0.04), transition=((0.9, 0.1), (0.3, 0.7)), initial_probabilities=(0.6, 0.4)
    )
    default = imm.default_imm_params(params)
    run = jax.jit(imm.run_imm, static_argnums=2)
    return dict(
        truth=truth,
        same=run(params, meas, config, same),
        default=run(params, meas, config, default),
        ukf=jax.jit(ukf.run_filter, static_argnums=2)(params, meas, config),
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
    stationary = np.array([0.75, 0.25])  # of [[0.9, 0.1], [0.3, 0.7]]
    np.testing.assert_allclose(mu[-1], stationary, atol=1e-9)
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
    pred = mu[58] @ np.array([[0.98, 0.02], [0.10, 0.90]])
    np.testing.assert_allclose(mu[59], pred, rtol=1e-10)
    # Moment-matched output covariance is positive definite.
    assert np.all(np.linalg.eigvalsh(np.asarray(est.P)[1:]) > 0)


def test_make_imm_params_validation():
    with pytest.raises(ValueError, match="sigma_w"):
        imm.make_imm_params(sigma_w=(0.04, -1.0))
    with pytest.raises(ValueError, match="transition rows"):
        imm.make_imm_params(transition=((0.9, 0.2), (0.1, 0.9)))
    with pytest.raises(ValueError, match="transition has shape"):
        imm.make_imm_params(transition=((1.0,),))
    with pytest.raises(ValueError, match="initial_probabilities"):
        imm.make_imm_params(initial_probabilities=(0.5, 0.6))
    p = imm.make_imm_params(
        sigma_w=(0.01, 0.1, 1.0),
        transition=np.full((3, 3), 1 / 3),
        initial_probabilities=(1.0, 0.0, 0.0),
    )
    assert p.transition.shape == (3, 3)


def test_float32_smoke():
    scen = scenario.scenario1(dtype=jnp.float32)
    _, meas = scenario.simulate(jax.random.PRNGKey(3), scen, 40)
    est, info = jax.jit(imm.run_filter, static_argnums=2)(
        make_params(dtype=jnp.float32), meas, FilterConfig()
    )
    assert est.x.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(est.x))) and bool(jnp.all(jnp.isfinite(info.gate)))


@pytest.mark.slow
def test_registered_with_monte_carlo_engine():
    from jaxtma import families, montecarlo

    res = montecarlo.run(
        jax.random.PRNGKey(0),
        families.scenario1,
        montecarlo.make_bank(),
        num_samples=60,
        num_runs=4,
        filter="imm",
        backend="reference",
        progress=False,
    )
    assert np.asarray(res.summary.converged)[..., 3].all()

"""EKF baseline: exact Kalman filter on a linear measurement (numpy), scenario 1, NaN handling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import metrics, models, montecarlo, scenario
from jaxtma.detect import FilterConfig
from jaxtma.filters import ekf, ukf
from jaxtma.params import make_params

C = np.array(
    [
        [0.0, 0.0, 0.0, 1.0, 0.2, 0.0],
        [0.1, 0.0, 0.0, 0.0, 0.001, 0.0005],
        [0.0, 0.0, 0.3, 0.0, 0.0, 0.002],
    ]
)


def _linear(x):
    return jnp.asarray(C, x.dtype) @ x


def test_ekf_equals_exact_kalman_filter_on_linear_measurement():
    params = make_params(
        sigma_w=0.2, sigma_range_m=5.0, sigma_bearing_deg=0.5, sigma_elevation_deg=0.8
    )
    R = np.diag(np.asarray([params.sigma_range, params.sigma_bearing, params.sigma_elevation]) ** 2)

    @jax.jit
    def step(x, P, z, dt, disp):
        xp, Pp = ukf.predict(x, P, dt, disp, params.sigma_w, jnp.ones(()))
        return ekf.update(xp, Pp, z, params, measure=_linear)

    rng = np.random.default_rng(0)
    x = np.array([1.0, -2.0, 0.1, 100.0, 50.0, 30.0])
    P = np.diag([1.0, 1.0, 0.5, 50.0, 50.0, 20.0])
    xj, Pj = jnp.asarray(x), jnp.asarray(P)
    for _ in range(25):
        dt = 0.5 + rng.uniform()
        disp = rng.normal(size=3)
        z = C @ x + rng.normal(size=3) * np.sqrt(np.diag(R))
        # Exact KF, numpy.
        Phi = np.eye(6)
        Phi[3:, :3] = dt * np.eye(3)
        G = np.concatenate([dt * np.eye(3), 0.5 * dt**2 * np.eye(3)])
        xp = Phi @ x - np.concatenate([np.zeros(3), disp])
        Pp = Phi @ P @ Phi.T + float(params.sigma_w) ** 2 * G @ G.T
        S = C @ Pp @ C.T + R
        K = Pp @ C.T @ np.linalg.inv(S)
        nu = z - C @ xp
        x = xp + K @ nu
        P = (np.eye(6) - K @ C) @ Pp @ (np.eye(6) - K @ C).T + K @ R @ K.T
        xj, Pj, nuj, Sj, rep = step(xj, Pj, jnp.asarray(z), dt, jnp.asarray(disp))
        np.testing.assert_allclose(np.asarray(xj), x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.asarray(Pj), P, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(np.asarray(nuj), nu, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(Sj), S, rtol=1e-10)
        assert not bool(rep)


def test_default_jacobian_is_eq7_and_matches_jacfwd():
    params = make_params()
    x = jnp.array([3.0, -4.0, 0.5, 1500.0, -2000.0, 900.0])
    P = jnp.diag(jnp.array([4.0, 4.0, 1.0, 400.0, 400.0, 400.0]))
    z = models.measure(x) + jnp.array([5.0, 0.004, -0.003])
    a = ekf.update(x, P, z, params)
    b = ekf.update(x, P, z, params, jacobian=jax.jacfwd(models.measure))
    for u, v in zip(a, b, strict=True):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=1e-10, atol=1e-12)


def test_ekf_scenario1_converges_without_nan():
    scen = scenario.scenario1()
    params, config = make_params(), FilterConfig()
    keys = montecarlo.trajectory_keys(jax.random.PRNGKey(11), 0, 8)
    T = 150

    @jax.jit
    def run(keys):
        def one(i, key):
            truth, meas = scenario.simulate(key, scen, T)
            # Run 0 loses samples 40-42 (NaN): predicted through, not fused.
            missing = (i == 0) & (jnp.arange(T) >= 39) & (jnp.arange(T) <= 41)
            meas = meas._replace(z=jnp.where(missing[:, None], jnp.nan, meas.z))
            est, info = ekf.run_filter(params, meas, config)
            conv = metrics.convergence(metrics.errors(truth.state, est.x), 3)
            return est, info, conv

        return jax.vmap(one)(jnp.arange(8), keys)

    est, info, conv = run(keys)
    assert bool(jnp.all(jnp.isfinite(est.x))) and bool(jnp.all(jnp.isfinite(est.P)))
    assert bool(jnp.all(conv.converged[:, 3]))
    assert float(np.median(np.asarray(conv.sample[:, 3]))) < 60
    assert not bool(jnp.any(info.fused[0, 39:42])) and bool(jnp.all(info.fused[0, 42:]))
    assert bool(jnp.all(info.fused[1:, 2:]))
    assert not bool(jnp.any(info.initialised[:, 0])) and bool(jnp.all(info.initialised[:, 1:]))
    assert int(jnp.sum(info.repaired)) == 0


def test_float32_smoke():
    scen = scenario.scenario1(dtype=jnp.float32)
    truth, meas = scenario.simulate(jax.random.PRNGKey(5), scen, 60)
    est, info = jax.jit(ekf.run_filter, static_argnums=2)(
        make_params(dtype=jnp.float32), meas, FilterConfig(detector="bearing")
    )
    assert est.x.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(est.x)))
    err = metrics.errors(truth.state, est.x)
    assert float(err.elevation[-1]) < metrics.BOUNDS[2]


@pytest.mark.slow
def test_runs_in_the_monte_carlo_engine():
    from jaxtma import families
    from jaxtma.filters import EKF
    from jaxtma.params import make_bank

    res = montecarlo.run(
        jax.random.PRNGKey(0),
        families.scenario1,
        EKF(),
        make_bank(EKF()),
        num_samples=60,
        num_runs=4,
        progress=False,
    )
    assert res.filter == EKF()
    conv = np.asarray(res.summary.converged)
    assert conv.shape[:2] == (1, 4) and conv[..., 3].all()

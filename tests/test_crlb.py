"""Posterior CRLB: closed forms (Kalman covariance on a linear measurement), numpy references."""

import chex
import jax
import jax.numpy as jnp
import numpy as np

from jaxtma import crlb, models, scenario


def _phi_q(dt, sw):
    Phi = np.eye(6)
    Phi[3:, :3] = dt * np.eye(3)
    G = np.concatenate([dt * np.eye(3), 0.5 * dt**2 * np.eye(3)])
    return Phi, sw**2 * G @ G.T


def test_recursion_equals_kalman_covariance_on_linear_measurement():
    # Linear measurement z = C x + v: the bound is the Kalman filter's covariance exactly.
    rng = np.random.default_rng(0)
    C = rng.normal(size=(3, 6))
    R = np.diag([4.0, 0.5, 2.0])
    P0 = np.diag([4.0, 3.0, 2.0, 100.0, 80.0, 50.0])
    dts = np.array([1.0, 0.5, 2.0, 1.0, 1.5] * 8)
    sw = 0.3
    M = np.broadcast_to(C.T @ np.linalg.solve(R, C), (dts.size, 6, 6))
    out = np.asarray(jax.jit(crlb.recursion)(jnp.asarray(P0), jnp.asarray(dts), sw, jnp.asarray(M)))
    P = P0
    for k, dt in enumerate(dts):
        Phi, Q = _phi_q(dt, sw)
        Pp = Phi @ P @ Phi.T + Q
        S = C @ Pp @ C.T + R
        K = Pp @ C.T @ np.linalg.inv(S)
        P = (np.eye(6) - K @ C) @ Pp @ (np.eye(6) - K @ C).T + K @ R @ K.T
        np.testing.assert_allclose(out[k], P, rtol=1e-9, atol=1e-12)


def _numpy_pcrlb(states, dt, sw, R):
    """Information-form reference with explicit inverses and finite-difference Jacobians."""

    def h(x):
        r = x[3:]
        return np.array(
            [np.linalg.norm(r), np.arctan2(r[0], r[1]), np.arctan2(np.hypot(r[0], r[1]), r[2])]
        )

    def jac(x):
        H = np.zeros((3, 6))
        for i in range(6):
            e = np.zeros(6)
            e[i] = 1e-3
            d = h(x + e) - h(x - e)
            d[1] = (d[1] + np.pi) % (2 * np.pi) - np.pi
            H[:, i] = d / 2e-3
        return H

    def fix_cov(r):
        rng_, b, e = (
            np.linalg.norm(r),
            np.arctan2(r[0], r[1]),
            np.arctan2(np.hypot(r[0], r[1]), r[2]),
        )
        J = np.array(
            [
                [np.sin(e) * np.sin(b), rng_ * np.sin(e) * np.cos(b), rng_ * np.cos(e) * np.sin(b)],
                [
                    np.sin(e) * np.cos(b),
                    -rng_ * np.sin(e) * np.sin(b),
                    rng_ * np.cos(e) * np.cos(b),
                ],
                [np.cos(e), 0.0, -rng_ * np.sin(e)],
            ]
        )
        return J @ R @ J.T

    J0 = np.zeros((6, 6))
    for s in states:
        P1, P2 = fix_cov(s[0, 3:]), fix_cov(s[1, 3:])
        P = np.block([[(P1 + P2) / dt**2, P2 / dt], [P2 / dt, P2]])
        J0 += np.linalg.inv(P) / len(states)
    Phi, Q = _phi_q(dt, sw)
    J = J0
    out = [np.linalg.inv(J)]
    for k in range(2, states.shape[1]):
        M = np.mean([jac(s[k]).T @ np.linalg.inv(R) @ jac(s[k]) for s in states], axis=0)
        J = np.linalg.inv(Q + Phi @ np.linalg.inv(J) @ Phi.T) + M
        out.append(np.linalg.inv(J))
    return np.stack(out)


def test_posterior_crlb_matches_information_form_reference():
    scen = scenario.scenario1(sigma_accel_mps2=0.05)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    truths = jax.jit(jax.vmap(lambda k: scenario.simulate(k, scen, 25)[0]))(keys)
    sw = 0.05
    b = jax.jit(crlb.posterior_crlb)(
        truths.state, truths.time[0], sw, scen.sigma_range, scen.sigma_bearing, scen.sigma_elevation
    )
    R = np.diag(np.asarray([scen.sigma_range, scen.sigma_bearing, scen.sigma_elevation]) ** 2)
    ref = _numpy_pcrlb(np.asarray(truths.state), 1.0, sw, R)
    chex.assert_shape(b.cov, (25, 6, 6))
    assert not bool(b.defined[0]) and bool(jnp.all(b.defined[1:]))
    np.testing.assert_array_equal(np.asarray(b.cov[0]), 0.0)
    np.testing.assert_allclose(np.asarray(b.cov[1:]), ref, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(
        np.asarray(b.position[1:]), np.sqrt(np.trace(ref[:, 3:, 3:], axis1=1, axis2=2)), rtol=1e-5
    )
    np.testing.assert_allclose(
        np.asarray(b.velocity[1:]), np.sqrt(np.trace(ref[:, :3, :3], axis1=1, axis2=2)), rtol=1e-5
    )
    # More data, less uncertainty: the bound shrinks over the run (position block).
    assert float(b.position[-1]) < float(b.position[1])


def test_expected_information_is_mean_over_truths():
    rng = np.random.default_rng(1)
    states = rng.normal(size=(3, 4, 6)) * np.array([1, 1, 1, 1000, 1000, 1000]) + np.array(
        [0, 0, 0, 2000, 2000, 2000]
    )
    R = jnp.diag(jnp.array([100.0, 1e-4, 2e-4]))
    M = np.asarray(crlb.expected_information(jnp.asarray(states), R))
    jac = jax.jit(jax.vmap(jax.jacfwd(models.measure)))
    H = np.asarray(jac(jnp.asarray(states.reshape(-1, 6)))).reshape(3, 4, 3, 6)
    Rinv = np.linalg.inv(np.asarray(R))
    ref = np.mean(np.einsum("nkmi,mp,nkpj->nkij", H, Rinv, H), axis=0)
    np.testing.assert_allclose(M, ref, rtol=1e-10)


def test_float32_smoke():
    scen = scenario.scenario1(dtype=jnp.float32)
    truth, _ = jax.jit(scenario.simulate, static_argnums=2)(jax.random.PRNGKey(2), scen, 50)
    b = jax.jit(crlb.posterior_crlb)(
        truth.state,
        truth.time,
        jnp.float32(0.04),
        scen.sigma_range,
        scen.sigma_bearing,
        scen.sigma_elevation,
    )
    assert b.cov.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(b.cov)))
    assert bool(jnp.all(b.position[1:] > 0))

"""Tests of jaxtma.models: closed forms of Phi, Gamma, Q, b, h and eq. 7 against jacfwd."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import models


def _np_phi(dt):
    phi = np.eye(6)
    phi[3:, :3] = dt * np.eye(3)
    return phi


@pytest.mark.parametrize("dt", [1.0, 0.5, 2.7])
def test_transition_gamma_q_closed_forms(dt):
    phi = models.transition_matrix(jnp.array(dt))
    chex.assert_shape(phi, (6, 6))
    np.testing.assert_array_equal(np.asarray(phi), _np_phi(dt))
    gamma = models.noise_gain(jnp.array(dt))
    chex.assert_shape(gamma, (6, 3))
    np.testing.assert_allclose(
        np.asarray(gamma), np.vstack([dt * np.eye(3), 0.5 * dt**2 * np.eye(3)]), rtol=1e-15
    )
    sw = 0.04
    Q = np.asarray(models.process_noise(jnp.array(dt), jnp.array(sw)))
    chex.assert_shape(Q, (6, 6))
    # Block closed forms of sigma_w^2 Gamma Gamma^T.
    np.testing.assert_allclose(Q[:3, :3], sw**2 * dt**2 * np.eye(3), rtol=1e-14, atol=0)
    np.testing.assert_allclose(Q[:3, 3:], sw**2 * dt**3 / 2 * np.eye(3), rtol=1e-14, atol=0)
    np.testing.assert_allclose(Q[3:, :3], sw**2 * dt**3 / 2 * np.eye(3), rtol=1e-14, atol=0)
    np.testing.assert_allclose(Q[3:, 3:], sw**2 * dt**4 / 4 * np.eye(3), rtol=1e-14, atol=0)
    np.testing.assert_array_equal(Q, Q.T)
    eig = np.linalg.eigvalsh(Q)
    assert np.sum(eig > 1e-12 * eig.max()) == 3  # rank 3 (three noise inputs)
    assert eig.min() > -1e-15


def test_transition_composes():
    a, b = 0.7, 1.9
    np.testing.assert_allclose(
        np.asarray(models.transition_matrix(a) @ models.transition_matrix(b)),
        np.asarray(models.transition_matrix(a + b)),
        rtol=1e-15,
        atol=1e-15,
    )


def test_observer_input_and_predict_state():
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=6) * [10, 10, 1, 1000, 1000, 500]
        d = rng.normal(size=3) * 5
        dt = rng.uniform(0.2, 3.0)
        b = np.asarray(models.observer_input(jnp.asarray(d)))
        np.testing.assert_array_equal(b, np.concatenate([np.zeros(3), -d]))
        pred = models.predict_state(jnp.asarray(x), jnp.asarray(dt), jnp.asarray(d))
        chex.assert_shape(pred, (6,))
        np.testing.assert_allclose(np.asarray(pred), _np_phi(dt) @ x + b, rtol=1e-14, atol=1e-10)


def test_measure_hand_values():
    x = jnp.array([1.0, 2.0, 3.0, 1500.0, 1500.0, 3000.0 / np.sqrt(2.0)])
    z = np.asarray(models.measure(x))
    np.testing.assert_allclose(z, [3000.0, np.pi / 4, np.pi / 4], rtol=1e-12)
    z = np.asarray(models.measure(jnp.array([0, 0, 0, -3.0, -4.0, 0.0])))
    np.testing.assert_allclose(z, [5.0, np.arctan2(-3.0, -4.0), np.pi / 2], rtol=1e-12)


def _random_states(rng, n):
    r = rng.uniform(50.0, 5000.0, n)
    b = rng.uniform(-np.pi, np.pi, n)
    e = rng.uniform(0.05, np.pi - 0.05, n)
    pos = np.stack([r * np.sin(e) * np.sin(b), r * np.sin(e) * np.cos(b), r * np.cos(e)], 1)
    vel = rng.normal(size=(n, 3)) * 10
    return np.concatenate([vel, pos], axis=1)


def test_measurement_jacobian_vs_jacfwd_many_states():
    rng = np.random.default_rng(1)
    X = jnp.asarray(_random_states(rng, 500))
    H = jax.vmap(models.measurement_jacobian)(X)
    chex.assert_shape(H, (500, 3, 6))
    H_ad = jax.vmap(jax.jacfwd(models.measure))(X)
    np.testing.assert_allclose(np.asarray(H), np.asarray(H_ad), rtol=1e-10, atol=1e-13)
    # Velocity columns are zero (h depends on position only).
    np.testing.assert_array_equal(np.asarray(H)[:, :, :3], 0.0)


def test_measurement_jacobian_vs_finite_differences():
    rng = np.random.default_rng(2)
    X = _random_states(rng, 10)
    for x in X:
        H = np.asarray(models.measurement_jacobian(jnp.asarray(x)))
        fd = np.zeros((3, 6))
        for j in range(6):
            h = 1e-4 * max(1.0, abs(x[j]))
            xp, xm = x.copy(), x.copy()
            xp[j] += h
            xm[j] -= h
            dz = np.asarray(models.measure(jnp.asarray(xp))) - np.asarray(
                models.measure(jnp.asarray(xm))
            )
            dz[1] = np.pi - np.mod(np.pi - dz[1], 2 * np.pi)
            fd[:, j] = dz / (2 * h)
        np.testing.assert_allclose(H, fd, rtol=1e-5, atol=1e-10)


def test_measurement_noise():
    R = models.measurement_noise(jnp.array(10.0), jnp.array(0.01), jnp.array(0.02))
    chex.assert_shape(R, (3, 3))
    np.testing.assert_allclose(np.asarray(R), np.diag([100.0, 1e-4, 4e-4]), rtol=1e-15)


def test_models_shapes_jit_vmap_float32():
    x = jnp.array([1.0, -2.0, 0.1, 1000.0, -500.0, 300.0])
    d = jnp.array([5.0, 0.0, 0.0])
    fns = {
        "transition_matrix": (models.transition_matrix, (jnp.array(1.0),), (6, 6)),
        "noise_gain": (models.noise_gain, (jnp.array(1.0),), (6, 3)),
        "process_noise": (models.process_noise, (jnp.array(1.0), jnp.array(0.04)), (6, 6)),
        "observer_input": (models.observer_input, (d,), (6,)),
        "predict_state": (models.predict_state, (x, jnp.array(1.0), d), (6,)),
        "measure": (models.measure, (x,), (3,)),
        "measurement_jacobian": (models.measurement_jacobian, (x,), (3, 6)),
        "measurement_noise": (
            models.measurement_noise,
            (jnp.array(10.0), jnp.array(0.01), jnp.array(0.01)),
            (3, 3),
        ),
    }
    for name, (fn, args, shape) in fns.items():
        out = fn(*args)
        chex.assert_shape(out, shape)
        assert out.dtype == jnp.float64, name
        chex.assert_trees_all_close(jax.jit(fn)(*args), out, rtol=1e-12)
        outb = jax.vmap(fn)(*[jnp.stack([a, a, a]) for a in args])
        chex.assert_shape(outb, (3,) + shape)
        chex.assert_trees_all_close(outb[1], out, rtol=1e-12)
        out32 = fn(*[a.astype(jnp.float32) for a in args])
        assert out32.dtype == jnp.float32, name
        chex.assert_trees_all_close(out32, out.astype(jnp.float32), rtol=1e-5, atol=1e-6)


def test_process_noise_no_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(dt, sw):
        return models.process_noise(dt, sw), models.transition_matrix(dt)

    for dt, sw in ((1.0, 0.04), (2.0, 0.1), (0.5, 1.0)):
        Q, _ = f(jnp.array(dt), jnp.array(sw))
        assert float(Q[0, 0]) == pytest.approx(sw**2 * dt**2)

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


# --------------------------------------------------------------------------------------------
# Coordinated turn (issue 16)


def _np_turn_factors(omega, dt):
    """``(cos a, sin a, S, C)`` through numpy's sinc (exact at 0, independent of the series)."""
    a = omega * dt
    S = dt * np.sinc(a / np.pi)  # sin(a) / a
    C = dt * 0.5 * a * np.sinc(a / (2.0 * np.pi)) ** 2  # (1 - cos a) / a = 2 sin^2(a/2) / a
    return np.cos(a), np.sin(a), S, C


def _np_ct(x, dt, d):
    vx, vy, vz, rx, ry, rz, w = x
    c, s, S, C = _np_turn_factors(w, dt)
    return np.array([vx * c + vy * s, -vx * s + vy * c, vz, rx + S * vx + C * vy - d[0],
                     ry - C * vx + S * vy - d[1], rz + dt * vz - d[2], w])  # fmt: skip


def test_ct_prediction_with_true_omega_follows_scenario2_turn():
    """Scenario 2 (255 -> 290 deg at 3 deg/s from sample 300): the CT prediction from the true
    state with the true turn rate gives the true next velocity to rounding. The simulator moves
    the position by ``dt v_k`` (the velocity held over the interval, its convention), the CT
    model by the integral of the turning velocity: their difference is the integral of
    ``Rot(omega t) v_k - v_k`` over the interval, computed here by quadrature."""
    from scipy.integrate import quad

    from jaxtma import scenario

    scen = scenario.scenario2()
    truth, _ = scenario.simulate(jax.random.PRNGKey(0), scen, 320, random_acceleration=False)
    state = np.asarray(truth.state)
    obs = np.asarray(truth.observer_position)
    dt = float(scen.dt)
    omega = float(scen.turn_rate)  # course increasing: omega > 0 (clockwise)
    predict = jax.jit(models.ct_predict_state)
    # Array index k holds sample k + 1; the full 3-degree steps are samples 300 -> 311.
    for k in range(299, 310):
        x = np.append(state[k], omega)
        got = np.asarray(predict(jnp.asarray(x), dt, jnp.asarray(obs[k + 1] - obs[k])))
        np.testing.assert_allclose(got[:3], state[k + 1, :3], rtol=1e-12, atol=1e-12)

        def turning(t, i, vx, vy):
            c, s = np.cos(omega * t), np.sin(omega * t)
            return (vx * c + vy * s, -vx * s + vy * c)[i]

        v = (state[k, 0], state[k, 1])
        shift = np.array([quad(turning, 0.0, dt, args=(i, *v), epsabs=1e-14)[0] for i in (0, 1)])
        shift -= dt * state[k, :2]
        # Relative 1e-12 of positions of ~10 km: rounding, not a difference of the models.
        np.testing.assert_allclose(got[3:5], state[k + 1, 3:5] + shift, rtol=1e-12, atol=1e-8)
        np.testing.assert_allclose(got[5], state[k + 1, 5], rtol=1e-12, atol=1e-8)
        assert got[6] == omega
        # The shift is real (about v dt a / 2 = 0.3 m): the test would see a CV position.
        assert np.linalg.norm(shift) > 0.1
    # On the straight legs the CT model with omega = 0 is the simulator's motion.
    for k in (10, 200, 315):
        x = np.append(state[k], 0.0)
        got = np.asarray(predict(jnp.asarray(x), dt, jnp.asarray(obs[k + 1] - obs[k])))
        np.testing.assert_allclose(got[:6], state[k + 1], rtol=1e-12, atol=1e-8)


@pytest.mark.parametrize("omega", [0.0, 1e-9, -1e-5, 0.02, 0.1999 / 1.7, 0.2001 / 1.7, -0.4])
def test_ct_predict_state_against_numpy_closed_form(omega):
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.normal(0, 5, 3), rng.normal(0, 3000, 3), [omega]])
    d = rng.normal(0, 5, 3)
    got = np.asarray(models.ct_predict_state(jnp.asarray(x), 1.7, jnp.asarray(d)))
    np.testing.assert_allclose(got, _np_ct(x, 1.7, d), rtol=1e-13, atol=1e-11)
    c, s, S, C = (float(v) for v in models.turn_factors(jnp.asarray(omega), 1.7))
    np.testing.assert_allclose([c, s, S, C], _np_turn_factors(omega, 1.7), rtol=1e-14,
                               atol=1e-16)  # fmt: skip


def test_ct_at_zero_turn_rate_is_the_cv_model():
    rng = np.random.default_rng(6)
    for _ in range(5):
        x = np.concatenate([rng.normal(0, 5, 3), rng.normal(0, 3000, 3)])
        d = rng.normal(0, 5, 3)
        cv = np.asarray(models.predict_state(jnp.asarray(x), 2.3, jnp.asarray(d)))
        ct = np.asarray(models.ct_predict_state(jnp.asarray(np.append(x, 0.0)), 2.3, d))
        np.testing.assert_allclose(ct[:6], cv, rtol=1e-15, atol=1e-12)
        assert ct[6] == 0.0
        # omega -> 0: the difference vanishes linearly (|d r| <= |omega| dt^2 |v| / 2 + ...).
        for w in (1e-3, 1e-5, 1e-7):
            ct = np.asarray(models.ct_predict_state(jnp.asarray(np.append(x, w)), 2.3, d))
            assert np.max(np.abs(ct[:6] - cv)) <= 2.0 * w * 2.3**2 * np.max(np.abs(x[:3])) + 1e-9


@pytest.mark.parametrize("omega", [0.0, 1e-6, -1e-6, 0.05, 0.1999, 0.2001, -0.3])
def test_ct_jacobian_against_finite_differences_around_zero(omega):
    """jacfwd (and the gradient) of the transition against central differences, at and around
    omega = 0 and on both sides of the series branch (|omega dt| = 0.2, dt = 1)."""
    rng = np.random.default_rng(7)
    x = np.concatenate([rng.normal(0, 5, 3), rng.normal(0, 3000, 3), [omega]])
    d = np.zeros(3)
    J = np.asarray(jax.jacfwd(models.ct_predict_state)(jnp.asarray(x), 1.0, jnp.asarray(d)))
    assert np.all(np.isfinite(J))
    h = 1e-6
    fd = np.empty((7, 7))
    for i in range(7):
        e = np.zeros(7)
        e[i] = h * max(1.0, abs(x[i]) * 1e-3)
        fd[:, i] = (_np_ct(x + e, 1.0, d) - _np_ct(x - e, 1.0, d)) / (2 * e[i])
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-6)
    # At omega = 0 the turn-rate column is the closed form: d v / d omega = dt [vy, -vx],
    # d r / d omega = dt^2 / 2 [vy, -vx].
    if omega == 0.0:
        vx, vy = x[0], x[1]
        np.testing.assert_allclose(J[[0, 1, 3, 4], 6], [vy, -vx, vy / 2, -vx / 2], rtol=1e-14)
    grad = jax.grad(lambda w: sum(models.turn_factors(w, 1.0)[2:]))(jnp.asarray(omega))
    assert np.isfinite(float(grad))


def test_ct_process_noise_blocks():
    Q = np.asarray(models.ct_process_noise(jnp.asarray(2.0), 0.04, 0.01))
    chex.assert_shape(Q, (7, 7))
    np.testing.assert_allclose(Q[:6, :6], np.asarray(models.process_noise(2.0, 0.04)),
                               rtol=1e-15)  # fmt: skip
    np.testing.assert_allclose(Q[6, 6], (0.01 * 2.0) ** 2, rtol=1e-15)
    np.testing.assert_array_equal(Q[6, :6], 0.0)
    np.testing.assert_array_equal(Q[:6, 6], 0.0)


def test_ct_float32_smoke():
    x = jnp.array([3.0, -4.0, 0.1, 2000.0, -1500.0, -80.0, 0.0], jnp.float32)
    d = jnp.array([5.0, 0.0, 0.0], jnp.float32)
    for w in (0.0, 0.05, 0.5):
        out = jax.jit(models.ct_predict_state)(x.at[6].set(w), jnp.float32(1.0), d)
        chex.assert_shape(out, (7,))
        chex.assert_type(out, jnp.float32)
        chex.assert_tree_all_finite(out)
        J = jax.jacfwd(models.ct_predict_state)(x.at[6].set(w), jnp.float32(1.0), d)
        chex.assert_type(J, jnp.float32)
        chex.assert_tree_all_finite(J)
    Q = models.ct_process_noise(jnp.float32(1.0), jnp.float32(0.04), jnp.float32(0.001))
    chex.assert_type(Q, jnp.float32)

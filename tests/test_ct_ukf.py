"""Tests of jaxtma.filters.ct_ukf: a numpy CT-UKF sample by sample, matched-truth consistency on
a coordinated-turn truth simulated here, the turn on scenario 2, float32, gradients, validation."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import detect, metrics, scenario
from jaxtma.filters import CTUKF, UKF, Vmapped
from jaxtma.scenario import Measurements

T = 340


# --------------------------------------------------------------------------------------------
# An independent numpy CT-UKF (textbook weights, numpy's sinc for the turn)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _np_ct(x, dt, d):
    vx, vy, vz, rx, ry, rz, w = x
    a = w * dt
    S = dt * np.sinc(a / np.pi)
    C = dt * 0.5 * a * np.sinc(a / (2 * np.pi)) ** 2
    c, s = np.cos(a), np.sin(a)
    return np.array([vx * c + vy * s, -vx * s + vy * c, vz, rx + S * vx + C * vy - d[0],
                     ry - C * vx + S * vy - d[1], rz + dt * vz - d[2], w])  # fmt: skip


def _np_h(x):
    rx, ry, rz = x[3:6]
    return np.array([np.sqrt(rx**2 + ry**2 + rz**2), np.arctan2(rx, ry),
                     np.arctan2(np.hypot(rx, ry), rz)])  # fmt: skip


def _np_q(dt, sw, so):
    G = np.vstack([dt * np.eye(3), 0.5 * dt**2 * np.eye(3)])
    Q = np.zeros((7, 7))
    Q[:6, :6] = sw**2 * G @ G.T
    Q[6, 6] = (so * dt) ** 2
    return Q


def _np_polar(z, R):
    r, b, e = z
    p = np.array([r * np.sin(e) * np.sin(b), r * np.sin(e) * np.cos(b), r * np.cos(e)])
    J = np.array([
        [np.sin(e) * np.sin(b), r * np.sin(e) * np.cos(b), r * np.cos(e) * np.sin(b)],
        [np.sin(e) * np.cos(b), -r * np.sin(e) * np.sin(b), r * np.cos(e) * np.cos(b)],
        [np.cos(e), 0.0, -r * np.sin(e)],
    ])  # fmt: skip
    return p, J @ R @ J.T


def _np_weights(p, n=7):
    lam = p["alpha"] ** 2 * (n + p["kappa"]) - n
    wm = np.full(2 * n + 1, 0.5 / (n + lam))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = wm[0] + 1 - p["alpha"] ** 2 + p["beta"]
    return np.sqrt(n + lam), wm, wc


def _np_points(x, P, scale):
    L = np.linalg.cholesky(P)
    return np.vstack([x, x + scale * L.T, x - scale * L.T])


def _np_ct_ukf(p, meas, threshold, window=5):
    """The CT-UKF in numpy: two-point start (omega 0), unscented prediction and update (textbook
    weighted sums), hard-gated window detector. Returns per-sample x (7,), P (7, 7), gate, NIS."""
    t, z, o = (np.asarray(a, np.float64) for a in meas)
    R = np.diag([p["sigma_range"], p["sigma_bearing"], p["sigma_elevation"]]) ** 2
    scale, wm, wc = _np_weights(p)
    xs, Ps, gates, nises = [], [], [], []
    first, x, P, t_est, o_est = None, None, None, None, None
    gate, hist = 0.0, []
    for k in range(len(t)):
        valid = np.all(np.isfinite(z[k]))
        nis = 0.0
        if x is None:
            if valid and first is None:
                first = (*_np_polar(z[k], R), t[k], o[k])
            elif valid:
                r1, P1, t1, o1 = first
                r2, P2 = _np_polar(z[k], R)
                dt = t[k] - t1
                x = np.concatenate([(r2 - r1 + o[k] - o1) / dt, r2, [0.0]])
                P = np.zeros((7, 7))
                P[:6, :6] = np.block([[(P1 + P2) / dt**2, P2 / dt], [P2 / dt, P2]])
                P[6, 6] = p["omega_prior_std"] ** 2
                t_est, o_est = t[k], o[k]
        else:
            dt, d = t[k] - t_est, o[k] - o_est
            X = _np_points(x, P, scale)
            Y = np.array([_np_ct(xi, dt, d) for xi in X])
            x = wm @ Y
            q = 1.0 + (p["fudge"] - 1.0) * gate
            P = (wc[:, None] * (Y - x)).T @ (Y - x) + q * _np_q(dt, p["sigma_w"], p["sigma_omega"])
            t_est, o_est = t[k], o[k]
            if valid:
                X = _np_points(x, P, scale)
                Z = np.array([_np_h(xi) for xi in X])
                dz = Z - Z[0]
                dz[:, 1] = _wrap(dz[:, 1])
                m = wm @ dz
                y_hat = Z[0] + m
                Pyy = (wc[:, None] * (dz - m)).T @ (dz - m) + R
                Pxy = (wc[:, None] * (X - x)).T @ (dz - m)
                G = np.linalg.solve(Pyy, Pxy.T).T
                nu = z[k] - y_hat
                nu[1] = _wrap(nu[1])
                x = x + G @ nu
                P = P - G @ Pyy @ G.T
                nis = float(nu @ np.linalg.solve(Pyy, nu))
                hist.append(nis)
                gate = float(len(hist) >= window and sum(hist[-window:]) > threshold)
        xs.append(np.zeros(7) if x is None else x.copy())
        Ps.append(np.zeros((7, 7)) if x is None else P.copy())
        gates.append(gate if x is not None else 0.0)
        nises.append(nis)
    return np.array(xs), np.array(Ps), np.array(gates), np.array(nises)


@pytest.fixture(scope="module")
def run2():
    scen = scenario.scenario2()
    truth, meas = scenario.simulate(jax.random.PRNGKey(3), scen, T)
    # Missing samples (one on the straight leg, one in the turn) are predicted through.
    meas = meas._replace(z=meas.z.at[59:62].set(jnp.nan).at[305].set(jnp.nan))
    filt = CTUKF()
    # A low threshold, so that the detector opens and its inflation is checked too.
    params = filt.make_params(threshold=12.0)
    est, info, turn = jax.jit(filt.run_with_turn)(params, meas)
    return truth, meas, filt, params, est, info, turn


def test_matches_numpy_ct_ukf_sample_by_sample(run2):
    truth, meas, filt, params, est, info, turn = run2
    user = {f.name: float(getattr(params, f.name)) for f in filt.schema.fields}
    x, P, gates, nis = _np_ct_ukf(user, meas, threshold=12.0)
    assert 0 < gates.sum() < T - 50  # the detector opened and closed again
    assert not np.any(np.asarray(info.repaired))
    # float64 throughout: equal to rounding, relative 1e-10 (positions are ~1e4 m).
    np.testing.assert_allclose(np.asarray(est.x), x[:, :6], rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(np.asarray(est.P), P[:, :6, :6], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.asarray(turn.omega), x[:, 6], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(
        np.asarray(turn.omega_std), np.sqrt(np.maximum(P[:, 6, 6], 0.0)), rtol=1e-8, atol=1e-13
    )
    np.testing.assert_array_equal(np.asarray(info.gate), gates)
    np.testing.assert_allclose(np.asarray(info.nis), nis, rtol=1e-8, atol=1e-10)
    fused = np.asarray(info.fused)
    assert not fused[59:62].any() and not fused[305]
    chex.assert_shape(est.x, (T, 6))
    chex.assert_shape(est.P, (T, 6, 6))
    chex.assert_shape(turn.omega, (T,))


def test_turn_rate_learnt_in_scenario2_turn(run2):
    truth, meas, filt, params, est, info, turn = run2
    omega = np.degrees(np.asarray(turn.omega))
    # Straight legs: near zero; in the 3 deg/s turn (samples 300-312) it moves towards 3.
    assert np.max(np.abs(omega[100:290])) < 1.0
    assert np.max(omega[300:320]) > 1.0
    assert np.all(np.isfinite(np.asarray(est.P)))


# --------------------------------------------------------------------------------------------
# Matched truth: a coordinated-turn target with the filter's own process noise


N_MC, T_MC = 96, 150
SIGMA_W, SIGMA_OMEGA_DEG = 0.04, 0.05


def _ct_truth(rng, filt_params):
    """One CT engagement drawn from the filter's own model: state ``x_{k+1} = f(x_k) + w``,
    ``w ~ N(0, Q)``, with omega_0 ~ N(0, omega_prior_std^2); a straight 5 m/s observer."""
    dt = 1.0
    so = np.radians(SIGMA_OMEGA_DEG)
    Q = _np_q(dt, SIGMA_W, so)
    course = rng.uniform(0, 2 * np.pi)
    v = 5.0 * np.array([np.sin(course), np.cos(course), 0.0])
    b = rng.uniform(-np.pi, np.pi)
    r = 3000.0 * np.array([np.sin(1.4) * np.sin(b), np.sin(1.4) * np.cos(b), np.cos(1.4)])
    x = np.concatenate([v, r, [rng.normal(0, float(filt_params.omega_prior_std))]])
    obs_v = np.array([5.0, 0.0, 0.0])
    states, obs = [x], [np.zeros(3)]
    for _ in range(T_MC - 1):
        x = _np_ct(x, dt, obs_v * dt) + rng.multivariate_normal(np.zeros(7), Q)
        states.append(x)
        obs.append(obs[-1] + obs_v * dt)
    states = np.array(states)
    sig = np.array([10.0, np.radians(0.33), np.radians(0.33)])
    z = np.array([_np_h(s) for s in states]) + sig * rng.normal(size=(T_MC, 3))
    z[:, 1] = _wrap(z[:, 1])
    meas = Measurements(time=np.arange(T_MC, dtype=float), z=z, observer_position=np.array(obs))
    return states, meas


def _fraction_outside(values, dof, n):
    lo = detect.chi2_quantile(0.025, dof * n) / n
    hi = detect.chi2_quantile(0.975, dof * n) / n
    return float(np.mean((values < lo) | (values > hi)))


def test_nees_and_nis_inside_chi2_band_on_matched_ct_truth():
    filt = CTUKF(detector="off")
    params = filt.make_params(sigma_w=SIGMA_W, sigma_omega_deg_s2=SIGMA_OMEGA_DEG)
    rng = np.random.default_rng(11)
    runs = [_ct_truth(rng, params) for _ in range(N_MC)]
    states = np.stack([s for s, _ in runs])
    meas = jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack(a)), *[m for _, m in runs])
    run = jax.jit(lambda p: filt.histories(p, meas))
    est, info = run(params)
    chex.assert_shape(est.x, (N_MC, T_MC, 6))
    chex.assert_tree_all_finite((est, info))
    nees = np.asarray(metrics.nees(states[:, 2:, :6], est.x[:, 2:], est.P[:, 2:])).mean(0)
    frac = _fraction_outside(nees, 6, N_MC)
    assert frac <= 0.10, frac
    assert 5.7 < nees.mean() < 6.3, nees.mean()
    mean_nis = np.asarray(info.nis[:, 2:]).mean(0)
    assert _fraction_outside(mean_nis, 3, N_MC) <= 0.10
    # The band has power: a CV-like filter (turn-rate noise 100x too small) fails it.
    bad = filt.make_params(sigma_w=SIGMA_W, sigma_omega_deg_s2=SIGMA_OMEGA_DEG / 100)
    est_b, _ = run(bad)
    nees_b = np.asarray(metrics.nees(states[:, 2:, :6], est_b.x[:, 2:], est_b.P[:, 2:])).mean(0)
    assert _fraction_outside(nees_b, 6, N_MC) > 0.3


# --------------------------------------------------------------------------------------------
# Contract, float32, gradients, validation


def test_float32_smoke_and_protocol(run2):
    truth, meas, filt, params, *_ = run2
    m32 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), meas)
    est, info = jax.jit(filt.run)(filt.default_params(jnp.float32), m32)
    chex.assert_type(est.x, jnp.float32)
    chex.assert_shape(est.P, (T, 6, 6))
    chex.assert_tree_all_finite((est, info))
    # step/init reproduce run (the Filter protocol).
    p = filt.default_params()
    state = filt.init(p, jnp.float64)
    xs = []
    step = jax.jit(filt.step)
    for k in range(40):
        state, (e, _) = step(p, state, (meas.time[k], meas.z[k], meas.observer_position[k]))
        xs.append(e.x)
    ref, _ = jax.jit(filt.run)(p, jax.tree_util.tree_map(lambda a: a[:40], meas))
    np.testing.assert_allclose(np.stack(xs), np.asarray(ref.x), rtol=1e-12, atol=1e-12)
    assert filt.kind == "ct_ukf" and hash(filt) != hash(UKF()) and filt != UKF()
    assert "sigma_omega_deg_s2" in filt.search_names


def test_gradient_through_filter_is_finite(run2):
    truth, meas, filt, params, *_ = run2
    short = jax.tree_util.tree_map(lambda a: a[:120], meas)

    def loss(p):
        est, _ = filt.run(p, short)
        return jnp.sum((est.x[10:, 3:] - truth.state[10:120, 3:]) ** 2)

    g = jax.grad(loss)(filt.default_params())
    chex.assert_tree_all_finite(g)
    assert float(g.sigma_omega) != 0.0 and float(g.omega_prior_std) != 0.0


def test_truth_gates_and_vmapped_batch(run2):
    truth, meas, filt, params, est, info, _ = run2
    f = CTUKF(gate_source="truth")
    with pytest.raises(ValueError, match="gate_source = 'truth' needs the gate sequence"):
        f.run(params, meas)
    gates = jnp.asarray(info.gate)
    est_g, info_g = jax.jit(f.run)(params, meas, gates)
    # Its own gates fed back reproduce the run.
    np.testing.assert_array_equal(np.asarray(est_g.x), np.asarray(est.x))
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), meas)
    est_b, _ = jax.jit(filt.histories)(params, batch)
    np.testing.assert_allclose(np.asarray(est_b.x[1]), np.asarray(est.x), rtol=1e-12, atol=1e-9)
    assert Vmapped(filt).kind == "ct_ukf"


def test_validation_messages(run2):
    truth, meas, filt, *_ = run2
    with pytest.raises(ValueError, match="params must be CTParams for CTUKF"):
        filt.run(UKF().default_params(), meas)
    with pytest.raises(ValueError, match="sigma_omega_deg_s2 = -1"):
        filt.make_params(sigma_omega_deg_s2=-1.0)
    with pytest.raises(ValueError, match="omega_prior_std_deg_s"):
        filt.make_params(omega_prior_std_deg_s=0.0)
    with pytest.raises(ValueError, match="detector"):
        CTUKF(detector="nope").validate()


def test_without_turn_uncertainty_it_is_the_ukf(run2):
    """With omega pinned at 0 (prior and noise ~1e-12 rad/s) the CT-UKF is the CV UKF: the same
    spread ``alpha sqrt(n + kappa)`` (kappa 0 in 7 states, 1 in 6) and, in the centred sums,
    the same weights; the two sigma points along omega see no change of the measurement."""
    truth, meas, *_ = run2
    tiny = np.degrees(1e-12)
    ct = CTUKF(detector="off")
    p_ct = ct.make_params(sigma_omega_deg_s2=tiny, omega_prior_std_deg_s=tiny)
    u = UKF(detector="off")
    est_u, info_u = jax.jit(u.run)(u.make_params(kappa=1.0), meas)
    est_c, info_c = jax.jit(ct.run)(p_ct, meas)
    np.testing.assert_allclose(np.asarray(est_c.x), np.asarray(est_u.x), rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(np.asarray(est_c.P), np.asarray(est_u.P), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(np.asarray(info_c.nis), np.asarray(info_u.nis), rtol=1e-7, atol=1e-9)

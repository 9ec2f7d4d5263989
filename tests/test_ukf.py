"""Tests of jaxtma.ukf against an exact linear Kalman filter, closed forms and a numpy detector.

Compiles dominate the run time on a small CPU: the single-trajectory tests share one run length
(T = 600) and a handful of static configurations, so each (config, dtype) compiles once.
"""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import detect, geometry, metrics, models, scenario
from jaxtma.detect import FilterConfig
from jaxtma.filters import ukf
from jaxtma.params import make_params

DEG = math.pi / 180.0
T = 600
P_DEFAULT = make_params()

_sim = jax.jit(scenario.simulate, static_argnums=2)
_run = jax.jit(ukf.run_filter, static_argnums=2)


@jax.jit
@chex.assert_max_traces(n=1)
def _run_default(params, meas):
    """The default filter for float64 runs of length T: every test that calls it with other
    parameter or measurement values also checks that jit does not retrace."""
    return ukf.run_filter(params, meas, FilterConfig())


def _wrap(a):
    return np.pi - np.mod(np.pi - np.asarray(a), 2 * np.pi)


def _np_phi(dt):
    phi = np.eye(6)
    phi[3:, :3] = dt * np.eye(3)
    return phi


def _np_q(dt, sw):
    g = np.vstack([dt * np.eye(3), 0.5 * dt**2 * np.eye(3)])
    return sw**2 * g @ g.T


def _assert_spd(P, what=""):
    P = np.asarray(P, dtype=np.float64)
    np.testing.assert_array_equal(P, np.swapaxes(P, -1, -2), err_msg=what)
    eig = np.linalg.eigvalsh(P)
    assert np.all(eig > 0), (what, eig.min())


def _final_errors(truth, est, last=100):
    err = metrics.errors(truth.state[-last:], est.x[-last:])
    return (
        float(jnp.max(err.course)) / DEG,
        float(jnp.max(err.speed)),
        float(jnp.max(err.elevation)) / DEG,
    )


def _converged(truth, est, last=100):
    c, s, e = _final_errors(truth, est, last)
    assert c < 3.0 and s < 1.0 and e < 1.0, (c, s, e)


@pytest.fixture(scope="module")
def run1():
    truth, meas = _sim(jax.random.PRNGKey(11), scenario.scenario1(), T)
    est, info = _run_default(P_DEFAULT, meas)
    return truth, meas, est, info


@pytest.fixture(scope="module")
def run2():
    truth, meas = _sim(jax.random.PRNGKey(12), scenario.scenario2(), T)
    est, info = _run_default(P_DEFAULT, meas)
    return truth, meas, est, info


# ------------------------------------------------------------- unscented transform pieces


@pytest.mark.parametrize("alpha,beta,kappa", [(0.5, 2.0, 0.0), (1e-2, 2.0, 0.0), (1.0, 0.0, 3.0)])
def test_sigma_weights_and_points_reproduce_mean_and_cov(alpha, beta, kappa):
    p = make_params(alpha=alpha, beta=beta, kappa=kappa)
    n = 6
    scale, w, wc0, wm0 = ukf.sigma_weights(p)
    lam = alpha**2 * (n + kappa) - n
    assert float(scale) == pytest.approx(math.sqrt(n + lam), rel=1e-12)
    assert float(w) == pytest.approx(1 / (2 * (n + lam)), rel=1e-12)
    assert float(wm0) == pytest.approx(lam / (n + lam), rel=1e-12, abs=1e-12)
    assert float(wc0) == pytest.approx(lam / (n + lam) + 1 - alpha**2 + beta, rel=1e-12)
    assert float(wm0) + 2 * n * float(w) == pytest.approx(1.0, abs=1e-9)
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    P = A @ A.T + np.eye(6)
    x = rng.normal(size=6) * 100
    X = np.asarray(ukf.sigma_points(jnp.asarray(x), jnp.asarray(P), scale))
    chex.assert_shape(X, (13, 6))
    wm = np.concatenate([[float(wm0)], np.full(12, float(w))])
    wc = np.concatenate([[float(wc0)], np.full(12, float(w))])
    np.testing.assert_allclose(X[0], x)
    np.testing.assert_allclose(wm @ X, x, rtol=1e-9, atol=1e-9 * np.abs(x).max())
    D = X - x
    np.testing.assert_allclose((wc[:, None] * D).T @ D, P, rtol=1e-9, atol=1e-9)


_C_LIN = np.array(
    [
        [0.1, 0.0, 0.0, 0.6, 0.8, 0.0],
        [0.0, 1e-4, 0.0, 4e-4, -2e-4, 1e-4],  # the "bearing" row: small, never near pi
        [0.0, 0.3, 0.0, 0.1, 0.0, 1.0],
    ]
)


def _linear_measure(x):
    return jnp.asarray(_C_LIN) @ x


@jax.jit
def _linear_step(x, P, dt, d, q, z, p):
    x, P = ukf.predict(x, P, dt, d, p.sigma_w, q)
    return ukf.update(x, P, z, p, _linear_measure)


@pytest.mark.parametrize("alpha,beta,kappa", [(0.5, 2.0, 0.0), (1e-2, 2.0, 0.0), (1.0, 0.0, 1.0)])
def test_ukf_equals_exact_linear_kalman_filter(alpha, beta, kappa):
    """UKF predict + update with a linear measurement = the exact Kalman filter (float64)."""
    rng = np.random.default_rng(1)
    C = _C_LIN
    R = np.diag([100.0, 4e-6, 16.0])
    sw = 0.3
    p = make_params(alpha=alpha, beta=beta, kappa=kappa, sigma_w=sw)
    f64 = P_DEFAULT.fudge.dtype
    p = p._replace(
        sigma_range=jnp.asarray(10.0, f64),
        sigma_bearing=jnp.asarray(2e-3, f64),
        sigma_elevation=jnp.asarray(4.0, f64),
    )
    x_true = np.array([3.0, -4.0, 0.5, 1500.0, 2000.0, 800.0])
    x = x_true + rng.normal(size=6) * [1, 1, 1, 50, 50, 50]
    A = rng.normal(size=(6, 6))
    P = A @ A.T + np.diag([1, 1, 1, 2500, 2500, 2500])
    x_kf, P_kf = x.copy(), P.copy()
    x_u, P_u = jnp.asarray(x), jnp.asarray(P)
    for k in range(12):
        dt = [1.0, 0.5, 2.0][k % 3]
        d = rng.normal(size=3) * 5
        q = [1.0, 10.0][k % 2]
        phi, Q = _np_phi(dt), _np_q(dt, sw) * q
        b = np.concatenate([np.zeros(3), -d])
        x_true = phi @ x_true + b + rng.multivariate_normal(np.zeros(6), _np_q(dt, sw))
        z = C @ x_true + rng.normal(size=3) * np.sqrt(np.diag(R))
        # Exact linear Kalman filter.
        x_kf = phi @ x_kf + b
        P_kf = phi @ P_kf @ phi.T + Q
        S = C @ P_kf @ C.T + R
        K = np.linalg.solve(S, C @ P_kf).T
        nu = z - C @ x_kf
        x_kf = x_kf + K @ nu
        IKC = np.eye(6) - K @ C
        P_kf = IKC @ P_kf @ IKC.T + K @ R @ K.T  # Joseph form
        # UKF pieces with the same linear measurement.
        x_u, P_u, nu_u, S_u, repaired = _linear_step(
            x_u, P_u, jnp.asarray(dt), jnp.asarray(d), jnp.asarray(q), jnp.asarray(z), p
        )
        assert not bool(repaired)
        np.testing.assert_allclose(np.asarray(nu_u), nu, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(np.asarray(S_u), S, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(np.asarray(x_u), x_kf, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(np.asarray(P_u), P_kf, rtol=1e-8, atol=1e-8 * np.abs(P_kf).max())


def test_unscented_measurement_linear_and_quadratic():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(6, 6))
    P = A @ A.T + np.eye(6)
    x = rng.normal(size=6)
    C = rng.normal(size=(3, 6)) * [[1], [1e-3], [1]]
    y, Pyy, Pxy = ukf.unscented_measurement(
        jnp.asarray(x), jnp.asarray(P), P_DEFAULT, lambda s: jnp.asarray(C) @ s
    )
    chex.assert_shape([y], (3,))
    chex.assert_shape([Pyy], (3, 3))
    chex.assert_shape([Pxy], (6, 3))
    np.testing.assert_allclose(np.asarray(y), C @ x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(Pyy), C @ P @ C.T, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(np.asarray(Pxy), P @ C.T, rtol=1e-10, atol=1e-13)
    # Quadratic component: the UT mean is exact, E[x^T M x] = mu^T M mu + tr(M P).
    M = rng.normal(size=(6, 6))
    M = M + M.T

    def quad(s):
        return jnp.stack([s @ jnp.asarray(M) @ s, 1e-3 * s[0], s[1]])

    for alpha in (0.5, 0.05, 1.0):
        p = P_DEFAULT._replace(alpha=jnp.array(alpha))
        y, _, _ = ukf.unscented_measurement(jnp.asarray(x), jnp.asarray(P), p, quad)
        assert float(y[0]) == pytest.approx(x @ M @ x + np.trace(M @ P), rel=1e-9)


def test_unscented_bearing_mean_near_north_and_south():
    # A position estimate due north (and due south) with a wide cross-range spread: the
    # predicted bearing stays at 0 (at 180 deg), never flips.
    for b0 in (0.0, math.pi):
        r = geometry.polar_to_cartesian(1000.0, b0, math.pi / 2)
        x = jnp.concatenate([jnp.zeros(3), r])
        P = jnp.diag(jnp.array([1.0, 1.0, 1.0, 200.0**2, 50.0**2, 10.0**2]))
        y, Pyy, _ = ukf.unscented_measurement(x, P, P_DEFAULT)
        assert abs(_wrap(float(y[1]) - b0)) < 1e-9
        # Bearing variance ~ (200 m / 1000 m)^2 rad^2 (a bit more from the curvature).
        assert 0.03 < float(Pyy[1, 1]) < 0.06


def test_predict_closed_form():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    P = A @ A.T
    x = rng.normal(size=6)
    d = rng.normal(size=3)
    x_p, P_p = ukf.predict(
        jnp.asarray(x),
        jnp.asarray(P),
        jnp.asarray(1.7),
        jnp.asarray(d),
        jnp.asarray(0.04),
        jnp.asarray(10.0),
    )
    phi = _np_phi(1.7)
    np.testing.assert_allclose(
        np.asarray(x_p), phi @ x + np.concatenate([np.zeros(3), -d]), rtol=1e-14
    )
    np.testing.assert_allclose(
        np.asarray(P_p), phi @ P @ phi.T + 10.0 * _np_q(1.7, 0.04), rtol=1e-12
    )
    np.testing.assert_array_equal(np.asarray(P_p), np.asarray(P_p).T)


def test_initial_state_exact_and_covariance():
    z_of = jax.jit(models.measure)
    v = np.array([3.0, -8.0, 0.5])
    r1 = np.array([1200.0, 900.0, 400.0])
    d = np.array([5.0, 1.0, 0.0]) * 2.0
    dt = 2.0
    r2 = r1 + v * dt - d
    o1 = np.array([10.0, 20.0, 30.0])
    o2 = o1 + d
    x0 = np.concatenate([np.zeros(3), r1])
    x1 = np.concatenate([v, r2])
    z1, z2 = z_of(jnp.asarray(x0)), z_of(jnp.asarray(x1))
    x, P = jax.jit(ukf.initial_state)(
        z1, z2, jnp.asarray(o1), jnp.asarray(o2), jnp.asarray(dt), P_DEFAULT
    )
    chex.assert_shape(x, (6,))
    chex.assert_shape(P, (6, 6))
    np.testing.assert_allclose(np.asarray(x), x1, rtol=1e-10, atol=1e-9)

    # Covariance: the measurement noise propagated through the linearised conversion, from an
    # independent jacfwd of the whole map (z1, z2) -> x.
    def init_map(zz):
        xx, _ = ukf.initial_state(
            zz[:3], zz[3:], jnp.asarray(o1), jnp.asarray(o2), jnp.asarray(dt), P_DEFAULT
        )
        return xx

    J = np.asarray(jax.jit(jax.jacfwd(init_map))(jnp.concatenate([z1, z2])))
    R = np.diag([10.0**2, (0.33 * DEG) ** 2, (0.33 * DEG) ** 2])
    Rb = np.block([[R, np.zeros((3, 3))], [np.zeros((3, 3)), R]])
    np.testing.assert_allclose(np.asarray(P), J @ Rb @ J.T, rtol=1e-9, atol=1e-12)
    _assert_spd(P)


# ------------------------------------------------------------------- run_filter basics


def test_run_filter_shapes_dtypes(run1):
    truth, meas, est, info = run1
    chex.assert_shape(est.x, (T, 6))
    chex.assert_shape(est.P, (T, 6, 6))
    chex.assert_shape(info.innovation, (T, 3))
    chex.assert_shape(info.innovation_cov, (T, 3, 3))
    chex.assert_shape(
        [info.nis, info.statistic, info.gate, info.fused, info.initialised, info.repaired], (T,)
    )
    for a in (
        est.x,
        est.P,
        info.innovation,
        info.innovation_cov,
        info.nis,
        info.statistic,
        info.gate,
    ):
        assert a.dtype == jnp.float64
    for a in (info.fused, info.initialised, info.repaired):
        assert a.dtype == jnp.bool_
    chex.assert_tree_all_finite((est, info))
    # Initialisation at sample 2, first update at sample 3.
    np.testing.assert_array_equal(np.asarray(info.initialised[:3]), [False, True, True])
    np.testing.assert_array_equal(np.asarray(info.fused[:3]), [False, False, True])
    assert bool(jnp.all(info.fused[2:])) and bool(jnp.all(info.initialised[1:]))
    np.testing.assert_array_equal(np.asarray(est.x[0]), 0.0)
    # Estimate at sample 2 is the two-point initialisation.
    x0, P0 = ukf.initial_state(
        meas.z[0],
        meas.z[1],
        meas.observer_position[0],
        meas.observer_position[1],
        meas.time[1] - meas.time[0],
        P_DEFAULT,
    )
    chex.assert_trees_all_close((est.x[1], est.P[1]), (x0, P0), rtol=1e-12, atol=1e-12)


def _reference_filter(params, meas, window=5, detector="full"):
    """Independent loop over the public one-step functions, with a numpy detector."""
    z = np.asarray(meas.z)
    t = np.asarray(meas.time)
    o = np.asarray(meas.observer_position)
    thr, fudge = float(params.threshold), float(params.fudge)
    pred = jax.jit(ukf.predict)
    upd = jax.jit(ukf.update)
    x, P = ukf.initial_state(
        meas.z[0],
        meas.z[1],
        meas.observer_position[0],
        meas.observer_position[1],
        t[1] - t[0],
        params,
    )
    xs, gates, stats, nises = [np.zeros(6), np.asarray(x)], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
    hist, gate = [], 0.0
    for k in range(2, len(t)):
        q = 1.0 + (fudge - 1.0) * gate
        x, P = pred(x, P, t[k] - t[k - 1], o[k] - o[k - 1], params.sigma_w, q)
        x, P, nu, S, _ = upd(x, P, z[k], params)
        nu, S = np.asarray(nu), np.asarray(S)
        e = nu[1] ** 2 / S[1, 1] if detector == "bearing" else nu @ np.linalg.solve(S, nu)
        hist.append(e)
        stat = sum(hist[-window:])
        gate = float(len(hist) >= window and stat > thr)
        xs.append(np.asarray(x))
        gates.append(gate)
        stats.append(stat)
        nises.append(e)
    return np.array(xs), np.array(gates), np.array(stats), np.array(nises)


@pytest.mark.parametrize("detector", ["full", "bearing"])
def test_run_filter_matches_step_by_step_reference_and_numpy_detector(detector, run2):
    truth, meas, est, info = run2
    params = P_DEFAULT
    if detector == "bearing":
        params = make_params(detector="bearing")
        assert float(params.threshold) == pytest.approx(15.086, abs=1e-3)
        est, info = _run(params, meas, FilterConfig(detector="bearing"))
        # Eq. 20: the bearing variance of S, not an element of its inverse.
        nu, S = np.asarray(info.innovation), np.asarray(info.innovation_cov)
        np.testing.assert_allclose(
            np.asarray(info.nis)[2:], nu[2:, 1] ** 2 / S[2:, 1, 1], rtol=1e-12
        )
    x_ref, g_ref, s_ref, e_ref = _reference_filter(params, meas, detector=detector)
    np.testing.assert_allclose(np.asarray(info.nis), e_ref, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(np.asarray(info.statistic)[2:], s_ref[2:], rtol=1e-7)
    np.testing.assert_array_equal(np.asarray(info.gate), g_ref)
    np.testing.assert_allclose(np.asarray(est.x), x_ref, rtol=1e-7, atol=1e-6)
    # The gate is off until 5 fused samples exist (sample 7 is the fifth update), and it does
    # come on during the turn.
    np.testing.assert_array_equal(np.asarray(info.gate[:6]), 0.0)
    assert np.asarray(info.gate)[300:330].sum() > 0


def test_long_runs_covariance_spd(run1, run2):
    for name, (truth, _, est, info) in (("scenario 1", run1), ("scenario 2", run2)):
        chex.assert_tree_all_finite((est, info))
        _assert_spd(est.P[1:], name)
        assert int(jnp.sum(info.repaired)) == 0, name
        _converged(truth, est)
        S = np.asarray(info.innovation_cov)[2:]
        _assert_spd(S, name)


def test_estimates_converge_scenario1(run1):
    truth, meas, est, info = run1
    c, s, e = _final_errors(truth, est, last=500)
    assert c < 3.0 and s < 1.0 and e < 1.0
    err = np.asarray(est.x[-1] - truth.state[-1])
    assert np.all(np.abs(err[:3]) < 0.5) and np.all(np.abs(err[3:]) < 30.0)


# ------------------------------------------------------------------- difficult geometry


def _pass_below(offset_m):
    """Target crossing 100 m below the observer with a horizontal miss of ``offset_m``."""
    # Relative motion due south at 10 m/s; the observer moves east at 5 m/s, so the target
    # moves at (5, -10, 0). Closest approach at t = 50 s (sample 51).
    rel0 = np.array([offset_m, 500.0, 100.0])
    r = float(np.linalg.norm(rel0))
    b = math.degrees(math.atan2(rel0[0], rel0[1]))
    e = math.degrees(math.atan2(math.hypot(rel0[0], rel0[1]), rel0[2]))
    return scenario.make_scenario(
        range_m=r,
        bearing_deg=b,
        elevation_deg=e,
        course_deg=math.degrees(math.atan2(5.0, -10.0)),
        speed_mps=math.hypot(5.0, 10.0),
    )


@pytest.mark.parametrize("offset", [2.0, 0.0])
def test_target_passing_directly_below(offset):
    truth, meas = _sim(jax.random.PRNGKey(5), _pass_below(offset), T)
    polar = np.asarray(truth.polar)
    assert polar[:, 0].min() == pytest.approx(math.hypot(offset, 100.0), abs=1e-6)
    assert np.degrees(polar[:, 2].min()) < 1.2  # elevation from the vertical near 0
    est, info = _run_default(P_DEFAULT, meas)
    chex.assert_tree_all_finite((est, info))
    _assert_spd(est.P[1:], f"offset {offset}")
    repairs = int(jnp.sum(info.repaired))
    assert 0 <= repairs < T
    # The filter survives the pass and recovers velocity afterwards.
    v_err = np.linalg.norm(np.asarray(est.x[-50:, :3] - truth.state[-50:, :3]), axis=1)
    assert v_err.max() < 1.0


def test_target_crossing_north():
    # Same depth, bearing 10 deg, relative motion westward: the bearing crosses 0 at ~sample 24.
    scen = scenario.make_scenario(
        range_m=2000.0, bearing_deg=10.0, elevation_deg=90.0, course_deg=270.0, speed_mps=10.0
    )
    truth, meas = _sim(jax.random.PRNGKey(6), scen, T)
    tb = np.asarray(truth.polar[:, 1])
    assert tb[0] > 0 and tb[-1] < 0
    est, info = _run_default(P_DEFAULT, meas)
    nu_b = np.asarray(info.innovation[:, 1])
    assert np.max(np.abs(nu_b)) < 10 * 0.33 * DEG  # never a 358 deg innovation
    b_est = np.asarray(geometry.bearing(est.x[2:, 3:]))
    assert np.max(np.abs(_wrap(np.diff(b_est)))) < 0.02
    assert np.max(np.linalg.norm(np.diff(np.asarray(est.x[2:, 3:]), axis=0), axis=1)) < 100.0
    _converged(truth, est)
    # Elevation near 90 deg (same depth) throughout.
    assert np.max(np.abs(np.asarray(truth.polar[:, 2]) - math.pi / 2)) < 1e-9


def test_target_crossing_south_bearing_wraps_at_180():
    # Bearing 170 deg moving west: the true bearing crosses +-180 deg, where measured bearings
    # jump between +pi and -pi.
    scen = scenario.make_scenario(
        range_m=2000.0, bearing_deg=170.0, elevation_deg=60.0, course_deg=270.0, speed_mps=10.0
    )
    truth, meas = _sim(jax.random.PRNGKey(7), scen, T)
    zb = np.asarray(meas.z[:, 1])
    assert np.any(zb > 3.1) and np.any(zb < -3.1)
    est, info = _run_default(P_DEFAULT, meas)
    chex.assert_tree_all_finite((est, info))
    nu_b = np.asarray(info.innovation[:, 1])
    assert np.max(np.abs(nu_b)) < 10 * 0.33 * DEG
    b_est = np.asarray(geometry.bearing(est.x[2:, 3:]))
    assert np.max(np.abs(np.diff(b_est))) > 6.0  # the raw estimate wraps across +-pi ...
    assert np.max(np.abs(_wrap(np.diff(b_est)))) < 0.02  # ... but is continuous on the circle
    _converged(truth, est)
    # NIS stays of chi2(3) size on average (no wrap-induced outliers).
    assert float(jnp.mean(info.nis[2:])) < 6.0


@pytest.mark.parametrize("elev_deg", [1.0, 179.0])
def test_elevation_near_vertical(elev_deg):
    scen = scenario.make_scenario(
        range_m=1500.0,
        bearing_deg=30.0,
        elevation_deg=elev_deg,
        course_deg=0.0,
        speed_mps=2.0,
        observer_speed_mps=0.0,
    )
    truth, meas = _sim(jax.random.PRNGKey(8), scen, T)
    est, info = _run_default(P_DEFAULT, meas)
    chex.assert_tree_all_finite((est, info))
    _assert_spd(est.P[1:])
    e_err = np.asarray(metrics.errors(truth.state, est.x).elevation[-100:])
    assert e_err.max() < 1.0 * DEG


# ------------------------------------------------------------------ missing and uneven


def test_nan_sample_predicted_through_and_masked(run2):
    truth, meas0, _, info0 = run2
    z = np.array(meas0.z)
    # Straight segment, a pair of consecutive gaps, and gaps inside the turn where the gate
    # is on (the inflated Q of the previous gate must drive the prediction).
    on = np.flatnonzero(np.asarray(info0.gate) > 0.5)
    on = on[on > 300]
    assert on.size > 0
    gaps = {40: [2], 41: [0, 1, 2], 150: [1], int(on[0]) + 1: [0]}
    for k, comps in gaps.items():
        z[k, comps] = np.nan
    meas = meas0._replace(z=jnp.asarray(z))
    est, info = _run_default(P_DEFAULT, meas)
    chex.assert_tree_all_finite((est, info))
    for k in gaps:
        assert not bool(info.fused[k])
        assert bool(info.initialised[k])
        np.testing.assert_array_equal(np.asarray(info.innovation[k]), 0.0)
        assert float(info.nis[k]) == 0.0
        # Pure prediction from the previous sample with the previous gate's Q.
        q = detect.process_noise_multiplier(info.gate[k - 1], P_DEFAULT.fudge)
        x_p, P_p = ukf.predict(
            est.x[k - 1],
            est.P[k - 1],
            meas.time[k] - meas.time[k - 1],
            meas.observer_position[k] - meas.observer_position[k - 1],
            P_DEFAULT.sigma_w,
            q,
        )
        chex.assert_trees_all_close((est.x[k], est.P[k]), (x_p, P_p), rtol=1e-12, atol=1e-9)
        # Window, statistic and gate hold.
        assert float(info.statistic[k]) == float(info.statistic[k - 1])
        assert float(info.gate[k]) == float(info.gate[k - 1])
    assert float(info.gate[int(on[0])]) == 1.0  # that gap's prediction was inflated
    assert bool(info.fused[42]) and bool(info.fused[151])
    _converged(truth, est)
    assert np.sum(np.asarray(info.fused)) == T - 2 - len(gaps)
    # Away from the gaps nothing changed before the first one.
    chex.assert_trees_all_close(est.x[:40], run2[2].x[:40], rtol=0, atol=0)


def test_missing_samples_at_start(run1):
    truth, meas0, _, _ = run1
    z = np.array(meas0.z)
    z[0, 1] = np.nan
    est, info = _run_default(P_DEFAULT, meas0._replace(z=jnp.asarray(z)))
    np.testing.assert_array_equal(np.asarray(info.initialised[:4]), [False, False, True, True])
    np.testing.assert_array_equal(np.asarray(info.fused[:4]), [False, False, False, True])
    np.testing.assert_array_equal(np.asarray(est.x[:2]), 0.0)
    x0, P0 = ukf.initial_state(
        meas0.z[1],
        meas0.z[2],
        meas0.observer_position[1],
        meas0.observer_position[2],
        1.0,
        P_DEFAULT,
    )
    chex.assert_trees_all_close((est.x[2], est.P[2]), (x0, P0), rtol=1e-12, atol=1e-12)
    chex.assert_tree_all_finite((est, info))
    # A gap at sample 2: initialisation from samples 1 and 3 (dt = 2).
    z = np.array(meas0.z)
    z[1] = np.nan
    est, info = _run_default(P_DEFAULT, meas0._replace(z=jnp.asarray(z)))
    np.testing.assert_array_equal(np.asarray(info.initialised[:4]), [False, False, True, True])
    x0, P0 = ukf.initial_state(
        meas0.z[0],
        meas0.z[2],
        meas0.observer_position[0],
        meas0.observer_position[2],
        2.0,
        P_DEFAULT,
    )
    chex.assert_trees_all_close((est.x[2], est.P[2]), (x0, P0), rtol=1e-12, atol=1e-12)
    _converged(truth, est)


def test_uneven_intervals():
    # Simulated at 0.5 s, then 600 of 900 samples kept: intervals from 0.5 s to several s.
    truth, meas = _sim(jax.random.PRNGKey(9), scenario.scenario1(dt_s=0.5), 900)
    rng = np.random.default_rng(9)
    keep = np.sort(np.concatenate([[0, 1], rng.choice(np.arange(2, 900), T - 2, replace=False)]))
    dts = np.diff(keep)
    assert dts.max() >= 4 and dts.min() == 1
    sub = jax.tree.map(lambda a: a[keep], meas)
    tsub = jax.tree.map(lambda a: a[keep], truth)
    est, info = _run_default(P_DEFAULT, sub)
    chex.assert_tree_all_finite((est, info))
    _assert_spd(est.P[1:])
    _converged(tsub, est)
    # Phi and Q rebuilt per interval: step-by-step reference with the actual intervals.
    x_ref, g_ref, _, e_ref = _reference_filter(P_DEFAULT, sub)
    np.testing.assert_allclose(np.asarray(est.x), x_ref, rtol=1e-7, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(info.gate), g_ref)
    assert 2.0 < float(jnp.mean(info.nis[2:])) < 4.5


# ----------------------------------------------------------------------- consistency

N_MC = 32
T_MC = 300


@pytest.fixture(scope="module")
def matched_mc():
    scen = scenario.scenario1(sigma_accel_mps2=float(P_DEFAULT.sigma_w))

    @jax.jit
    def mc(keys, params):
        def one(k):
            truth, meas = scenario.simulate(k, scen, T_MC)
            est, info = ukf.run_filter(params, meas, FilterConfig(detector="off"))
            return truth, est, info

        return jax.vmap(one)(keys)

    keys = jax.random.split(jax.random.PRNGKey(2024), N_MC)
    return mc, keys


def _fraction_outside(values, dof, n):
    lo = detect.chi2_quantile(0.025, dof * n) / n
    hi = detect.chi2_quantile(0.975, dof * n) / n
    return float(np.mean((values < lo) | (values > hi)))


def test_nis_and_nees_consistent_on_matched_truth(matched_mc):
    mc, keys = matched_mc
    truth, est, info = mc(keys, P_DEFAULT)
    chex.assert_shape(est.x, (N_MC, T_MC, 6))
    chex.assert_shape(info.nis, (N_MC, T_MC))
    chex.assert_tree_all_finite((est, info))
    assert bool(jnp.all(info.fused[:, 2:]))
    mean_nis = np.asarray(info.nis[:, 2:]).mean(axis=0)  # per-sample mean over runs
    frac = _fraction_outside(mean_nis, 3, N_MC)
    assert frac <= 0.10, frac
    assert 2.85 < mean_nis.mean() < 3.15
    nees = np.asarray(metrics.nees(truth.state[:, 2:], est.x[:, 2:], est.P[:, 2:])).mean(0)
    frac_nees = _fraction_outside(nees, 6, N_MC)
    assert frac_nees <= 0.10, frac_nees
    # The band test has power: a filter assuming 10x too little process noise fails it.
    _, _, info_bad = mc(keys, make_params(sigma_w=0.004))
    frac_bad = _fraction_outside(np.asarray(info_bad.nis[:, 2:]).mean(0), 3, N_MC)
    assert frac_bad > 0.3, frac_bad


# --------------------------------------------------------------------- gates, detector


def test_soft_gate_tends_to_hard_and_straight_through(run2):
    truth, meas, est_h, info_h = run2
    tiny = make_params(gate_temperature=1e-9)
    est_s, info_s = _run(tiny, meas, FilterConfig(gate="soft"))
    stat = np.asarray(info_h.statistic)
    assert np.min(np.abs(stat[6:] - float(P_DEFAULT.threshold))) > 1e-6  # no near-ties
    np.testing.assert_allclose(np.asarray(info_s.gate), np.asarray(info_h.gate), atol=1e-12)
    chex.assert_trees_all_close(est_s, est_h, rtol=1e-9, atol=1e-9)
    # At a moderate temperature the soft filter differs (the temperature is wired in).
    est_m, info_m = _run(make_params(gate_temperature=3.0), meas, FilterConfig(gate="soft"))
    g = np.asarray(info_m.gate)
    assert np.any((g > 0.01) & (g < 0.99))
    assert float(jnp.max(jnp.abs(est_m.x - est_h.x))) > 1e-3
    # Straight-through: forward pass is the hard filter.
    est_t, info_t = _run(P_DEFAULT, meas, FilterConfig(gate="straight_through"))
    np.testing.assert_array_equal(np.asarray(info_t.gate), np.asarray(info_h.gate))
    chex.assert_trees_all_close(est_t, est_h, rtol=1e-12, atol=1e-12)


def test_detector_off_never_inflates(run2):
    truth, meas, est_h, info_h = run2
    assert np.asarray(info_h.gate).sum() > 0
    est_off, info_off = _run(P_DEFAULT, meas, FilterConfig(detector="off"))
    np.testing.assert_array_equal(np.asarray(info_off.gate), 0.0)
    # NIS still reported; equals a fudge-1 filter (no inflation) with the full detector.
    est_f1, info_f1 = _run_default(make_params(fudge=1.0), meas)
    chex.assert_trees_all_close(est_off, est_f1, rtol=1e-12, atol=1e-10)
    chex.assert_trees_all_close(info_off.nis, info_f1.nis, rtol=1e-12, atol=1e-12)
    assert float(jnp.max(jnp.abs(est_off.x - est_h.x))) > 0.1


def test_min_on_keeps_gate_on(run2):
    truth, meas, _, info_h = run2
    m = 10
    est, info = _run(P_DEFAULT, meas, FilterConfig(min_on=m))
    stat = np.asarray(info.statistic)
    fused_count = np.cumsum(np.asarray(info.fused))
    opened = (stat > float(P_DEFAULT.threshold)) & (fused_count >= 5)
    assert opened.sum() > 0
    expected = np.array([opened[max(0, k - m + 1) : k + 1].any() for k in range(T)], float)
    np.testing.assert_array_equal(np.asarray(info.gate), expected)
    # Longer on-time than the paper's switch.
    assert np.asarray(info.gate).sum() > np.asarray(info_h.gate).sum()


def test_bad_config_raises(run1):
    _, meas, _, _ = run1
    for cfg, field in (
        (FilterConfig(detector="both"), "detector"),
        (FilterConfig(gate="sigmoid"), "gate"),
    ):
        with pytest.raises(ValueError, match=field):
            ukf.run_filter(P_DEFAULT, meas, cfg)


# ---------------------------------------------------------------- float32, jit, grad


def test_float32_smoke():
    p32 = make_params(dtype=jnp.float32)
    for scen, key in (
        (scenario.scenario1(dtype=jnp.float32), 21),
        (scenario.scenario2(dtype=jnp.float32), 22),
    ):
        truth, meas = _sim(jax.random.PRNGKey(key), scen, T)
        assert meas.z.dtype == jnp.float32
        est, info = _run(p32, meas, FilterConfig())
        for leaf in (est.x, est.P, info.nis, info.statistic, info.gate, info.innovation):
            assert leaf.dtype == jnp.float32
        chex.assert_tree_all_finite((est, info))
        _assert_spd(est.P[1:])
        assert int(jnp.sum(info.repaired)) < T  # counted, not NaN
        _converged(truth, est)
        assert 2.0 < float(jnp.mean(info.nis[2:])) < 5.0


def test_jit_no_retrace_for_params_values(run1):
    _, meas, est_ref, _ = run1
    outs = []
    for kw in (
        dict(),
        dict(fudge=5.0),
        dict(threshold=20.0),
        dict(sigma_w=0.1),
        dict(alpha=0.3, sigma_range_m=12.0),
    ):
        outs.append(_run_default(make_params(**kw), meas))  # traced at most once, ever
    chex.assert_trees_all_close(outs[0][0], est_ref, rtol=1e-12, atol=1e-12)
    assert float(jnp.max(jnp.abs(outs[3][0].x - outs[0][0].x))) > 1e-3


def test_one_step_functions_under_jit_and_vmap():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(4, 6, 6))
    P = jnp.asarray(A @ np.swapaxes(A, 1, 2) + 100 * np.eye(6))
    x = jnp.asarray(
        np.concatenate([rng.normal(size=(4, 3)), rng.uniform(500, 1500, (4, 3))], axis=1)
    )
    z = jax.vmap(models.measure)(x) + 0.001
    out = jax.jit(jax.vmap(lambda a, b, c: ukf.update(a, b, c, P_DEFAULT)))(x, P, z)
    chex.assert_shape([out[0], out[2]], [(4, 6), (4, 3)])
    chex.assert_shape([out[1]], (4, 6, 6))
    chex.assert_shape([out[3]], (4, 3, 3))
    chex.assert_shape(out[4], (4,))
    single = jax.jit(ukf.update)(x[1], P[1], z[1], P_DEFAULT)
    chex.assert_trees_all_close(jax.tree.map(lambda a: a[1], out), single, rtol=1e-10, atol=1e-10)


@pytest.mark.slow
def test_gradient_through_filter_is_finite(run2):
    truth, meas, _, _ = run2

    def loss(p):
        est, _ = ukf.run_filter(p, meas, FilterConfig(gate="soft"))
        return jnp.sum((est.x[-100:, :3] - truth.state[-100:, :3]) ** 2)

    g = jax.jit(jax.grad(loss))(P_DEFAULT)
    chex.assert_tree_all_finite(g)
    for name in ("fudge", "threshold", "sigma_w", "gate_temperature"):
        assert float(getattr(g, name)) != 0.0, name


# ------------------------------------------------------------------ external gate sequences


def test_own_hard_gates_fed_back_reproduce_the_run_bitwise(run2):
    truth, meas, est_h, info_h = run2
    est_g, info_g = _run_gated(P_DEFAULT, meas, info_h.gate)
    for a, b in ((est_g.x, est_h.x), (est_g.P, est_h.P), (info_g.nis, info_h.nis)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(info_g.gate), np.asarray(info_h.gate))
    # Another sequence changes the run: the input is wired in.
    est_z, _ = _run_gated(P_DEFAULT, meas, jnp.zeros_like(info_h.gate))
    assert float(jnp.max(jnp.abs(est_z.x - est_h.x))) > 1e-3


_run_gated = jax.jit(lambda p, m, g: ukf.run_filter(p, m, FilterConfig(), g))


def test_truth_gate_source_needs_the_sequence(run2):
    _, meas, _, _ = run2
    from jaxtma.filters import UKF

    with pytest.raises(ValueError, match="gates="):
        UKF(gate_source="truth").run(P_DEFAULT, meas)
    for cfg, field in (
        (FilterConfig(statistic="cusum"), "statistic"),
        (FilterConfig(gate_source="oracle"), "gate_source"),
        (FilterConfig(truth_margin=-1), "truth_margin"),
    ):
        with pytest.raises(ValueError, match=field):
            ukf.run_filter(P_DEFAULT, meas, cfg)

"""The single-model scaffold (jaxtma.filters.scaffold): the two-point initialisation and its P0
floor below/above the observer, the counted covariance repair, the track bookkeeping and the
DetectorFilter that the UKF and the EKF subclass."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import geometry, models
from jaxtma.detect import FilterConfig
from jaxtma.filters import EKF, IMM, UKF, scaffold, ukf
from jaxtma.params import make_params
from jaxtma.scenario import Measurements

DEG = math.pi / 180.0
SLOW = pytest.mark.slow
SR, SB, SE = 10.0, 0.33 * DEG, 0.33 * DEG
R = jnp.diag(jnp.array([SR**2, SB**2, SE**2]))


def _propagated(z):
    """``J R J^T`` without any floor (independent of the function under test)."""
    J = np.asarray(geometry.polar_to_cartesian_jacobian(*z), dtype=np.float64)
    P = J @ np.diag([SR**2, SB**2, SE**2]) @ J.T
    return 0.5 * (P + P.T)


def test_vertical_floor_leaves_ordinary_geometry_bit_for_bit():
    rng = np.random.default_rng(0)
    zs = [np.array([3000.0, 45 * DEG, 45 * DEG])]  # the paper's scenarios
    for _ in range(200):
        r = 10 ** rng.uniform(1, 5)
        e = rng.uniform(0.05, math.pi - 0.05)  # rho = r sin E > r sigma_E
        zs.append(np.array([r, rng.uniform(-math.pi, math.pi), e]))
    fn = jax.jit(scaffold.polar_to_cartesian_with_cov)
    for z in zs:
        z = jnp.asarray(z)
        _, P = fn(z, R)
        J = geometry.polar_to_cartesian_jacobian(z[0], z[1], z[2])
        want = scaffold.symmetrise(J @ R @ J.T)
        np.testing.assert_array_equal(np.asarray(P), np.asarray(jax.jit(lambda w: w)(want)))


@pytest.mark.parametrize("elevation", [0.0, math.pi, 1e-4, math.pi - 2e-3])
def test_vertical_floor_near_the_vertical(elevation):
    r, b = 500.0, 0.7
    z = np.array([r, b, elevation])
    _, P = jax.jit(scaffold.polar_to_cartesian_with_cov)(jnp.asarray(z), R)
    P = np.asarray(P)
    rho = r * abs(math.sin(elevation))
    u = np.array([math.cos(b), -math.sin(b), 0.0])  # across the bearing
    a = np.array([math.sin(b), math.cos(b), 0.0])  # along it
    # Closed forms: across the bearing max((r sE - rho)^2, (rho sB)^2); elsewhere unchanged.
    want_u = max((r * SE - rho) ** 2, (rho * SB) ** 2)
    np.testing.assert_allclose(u @ P @ u, want_u, rtol=1e-9)
    Q = _propagated(z)
    np.testing.assert_allclose(a @ P @ a, a @ Q @ a, rtol=1e-12)
    np.testing.assert_allclose(P[2, 2], Q[2, 2], rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(P) > 0)
    if rho == 0.0 or elevation == math.pi:
        # Straight below / above: isotropic (r sigma_E)^2 horizontally.
        np.testing.assert_allclose(P[:2, :2], (r * SE) ** 2 * np.eye(2), rtol=1e-9, atol=1e-6)


def _log(kind, T=80, seed=0):
    """A log whose target starts exactly below/above the observer (elevation 0 or 180 in the
    file), the cases of issue 10, item 3."""
    rng = np.random.default_rng(seed)
    t = np.arange(T, dtype=np.float64)
    obs_v = np.array([5.0, 0.0, 0.0])
    tgt_v = obs_v.copy()
    depth = 500.0
    elevation = np.zeros(T)
    if kind == "above":
        depth, elevation = -300.0, np.full(T, math.pi)
    elif kind == "moving observer":
        obs_v = np.array([3.0, 4.0, 0.0])
        tgt_v = obs_v.copy()
    obs = t[:, None] * obs_v
    rel = np.array([0.0, 0.0, depth]) + t[:, None] * (tgt_v - obs_v)
    rng_m = np.linalg.norm(rel, axis=1) + SR * rng.standard_normal(T)
    # Undefined there: what a sonar reports, e.g. a fixed direction plus noise (the simulator
    # gives atan2(0, 0) = 0 plus noise).
    bearing = 0.7 + SB * rng.standard_normal(T)
    if kind == "first two rows":
        # Then the target drifts off the vertical (0.5 m/s across) and is seen normally.
        rel = rel + t[:, None] * np.array([0.0, 20.0, 0.0])
        rel[:2] = [0.0, 0.0, depth]
        bearing[2:] = np.arctan2(rel[2:, 0], rel[2:, 1]) + SB * rng.standard_normal(T - 2)
        elevation = np.arctan2(np.hypot(rel[:, 0], rel[:, 1]), rel[:, 2])
        elevation[2:] += SE * rng.standard_normal(T - 2)
        elevation[:2] = 0.0
        rng_m = np.linalg.norm(rel, axis=1) + SR * rng.standard_normal(T)
    z = np.stack([rng_m, bearing, elevation], axis=-1)
    return Measurements(t, z, obs), rel


_runs = {}


def _run(filt, params, meas):
    if filt not in _runs:
        _runs[filt] = jax.jit(lambda p, m, f=filt: f.run(p, m))
    return _runs[filt](params, meas)


_KINDS = ["below", "above", "moving observer", "first two rows"]


@pytest.mark.parametrize(
    "kind, dtype",
    [(k, jnp.float32) for k in _KINDS]
    + [("below", jnp.float64)]
    + [pytest.param(k, jnp.float64, marks=pytest.mark.slow) for k in _KINDS[1:]],
)
def test_track_starting_straight_below_or_above_stays_finite(kind, dtype):
    meas, rel = _log(kind)
    meas = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), meas)
    for filt in (UKF(), EKF(), IMM()):
        est, info = _run(filt, filt.default_params(dtype), meas)
        x, P = np.asarray(est.x), np.asarray(est.P)
        init = np.asarray(info.initialised)
        assert init[1:].all()
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(P)), (kind, filt)
        # And it tracks: the position error stays within a few range-noise sigmas.
        err = np.linalg.norm(x[init, 3:] - rel[init], axis=1)
        assert np.median(err) < 5 * SR, (kind, filt, np.median(err))


def test_two_point_initialisation_closed_form():
    R = models.measurement_noise(*jnp.asarray([10.0, 0.006, 0.006]))
    z1, z2 = jnp.array([3000.0, 0.8, 0.7]), jnp.array([2990.0, 0.801, 0.7005])
    r1, P1 = scaffold.polar_to_cartesian_with_cov(z1, R)
    r2, P2 = scaffold.polar_to_cartesian_with_cov(z2, R)
    disp, dt = jnp.array([5.0, 0.0, 0.0]), 2.0
    x, P = scaffold.two_point(r1, P1, r2, P2, disp, dt)
    np.testing.assert_allclose(np.asarray(x[:3]), np.asarray((r2 - r1 + disp) / dt), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(r2), np.asarray(geometry.polar_to_cartesian(*z2)))
    # Covariance of the linear map (r1, r2) -> ((r2 - r1 + d) / dt, r2), built by hand.
    A = np.block([[-np.eye(3) / dt, np.eye(3) / dt], [np.zeros((3, 3)), np.eye(3)]])
    C = np.block([[np.asarray(P1), np.zeros((3, 3))], [np.zeros((3, 3)), np.asarray(P2)]])
    np.testing.assert_allclose(np.asarray(P), A @ C @ A.T, rtol=1e-12, atol=1e-12)


def test_covariance_update_counts_its_repair():
    P = jnp.diag(jnp.array([4.0, 4.0, 4.0, 9.0, 9.0, 9.0]))
    H = jnp.zeros((3, 6)).at[:, 3:].set(jnp.eye(3))
    R = jnp.eye(3)
    S = H @ P @ H.T + R
    G = P @ H.T @ jnp.linalg.inv(S)
    P_new, repaired = scaffold.covariance_update(P, G, S, H, R)
    assert not bool(repaired)
    np.testing.assert_allclose(np.asarray(P_new), np.asarray(P - G @ S @ G.T), rtol=1e-14)
    # A gain that overshoots makes P - G S G^T indefinite: the Joseph form is used instead.
    P_bad, repaired = scaffold.covariance_update(P, 3.0 * G, S, H, R)
    IKH = jnp.eye(6) - 3.0 * G @ H
    joseph = IKH @ P @ IKH.T + 9.0 * G @ R @ G.T
    assert bool(repaired)
    np.testing.assert_allclose(np.asarray(P_bad), np.asarray(joseph), rtol=1e-12)


def test_track_bookkeeping_stages():
    dtype = jnp.float64
    R = jnp.eye(3)
    track = scaffold.initial_track(dtype)
    zs = [jnp.array([jnp.nan, 0.0, 1.0]), jnp.array([100.0, 0.1, 1.2]),
          jnp.array([101.0, 0.1, 1.2]), jnp.array([102.0, 0.1, 1.2])]  # fmt: skip
    stages, fused = [], []
    for k, z in enumerate(zs):
        t, obs = jnp.asarray(float(k), dtype), jnp.full((3,), float(k), dtype)
        step = scaffold.begin_track(track, t, z, obs, R)
        track = scaffold.advance_track(track, step, t, obs)
        stages.append(int(track.stage))
        fused.append(bool(step.fused))
    assert stages == [0, 1, 2, 2] and fused == [False, False, False, True]
    assert float(track.time) == 3.0 and float(track.first_time) == 1.0


def test_detector_filter_is_the_shared_value_of_ukf_and_ekf():
    assert issubclass(UKF, scaffold.DetectorFilter) and issubclass(EKF, scaffold.DetectorFilter)
    assert UKF.update is ukf.update and EKF().config_options is UKF().config_options
    # Its fields are FilterConfig's, not shadowed by the ReferenceFilter defaults.
    assert UKF(gate_source="truth", truth_margin=3).gate_source == "truth"
    assert UKF(gate_source="truth", truth_margin=3).truth_margin == 3
    with pytest.raises(
        ValueError, match=r"window = 0 is out of range: allowed integer \[1, 1000\]"
    ):
        UKF(window=0).validate()
    with pytest.raises(ValueError, match="statistic = 'cusum': allowed"):
        EKF(statistic="cusum").make_params()


def test_run_detector_filter_with_a_linear_update_is_the_kalman_filter():
    # A DetectorFilter subclass gives only its update; with a linear position measurement and
    # the detector off, its run is the textbook Kalman filter (numpy reference below).
    H = np.zeros((3, 6))
    H[:, 3:] = np.eye(3)

    def linear_update(x, P, z, params):
        Rm = scaffold.measurement_noise(params)
        Hj = jnp.asarray(H, x.dtype)
        S = scaffold.symmetrise(Hj @ P @ Hj.T + Rm)
        K = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(S, lower=True), Hj @ P).T
        nu = z - Hj @ x
        P_new, repaired = scaffold.covariance_update(P, K, S, Hj, Rm)
        return x + K @ nu, P_new, nu, S, repaired

    t = np.arange(1.0, 13.0)
    obs = np.zeros((12, 3))
    rng = np.random.default_rng(3)
    pos = np.array([100.0, 200.0, 50.0]) + t[:, None] * np.array([1.0, -2.0, 0.5])
    z = pos + rng.standard_normal((12, 3))
    meas = Measurements(jnp.asarray(t), jnp.asarray(z), jnp.asarray(obs))
    params = make_params(sigma_range_m=1.0, sigma_bearing_deg=1.0, sigma_elevation_deg=1.0)
    est, info = scaffold.run_detector_filter(
        linear_update, params, meas, FilterConfig(detector="off")
    )
    # The two-point start sees z as polar; take the scaffold's state at sample 2 and run numpy
    # from there (prediction: models, update: textbook form).
    x, P = np.asarray(est.x[1]), np.asarray(est.P[1])
    Rm = np.asarray(scaffold.measurement_noise(params))
    for k in range(2, 12):
        Phi = np.asarray(models.transition_matrix(1.0))
        Q = np.asarray(models.process_noise(1.0, params.sigma_w))
        x, P = Phi @ x, Phi @ P @ Phi.T + Q
        S = H @ P @ H.T + Rm
        K = P @ H.T @ np.linalg.inv(S)
        x, P = x + K @ (z[k] - H @ x), P - K @ S @ K.T
        # Independent numpy reference; 1e-9 relative covers the float64 rounding of two paths.
        np.testing.assert_allclose(np.asarray(est.x[k]), x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.asarray(est.P[k]), P, rtol=1e-9, atol=1e-9)
    assert bool(info.fused[2:].all())


def test_another_filters_params_or_config_is_a_message_not_an_attribute_error():
    # Before: AttributeError deep in the step, or IMM fields read positionally as a FilterConfig
    # ("gate = 5: allowed (...)").
    from jaxtma import scenario
    from jaxtma.filters import EKF, IMM, UKF
    from jaxtma.filters.ukf import run_filter

    _, meas = scenario.simulate(jax.random.PRNGKey(0), scenario.scenario1(), 20)
    imm_params = IMM().default_params()
    for filt in (UKF(), EKF()):
        name = type(filt).__name__
        with pytest.raises(ValueError, match=f"params must be FilterParams for {name}\\(\\)"):
            filt.run(imm_params, meas)
    with pytest.raises(
        ValueError, match="config must be a FilterConfig or a UKF/EKF value, got IMM"
    ):
        run_filter(imm_params, meas, IMM())
    with pytest.raises(ValueError, match="params must be FilterParams for FilterConfig"):
        run_filter(imm_params, meas)

"""The shared filter scaffold (jaxtma.filters.base): value semantics, the Vmapped wrapper, the
two-point initialisation and its P0 floor below/above the observer, the counted covariance
repair, the track bookkeeping, the scan driver, the measurement checks made before tracing, and
the chunked stream (bit for bit the one-shot run)."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import geometry, models, scenario
from jaxtma.filters import EKF, IMM, UKF, Vmapped, base, ukf
from jaxtma.params import FilterConfig, make_params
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


# --------------------------------------------------------------------------------------------
# The P0 floor (issue 10, item 3)


def test_vertical_floor_leaves_ordinary_geometry_bit_for_bit():
    rng = np.random.default_rng(0)
    zs = [np.array([3000.0, 45 * DEG, 45 * DEG])]  # the paper's scenarios
    for _ in range(200):
        r = 10 ** rng.uniform(1, 5)
        e = rng.uniform(0.05, math.pi - 0.05)  # rho = r sin E > r sigma_E
        zs.append(np.array([r, rng.uniform(-math.pi, math.pi), e]))
    fn = jax.jit(base.polar_to_cartesian_with_cov)
    for z in zs:
        z = jnp.asarray(z)
        _, P = fn(z, R)
        J = geometry.polar_to_cartesian_jacobian(z[0], z[1], z[2])
        want = base.symmetrise(J @ R @ J.T)
        np.testing.assert_array_equal(np.asarray(P), np.asarray(jax.jit(lambda w: w)(want)))


@pytest.mark.parametrize("elevation", [0.0, math.pi, 1e-4, math.pi - 2e-3])
def test_vertical_floor_near_the_vertical(elevation):
    r, b = 500.0, 0.7
    z = np.array([r, b, elevation])
    _, P = jax.jit(base.polar_to_cartesian_with_cov)(jnp.asarray(z), R)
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


# --------------------------------------------------------------------------------------------
# Measurement checks before tracing (issue 10, item 11)


def _meas(T=10):
    t = np.arange(T, dtype=np.float64)
    z = np.tile([3000.0, 0.7, 0.8], (T, 1))
    return Measurements(jnp.asarray(t), jnp.asarray(z), jnp.zeros((T, 3)))


@pytest.mark.parametrize(
    "change, pattern",
    [
        (lambda m: m._replace(time=m.time[:-1]), r"time has shape \(9,\) but z has \(10, 3\)"),
        (lambda m: m._replace(z=m.z[:, :2]), r"z has shape \(10, 2\): allowed \(T, 3\)"),
        (
            lambda m: m._replace(observer_position=m.observer_position[:5]),
            r"observer_position has shape \(5, 3\)",
        ),
        (lambda m: m._replace(z=m.z.astype(jnp.int32)), r"z has dtype int32: allowed float32"),
        (lambda m: m._replace(time=m.time.at[4].set(jnp.nan)), r"time at sample 5 is nan"),
        (
            lambda m: m._replace(observer_position=m.observer_position.at[7, 1].set(jnp.nan)),
            r"observer_position at sample 8 .* must be finite",
        ),
        (lambda m: m._replace(time=m.time.at[3].set(1.0)), r"time at sample 4 is 1.0, not after"),
    ],
)
def test_run_refuses_bad_measurements_before_tracing(change, pattern):
    bad = change(_meas())
    for filt in (UKF(), EKF(), IMM()):
        with pytest.raises(ValueError, match=pattern):
            filt.run(filt.default_params(), bad)
    with pytest.raises(ValueError, match=pattern):
        base.validate_measurements(bad)


def test_missing_measurements_and_traced_inputs_are_allowed():
    m = _meas()
    m = m._replace(z=m.z.at[3, 1].set(jnp.nan).at[5].set(jnp.inf))  # "not measured"
    assert base.validate_measurements(m) is m
    # Under jit the values are unknown: shapes and dtypes are still checked, values are not.
    jax.jit(lambda mm: base.validate_measurements(mm).z)(m._replace(time=m.time.at[2].set(0.0)))
    with pytest.raises(ValueError, match="time has shape"):
        jax.jit(lambda mm: base.validate_measurements(mm).z)(m._replace(time=m.time[:3]))
    # Batched (histories): the trajectory is named.
    b = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), _meas())
    b = b._replace(time=b.time.at[1, 6].set(jnp.inf))
    with pytest.raises(ValueError, match=r"sample 7 of trajectory \(1,\)"):
        UKF().histories(UKF().default_params(), b)


# --------------------------------------------------------------------------------------------
# The chunked stream


def _long(T=300, dtype=jnp.float64):
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.5, 2.0, T))
    v = np.array([3.0, -7.0, 0.2])
    obs = t[:, None] * np.array([5.0, 0.0, 0.0])
    rel = np.array([1500.0, 2000.0, 800.0]) + t[:, None] * v - obs
    z = np.asarray(models.measure(jnp.asarray(np.concatenate([np.zeros((T, 3)), rel], 1))))
    z = z + np.array([SR, SB, SE]) * rng.standard_normal((T, 3))
    z[[i for i in (7, 40, 41, 150) if i < T], 1] = np.nan  # missing samples
    return Measurements(*(jnp.asarray(a, dtype) for a in (t, z, obs)))


@pytest.mark.parametrize(
    "filt, dtype",
    [
        (UKF(), jnp.float64),
        (IMM(), jnp.float64),
        pytest.param(UKF(detector="bearing", gate="soft", min_on=3), jnp.float64, marks=SLOW),
        pytest.param(EKF(), jnp.float64, marks=SLOW),
        pytest.param(UKF(), jnp.float32, marks=SLOW),
    ],
)
def test_stream_equals_one_shot_run_bit_for_bit(filt, dtype):
    meas = _long(dtype=dtype)
    L = 64  # 300 rows: 4 full chunks and a padded fifth
    params = filt.default_params(dtype)
    one = _run(filt, params, meas)
    chunks = [jax.tree_util.tree_map(lambda a, i=i: a[i : i + L], meas) for i in range(0, 300, L)]
    parts = list(base.stream_filter(filt, params, chunks, chunk_length=L))
    assert len(parts) == 5
    got = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)
    leaves = zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(got), strict=True)
    for a, b in leaves:
        np.testing.assert_array_equal(np.asarray(a), b)
    assert np.isnan(np.asarray(meas.z)[7, 1]) and not np.asarray(one[1].fused)[7]


def test_stream_refuses_bad_chunking():
    meas = _long(40)
    head = jax.tree_util.tree_map(lambda a: a[:10], meas)
    tail = jax.tree_util.tree_map(lambda a: a[10:30], meas)
    p = UKF().default_params()
    with pytest.raises(ValueError, match="only the last chunk may be short"):
        list(base.stream_filter(UKF(), p, [head, tail], chunk_length=20))
    with pytest.raises(ValueError, match="chunk 0 has 40 samples: allowed at most 20"):
        list(base.stream_filter(UKF(), p, [meas], chunk_length=20))


def test_filter_values_are_hashable_and_typed():
    assert UKF() == UKF() and hash(UKF()) == hash(UKF())
    # Equal fields, other filter: never equal (jit would otherwise share compiled functions).
    assert UKF() != EKF() and hash(UKF()) != hash(EKF())
    assert UKF() != FilterConfig() and UKF(min_on=2) != UKF()
    assert len({UKF(), EKF(), IMM(), Vmapped(UKF()), Vmapped(EKF())}) == 5
    assert UKF()._replace(gate="soft") == UKF(gate="soft")
    assert isinstance(UKF()._replace(gate="soft"), UKF)
    # Static arguments: one compile per value, reused for an equal value.
    traces = []
    g = jax.jit(lambda filt, x: (traces.append(filt), x)[1], static_argnums=0)
    g(UKF(), 1.0), g(UKF(), 2.0), g(EKF(), 3.0)
    assert traces == [UKF(), EKF()]


def test_vmapped_delegates_and_keeps_the_protocol():
    v = Vmapped(UKF(detector="bearing"))
    assert v.kind == "ukf" and v.schema is UKF().schema
    chex.assert_trees_all_close(v.default_params(), UKF(detector="bearing").default_params())
    assert v.with_gate("soft") == Vmapped(UKF(detector="bearing", gate="soft"))
    assert v.differentiable == v and UKF().differentiable == Vmapped(UKF())
    assert IMM().differentiable == IMM()


def test_two_point_initialisation_closed_form():
    R = models.measurement_noise(*jnp.asarray([10.0, 0.006, 0.006]))
    z1, z2 = jnp.array([3000.0, 0.8, 0.7]), jnp.array([2990.0, 0.801, 0.7005])
    r1, P1 = base.polar_to_cartesian_with_cov(z1, R)
    r2, P2 = base.polar_to_cartesian_with_cov(z2, R)
    disp, dt = jnp.array([5.0, 0.0, 0.0]), 2.0
    x, P = base.two_point(r1, P1, r2, P2, disp, dt)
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
    P_new, repaired = base.covariance_update(P, G, S, H, R)
    assert not bool(repaired)
    np.testing.assert_allclose(np.asarray(P_new), np.asarray(P - G @ S @ G.T), rtol=1e-14)
    # A gain that overshoots makes P - G S G^T indefinite: the Joseph form is used instead.
    P_bad, repaired = base.covariance_update(P, 3.0 * G, S, H, R)
    IKH = jnp.eye(6) - 3.0 * G @ H
    joseph = IKH @ P @ IKH.T + 9.0 * G @ R @ G.T
    assert bool(repaired)
    np.testing.assert_allclose(np.asarray(P_bad), np.asarray(joseph), rtol=1e-12)


def test_track_bookkeeping_stages():
    dtype = jnp.float64
    R = jnp.eye(3)
    track = base.initial_track(dtype)
    zs = [jnp.array([jnp.nan, 0.0, 1.0]), jnp.array([100.0, 0.1, 1.2]),
          jnp.array([101.0, 0.1, 1.2]), jnp.array([102.0, 0.1, 1.2])]  # fmt: skip
    stages, fused = [], []
    for k, z in enumerate(zs):
        t, obs = jnp.asarray(float(k), dtype), jnp.full((3,), float(k), dtype)
        step = base.begin_track(track, t, z, obs, R)
        track = base.advance_track(track, step, t, obs)
        stages.append(int(track.stage))
        fused.append(bool(step.fused))
    assert stages == [0, 1, 2, 2] and fused == [False, False, False, True]
    assert float(track.time) == 3.0 and float(track.first_time) == 1.0


def test_scan_driver_and_run_agree():
    _, meas = scenario.simulate(jax.random.PRNGKey(1), scenario.scenario1(), 40)
    params = make_params()
    a = jax.jit(UKF().run)(params, meas)
    b = jax.jit(lambda p, m: ukf.run_filter(p, m, FilterConfig()))(params, meas)
    chex.assert_trees_all_equal(a, b)
    # The batched reference is vmap over trajectories of the same per-trajectory run.
    batch = jax.tree_util.tree_map(lambda v: jnp.stack([v, v]), meas)
    h = jax.jit(Vmapped(UKF()).histories)(params, batch)
    chex.assert_trees_all_close(jax.tree_util.tree_map(lambda v: v[1], h), a, rtol=1e-12)


@pytest.mark.parametrize("filt", [UKF(), EKF(), IMM()])
def test_protocol_init_step_equals_run(filt):
    _, meas = scenario.simulate(jax.random.PRNGKey(2), scenario.scenario2(), 30)
    params = filt.default_params()
    est, info = jax.jit(filt.run)(params, meas)
    state = filt.init(params, jnp.float64)
    step = jax.jit(filt.step)
    xs = []
    for k in range(30):
        state, (e, _) = step(params, state, (meas.time[k], meas.z[k], meas.observer_position[k]))
        xs.append(e.x)
    np.testing.assert_allclose(np.stack(xs), np.asarray(est.x), rtol=1e-12, atol=1e-12)

"""Tests of jaxtma.filters.base: the P0 floor below/above the observer, the measurement checks
made before tracing, and the chunked stream (bit for bit the one-shot run)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import geometry, models
from jaxtma.filters import EKF, IMM, UKF, base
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

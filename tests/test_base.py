"""The shared filter scaffold (jaxtma.filters.base): value semantics, the Vmapped wrapper, the
two-point initialisation, the counted covariance repair, the track bookkeeping, the scan driver."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import geometry, models, scenario
from jaxtma.filters import EKF, IMM, UKF, Vmapped, base, ukf
from jaxtma.params import FilterConfig, make_params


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

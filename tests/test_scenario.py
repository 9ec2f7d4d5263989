"""Tests of jaxtma.scenario: the simulator against closed forms, validation, vmap, dtype."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import geometry, scenario

DEG = math.pi / 180.0


def _wrap(a):
    return np.pi - np.mod(np.pi - np.asarray(a), 2 * np.pi)


def _polar_np(r, b, e):
    return np.array([r * np.sin(e) * np.sin(b), r * np.sin(e) * np.cos(b), r * np.cos(e)])


# Shared jitted simulators: num_samples static. Compiles dominate the run time, so the tests
# share a few run lengths (60, 320) and one batch size over keys (40).
_sim = jax.jit(scenario.simulate, static_argnums=2)
_sim_keys = jax.jit(jax.vmap(scenario.simulate, in_axes=(0, None, None)), static_argnums=2)
_sim_scens = jax.jit(jax.vmap(scenario.simulate, in_axes=(None, 0, None)), static_argnums=2)


@pytest.mark.parametrize("dt", [1.0, 2.5])
def test_straight_line_closed_form(dt):
    scen = scenario.scenario1(dt_s=dt, observer_position_m=(10.0, -20.0, 5.0))
    T = 60
    truth, meas = _sim(jax.random.PRNGKey(0), scen, T)
    k = np.arange(1, T + 1)[:, None]
    v_t = 10.0 * np.array([np.sin(255 * DEG), np.cos(255 * DEG), 0.0])
    v_o = 5.0 * np.array([1.0, 0.0, 0.0])
    obs0 = np.array([10.0, -20.0, 5.0])
    x0 = obs0 + _polar_np(3000.0, 45 * DEG, 45 * DEG)
    np.testing.assert_allclose(np.asarray(truth.time), (k[:, 0] - 1) * dt, rtol=1e-15)
    np.testing.assert_allclose(
        np.asarray(truth.target_position), x0 + (k - 1) * dt * v_t, rtol=1e-12, atol=1e-9
    )
    np.testing.assert_allclose(
        np.asarray(truth.observer_position), obs0 + (k - 1) * dt * v_o, rtol=1e-12, atol=1e-9
    )
    np.testing.assert_allclose(
        np.asarray(truth.target_velocity), np.broadcast_to(v_t, (T, 3)), atol=1e-12
    )
    np.testing.assert_allclose(
        np.asarray(truth.observer_velocity), np.broadcast_to(v_o, (T, 3)), atol=1e-12
    )
    rel = np.asarray(truth.target_position - truth.observer_position)
    np.testing.assert_allclose(np.asarray(truth.state[:, 3:]), rel, atol=1e-9)
    np.testing.assert_allclose(np.asarray(truth.state[:, :3]), np.asarray(truth.target_velocity))
    # Truth polar by eqs. 40-42 by hand.
    rng_ = np.linalg.norm(rel, axis=1)
    np.testing.assert_allclose(np.asarray(truth.polar[:, 0]), rng_, rtol=1e-12)
    np.testing.assert_allclose(
        np.asarray(truth.polar[:, 1]), np.arctan2(rel[:, 0], rel[:, 1]), atol=1e-12
    )
    np.testing.assert_allclose(
        np.asarray(truth.polar[:, 2]),
        np.arctan2(np.hypot(rel[:, 0], rel[:, 1]), rel[:, 2]),
        atol=1e-12,
    )
    # Initial geometry: range 3000 m, bearing 45 deg, elevation 45 deg (2121 m deeper).
    np.testing.assert_allclose(np.asarray(truth.polar[0]), [3000.0, 45 * DEG, 45 * DEG], rtol=1e-12)
    assert float(truth.state[0, 5]) == pytest.approx(2121.32, abs=0.01)
    # Measurements carry the navigation observer positions and the sample times.
    np.testing.assert_array_equal(
        np.asarray(meas.observer_position), np.asarray(truth.observer_position)
    )
    np.testing.assert_array_equal(np.asarray(meas.time), np.asarray(truth.time))


def test_initial_geometry_from_range_bearing_elevation():
    for r, b, e in (
        (1000.0, 0.0, 90.0),
        (500.0, 180.0, 30.0),
        (2500.0, -120.0, 135.0),
        (800.0, 350.0, 60.0),
    ):
        scen = scenario.make_scenario(range_m=r, bearing_deg=b, elevation_deg=e)
        truth, _ = _sim(jax.random.PRNGKey(1), scen, 60)
        np.testing.assert_allclose(
            np.asarray(truth.state[0, 3:]), _polar_np(r, b * DEG, e * DEG), rtol=1e-12, atol=1e-9
        )
        assert float(truth.polar[0, 0]) == pytest.approx(r, rel=1e-12)
        assert _wrap(float(truth.polar[0, 1]) - b * DEG) == pytest.approx(0.0, abs=1e-12)
        assert float(truth.polar[0, 2]) == pytest.approx(e * DEG, abs=1e-12)


def test_scenario2_course_schedule():
    scen = scenario.scenario2()
    truth, _ = _sim(jax.random.PRNGKey(0), scen, 320)
    course_deg = np.degrees(np.asarray(geometry.wrap_to_2pi(geometry.course(truth.state[:, :3]))))

    def at(sample):
        return course_deg[sample - 1]

    for s in (1, 100, 299, 300):
        assert at(s) == pytest.approx(255.0, abs=1e-9), s
    assert at(301) == pytest.approx(258.0, abs=1e-9)
    for j in range(11):
        assert at(301 + j) == pytest.approx(258.0 + 3 * j, abs=1e-9)
    assert at(311) == pytest.approx(288.0, abs=1e-9)
    assert at(312) == pytest.approx(290.0, abs=1e-12)
    np.testing.assert_allclose(course_deg[311:], 290.0, atol=1e-12)  # exactly on, and after
    np.testing.assert_allclose(np.asarray(geometry.speed(truth.state[:, :3])), 10.0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(truth.state[:, 2]), 0.0, atol=1e-12)
    # Positions integrate the velocity at the earlier sample (eqs. 34-39).
    steps = np.diff(np.asarray(truth.target_position), axis=0)
    np.testing.assert_allclose(steps, np.asarray(truth.target_velocity[:-1]), atol=1e-9)


def test_maneuver_window_and_has_maneuver():
    onset, end = scenario.maneuver_window(scenario.scenario2())
    assert (int(onset), int(end)) == (300, 312)
    assert bool(scenario.has_maneuver(scenario.scenario2()))
    s1 = scenario.scenario1()
    assert not bool(scenario.has_maneuver(s1))
    o1, e1 = scenario.maneuver_window(s1)
    assert int(o1) == scenario.NO_MANEUVER and int(e1) == scenario.NO_MANEUVER
    # 30 deg at 3 deg/s: an exact multiple, 10 steps.
    s = scenario.make_scenario(maneuver_onset=50, next_course_deg=285.0, turn_rate_deg_s=3.0)
    assert tuple(int(v) for v in scenario.maneuver_window(s)) == (50, 60)
    # Zero rate or no change: no manoeuvre.
    s = scenario.make_scenario(maneuver_onset=50, next_course_deg=285.0, turn_rate_deg_s=0.0)
    assert not bool(scenario.has_maneuver(s))
    s = scenario.make_scenario(maneuver_onset=50)
    assert not bool(scenario.has_maneuver(s))
    # A speed change 10 -> 15 m/s at 1 m/s^2 takes 5 samples.
    s = scenario.make_scenario(maneuver_onset=20, next_speed_mps=15.0, speed_rate_mps2=1.0)
    assert tuple(int(v) for v in scenario.maneuver_window(s)) == (20, 25)


def test_turn_the_shorter_way_across_north():
    s = scenario.make_scenario(
        course_deg=350.0, maneuver_onset=10, next_course_deg=10.0, turn_rate_deg_s=2.0
    )
    truth, _ = _sim(jax.random.PRNGKey(0), s, 60)
    c = np.degrees(np.asarray(geometry.course(truth.state[:, :3])))
    expected = np.concatenate(
        [np.full(10, -10.0), -10.0 + 2.0 * np.arange(1, 11), np.full(40, 10.0)]
    )
    np.testing.assert_allclose(_wrap(np.radians(c - expected)), 0.0, atol=1e-12)
    assert tuple(int(v) for v in scenario.maneuver_window(s)) == (10, 20)
    # And the other way, 10 -> 340 turns left through north (30 deg), not right (330 deg).
    s = scenario.make_scenario(
        course_deg=10.0, maneuver_onset=5, next_course_deg=340.0, turn_rate_deg_s=4.0
    )
    truth, _ = _sim(jax.random.PRNGKey(0), s, 60)
    c = np.degrees(np.asarray(geometry.course(truth.state[:, :3])))
    assert c[5] == pytest.approx(6.0)
    assert c[12] == pytest.approx(-20.0) and c[13] == pytest.approx(-20.0)  # last step shortened
    assert tuple(int(v) for v in scenario.maneuver_window(s)) == (5, 13)


def test_speed_and_pitch_ramps():
    s = scenario.make_scenario(
        maneuver_onset=10,
        next_speed_mps=12.5,
        speed_rate_mps2=1.0,
        next_pitch_deg=80.0,
        pitch_rate_deg_s=4.0,
    )
    truth, _ = _sim(jax.random.PRNGKey(0), s, 60)
    v = truth.state[:, :3]
    sp = np.asarray(geometry.speed(v))
    np.testing.assert_allclose(sp[:10], 10.0, rtol=1e-12)
    np.testing.assert_allclose(sp[10:12], [11.0, 12.0], rtol=1e-12)
    np.testing.assert_allclose(sp[12:], 12.5, rtol=1e-12)
    pitch = np.degrees(np.asarray(geometry.pitch(v)))
    np.testing.assert_allclose(pitch[:10], 90.0, atol=1e-9)
    np.testing.assert_allclose(pitch[10:12], [86.0, 82.0], atol=1e-9)
    np.testing.assert_allclose(pitch[12:], 80.0, atol=1e-9)
    assert tuple(int(x) for x in scenario.maneuver_window(s)) == (10, 13)


def test_observer_turn():
    s = scenario.make_scenario(
        observer_turn_onset=5, observer_next_course_deg=0.0, observer_turn_rate_deg_s=30.0
    )
    truth, _ = _sim(jax.random.PRNGKey(0), s, 60)
    c = np.degrees(np.asarray(geometry.course(truth.observer_velocity)))
    np.testing.assert_allclose(c[:5], 90.0, atol=1e-9)
    np.testing.assert_allclose(c[5:8], [60.0, 30.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(c[8:], 0.0, atol=1e-9)
    steps = np.diff(np.asarray(truth.observer_position), axis=0)
    np.testing.assert_allclose(steps, np.asarray(truth.observer_velocity[:-1]), atol=1e-9)


def test_matched_truth_velocity_increments():
    sigma = 0.5
    dt = 2.0
    scen = scenario.scenario1(sigma_accel_mps2=sigma, dt_s=dt)
    keys = jax.random.split(jax.random.PRNGKey(7), 40)
    truth, _ = _sim_keys(keys, scen, 60)
    v = np.asarray(truth.target_velocity)
    r = np.asarray(truth.target_position)
    dv = np.diff(v, axis=1)  # (40, 59, 3) = dt * w
    std = sigma * dt
    # Fraction outside the two-sided 95 % band: 5 % expected, 7,080 draws (sd 0.26 %).
    frac = np.mean(np.abs(dv) > 1.959964 * std)
    assert 0.04 < frac < 0.06, frac
    assert np.var(dv) == pytest.approx(std**2, rel=0.05)
    assert abs(np.mean(dv)) < 4 * std / np.sqrt(dv.size)
    # Increments are independent across samples and components.
    flat = dv.reshape(40, -1)
    lag1 = np.mean(flat[:, :-3] * flat[:, 3:]) / std**2
    assert abs(lag1) < 0.05
    cross = np.mean(dv[..., 0] * dv[..., 1]) / std**2
    assert abs(cross) < 0.05
    # Position follows the filter's model exactly: dr = v dt + dt^2/2 w = v dt + dt/2 dv.
    dr = np.diff(r, axis=1)
    np.testing.assert_allclose(dr, v[:, :-1] * dt + 0.5 * dt * dv, atol=1e-9)
    # Zero sigma_accel: deterministic truth, identical across keys.
    t0, _ = _sim_keys(keys, scenario.scenario1(dt_s=dt), 60)
    np.testing.assert_array_equal(np.asarray(t0.state[0]), np.asarray(t0.state[1]))


def test_measurement_noise_per_component():
    scen = scenario.scenario1(sigma_range_m=7.0, sigma_bearing_deg=0.5, sigma_elevation_deg=0.2)
    keys = jax.random.split(jax.random.PRNGKey(3), 40)
    truth, meas = _sim_keys(keys, scen, 60)
    err = np.array(meas.z - truth.polar)
    err[..., 1] = _wrap(err[..., 1])
    for i, s in enumerate((7.0, 0.5 * DEG, 0.2 * DEG)):
        e = err[..., i].ravel()  # 2400 draws (sd of the fraction 0.44 %)
        frac = np.mean(np.abs(e) > 1.959964 * s)
        assert 0.035 < frac < 0.065, (i, frac)
        assert np.std(e) == pytest.approx(s, rel=0.05)
        assert abs(np.mean(e)) < 4 * s / np.sqrt(e.size)
    # Noise components are independent.
    c = np.corrcoef(err[..., 0].ravel(), err[..., 2].ravel())[0, 1]
    assert abs(c) < 0.06
    # Measured bearings stay wrapped.
    zb = np.asarray(meas.z[..., 1])
    assert np.all(zb > -np.pi) and np.all(zb <= np.pi)


def test_measured_bearing_wrapped_due_south():
    scen = scenario.make_scenario(
        bearing_deg=180.0, course_deg=90.0, speed_mps=5.0, sigma_bearing_deg=1.0
    )
    truth, meas = _sim(jax.random.PRNGKey(0), scen, 60)
    zb = np.asarray(meas.z[:, 1])
    assert np.all(zb > -np.pi) and np.all(zb <= np.pi)
    assert np.any(zb > 3.0) and np.any(zb < -3.0)  # straddles +-180 deg
    assert np.max(np.abs(_wrap(zb - np.asarray(truth.polar[:, 1])))) < 5 * DEG


@pytest.mark.parametrize(
    "field,value",
    [
        ("range_m", 0.0),
        ("range_m", -5.0),
        ("range_m", float("nan")),
        ("bearing_deg", 400.0),
        ("elevation_deg", -1.0),
        ("elevation_deg", 181.0),
        ("course_deg", -361.0),
        ("speed_mps", -1.0),
        ("pitch_deg", 190.0),
        ("observer_speed_mps", -0.1),
        ("observer_course_deg", 1e4),
        ("observer_pitch_deg", -1.0),
        ("turn_rate_deg_s", -3.0),
        ("speed_rate_mps2", -1.0),
        ("pitch_rate_deg_s", 200.0),
        ("observer_turn_rate_deg_s", -1.0),
        ("sigma_range_m", 0.0),
        ("sigma_bearing_deg", 0.0),
        ("sigma_elevation_deg", 31.0),
        ("dt_s", 0.0),
        ("dt_s", float("inf")),
        ("sigma_accel_mps2", -0.01),
        ("maneuver_onset", 0),
        ("observer_turn_onset", -2),
        ("next_course_deg", 500.0),
        ("observer_next_course_deg", -400.0),
        ("next_speed_mps", -2.0),
        ("next_pitch_deg", 181.0),
    ],
)
def test_make_scenario_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        scenario.make_scenario(**{field: value})


def test_make_scenario_bad_observer_position():
    with pytest.raises(ValueError, match="observer_position_m"):
        scenario.make_scenario(observer_position_m=(0.0, 0.0))
    with pytest.raises(ValueError, match=r"observer_position_m\[2\]"):
        scenario.make_scenario(observer_position_m=(0.0, 0.0, float("nan")))


def test_presets_match_tables():
    s1, s2 = scenario.scenario1(), scenario.scenario2()
    for s in (s1, s2):
        assert float(s.target_range) == 3000.0
        assert float(s.target_bearing) == pytest.approx(45 * DEG)
        assert float(s.target_elevation) == pytest.approx(45 * DEG)
        assert float(s.target_course) == pytest.approx(255 * DEG)
        assert float(s.target_speed) == 10.0
        assert float(s.target_pitch) == pytest.approx(90 * DEG)
        assert float(s.sigma_range) == 10.0
        assert float(s.sigma_bearing) == pytest.approx(0.33 * DEG)
        assert float(s.sigma_elevation) == pytest.approx(0.33 * DEG)
        assert float(s.dt) == 1.0 and float(s.sigma_accel) == 0.0
        assert float(s.observer_speed) == 5.0
        assert float(s.observer_course) == pytest.approx(90 * DEG)
    assert float(s2.next_course) == pytest.approx(290 * DEG)
    assert int(s2.maneuver_onset) == 300
    assert float(s2.turn_rate) == pytest.approx(3 * DEG)


def test_simulate_shapes_and_vmap_over_keys():
    scen = scenario.scenario1()
    B, T = 40, 60
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    truth, meas = _sim_keys(keys, scen, T)
    chex.assert_shape([truth.time, meas.time], (B, T))
    chex.assert_shape(
        [
            truth.target_position,
            truth.target_velocity,
            truth.observer_position,
            truth.observer_velocity,
            truth.polar,
            meas.z,
            meas.observer_position,
        ],
        (B, T, 3),
    )
    chex.assert_shape(truth.state, (B, T, 6))
    chex.assert_tree_all_finite((truth, meas))
    # Deterministic truth: identical across keys; noise differs.
    chex.assert_trees_all_close(truth.state[0], truth.state[3], rtol=0, atol=0)
    assert not np.allclose(np.asarray(meas.z[0]), np.asarray(meas.z[1]))
    # Each vmapped row equals the single-trajectory simulation with that key.
    t2, m2 = _sim(keys[2], scen, T)
    chex.assert_trees_all_close(
        jax.tree.map(lambda a: a[2], (truth, meas)), (t2, m2), rtol=1e-13, atol=1e-9
    )
    # Same key, same draw.
    t2b, m2b = _sim(keys[2], scen, T)
    chex.assert_trees_all_close(m2b, m2, rtol=0, atol=0)


def test_simulate_vmap_over_scenario_parameters():
    scens = [
        scenario.make_scenario(
            range_m=r, bearing_deg=b, maneuver_onset=on, next_course_deg=290.0, sigma_accel_mps2=sa
        )
        for r, b, on, sa in (
            (2000.0, 10.0, 20, 0.0),
            (3000.0, 200.0, 30, 0.1),
            (4000.0, -45.0, 40, 0.0),
        )
    ]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *scens)
    key = jax.random.PRNGKey(5)
    truth, meas = _sim_scens(key, stacked, 60)
    chex.assert_shape(truth.state, (3, 60, 6))
    for i, s in enumerate(scens):
        t_i, m_i = _sim(key, s, 60)
        chex.assert_trees_all_close(
            jax.tree.map(lambda a, i=i: a[i], (truth, meas)), (t_i, m_i), rtol=1e-12, atol=1e-9
        )
    # Batched manoeuvre windows.
    onset, end = jax.vmap(scenario.maneuver_window)(stacked)
    np.testing.assert_array_equal(np.asarray(onset), [20, 30, 40])
    np.testing.assert_array_equal(np.asarray(end), [32, 42, 52])


def test_simulate_no_retrace_over_scenario_values():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(key, scen):
        return scenario.simulate(key, scen, 60)

    for r in (1000.0, 2000.0, 3000.0):
        truth, _ = f(jax.random.PRNGKey(0), scenario.scenario2(range_m=r, maneuver_onset=10))
        assert float(truth.polar[0, 0]) == pytest.approx(r)


def test_dtype_follows_input_float32():
    scen32 = scenario.scenario2(dtype=jnp.float32)
    for leaf in jax.tree.leaves(scen32):
        assert leaf.dtype in (jnp.float32, jnp.int32)
    truth, meas = _sim(jax.random.PRNGKey(0), scen32, 320)
    for leaf in jax.tree.leaves((truth, meas)):
        assert leaf.dtype == jnp.float32
    chex.assert_tree_all_finite((truth, meas))
    truth64, _ = _sim(jax.random.PRNGKey(0), scenario.scenario2(), 320)
    np.testing.assert_allclose(
        np.asarray(truth.state), np.asarray(truth64.state), rtol=1e-5, atol=0.05
    )
    c = np.degrees(np.asarray(geometry.wrap_to_2pi(geometry.course(truth.state[:, :3]))))
    assert c[311] == pytest.approx(290.0, abs=1e-3) and c[299] == pytest.approx(255.0, abs=1e-3)


def test_min_range():
    truth, _ = _sim(jax.random.PRNGKey(0), scenario.scenario1(), 60)
    assert float(scenario.min_range(truth)) == pytest.approx(
        float(np.min(np.linalg.norm(np.asarray(truth.state[:, 3:]), axis=1)))
    )
    assert float(scenario.min_range(truth)) > scenario.MIN_RANGE_M


@pytest.mark.parametrize("steps", [0, -3, 2.5, "10", None, True])
def test_simulate_refuses_bad_step_counts_before_tracing(steps):
    with pytest.raises(ValueError, match="num_samples = .* is out of range: allowed integer"):
        scenario.simulate(jax.random.PRNGKey(0), scenario.scenario1(), steps)


def test_maneuver_window_float32_exact_multiples():
    # 1e-9 was below float32 resolution: a turn ending on an exact multiple of the rate ended
    # one sample late in float32 (issue 10, item 14).
    for dtype in (jnp.float32, jnp.float64):
        for change, rate in ((30.0, 3.0), (35.0, 3.5), (45.0, 1.5), (90.0, 4.5), (12.0, 0.4)):
            s = scenario.make_scenario(
                maneuver_onset=50,
                course_deg=100.0,
                next_course_deg=100.0 + change,
                turn_rate_deg_s=rate,
                dtype=dtype,
            )
            assert int(scenario.maneuver_window(s)[1]) == 50 + round(change / rate), (dtype, rate)
    s = scenario.make_scenario(maneuver_onset=300, next_course_deg=290.0, dtype=jnp.float32)
    assert tuple(int(v) for v in scenario.maneuver_window(s)) == (300, 312)  # 35/3: not exact


def test_observer_legs_closed_form_and_validation():
    # Two legs: north at 5 m/s, then a 90 deg turn to the east at 9 deg/s from sample 10
    # (10 steps) with a dive at 1 m/s; positions against straight segments + the chord
    # polygon of the turn (its vertices lie on a circle), summed in closed form.
    s = scenario.make_scenario(observer_legs=[(0.0, 5.0, 0.0), (90.0, 5.0, 1.0)],
                               observer_leg_turns=[(10, 9.0)])  # fmt: skip
    assert bool(scenario.observer_legs(s))
    chex.assert_shape(s.observer_leg_course, (scenario.MAX_LEGS,))
    truth, _ = scenario.simulate(jax.random.PRNGKey(0), s, 40, random_acceleration=False)
    d = np.radians(9.0)
    ref = []
    for n in range(1, 41):
        k = n - 1
        a, m, b = min(k, 10), min(max(k - 10, 0), 10), max(k - 20, 0)
        x = 5 * np.sin(m * d / 2) / np.sin(d / 2) * np.sin((m + 1) * d / 2) if m else 0.0
        y = 5 * a + (5 * np.sin(m * d / 2) / np.sin(d / 2) * np.cos((m + 1) * d / 2) if m else 0)
        ref.append([x + 5 * b, y, float(max(k - 10, 0))])
    np.testing.assert_allclose(np.asarray(truth.observer_position), np.array(ref), atol=1e-9)
    with pytest.raises(ValueError, match=r"observer_legs: 2 legs need observer_leg_turns .*got 0"):
        scenario.make_scenario(observer_legs=[(0.0, 5.0, 0.0), (90.0, 5.0, 0.0)])
    with pytest.raises(ValueError, match=r"observer_leg_turns\[0\] turn_rate_deg_s = 0.0"):
        scenario.make_scenario(observer_legs=[(0.0, 5.0, 0.0), (90.0, 5.0, 0.0)],
                               observer_leg_turns=[(10, 0.0)])  # fmt: skip


def test_ramp_is_the_one_ramp_of_the_simulator():
    # The target course of scenario 2 is the public ramp at every sample (relative: the change).
    s = scenario.scenario2()
    truth, _ = scenario.simulate(jax.random.PRNGKey(0), s, 400)
    k = jnp.arange(1, 401, dtype=jnp.int32)
    c = scenario.ramp(s.target_course, s.next_course, s.turn_rate, s.maneuver_onset, k, s.dt,
                      angular=True)  # fmt: skip
    v = np.asarray(truth.target_velocity)
    np.testing.assert_allclose(np.arctan2(v[:, 0], v[:, 1]), np.asarray(c), atol=1e-12)
    change = scenario.ramp(s.target_course, s.next_course, s.turn_rate, s.maneuver_onset, k,
                           s.dt, angular=True, relative=True)  # fmt: skip
    np.testing.assert_allclose(float(change[-1]), np.radians(35.0), rtol=1e-12)


@pytest.mark.parametrize("legs", [0.0, "00", [1.0, 2.0], [(90.0, 4.0, 0.0), 5.0]])
def test_malformed_observer_legs_are_a_message_naming_the_field(legs):
    # Found by the fuzz suite: a float raised TypeError, a string was split into characters.
    with pytest.raises(ValueError, match=r"observer_leg"):
        scenario.make_scenario(observer_legs=legs, observer_leg_turns=[(100, 3.0)])


_T = 600


def test_turn_rates_of_scenario_2_are_its_3_deg_s_turn_from_sample_301():
    scen = scenario.scenario2()
    omega = np.asarray(scenario.turn_rates(scen, _T))
    chex.assert_shape(omega, (_T,))
    onset, end = (int(v) for v in scenario.maneuver_window(scen))
    # Samples 301..311 turn 3 deg/s; sample 312 takes the shortened rest of the 35 degrees.
    k = np.arange(1, _T + 1)
    turning = (k > onset) & (k <= end)
    np.testing.assert_allclose(omega[turning][:-1], np.deg2rad(3.0), rtol=1e-12)
    assert 0 < omega[turning][-1] < np.deg2rad(3.0)
    np.testing.assert_allclose(omega.sum() * float(scen.dt), np.deg2rad(290 - 255), rtol=1e-12)
    assert np.all(omega[~turning] == 0)
    # The simulator's own course changes (noiseless truth): the same rates.
    truth, _ = scenario.simulate(jax.random.PRNGKey(0), scen, _T, random_acceleration=False)
    v = np.asarray(truth.target_velocity)
    course = np.arctan2(v[:, 0], v[:, 1])
    dcourse = np.angle(np.exp(1j * np.diff(course))) / float(scen.dt)
    np.testing.assert_allclose(omega[1:], dcourse, atol=1e-12)
    assert np.all(np.asarray(scenario.turn_rates(scenario.scenario1(), _T)) == 0)

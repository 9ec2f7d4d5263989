"""Scenario families: stated ranges, minimum true range over the run, dtype, vmappability."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import families, scenario

T = 600


N = 1000  # one batch shape everywhere, so each jitted function compiles once per dtype


def _draw(family, n=N, seed=0):
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return jax.device_get(jax.jit(jax.vmap(lambda k: family(k)))(keys))


@jax.jit
def _sim(keys, scens):
    return jax.vmap(lambda k, s: scenario.simulate(k, s, T)[0].polar)(keys, scens)


@jax.jit
def _closest(scens):
    return jax.vmap(lambda s: families.true_min_range(s, T))(scens)


def _simulate_polar(scens, seed=1):
    keys = jax.random.split(jax.random.PRNGKey(seed), scens.dt.shape[0])
    return np.asarray(_sim(keys, scens))


def _deg(x):
    return np.degrees(np.asarray(x))


def test_presets_ignore_key_and_match_scenario_module():
    s1 = _draw(families.scenario1, 3)
    ref = scenario.scenario1()
    for field in scenario.Scenario._fields:
        np.testing.assert_array_equal(getattr(s1, field)[2], np.asarray(getattr(ref, field)))
    s2 = families.scenario2(jax.random.PRNGKey(5))
    assert int(s2.maneuver_onset) == 300
    assert bool(scenario.has_maneuver(s2))


def test_paper_family_ranges_and_manoeuvre_fraction():
    s = _draw(families.paper, 4 * N)
    assert np.all((s.target_range >= 2000) & (s.target_range <= 4000))
    assert np.all((_deg(s.target_bearing) >= 15) & (_deg(s.target_bearing) <= 75))
    assert np.all((_deg(s.target_elevation) >= 30) & (_deg(s.target_elevation) <= 60))
    assert np.all((_deg(s.target_course) >= 225) & (_deg(s.target_course) <= 285))
    assert np.all((s.target_speed >= 8) & (s.target_speed <= 12))
    np.testing.assert_allclose(_deg(s.target_pitch), 90.0)
    man = np.asarray(jax.vmap(scenario.has_maneuver)(s))
    # Binomial(4000, 0.5): sd 0.0079; 4 sd band.
    assert abs(man.mean() - 0.5) < 0.032
    onset = s.maneuver_onset[man]
    assert onset.min() >= 250 and onset.max() <= 350
    assert onset.min() <= 255 and onset.max() >= 345  # the window is used, not one value
    turn = np.abs(_deg(np.angle(np.exp(1j * (s.next_course - s.target_course)))))[man]
    assert turn.min() >= 20 - 1e-9 and turn.max() <= 50 + 1e-9
    rate = _deg(s.turn_rate[man])
    assert rate.min() >= 2 and rate.max() <= 4
    assert np.all(s.maneuver_onset[~man] == scenario.NO_MANEUVER)
    # Minimum range by construction: the vertical separation R cos E >= 1000 m never changes.
    polar = _simulate_polar(jax.tree_util.tree_map(lambda a: a[:N], s))
    assert polar[..., 0].min() >= 1000.0


def test_mixed_fraction_and_validation():
    none = _draw(families.mixed(0.0), 64)
    all_ = _draw(families.mixed(1.0), 64)
    assert not np.any(jax.vmap(scenario.has_maneuver)(none))
    assert np.all(jax.vmap(scenario.has_maneuver)(all_))
    with pytest.raises(ValueError, match="maneuver_fraction"):
        families.mixed(1.5)
    with pytest.raises(ValueError, match="family"):
        families.get_family("nope")
    with pytest.raises(ValueError, match="num_samples"):
        families.Broad(num_samples=2).validate()


@pytest.fixture(scope="module")
def broad_draw():
    s = _draw(families.broad, 3 * N, seed=3)
    parts = [jax.tree_util.tree_map(lambda a, i=i: a[i * N : (i + 1) * N], s) for i in range(3)]
    polar = np.concatenate([_simulate_polar(p, seed=4 + i) for i, p in enumerate(parts)])
    return s, polar


def test_broad_family_stated_ranges(broad_draw):
    s, _ = broad_draw
    r = s.target_range
    assert r.min() >= 100.0 and r.max() <= 50000.0
    assert r.min() < 200.0 and r.max() > 30000.0  # log-uniform: both ends are reached
    el = _deg(s.target_elevation)
    assert el.min() >= 5.0 - 1e-9 and el.max() <= 175.0 + 1e-9
    b = _deg(s.target_bearing)
    # All round: every 30-degree sector is populated, including both sides of north.
    hist, _ = np.histogram(np.mod(b, 360.0), bins=12, range=(0, 360))
    assert hist.min() > 0.04 * len(b)
    speed = s.target_speed
    assert speed.min() >= 0.5 and speed.max() <= 15.0
    assert s.observer_speed.max() <= 10.0 and s.observer_speed.min() >= 0.0
    man = np.asarray(jax.vmap(scenario.has_maneuver)(s))
    assert 0.35 < man.mean() < 0.55  # 0.9 * 0.5 = 0.45 expected
    obs_turn = s.observer_turn_onset < scenario.NO_MANEUVER
    assert 0.2 < obs_turn.mean() < 0.34  # 0.9 * 0.3 = 0.27 expected
    assert np.all(_deg(s.turn_rate) <= 6.0 + 1e-9)
    sr, sb = s.sigma_range, _deg(s.sigma_bearing)
    assert sr.min() >= 3.0 and sr.max() <= 30.0 and sb.min() >= 0.1 and sb.max() <= 1.0
    assert np.all(s.sigma_accel == 0.0)


def test_broad_family_minimum_range_and_overhead_passes(broad_draw):
    s, polar = broad_draw
    # Independent reference: the simulator's own truth over the stated run length.
    assert polar[..., 0].min() >= scenario.MIN_RANGE_M
    # Some passes almost directly above or below the observer.
    from_vertical = np.minimum(polar[..., 2], np.pi - polar[..., 2]).min(axis=1)
    assert np.mean(from_vertical < math.radians(3.0)) > 0.05
    # Bearings crossing north during a run (not through south): sign change near 0.
    b = polar[..., 1]
    crosses_north = np.any(
        (np.abs(b[:, 1:]) < 0.5) & (np.sign(b[:, 1:]) != np.sign(b[:, :-1])), axis=1
    )
    assert crosses_north.sum() > 20


def test_closest_ranges_matches_simulator_and_fallback_holds():
    # One candidate per key: no resampling, so some keys hit the fallback; the guarantee must
    # hold for them too, and the scan's closest range must equal the simulator's.
    fam = families.Broad(candidates=1)
    s = _draw(fam, 2 * N, seed=11)
    halves = [jax.tree_util.tree_map(lambda a, i=i: a[i * N : (i + 1) * N], s) for i in range(2)]
    for i, half in enumerate(halves):
        polar = _simulate_polar(half, seed=12 + i)
        assert polar[..., 0].min() >= scenario.MIN_RANGE_M
        np.testing.assert_allclose(np.asarray(_closest(half)), polar[..., 0].min(axis=1), rtol=1e-9)
    # Raw candidates (before selection and fallback): the check is exact there as well,
    # including the ones that come closer than the minimum.
    keys = jax.random.split(jax.random.PRNGKey(13), 4 * N)
    cand = jax.device_get(
        jax.jit(jax.vmap(lambda k: families._broad_general(k, T, jnp.dtype(jnp.float64))))(keys)
    )
    # keep the N candidates with the smallest initial range (the ones that can come close)
    order = np.argsort(cand.target_range)[:N]
    cand = jax.tree_util.tree_map(lambda a: a[order], cand)
    ref = _simulate_polar(cand)[..., 0].min(axis=1)
    np.testing.assert_allclose(np.asarray(_closest(cand)), ref, rtol=1e-9)
    assert np.any(ref < scenario.MIN_RANGE_M + families.RANGE_MARGIN_M)


def test_float32_family_and_vmappable():
    fam = families.Broad(dtype=jnp.float32)
    s = _draw(fam, N, seed=7)
    for field in scenario.Scenario._fields:
        leaf = getattr(s, field)
        if field in ("maneuver_onset", "observer_turn_onset"):
            assert leaf.dtype == np.int32
        else:
            assert leaf.dtype == np.float32, field
    chex.assert_shape(s.observer_position, (N, 3))
    polar = _simulate_polar(s)
    assert np.all(np.isfinite(polar))
    assert polar[..., 0].min() >= scenario.MIN_RANGE_M
    p32 = families.Paper(dtype=jnp.float32)(jax.random.PRNGKey(0))
    assert p32.target_range.dtype == jnp.float32 and p32.target_range.shape == ()


def test_same_key_same_scenario():
    k = jax.random.PRNGKey(42)
    draw = jax.jit(lambda k: families.broad(k))
    a, b = draw(k), draw(k)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c = draw(jax.random.PRNGKey(43))
    assert float(c.target_range) != float(a.target_range)

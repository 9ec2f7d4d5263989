"""Tests of jaxtma.batch_sim: bitwise against vmap(scenario.simulate) and jax's own primitives.

The references are jax's ``jax.random.normal`` and ``jnp.cumsum`` (for the two rewritten
primitives) and ``jax.vmap(scenario.simulate)`` (for the whole simulator), each compiled in its
own program. Bitwise equality is the contract (module docstring): it keeps every published
figure unchanged by the fast path.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import batch_sim, families, montecarlo, scenario

T = 600


def _draw(family, n, seed=5):
    keys = montecarlo.trajectory_keys(jax.random.PRNGKey(seed), 0, n)
    return keys, jax.jit(jax.vmap(family))(montecarlo.scenario_keys(keys))


_reference = jax.jit(
    lambda keys, scens, t: jax.vmap(scenario.simulate, (0, 0, None))(keys, scens, t),
    static_argnums=2,
)
_fast = jax.jit(
    lambda keys, scens, t, ra: batch_sim.simulate_batch(keys, scens, t, random_acceleration=ra),
    static_argnums=(2, 3),
)


def _mismatches(ref, new):
    bad = {}
    for part_r, part_n in zip(ref, new, strict=True):
        for f in part_r._fields:
            a = np.asarray(getattr(part_r, f))
            b = np.moveaxis(np.asarray(getattr(part_n, f)), -1, 0)
            assert a.shape == b.shape, f
            if not np.array_equal(a, b):
                bad[f] = int(np.sum(a != b))
    return bad


_SLOW = pytest.mark.slow


@pytest.mark.parametrize(
    "name, dtype",
    [
        ("paper", jnp.float64),
        pytest.param("broad", jnp.float32, marks=_SLOW),
        ("two_leg", jnp.float64),
        ("zigzag", jnp.float32),
        pytest.param("zigzag", jnp.float64, marks=_SLOW),
        pytest.param("paper", jnp.float32, marks=_SLOW),
        pytest.param("broad", jnp.float64, marks=_SLOW),
        pytest.param("scenario2", jnp.float64, marks=_SLOW),
        pytest.param("scenario2", jnp.float32, marks=_SLOW),
    ],
)
def test_families_bitwise_equal_to_vmapped_simulate(name, dtype):
    # two_leg and zigzag: observer legs (the batch's lax.cond branch that follows them).
    family = families.get_family(name, T, dtype)
    assert not families.random_acceleration(family)
    keys, scens = _draw(family, 64)
    ref = _reference(keys, scens, T)
    # Without the acceleration draw, and with it (the draw adds only signed zeros).
    assert _mismatches(ref, _fast(keys, scens, T, False)) == {}
    assert _mismatches(ref, _fast(keys, scens, T, True)) == {}
    # The same through the reference simulator's own static switch.
    skip = jax.jit(jax.vmap(lambda k, s: scenario.simulate(k, s, T, random_acceleration=False)))(
        keys, scens
    )
    for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(skip), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_random_acceleration_bitwise_at_unit_interval():
    keys, scens = _draw(families.scenario1, 32)
    scens = scens._replace(sigma_accel=jnp.full_like(scens.dt, 0.04))
    ref = _reference(keys, scens, T)
    assert _mismatches(ref, _fast(keys, scens, T, True)) == {}
    # The acceleration is really drawn: the truth differs between trajectories.
    assert not np.array_equal(np.asarray(ref[0].state[0]), np.asarray(ref[0].state[1]))


@pytest.mark.slow
def test_other_intervals_and_lengths_equal_to_rounding():
    # XLA fuses (and so contracts into multiply-adds) differently for other shapes, in the
    # reference too: here the contract is agreement to rounding.
    keys, scens = _draw(families.Paper(0.5, 60), 16)
    for dt, sigma, t in ((0.3, 0.0, 40), (0.1, 0.3, 77), (1.0, 0.0, 3), (2.5, 0.0, 17)):
        full = jnp.full_like
        s = scens._replace(dt=full(scens.dt, dt), sigma_accel=full(scens.dt, sigma))
        ref = _reference(keys, s, t)
        new = _fast(keys, s, t, sigma > 0)
        for part_r, part_n in zip(ref, new, strict=True):
            for f in part_r._fields:
                np.testing.assert_allclose(
                    np.moveaxis(np.asarray(getattr(part_n, f)), -1, 0),
                    np.asarray(getattr(part_r, f)),
                    rtol=1e-12,
                    atol=1e-9,
                    err_msg=f"{f} dt={dt} T={t}",
                )


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_normals_bitwise_equal_to_jax_random(dtype):
    keys = montecarlo.trajectory_keys(jax.random.PRNGKey(3), 0, 9)
    for shape in ((T, 3), (T - 1, 3), (7,), (2, 3, 4)):
        ref = jax.jit(jax.vmap(lambda k, s=shape: jax.random.normal(k, s, dtype)))(keys)
        new = jax.jit(lambda k, s=shape: batch_sim.normal_batch_last(k, s, dtype))(keys)
        np.testing.assert_array_equal(np.moveaxis(np.asarray(new), -1, 0), np.asarray(ref))


def test_threefry_matches_the_published_test_vector():
    # Random123's known-answer test for Threefry-2x32, 20 rounds (key = counter = 0xFF..FF).
    ones = np.uint32(0xFFFFFFFF)
    out = jax.jit(batch_sim.threefry2x32)(ones, ones, ones, ones)
    assert [int(v) for v in out] == [0x1CB996FC, 0xBB002BE7]
    zero = np.uint32(0)
    out = jax.jit(batch_sim.threefry2x32)(zero, zero, zero, zero)
    assert [int(v) for v in out] == [0x6B200159, 0x99BA4EFE]
    out = jax.jit(batch_sim.threefry2x32)(
        np.uint32(0x13198A2E), np.uint32(0x03707344), np.uint32(0x243F6A88), np.uint32(0x85A308D3)
    )
    assert [int(v) for v in out] == [0xC4923A9C, 0x483DF7A0]


@pytest.mark.parametrize("dtype", [jnp.float64, pytest.param(jnp.float32, marks=pytest.mark.slow)])
def test_prefix_sum_bitwise_equal_to_cumsum(dtype):
    # Both sides of each power of two the scan's blocks split at, and a run length.
    for n in (1, 15, 16, 17, 255, 257, 599, 4097):
        x = jax.random.normal(jax.random.PRNGKey(n), (n, 3, 5), dtype)
        x = x * 10.0 ** jax.random.uniform(jax.random.PRNGKey(-n), (n, 3, 5), dtype, -3, 3)
        ref = jax.jit(lambda v: jnp.cumsum(v, axis=0))(x)
        got = jax.jit(batch_sim.prefix_sum)(x)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref), err_msg=str(n))
    # A tuple of arrays is one scan.
    a, b = jax.jit(batch_sim.prefix_sum)((x, 2 * x))
    np.testing.assert_array_equal(np.asarray(b), np.asarray(jnp.cumsum(2 * x, axis=0)))


def test_long_turns_take_the_direct_velocity_path():
    # Ramps longer than RAMP_TABLE samples (0.5 deg/s through 100 deg) are evaluated per
    # sample; the table path covers the rest. Both must give the reference's bits.
    long_turn = scenario.make_scenario(
        maneuver_onset=20, next_course_deg=355.0, turn_rate_deg_s=0.5, course_deg=255.0
    )
    short = scenario.scenario2()
    for scen in (long_turn, short):
        scens = jax.tree_util.tree_map(lambda leaf: jnp.broadcast_to(leaf, (3,) + leaf.shape), scen)
        keys = montecarlo.trajectory_keys(jax.random.PRNGKey(0), 0, 3)
        ref = _reference(keys, scens, 400)
        np.testing.assert_array_equal(
            np.moveaxis(np.asarray(_fast(keys, scens, 400, False)[0].target_velocity), -1, 0),
            np.asarray(ref[0].target_velocity),
        )


def test_mixed_batch_of_legs_and_straight_observers_bitwise():
    # Half the batch follows legs, half keeps the single-turn observer: the select inside the
    # legs branch keeps the straight half's bits (both halves checked against vmap(simulate)).
    _, legs = _draw(families.get_family("two_leg", T), 32, seed=3)
    keys, straight = _draw(families.get_family("paper", T), 32, seed=4)
    mixed = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[:16], b[16:]]), legs, straight)
    assert np.asarray(scenario.observer_legs(mixed)).tolist() == [True] * 16 + [False] * 16
    ref = _reference(keys, mixed, T)
    assert _mismatches(ref, _fast(keys, mixed, T, False)) == {}

"""Batch-last simulator: :func:`jaxtma.scenario.simulate` for a batch, bit for bit, cheaply.

:func:`simulate_batch` returns exactly (every bit) what ``jax.vmap(scenario.simulate)`` returns
for the same keys and scenarios, but with the batch axis last (leaves ``(T, B)`` and
``(T, k, B)``), the layout the fast filter kernel (:mod:`jaxtma.filters.fast_ukf`) scans over.
It is the simulator of the Monte Carlo engine's fast path; ``scenario.simulate`` stays the
readable reference and ``tests/test_batch_sim.py`` checks the two against each other bitwise
(float64 and float32, the shipped families, random acceleration, uneven ``dt``, several run
lengths). Bitwise equality is what keeps every published figure (the paper tables, the tuning
study's held-out evaluations) unchanged by this faster path.

Where the time went in ``vmap(simulate)`` and what this module does instead (each rewrite
computes the same floating-point operations on the same operands, so the bits agree):

* **Normal draws.** ``jax.random.normal`` lowers Threefry-2x32 on the CPU as a rolled loop (a
  while loop over 5 groups of 4 rounds on the whole array). :func:`normal_batch_last` runs
  the same 20 rounds unrolled (integer arithmetic: exact) on jax's counters, then the same
  uniform and ``erf_inv`` transforms: one fused elementwise kernel, about 3x faster.
* **No acceleration draw when there is none.** With ``random_acceleration=False`` (static) the
  acceleration normals are not drawn. Their key is split from the trajectory's key apart from
  the measurement-noise key, so the noise is unchanged; and with ``sigma_accel = 0`` the draw
  only ever added signed zeros: velocity ``v + 0`` (which this module reproduces: ``-0``
  becomes ``+0``) and position steps ``v dt + (+-0)``, whose cumulative sums start from
  ``+0`` and so never depend on the sign of a zero term.
* **Cumulative sums.** XLA:CPU rewrites ``jnp.cumsum`` over ``n > 16`` samples into a
  two-level scan (within blocks of 16, then the block totals, recursively; :func:`prefix_sum`
  spells it out) executed as reduce-windows over a transposed copy. This module runs the same
  additions in the same order as one ``lax.scan`` over time on ``(3, B)`` vectors (on the CPU;
  other platforms keep ``jnp.cumsum``, so there the simulator agrees with the reference to
  rounding).
* **Observer legs.** Evaluated (by :func:`jaxtma.scenario.legs_velocity`, the reference's
  function) only when some trajectory of the batch follows legs (``lax.cond``); otherwise
  the observer's profile is the single-turn one below, untouched.
* **Velocity profiles.** The velocity at sample ``k`` is a function of the elapsed samples
  since the onset, ``m = max(k - onset, 0)``, which is constant (``m = 0``) before the onset
  and constant again once every ramp has reached its final value. If no trajectory of the
  batch changes velocity during the run (a straight observer), the velocity (its sines and
  cosines) is evaluated once; when every trajectory settles within :data:`RAMP_TABLE`
  samples, for ``m = 0 .. RAMP_TABLE + 1`` only and spread over the run; otherwise (a long
  turn, as in the ``broad`` family) at every sample (``lax.switch``).
* XLA:CPU contracts a multiply feeding an add into a fused multiply-add when both are in one
  kernel, so the same expression can round differently in a different program. Where the
  reference's rounding depends on it (the range ``sqrt(h^2 + z^2)``, the cumulative sums' inputs)
  the operand is passed through ``where(isnan(a), a, a * b)``, which is the same value but not a
  multiply, so it is rounded before the add exactly as the reference rounds it.

The static ``random_acceleration`` flag is the caller's promise that ``sigma_accel`` is zero;
the engine derives it from the family (:func:`jaxtma.families.random_acceleration`) and checks
the promise on every block.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxtma import geometry
from jaxtma import scenario as scenario_lib
from jaxtma.scenario import Measurements, Scenario, Truth

__all__ = ["RAMP_TABLE", "simulate_batch", "normal_batch_last", "threefry2x32", "prefix_sum"]

#: Samples after an onset for which the velocity is tabulated (longer ramps: every sample).
RAMP_TABLE = 64
#: Block length of XLA:CPU's cumulative-sum rewrite.
_SCAN_BLOCK = 16
_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


# --------------------------------------------------------------------------------------------
# Random numbers


def _rotate_left(x, d: int):
    return lax.shift_left(x, np.uint32(d)) | lax.shift_right_logical(x, np.uint32(32 - d))


def threefry2x32(k1, k2, x1, x2):
    """Threefry-2x32 with 20 rounds, unrolled: the hash of ``jax.random``'s default PRNG.

    All four words are uint32 arrays that broadcast together.

    Args:
        k1: first uint32 key word.
        k2: second uint32 key word.
        x1: first uint32 counter word.
        x2: second uint32 counter word.

    Returns:
        The two uint32 output words.
    """
    ks = (k1, k2, k1 ^ k2 ^ np.uint32(0x1BD11BDA))
    x = [x1 + ks[0], x2 + ks[1]]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x[0] = x[0] + x[1]
            x[1] = x[0] ^ _rotate_left(x[1], r)
        x[0] = x[0] + ks[(i + 1) % 3]
        x[1] = x[1] + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x[0], x[1]


def normal_batch_last(keys, shape: tuple, dtype):
    """``jax.random.normal(keys[b], shape, dtype)`` for every key, with the batch axis last.

    Bitwise equal to ``jax.vmap(lambda k: jax.random.normal(k, shape, dtype))(keys)`` moved to
    ``shape + (B,)`` under jax's default ``threefry2x32`` PRNG with partitionable counters
    (``jax_threefry_partitionable``, the default); otherwise it calls ``jax.random.normal``.

    Args:
        keys: ``(B, 2)`` uint32 raw keys (``jax.random.PRNGKey``).
        shape: static shape of one draw.
        dtype: float32 or float64.

    Returns:
        ``shape + (B,)`` standard normals.
    """
    dtype = jnp.dtype(dtype)
    keys = jnp.asarray(keys)
    if (
        keys.dtype != jnp.uint32
        or keys.shape[-1:] != (2,)
        # (the ignores: jax's Config stub declares neither option)
        or not jax.config.jax_threefry_partitionable  # type: ignore[attr-defined]
        or jax.config.jax_default_prng_impl != "threefry2x32"  # type: ignore[attr-defined]
        or dtype not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64))
    ):
        draws = jax.vmap(lambda k: jax.random.normal(k, shape, dtype))(keys)
        return jnp.moveaxis(draws, 0, -1)
    count = np.arange(math.prod(shape), dtype=np.uint64).reshape(shape)
    hi = jnp.asarray((count >> np.uint64(32)).astype(np.uint32))[..., None]
    lo = jnp.asarray(count.astype(np.uint32))[..., None]
    b1, b2 = threefry2x32(keys[:, 0], keys[:, 1], hi, lo)
    finfo = jnp.finfo(dtype)
    udtype: type[np.unsignedinteger]
    if finfo.bits == 64:
        bits = lax.shift_left(b1.astype(jnp.uint64), np.uint64(32)) | b2.astype(jnp.uint64)
        udtype = np.uint64
    else:
        bits = b1 ^ b2
        udtype = np.uint32
    # As jax.random.uniform(key, shape, dtype, nextafter(-1, 0), 1), then sqrt(2) erfinv(u).
    mantissa = lax.shift_right_logical(bits, np.array(finfo.bits - finfo.nmant, udtype))
    one_bits = np.array(1.0, dtype).view(udtype)
    floats = lax.bitcast_convert_type(mantissa | one_bits, dtype) - np.array(1.0, dtype)
    low = np.nextafter(np.array(-1.0, dtype), np.array(0.0, dtype), dtype=dtype)
    high = np.array(1.0, dtype)
    u = lax.max(low, floats * (high - low) + low)
    return lax.mul(np.array(np.sqrt(2), dtype), lax.erf_inv(u))


# --------------------------------------------------------------------------------------------
# Cumulative sums


def _levels(n: int) -> list[int]:
    """Lengths of the levels of XLA:CPU's cumulative-sum rewrite for ``n`` elements."""
    sizes = [n]
    while sizes[-1] > _SCAN_BLOCK:
        sizes.append(-(-sizes[-1] // _SCAN_BLOCK))
    return sizes


def _sequential(values):
    """Inclusive running sums of a list of arrays, from ``+0`` (XLA's reduce-window order)."""
    total = jnp.zeros_like(values[0])
    out = []
    for v in values:
        total = total + v
        out.append(total)
    return out


def _feed(state, value, index, depth: int):
    """Feed element ``index`` of a level into a streaming cumulative sum of ``depth`` levels.

    ``state`` holds, per level, the running sum within the current block and the total of
    the blocks before it. Returns the new state and the element's inclusive sum.
    """
    running, before = state
    if depth == 1:
        total = running[0] + value
        return ((total,), before), total
    j = index % _SCAN_BLOCK
    run0 = jnp.where(j == 0, jnp.zeros_like(value), running[0]) + value
    inclusive = run0 + before[0]
    closes = j == _SCAN_BLOCK - 1
    # When this block closes, its total is the next element of the level above, and that
    # element's inclusive sum is the total before this level's next block.
    (up_running, up_before), up_inclusive = _feed(
        (running[1:], before[1:]), run0, index // _SCAN_BLOCK, depth - 1
    )
    running = (run0,) + tuple(
        jnp.where(closes, a, b) for a, b in zip(up_running, running[1:], strict=True)
    )
    before = (jnp.where(closes, up_inclusive, before[0]),) + tuple(
        jnp.where(closes, a, b) for a, b in zip(up_before, before[1:], strict=True)
    )
    return (running, before), inclusive


def prefix_sum(x):
    """Inclusive cumulative sum along axis 0, bitwise equal to ``jnp.cumsum(x, axis=0)``.

    XLA:CPU computes ``cumsum`` over ``n > 16`` elements as: pad to whole blocks of 16, sum
    sequentially within each block (from ``+0``), take the cumulative sum of the block totals
    by the same rule (recursively), and add the total of the blocks before to each element;
    ``n <= 16`` is one sequential sum. This performs those additions, in that order, as one
    ``lax.scan`` over the elements that carries the running sums of every level, on vectors
    of the trailing shape: no transposed copies.

    On other platforms (whose ``cumsum`` is another algorithm) it is ``jnp.cumsum`` itself.

    Args:
        x: ``(n, ...)`` array, or a tuple of such arrays with the same ``n`` (one scan).
    """
    xs = x if isinstance(x, tuple) else (x,)
    out = lax.platform_dependent(
        xs, cpu=_prefix_sum_cpu, default=lambda v: tuple(jnp.cumsum(a, axis=0) for a in v)
    )
    return out if isinstance(x, tuple) else out[0]


def _prefix_sum_cpu(xs):
    n = xs[0].shape[0]
    depth = len(_levels(n))

    def body(states, inputs):
        i, values = inputs
        out = [_feed(s, v, i, depth) for s, v in zip(states, values, strict=True)]
        return tuple(o[0] for o in out), tuple(o[1] for o in out)

    states0 = tuple(((jnp.zeros_like(v[0]),) * depth,) * 2 for v in xs)
    idx = jnp.arange(n, dtype=jnp.int32)
    _, out = lax.scan(body, states0, (idx, xs))
    return tuple(out)


def _rounded_product(a, b):
    """``a * b``, rounded before any following addition (no fused multiply-add; see module)."""
    return jnp.where(jnp.isnan(a), a, a * b)


# --------------------------------------------------------------------------------------------
# Velocity profiles


def _profile(speed, course, pitch, onset, next_speed, speed_rate, next_course, turn_rate,
             next_pitch, pitch_rate, samples, dt):  # fmt: skip
    """``scenario._velocity_profile`` on ``(S, B)`` sample numbers: 3 ``(S, B)`` arrays."""
    ramp = scenario_lib.ramp
    c = ramp(course, next_course, turn_rate, onset, samples, dt, angular=True)
    s = ramp(speed, next_speed, speed_rate, onset, samples, dt, angular=False)
    p = ramp(pitch, next_pitch, pitch_rate, onset, samples, dt, angular=False)
    v = geometry.velocity_from_course(s, c, p)
    return v[..., 0], v[..., 1], v[..., 2]


def _settled(start, end, rate, dt, angular):
    """Whether the ramp (:func:`jaxtma.scenario.ramp`) is final from ``RAMP_TABLE + 1`` on."""
    delta = geometry.wrap_angle(end - start) if angular else end - start
    elapsed = jnp.asarray(RAMP_TABLE + 1, jnp.int32).astype(dt.dtype) * dt
    # min(rate * elapsed, |delta|) is |delta| from here on (rate * elapsed only grows), or
    # always 0 for a zero rate.
    return (rate * elapsed >= jnp.abs(delta)) | (rate == 0)


def _constant(start, end, rate, onset, num_samples, angular):
    """Whether the ramp never moves during the run (no rate, no change, or a late onset)."""
    delta = geometry.wrap_angle(end - start) if angular else end - start
    return (rate == 0) | (delta == 0) | (onset >= num_samples)


#: The ten leading arguments of :func:`_profile` (``(B,)`` arrays; ``onset`` the fourth).
_ProfileArgs = tuple[
    jax.Array, jax.Array, jax.Array, jax.Array, jax.Array,
    jax.Array, jax.Array, jax.Array, jax.Array, jax.Array,
]  # fmt: skip
#: ``((start, end, rate), angular)`` of each ramp of a profile.
_Ramps = tuple[tuple[tuple[jax.Array, jax.Array, jax.Array], bool], ...]


def _velocity(args: _ProfileArgs, ramps: _Ramps, dt, num_samples: int):
    """Velocity ``(T, 3, B)`` of a profile.

    Constant when no ramp moves within the run, tabulated when every ramp settles within
    ``RAMP_TABLE`` samples, else evaluated at every sample (the same values in every case).
    """
    onset = args[3]
    samples = jnp.arange(1, num_samples + 1, dtype=jnp.int32)[:, None]
    shape = (num_samples, 3) + onset.shape

    def direct():
        return jnp.stack(_profile(*args, samples, dt), axis=1)

    def table(rows: int):
        # The profile at m = 0 .. rows - 1 samples after the onset (m = 0: before it).
        m = jnp.arange(rows, dtype=jnp.int32)[:, None]
        return jnp.stack(_profile(*args, onset + m, dt), axis=1)  # (rows, 3, B)

    def constant():
        return jnp.broadcast_to(table(1)[0], shape)

    def tabulated():
        elapsed = jnp.clip(samples - onset, 0, RAMP_TABLE + 1)  # (T, B): the table row
        rows = jnp.broadcast_to(elapsed[:, None, :], shape)
        return jnp.take_along_axis(table(RAMP_TABLE + 2), rows, axis=0)

    is_constant = jnp.all(
        jnp.stack([_constant(*r, onset, num_samples, angular) for r, angular in ramps])
    )
    settled = jnp.all(jnp.stack([_settled(*r, dt, angular) for r, angular in ramps]))
    branch = jnp.where(is_constant, 0, jnp.where(settled, 1, 2))
    return lax.switch(branch, [constant, tabulated, direct])


# --------------------------------------------------------------------------------------------
# The simulator


def simulate_batch(keys, scenarios: Scenario, num_samples: int, *, random_acceleration=True):
    """Simulate a batch of engagements; ``vmap(scenario.simulate)`` with the batch axis last.

    Args:
        keys: ``(B, 2)`` trajectory keys.
        scenarios: :class:`jaxtma.scenario.Scenario` with leaves ``(B, ...)``.
        num_samples: run length ``T`` (static).
        random_acceleration: static; ``False`` promises ``sigma_accel == 0`` for every
            trajectory and skips the acceleration draw (the results are the same).

    Returns:
        ``(Truth, Measurements)`` whose leaves are ``(T, B)`` (times) and ``(T, k, B)``
        (vectors): ``leaf[..., b]`` equals ``vmap(simulate)(keys, scenarios, T)`` at ``b``.
    """
    T = int(num_samples)
    sc = scenarios
    dtype = sc.dt.dtype
    dt = sc.dt  # (B,)
    B = dt.shape[0]
    samples = jnp.arange(1, T + 1, dtype=jnp.int32)[:, None]
    time = (samples - 1).astype(dtype) * dt  # (T, B)
    zero_b = jnp.zeros_like(dt)

    observer_args = (
        sc.observer_speed, sc.observer_course, sc.observer_pitch, sc.observer_turn_onset,
        sc.observer_speed, zero_b, sc.observer_next_course, sc.observer_turn_rate,
        sc.observer_pitch, zero_b,
    )  # fmt: skip
    observer_ramps = (((sc.observer_course, sc.observer_next_course, sc.observer_turn_rate), True),)
    observer_velocity = _velocity(observer_args, observer_ramps, dt, T)  # (T, 3, B)
    legs_on = scenario_lib.observer_legs(sc)  # (B,)

    def follow_legs(straight):
        legs = [
            [leaf[:, j] for j in range(scenario_lib.MAX_LEGS)]
            for leaf in (
                sc.observer_leg_onset, sc.observer_leg_course, sc.observer_leg_speed,
                sc.observer_leg_depth_rate, sc.observer_leg_turn_rate,
            )
        ]  # fmt: skip
        leg_velocity = jnp.stack(
            scenario_lib.legs_velocity(legs[0], legs[1], legs[2], legs[3], legs[4], samples, dt),
            axis=1,
        )
        return jnp.where(legs_on, leg_velocity, straight)

    # Families without legs (every built-in one) skip the leg profile altogether.
    observer_velocity = lax.cond(
        jnp.any(legs_on), follow_legs, lambda straight: straight, observer_velocity
    )
    target_args = (
        sc.target_speed, sc.target_course, sc.target_pitch, sc.maneuver_onset, sc.next_speed,
        sc.speed_rate, sc.next_course, sc.turn_rate, sc.next_pitch, sc.pitch_rate,
    )  # fmt: skip
    target_ramps = (
        ((sc.target_course, sc.next_course, sc.turn_rate), True),
        ((sc.target_speed, sc.next_speed, sc.speed_rate), False),
        ((sc.target_pitch, sc.next_pitch, sc.pitch_rate), False),
    )
    velocity = _velocity(target_args, target_ramps, dt, T)

    split = jax.vmap(jax.random.split)(keys)
    key_accel, key_noise = split[:, 0], split[:, 1]
    zero = jnp.zeros((1, 3, B), dtype)
    observer_increments = _rounded_product(observer_velocity[:-1], dt)
    if random_acceleration:
        accel = sc.sigma_accel * normal_batch_last(key_accel, (T - 1, 3), dtype)
        velocity = velocity + jnp.concatenate([zero, prefix_sum(_rounded_product(accel, dt))])
        increments = _rounded_product(velocity[:-1], dt) + 0.5 * dt**2 * accel
    else:
        velocity = jnp.where(velocity == 0, jnp.zeros((), dtype), velocity)  # v + 0
        increments = _rounded_product(velocity[:-1], dt)
    observer_steps, target_steps = prefix_sum((observer_increments, increments))
    observer0 = sc.observer_position.T  # (3, B)
    observer_position = observer0 + jnp.concatenate([zero, observer_steps])
    start = geometry.polar_to_cartesian(sc.target_range, sc.target_bearing, sc.target_elevation)
    target_position = (observer0 + start.T) + jnp.concatenate([zero, target_steps])

    relative = target_position - observer_position
    x, y, z = relative[:, 0], relative[:, 1], relative[:, 2]
    horizontal = jnp.hypot(x, y)
    range_ = jnp.sqrt(horizontal**2 + _rounded_product(z, z))
    polar = jnp.stack([range_, jnp.arctan2(x, y), jnp.arctan2(horizontal, z)], axis=1)
    sigmas = jnp.stack([sc.sigma_range, sc.sigma_bearing, sc.sigma_elevation])  # (3, B)
    measured = polar + sigmas * normal_batch_last(key_noise, (T, 3), dtype)
    measured = measured.at[:, 1].set(geometry.wrap_angle(measured[:, 1]))

    truth = Truth(
        time=time,
        target_position=target_position,
        target_velocity=velocity,
        observer_position=observer_position,
        observer_velocity=observer_velocity,
        state=jnp.concatenate([velocity, relative], axis=1),
        polar=polar,
    )
    return truth, Measurements(time=time, z=measured, observer_position=observer_position)

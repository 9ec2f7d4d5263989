"""The ``broad`` robustness family: minimum range by vectorised resample-and-select.

Each key is an *overhead pass* with probability ``overhead_fraction`` (0.1), else *general*
(distributions in :mod:`jaxtma.families`' docstring). Its draws stay Python (not a family
file): a drawn motion is checked against ``candidates`` initial positions with
:func:`jaxtma.scenario.closest_ranges` (the noiseless motion of the simulator) and the first
candidate that keeps the true range above ``MIN_RANGE_M + RANGE_MARGIN_M`` is kept.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxtma import geometry
from jaxtma import scenario as scenario_lib
from jaxtma.scenario import MIN_RANGE_M, NO_MANEUVER, Scenario, closest_ranges

__all__ = ["Broad", "MAX_RELATIVE_SPEED", "RANGE_MARGIN_M"]

#: Bound on the relative speed in :class:`Broad` (15 m/s target + 10 m/s observer).
MAX_RELATIVE_SPEED = 25.0
#: Margin above :data:`MIN_RANGE_M` that a resampled candidate must clear (rounding).
RANGE_MARGIN_M = 1.0

_DEG = math.pi / 180.0


def _dtype(dtype):
    return jnp.dtype(dtype) if dtype is not None else jnp.dtype(jnp.result_type(float))


def _check_samples(num_samples):
    if not (isinstance(num_samples, int) and 3 <= num_samples <= 10_000_000):
        raise ValueError(f"num_samples = {num_samples!r} is out of range: allowed integer >= 3")


class _Draws:
    """Uniforms for one sampler from a single ``jax.random.uniform`` call, used in order.

    One threefry call per sampler instead of one per field keeps compilation fast; each field
    takes the next uniform (a trace-time counter), so the order of use fixes the mapping.
    """

    def __init__(self, key, n, dtype):
        self.values = jax.random.uniform(key, (n,), dtype)
        self.n, self.i, self.dtype = n, 0, dtype

    def _next(self):
        if self.i >= self.n:
            raise RuntimeError("_Draws exhausted: raise n")  # a programming error
        self.i += 1
        return self.values[self.i - 1]

    def u(self, low, high):
        return low + (high - low) * self._next()

    def logu(self, low, high):
        return jnp.exp(self.u(math.log(low), math.log(high)))

    def randint(self, low, high):
        """Integer uniform on ``{low, ..., high}`` (inclusive), int32."""
        v = jnp.floor(low + (high - low + 1) * self._next()).astype(jnp.int32)
        return jnp.clip(v, int(low), int(high))

    def bernoulli(self, p):
        return self._next() < p

    def sign(self):
        return jnp.where(self._next() < 0.5, 1.0, -1.0).astype(self.dtype)


def _scenario(dtype, **fields) -> Scenario:
    """A Scenario from traced fields; unspecified fields take straight, paper-like values."""
    f = {k: jnp.asarray(v) for k, v in fields.items()}
    zero = jnp.zeros((), dtype)
    defaults = dict(
        observer_position=jnp.zeros((3,), dtype),
        observer_speed=jnp.asarray(5.0, dtype),
        observer_course=jnp.asarray(90.0 * _DEG, dtype),
        observer_pitch=jnp.asarray(90.0 * _DEG, dtype),
        observer_turn_onset=jnp.asarray(NO_MANEUVER, jnp.int32),
        observer_turn_rate=zero,
        target_pitch=jnp.asarray(90.0 * _DEG, dtype),
        maneuver_onset=jnp.asarray(NO_MANEUVER, jnp.int32),
        turn_rate=zero,
        speed_rate=zero,
        pitch_rate=zero,
        sigma_range=jnp.asarray(10.0, dtype),
        sigma_bearing=jnp.asarray(0.33 * _DEG, dtype),
        sigma_elevation=jnp.asarray(0.33 * _DEG, dtype),
        dt=jnp.asarray(1.0, dtype),
        sigma_accel=zero,
    )
    defaults.update(scenario_lib.leg_fields(None, dtype))  # the single-turn observer
    for k, v in defaults.items():
        f.setdefault(k, v)
    f.setdefault("observer_next_course", f["observer_course"])
    f.setdefault("next_course", f["target_course"])
    f.setdefault("next_speed", f["target_speed"])
    f.setdefault("next_pitch", f["target_pitch"])
    out = {}
    for name in Scenario._fields:
        v = f[name]
        out[name] = v if jnp.issubdtype(v.dtype, jnp.integer) else v.astype(dtype)
    return Scenario(**out)


def _broad_general(key, T, dtype) -> Scenario:
    dt = dtype
    d = _Draws(key, 32, dt)
    course = d.u(-math.pi, math.pi)
    speed = d.u(0.5, 15.0)
    pitch = d.u(70.0 * _DEG, 110.0 * _DEG)
    turning = d.bernoulli(0.5)
    speed_change = turning & d.bernoulli(0.3)
    pitch_change = turning & d.bernoulli(0.2)
    onset = d.randint(max(3, int(0.15 * T)), max(3, int(0.75 * T)))
    next_course = course + d.sign() * d.u(10.0 * _DEG, 179.0 * _DEG)
    obs_course = d.u(-math.pi, math.pi)
    obs_turn = d.bernoulli(0.3)
    obs_next = obs_course + d.sign() * d.u(20.0 * _DEG, 179.0 * _DEG)
    zero = jnp.zeros((), dt)
    return _scenario(
        dt,
        observer_position=_observer_position(d),
        observer_speed=d.u(0.0, 10.0),
        observer_course=obs_course,
        observer_turn_onset=jnp.where(
            obs_turn, d.randint(max(1, int(0.1 * T)), max(1, int(0.8 * T))), NO_MANEUVER
        ).astype(jnp.int32),
        observer_next_course=geometry.wrap_angle(jnp.where(obs_turn, obs_next, obs_course)),
        observer_turn_rate=jnp.where(obs_turn, d.u(0.5 * _DEG, 3.0 * _DEG), zero),
        target_range=d.logu(100.0, 50000.0),
        target_bearing=d.u(-math.pi, math.pi),
        target_elevation=d.u(5.0 * _DEG, 175.0 * _DEG),
        target_course=course,
        target_speed=speed,
        target_pitch=pitch,
        maneuver_onset=jnp.where(turning, onset, NO_MANEUVER).astype(jnp.int32),
        next_course=geometry.wrap_angle(jnp.where(turning, next_course, course)),
        turn_rate=jnp.where(turning, d.u(0.5 * _DEG, 6.0 * _DEG), zero),
        next_speed=jnp.where(speed_change, d.u(0.5, 15.0), speed),
        speed_rate=jnp.where(speed_change, d.u(0.05, 0.5), zero),
        next_pitch=jnp.where(pitch_change, d.u(70.0 * _DEG, 110.0 * _DEG), pitch),
        pitch_rate=jnp.where(pitch_change, d.u(0.2 * _DEG, 2.0 * _DEG), zero),
        **_broad_noise(d),
    )


def _observer_position(d):
    return jnp.stack([d.u(-5000.0, 5000.0), d.u(-5000.0, 5000.0), d.u(0.0, 500.0)])


def _broad_noise(d):
    return dict(
        sigma_range=d.logu(3.0, 30.0),
        sigma_bearing=d.logu(0.1 * _DEG, 1.0 * _DEG),
        sigma_elevation=d.logu(0.1 * _DEG, 1.0 * _DEG),
    )


def _broad_overhead(key, T, dtype) -> Scenario:
    dt = dtype
    d = _Draws(key, 16, dt)
    speed = d.u(3.0, 15.0)
    obs_speed = d.u(0.0, 0.6) * speed
    obs_course = d.u(-math.pi, math.pi)
    phi = d.u(-math.pi, math.pi)  # direction of the horizontal relative motion
    w = jnp.stack([jnp.sin(phi), jnp.cos(phi)])
    w_perp = jnp.stack([jnp.cos(phi), -jnp.sin(phi)])
    v_obs = obs_speed * jnp.stack([jnp.sin(obs_course), jnp.cos(obs_course)])
    # Target velocity v_obs + lam w with |v| = speed: lam > 0 since speed > |v_obs|.
    vw = jnp.dot(v_obs, w)
    lam = -vw + jnp.sqrt(vw**2 - obs_speed**2 + speed**2)
    v_t = v_obs + lam * w
    t_pass = jnp.maximum(d.u(0.2, 0.8) * T, 100.0 / lam)
    along = lam * t_pass
    depth_high = jnp.minimum(2000.0, along / math.tan(5.0 * _DEG))
    depth = jnp.exp(d.u(0.0, 1.0) * (jnp.log(depth_high) - math.log(60.0)) + math.log(60.0))
    depth = jnp.where(depth_high > 60.0, depth, 60.0)
    rz = d.sign() * depth
    miss = d.u(-0.03, 0.03) * depth
    r_h = miss * w_perp - along * w
    horizontal = jnp.hypot(r_h[0], r_h[1])
    return _scenario(
        dt,
        observer_position=_observer_position(d),
        observer_speed=obs_speed,
        observer_course=obs_course,
        target_range=jnp.hypot(horizontal, rz),
        target_bearing=jnp.arctan2(r_h[0], r_h[1]),
        target_elevation=jnp.arctan2(horizontal, rz),
        target_course=jnp.arctan2(v_t[0], v_t[1]),
        target_speed=speed,
        **_broad_noise(d),
    )


class Broad(NamedTuple):
    """Broad robustness family (module docstring), minimum range by resample-and-select.

    Attributes:
        num_samples: run length the minimum-range guarantee covers (and onsets scale with).
        candidates: initial positions drawn per key for the one drawn motion.
        overhead_fraction: probability of an overhead pass.
        dtype: floating dtype of the scenario leaves.
    """

    num_samples: int = 600
    candidates: int = 4
    overhead_fraction: float = 0.1
    dtype: Any = None

    @property
    def random_acceleration(self) -> bool:
        """``False``: every scenario has ``sigma_accel == 0``."""
        return False

    @property
    def max_samples(self):
        """``num_samples``: the longest run the minimum-range guarantee covers."""
        return self.num_samples

    def validate(self) -> Broad:
        """This family, its fields checked.

        Returns:
            ``self``.

        Raises:
            ValueError: for ``num_samples`` not an integer in [3, 10_000_000], ``candidates``
                not an integer in [1, 64], or ``overhead_fraction`` outside [0, 1].
        """
        _check_samples(self.num_samples)
        if not (isinstance(self.candidates, int) and 1 <= self.candidates <= 64):
            raise ValueError(f"candidates = {self.candidates!r}: allowed integer [1, 64]")
        if not (0.0 <= float(self.overhead_fraction) <= 1.0):
            raise ValueError(f"overhead_fraction = {self.overhead_fraction!r}: allowed [0, 1]")
        return self

    def __call__(self, key) -> Scenario:
        """One scenario drawn from ``key``.

        Its true range stays at least ``MIN_RANGE_M`` for ``num_samples`` samples
        (resample-and-select, module docstring).

        Args:
            key: PRNG key.

        Returns:
            A :class:`~jaxtma.scenario.Scenario` of the family's dtype.
        """
        dt = _dtype(self.dtype)
        T = self.num_samples
        k_mode, k_gen, k_over, k_pos = jax.random.split(key, 4)
        is_over = jax.random.uniform(k_mode, (), dt) < self.overhead_fraction
        general = _broad_general(k_gen, T, dt)
        over = _broad_overhead(k_over, T, dt)
        scen = jax.tree_util.tree_map(lambda a, b: jnp.where(is_over, a, b), over, general)
        K = self.candidates
        u = jax.random.uniform(k_pos, (3, K), dt)
        ranges = jnp.exp(math.log(100.0) + (math.log(50000.0) - math.log(100.0)) * u[0])
        bearings = -math.pi + 2.0 * math.pi * u[1]
        elevations = (5.0 + 170.0 * u[2]) * _DEG
        # An overhead pass is valid by construction: every slot holds its own position.
        ranges = jnp.where(is_over, scen.target_range, ranges)
        bearings = jnp.where(is_over, scen.target_bearing, bearings)
        elevations = jnp.where(is_over, scen.target_elevation, elevations)
        r0 = geometry.polar_to_cartesian(ranges, bearings, elevations)
        closest, far = closest_ranges(scen, r0, T)
        ok = closest >= MIN_RANGE_M + RANGE_MARGIN_M
        index = jnp.argmax(ok)  # first valid candidate (0 if none)
        # No valid candidate: push the first one out beyond the largest displacement.
        safe = (MIN_RANGE_M + RANGE_MARGIN_M + far).astype(dt)
        range_ = jnp.where(jnp.any(ok), ranges[index], jnp.maximum(ranges[0], safe))
        return scen._replace(
            target_range=range_,
            target_bearing=bearings[index],
            target_elevation=elevations[index],
        )

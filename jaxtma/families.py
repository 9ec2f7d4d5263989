"""Seeded scenario families: distributions over engagements for the Monte Carlo engine.

A family is a hashable callable ``family(key) -> Scenario`` with scalar leaves: pure, jit- and
vmap-friendly (the engine calls ``jax.vmap(family)(keys)``), configured by a small NamedTuple
(run length, manoeuvre fraction, dtype). Floating leaves have ``dtype`` (default: the default
float, float64 when x64 is enabled); onsets are int32. The module-level instances
(:data:`scenario1`, :data:`scenario2`, :data:`paper`, :data:`broad`) use the defaults; build
others with the classes (``Paper(maneuver_fraction=0.2, dtype=jnp.float32)``) or
:func:`mixed`.

Minimum range. Every family keeps the true (noiseless; the families never set
``sigma_accel``) range above :data:`jaxtma.scenario.MIN_RANGE_M` = 50 m at every sample of a run
of up to ``max_samples`` samples (``None``: any length):

* :data:`scenario1`, :data:`scenario2`, :class:`Paper`, :func:`mixed`: **by construction**.
  Target and observer both move horizontally (pitch 90 deg), so the vertical separation never
  changes; it is ``R cos E >= 2000 m * cos 60 deg = 1000 m`` (2121 m for the presets).
* :class:`Broad`: **by vectorised resample-and-select**. Each key draws one motion (target
  and observer velocities, manoeuvres) and ``candidates`` (default 4) initial target
  positions; one ``lax.scan`` over the ``num_samples`` samples steps the exact noiseless
  relative motion (the same discrete motion as :func:`jaxtma.scenario.simulate`, no random
  numbers, no trigonometric call per sample: :func:`closest_ranges`) for all candidates at
  once, and the first candidate whose smallest range is at least ``MIN_RANGE_M + 1 m`` (the
  metre absorbs rounding) is kept. About 0.4 % of candidates fail (measured on 20,000), so
  all 4 fail practically never; if they do, the first candidate's initial range is raised to
  ``MIN_RANGE_M + 1 m +`` the largest relative displacement over the run, which the triangle
  inequality keeps valid. Overhead passes are valid by construction (constant vertical
  separation >= 60 m) and go through the same check. The guarantee covers runs of up to
  ``num_samples`` samples (``max_samples``); the engine refuses longer runs. The check costs
  about 40 us per key on this CPU (float64, 600 samples), against about 1 ms to simulate and
  filter.

Distributions (U uniform, logU log-uniform, ``T`` = ``num_samples``, ``dt`` = 1 s; angles in
degrees here, radians in the Scenario):

:class:`Paper` (around Tables 2 and 4):
    range U(2000, 4000) m; bearing U(15, 75); elevation U(30, 60); course U(225, 285);
    speed U(8, 12) m/s; pitch 90. With probability ``maneuver_fraction`` (default 0.5) a turn:
    onset an integer U{floor(5T/12), ..., floor(7T/12)} (250..350 at T = 600), rate
    U(2, 4) deg/s, next course = course +- U(20, 50) (sign even odds; scenario 2: +35 at 3 deg/s
    from sample 300). Observer at the origin, 5 m/s, course 90, horizontal, straight. Noise
    10 m, 0.33, 0.33 (the paper's). Straight runs have no onset (``NO_MANEUVER``).

:class:`Broad` (robustness): each key is an *overhead pass* with probability 0.1, else
*general*.

* General: range logU(100, 50000) m; bearing U(-180, 180) (all round, across north);
  elevation U(5, 175); target speed U(0.5, 15) m/s, course U(-180, 180), pitch U(70, 110).
  With probability 0.5 a target manoeuvre: onset U{max(3, floor(0.15 T)), ..., floor(0.75 T)},
  a turn at U(0.5, 6) deg/s to course +- U(10, 179); with probability 0.3 also a speed change
  to U(0.5, 15) m/s at U(0.05, 0.5) m/s^2; with probability 0.2 a pitch change to U(70, 110)
  at U(0.2, 2) deg/s. Observer: speed U(0, 10) m/s, course U(-180, 180), horizontal; with
  probability 0.3 a turn at onset U{floor(0.1 T), ..., floor(0.8 T)}, rate U(0.5, 3) deg/s,
  to course +- U(20, 179).
* Overhead pass: target and observer straight and horizontal; target speed U(3, 15) m/s,
  observer speed U(0, 0.6) x target speed, observer course U(-180, 180); the horizontal
  relative motion (direction U(-180, 180)) passes the observer at time
  ``max(U(0.2, 0.8) T dt, 100 m / relative speed)`` with a horizontal miss distance of
  U(-0.03, 0.03) x the vertical separation, which is logU(60, min(2000, horizontal
  range / tan 5 deg)) m, above or below with even odds. So the elevation at closest approach
  is within 1.8 deg of the vertical, the initial elevation stays in [5, 175] and the initial
  range in [100 m, 50 km] (at T = 600).
* Both: observer initial position x, y U(-5000, 5000) m, depth U(0, 500) m; noise
  sigma_range logU(3, 30) m, sigma_bearing and sigma_elevation logU(0.1, 1) deg each.
  The filter bank's assumed noise is not matched to these: ``broad`` is a stress test.

Random acceleration: a family states ``random_acceleration`` (a class attribute): ``False``
means every scenario it draws has ``sigma_accel == 0``, so the simulator may skip the
acceleration draw (:func:`random_acceleration`; the results are the same, and the engine checks
the promise). All families here are deterministic-motion families and state ``False``; a
family without the attribute is taken to draw random acceleration.

Keys: every draw of a family comes from its ``key`` (a few ``jax.random.split`` and one
``jax.random.uniform`` vector per sampler, which keeps compilation fast); a family never draws
measurement noise (the engine passes a separate key to the simulator).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, TypeVar, cast

import jax
import jax.numpy as jnp

from jaxtma import geometry
from jaxtma import scenario as scenario_lib
from jaxtma.scenario import MIN_RANGE_M, NO_MANEUVER, Scenario

__all__ = [
    "Preset",
    "Paper",
    "Broad",
    "scenario1",
    "scenario2",
    "paper",
    "broad",
    "mixed",
    "FAMILIES",
    "get_family",
    "by_name",
    "random_acceleration",
    "true_min_range",
    "closest_ranges",
    "MAX_RELATIVE_SPEED",
    "RANGE_MARGIN_M",
]

#: Bound on the relative speed in :class:`Broad` (15 m/s target + 10 m/s observer).
MAX_RELATIVE_SPEED = 25.0
#: Margin above :data:`MIN_RANGE_M` that a resampled candidate must clear (rounding).
RANGE_MARGIN_M = 1.0

_DEG = math.pi / 180.0


def _dtype(dtype):
    return jnp.dtype(dtype) if dtype is not None else jnp.dtype(jnp.result_type(float))


def random_acceleration(family) -> bool:
    """Whether ``family`` may draw scenarios with ``sigma_accel != 0`` (static).

    ``False`` only where the family states ``random_acceleration = False``: the simulator then
    skips the acceleration draw (:func:`jaxtma.batch_sim.simulate_batch`).
    """
    return bool(getattr(family, "random_acceleration", True))


_Family = TypeVar("_Family", bound=type)


def _no_random_acceleration(cls: _Family) -> _Family:
    """Class decorator: the family states ``random_acceleration = False`` (a class attribute).

    Every scenario it draws has ``sigma_accel == 0`` (:func:`random_acceleration`). The same
    as ``random_acceleration = False`` in the class body (``typing.NamedTuple`` copies body
    attributes onto the class with ``setattr``), which type checkers would read as a field
    without a default.
    """
    cast(Any, cls).random_acceleration = False
    return cls


def _check_samples(num_samples):
    if not (isinstance(num_samples, int) and 3 <= num_samples <= 10_000_000):
        raise ValueError(f"num_samples = {num_samples!r} is out of range: allowed integer >= 3")


@_no_random_acceleration
class Preset(NamedTuple):
    """A fixed paper preset ignoring the key: ``"scenario1"`` (Table 2) or ``"scenario2"``."""

    name: str = "scenario1"
    dtype: Any = None

    @property
    def max_samples(self):
        return None

    def __call__(self, key) -> Scenario:
        del key
        if self.name == "scenario1":
            return scenario_lib.scenario1(dtype=_dtype(self.dtype))
        if self.name == "scenario2":
            return scenario_lib.scenario2(dtype=_dtype(self.dtype))
        raise ValueError(f"Preset name = {self.name!r}: allowed 'scenario1', 'scenario2'")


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


@_no_random_acceleration
class Paper(NamedTuple):
    """Paper-like geometry (Tables 2 and 4) with a fraction of manoeuvring targets.

    Attributes:
        maneuver_fraction: probability that a trajectory's target turns, in [0, 1].
        num_samples: run length the onset window is placed in (onsets 5T/12 .. 7T/12).
        dtype: floating dtype of the scenario leaves (default: the default float).
        onset_window: ``None`` (the default window above) or ``(low, high)`` fractions of
            ``num_samples`` for the onset (a variant family for generalisation checks).
        observer_course_deg: the observer's course (90 = east, the paper's default).
    """

    maneuver_fraction: float = 0.5
    num_samples: int = 600
    dtype: Any = None
    onset_window: tuple | None = None
    observer_course_deg: float = 90.0

    @property
    def max_samples(self):
        return None  # minimum range holds by construction for any run length

    def validate(self) -> Paper:
        mf = float(self.maneuver_fraction)
        if not (0.0 <= mf <= 1.0):
            raise ValueError(f"maneuver_fraction = {self.maneuver_fraction!r}: allowed [0, 1]")
        _check_samples(self.num_samples)
        if self.onset_window is not None:
            lo, hi = self.onset_window
            if not (0.0 < float(lo) <= float(hi) < 1.0):
                raise ValueError(
                    f"onset_window = {self.onset_window!r}: allowed 0 < low <= high < 1"
                )
        if not (-360.0 <= float(self.observer_course_deg) <= 360.0):
            raise ValueError(
                f"observer_course_deg = {self.observer_course_deg!r}: allowed [-360, 360]"
            )
        return self

    def __call__(self, key) -> Scenario:
        dt = _dtype(self.dtype)
        T = self.num_samples
        d = _Draws(key, 10, dt)
        turning = d.bernoulli(self.maneuver_fraction)
        course = d.u(225.0 * _DEG, 285.0 * _DEG)
        next_course = course + d.sign() * d.u(20.0 * _DEG, 50.0 * _DEG)
        if self.onset_window is None:
            first, last = (5 * T) // 12, (7 * T) // 12
        else:
            first, last = int(self.onset_window[0] * T), int(self.onset_window[1] * T)
        onset = d.randint(max(3, first), max(3, last))
        extra = {}
        if self.observer_course_deg != 90.0:
            extra["observer_course"] = jnp.asarray(self.observer_course_deg * _DEG, dt)
        return _scenario(
            dt,
            **extra,
            target_range=d.u(2000.0, 4000.0),
            target_bearing=d.u(15.0 * _DEG, 75.0 * _DEG),
            target_elevation=d.u(30.0 * _DEG, 60.0 * _DEG),
            target_course=course,
            target_speed=d.u(8.0, 12.0),
            maneuver_onset=jnp.where(turning, onset, NO_MANEUVER).astype(jnp.int32),
            next_course=geometry.wrap_angle(jnp.where(turning, next_course, course)),
            turn_rate=jnp.where(turning, d.u(2.0 * _DEG, 4.0 * _DEG), 0.0),
        )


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


def _sin_cos_small(x):
    """sin and cos of small angles (|x| <= 0.2 rad) by Taylor series, errors below 2e-12."""
    x2 = x * x
    sin = x * (1.0 - x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0 * (1.0 - x2 / 72.0))))
    cos = 1.0 - x2 / 2.0 * (1.0 - x2 / 12.0 * (1.0 - x2 / 30.0 * (1.0 - x2 / 56.0)))
    return sin, cos


def _ramp_step(k, start, end, rate, onset, dt, *, angular):
    """Increment from sample ``k`` to ``k + 1`` of a ramp as in ``scenario._ramp``."""
    delta = geometry.wrap_angle(end - start) if angular else end - start
    mag = jnp.abs(delta)

    def value(j):
        return jnp.minimum(rate * jnp.maximum(j - onset, 0).astype(dt.dtype) * dt, mag)

    return jnp.sign(delta) * (value(k + 1) - value(k))


def _rotate(sc, inc):
    s, c = sc
    si, ci = _sin_cos_small(inc)
    return s * ci + c * si, c * ci - s * si


def closest_ranges(scen: Scenario, initial_positions, num_samples: int):
    """Noiseless closest range for several initial positions sharing one motion.

    Steps the same discrete motion as :func:`jaxtma.scenario.simulate` (velocity at sample
    ``k`` used from ``k`` to ``k + 1``; no random acceleration) with a ``lax.scan`` that
    carries the relative displacement and rotates course and pitch by their per-sample
    increments (small-angle series, valid for steps up to 0.2 rad = 11 deg per sample; the
    families draw at most 6 deg), so no trigonometric call or ``(T, 3)`` array per sample.
    The initial target position in ``scen`` is ignored. Computed in the widest enabled float.

    Args:
        scen: the motion (scalar leaves).
        initial_positions: ``(K, 3)`` candidate initial relative positions (m).
        num_samples: run length ``T`` (static).

    Returns:
        ``(closest, max_displacement)``: ``(K,)`` smallest range over samples ``1..T`` of each
        candidate and the largest relative displacement from the start (m).
    """
    cdt = jnp.result_type(float)
    s = jax.tree_util.tree_map(
        lambda v: v if jnp.issubdtype(v.dtype, jnp.integer) else v.astype(cdt), scen
    )
    r0 = jnp.asarray(initial_positions, cdt)
    dt = s.dt
    zero = jnp.zeros((), cdt)
    obs_sp = jnp.sin(s.observer_pitch), jnp.cos(s.observer_pitch)

    def step(carry, k):
        d, tc, tp, oc, closest, far = carry
        closest = jnp.minimum(closest, jnp.sum((r0 + d) ** 2, axis=-1))
        far = jnp.maximum(far, jnp.sum(d**2))
        speed = s.target_speed + jnp.sign(s.next_speed - s.target_speed) * jnp.minimum(
            s.speed_rate * jnp.maximum(k - s.maneuver_onset, 0).astype(cdt) * dt,
            jnp.abs(s.next_speed - s.target_speed),
        )
        v_t = speed * jnp.stack([tc[0] * tp[0], tc[1] * tp[0], tp[1]])
        v_o = s.observer_speed * jnp.stack([oc[0] * obs_sp[0], oc[1] * obs_sp[0], obs_sp[1]])
        d = d + (v_t - v_o) * dt
        tc = _rotate(
            tc,
            _ramp_step(
                k, s.target_course, s.next_course, s.turn_rate, s.maneuver_onset, dt, angular=True
            ),
        )
        tp = _rotate(
            tp,
            _ramp_step(
                k, s.target_pitch, s.next_pitch, s.pitch_rate, s.maneuver_onset, dt, angular=False
            ),
        )
        oc = _rotate(
            oc,
            _ramp_step(
                k,
                s.observer_course,
                s.observer_next_course,
                s.observer_turn_rate,
                s.observer_turn_onset,
                dt,
                angular=True,
            ),
        )
        return (d, tc, tp, oc, closest, far), None

    init = (
        jnp.zeros((3,), cdt),
        (jnp.sin(s.target_course), jnp.cos(s.target_course)),
        (jnp.sin(s.target_pitch), jnp.cos(s.target_pitch)),
        (jnp.sin(s.observer_course), jnp.cos(s.observer_course)),
        jnp.full((r0.shape[0],), jnp.inf, cdt),
        zero,
    )
    ks = jnp.arange(1, num_samples + 1, dtype=jnp.int32)
    (_, _, _, _, closest, far), _ = jax.lax.scan(step, init, ks)
    return jnp.sqrt(closest), jnp.sqrt(far)


def true_min_range(scen: Scenario, num_samples: int):
    """Smallest noiseless true range of ``scen`` over samples ``1..num_samples`` (m)."""
    r0 = geometry.polar_to_cartesian(scen.target_range, scen.target_bearing, scen.target_elevation)
    return closest_ranges(scen, r0[None], num_samples)[0][0]


@_no_random_acceleration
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
    def max_samples(self):
        return self.num_samples

    def validate(self) -> Broad:
        _check_samples(self.num_samples)
        if not (isinstance(self.candidates, int) and 1 <= self.candidates <= 64):
            raise ValueError(f"candidates = {self.candidates!r}: allowed integer [1, 64]")
        if not (0.0 <= float(self.overhead_fraction) <= 1.0):
            raise ValueError(f"overhead_fraction = {self.overhead_fraction!r}: allowed [0, 1]")
        return self

    def __call__(self, key) -> Scenario:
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


def mixed(maneuver_fraction: float = 0.5, num_samples: int = 600, dtype=None) -> Paper:
    """Paper-like geometry with ``maneuver_fraction`` of manoeuvring targets (for tuning).

    Raises:
        ValueError: if ``maneuver_fraction`` is outside [0, 1].
    """
    return Paper(maneuver_fraction, num_samples, dtype).validate()


scenario1 = Preset("scenario1")
scenario2 = Preset("scenario2")
paper = Paper()
broad = Broad()

#: Family constructors by CLI name: ``FAMILIES[name](num_samples, dtype)``.
FAMILIES = {
    "scenario1": lambda num_samples=600, dtype=None: Preset("scenario1", dtype),
    "scenario2": lambda num_samples=600, dtype=None: Preset("scenario2", dtype),
    "paper": lambda num_samples=600, dtype=None: Paper(0.5, num_samples, dtype).validate(),
    "broad": lambda num_samples=600, dtype=None: Broad(num_samples, dtype=dtype).validate(),
}


def get_family(name: str, num_samples: int = 600, dtype=None, *, maneuver_fraction: float = 0.5):
    """A family by name (``scenario1``, ``scenario2``, ``paper``, ``broad``, ``mixed``).

    ``maneuver_fraction`` applies to ``paper`` and ``mixed`` (the same family: paper-like
    geometry with that fraction of manoeuvring targets).

    Raises:
        ValueError: naming the allowed families.
    """
    if name in ("paper", "mixed"):
        return mixed(maneuver_fraction, num_samples, dtype)
    if name not in FAMILIES:
        raise ValueError(f"family = {name!r}: allowed {sorted([*FAMILIES, 'mixed'])}")
    return FAMILIES[name](num_samples, dtype)


by_name = get_family

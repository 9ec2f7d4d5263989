"""Engagement families as data: the :class:`Spec` value, its file format and its one sampler.

A family file (TOML, or JSON with the same structure) declares every scenario quantity as a
fixed value or a distribution (README, "Your own engagements: family files"). :func:`parse`
checks a document completely before anything is traced (unknown keys, types, allowed ranges;
a ``ValueError`` naming the key, the value and what is allowed) and returns a :class:`Spec`: a
hashable NamedTuple of user-unit values (degrees, metres, seconds) that is itself a family,
``spec(key) -> Scenario``, jit- and vmap-friendly, like every family of
:mod:`jaxtma.families`. :func:`to_toml` writes a spec back as a file that parses to an equal
spec.

Random numbers (what keeps the shipped ``paper`` bit for bit the family it always was): the
sampler draws one vector of 10 uniforms ``jax.random.uniform(key, (10,))``, one slot per
quantity in :data:`CORE_SLOTS` order (the order of the historical ``Paper`` sampler), and,
only when one of the other quantities is random, a second vector from
``fold_in(key, EXTRA_SALT)`` (:data:`EXTRA_SLOTS`, then 4 slots per observer leg: course or
turn, speed, depth rate, turn rate). A fixed value ignores its slot, so the quantity -> uniform
mapping never depends on what else is fixed. With a uniform ``u`` in [0, 1):

* ``uniform = [a, b]``: ``a + (b - a) u`` (in radians for angles: ``a``, ``b`` converted first);
* ``loguniform = [a, b]``: ``exp(log a + (log b - log a) u)``;
* ``choice = [v1, ..., vn]``: ``v[min(floor(n u), n - 1)]``;
* ``normal = [mean, std, low, high]`` (truncated to [low, high]):
  ``mean + std ndtri(Phi(alpha) + (Phi(beta) - Phi(alpha)) u)``, clipped to [low, high];
* ``randint = [a, b]`` (integers): ``clip(floor(a + (b - a + 1) u), a, b)``;
* the manoeuvre happens when ``u < fraction``; a turn is to the right (+) when ``u < 0.5``.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.special import ndtri
from scipy.special import ndtr

from jaxtma import geometry
from jaxtma import scenario as scenario_lib
from jaxtma._checks import short as _short
from jaxtma.scenario import MAX_LEGS, NO_MANEUVER, Scenario

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - the backport (pyproject: tomli; python_version < '3.11')
    import tomli as tomllib

__all__ = [
    "Dist",
    "Target",
    "Maneuver",
    "Leg",
    "Observer",
    "Noise",
    "Spec",
    "fixed",
    "parse",
    "load",
    "loads",
    "to_dict",
    "to_toml",
    "CORE_SLOTS",
    "EXTRA_SLOTS",
    "EXTRA_SALT",
    "DISTRIBUTIONS",
]

_DEG = math.pi / 180.0
#: ``fold_in`` constant of the second uniform vector (far above any slot index).
EXTRA_SALT = 0xFA3117
#: Slots of the first uniform vector, in order (those of the historical ``Paper`` sampler).
CORE_SLOTS = (
    "maneuver.fraction", "target.course", "maneuver.turn_direction", "maneuver.turn_angle",
    "maneuver.onset", "target.range", "target.bearing", "target.elevation", "target.speed",
    "maneuver.turn_rate",
)  # fmt: skip
#: Slots of the second vector (then 4 per observer leg: course/turn, speed, depth rate, rate).
EXTRA_SLOTS = (
    "target.pitch", "maneuver.new_speed", "maneuver.speed_rate", "maneuver.new_pitch",
    "maneuver.pitch_rate", "noise.range", "noise.bearing", "noise.elevation", "dt",
    "target.sigma_accel", "observer.position[0]", "observer.position[1]",
    "observer.position[2]",
)  # fmt: skip
#: Distribution forms (one key of an inline table) and their parameters.
DISTRIBUTIONS = {
    "uniform": "[low, high]",
    "loguniform": "[low, high], low > 0",
    "choice": "[v1, v2, ...]",
    "normal": "[mean, std, low, high] (truncated to [low, high])",
    "randint": "[low, high] (integers, both included)",
}


class Dist(NamedTuple):
    """A fixed value or a distribution, in user units.

    Attributes:
        kind: ``"fixed"``, ``"uniform"``, ``"loguniform"``, ``"choice"``, ``"normal"``,
            ``"randint"`` or ``"never"`` (an onset that never comes).
        values: the parameters (:data:`DISTRIBUTIONS`; ``(value,)`` for ``fixed``).
    """

    kind: str
    values: tuple = ()

    @property
    def is_fixed(self) -> bool:
        """Whether nothing is drawn: ``kind`` is ``"fixed"`` or ``"never"``."""
        return self.kind in ("fixed", "never")


def fixed(value) -> Dist:
    """A fixed value.

    Args:
        value: the value every draw takes (a number, or a tuple for a vector field).

    Returns:
        The :class:`Dist`.
    """
    return Dist("fixed", (value,))


class Target(NamedTuple):
    """The target's start and motion (m, deg from north / from the vertical, m/s, m/s^2)."""

    range: Dist = fixed(3000.0)
    bearing: Dist = fixed(45.0)
    elevation: Dist = fixed(45.0)
    course: Dist = fixed(255.0)
    speed: Dist = fixed(10.0)
    pitch: Dist = fixed(90.0)
    sigma_accel: Dist = fixed(0.0)


class Maneuver(NamedTuple):
    """The target manoeuvre of a fraction of the runs (no manoeuvre: ``fraction = 0``).

    ``onset`` (samples) or ``onset_fraction`` (of the run length: an integer uniform on
    ``max(3, floor(low T)) .. max(3, floor(high T))``); ``turn_angle`` (deg, with
    ``turn_direction``) or ``new_course`` (deg); rates in deg/s and m/s^2.
    """

    fraction: float = 0.0
    onset: Dist = Dist("never")
    onset_fraction: tuple | None = None
    turn_angle: Dist | None = None
    new_course: Dist | None = None
    turn_direction: str = "either"
    turn_rate: Dist = fixed(0.0)
    new_speed: Dist | None = None
    speed_rate: Dist = fixed(0.0)
    new_pitch: Dist | None = None
    pitch_rate: Dist = fixed(0.0)


class Leg(NamedTuple):
    """One observer leg of a family file.

    ``course`` (deg) or, after the first leg, ``turn`` (deg, + = right) from the previous leg;
    ``speed`` (m/s, horizontal) and ``depth_rate`` (m/s, + = down), ``None`` = the previous
    leg's; the turn into it starts at sample ``start`` at ``turn_rate`` deg/s.
    """

    course: Dist | None = None
    turn: Dist | None = None
    speed: Dist | None = None
    depth_rate: Dist | None = None
    start: int | None = None
    turn_rate: Dist = fixed(3.0)


class Observer(NamedTuple):
    """The observer: initial ``position`` (3 values, m: x east, y north, z down) and legs."""

    position: tuple = (fixed(0.0), fixed(0.0), fixed(0.0))
    legs: tuple = (Leg(course=fixed(90.0), speed=fixed(5.0), depth_rate=fixed(0.0)),)


class Noise(NamedTuple):
    """Measurement noise standard deviations: range (m), bearing and elevation (deg)."""

    range: Dist = fixed(10.0)
    bearing: Dist = fixed(0.33)
    elevation: Dist = fixed(0.33)


# (key, unit, low, high, low_open) of every numeric quantity.
_RANGES = {
    "dt": ("s", 0.0, 3600.0, True),
    "target.range": ("m", 0.0, 1e7, True),
    "target.bearing": ("deg", -360.0, 360.0, False),
    "target.elevation": ("deg", 0.0, 180.0, False),
    "target.course": ("deg", -360.0, 360.0, False),
    "target.speed": ("m/s", 0.0, 1e3, False),
    "target.pitch": ("deg", 0.0, 180.0, False),
    "target.sigma_accel": ("m/s^2", 0.0, 100.0, False),
    "maneuver.turn_angle": ("deg", 0.0, 180.0, False),
    "maneuver.new_course": ("deg", -360.0, 360.0, False),
    "maneuver.turn_rate": ("deg/s", 0.0, 180.0, False),
    "maneuver.new_speed": ("m/s", 0.0, 1e3, False),
    "maneuver.speed_rate": ("m/s^2", 0.0, 100.0, False),
    "maneuver.new_pitch": ("deg", 0.0, 180.0, False),
    "maneuver.pitch_rate": ("deg/s", 0.0, 180.0, False),
    "observer.position": ("m", -1e8, 1e8, False),
    "leg.course": ("deg", -360.0, 360.0, False),
    "leg.turn": ("deg", -180.0, 180.0, False),
    "leg.speed": ("m/s", 0.0, 1e3, False),
    "leg.depth_rate": ("m/s", -100.0, 100.0, False),
    "leg.turn_rate": ("deg/s", 0.0, 180.0, True),
    "noise.range": ("m", 0.0, 1e4, True),
    "noise.bearing": ("deg", 0.0, 30.0, True),
    "noise.elevation": ("deg", 0.0, 30.0, True),
}
_ANGLES = {
    "target.bearing", "target.elevation", "target.course", "target.pitch",
    "maneuver.turn_angle", "maneuver.new_course", "maneuver.turn_rate", "maneuver.new_pitch",
    "maneuver.pitch_rate", "leg.course", "leg.turn", "leg.turn_rate", "noise.bearing",
    "noise.elevation",
}  # fmt: skip
_MAX_SAMPLES = 10_000_000
_DIRECTIONS = ("either", "right", "left")


# --------------------------------------------------------------------------------------------
# The spec (a family)


class Spec(NamedTuple):
    """An engagement family as data; ``spec(key) -> Scenario`` (scalar leaves).

    Attributes:
        name: short name (shown by ``jaxtma families``).
        description: one line.
        samples: run length ``T`` the onset fractions refer to.
        dt: sample interval (s).
        target, maneuver, observer, noise: the quantities (:class:`Target`, ...).
        dtype: floating dtype of the scenario leaves (default: the default float); not part
            of the file.
    """

    name: str = "custom"
    description: str = ""
    samples: int = 600
    dt: Dist = fixed(1.0)
    target: Target = Target()
    maneuver: Maneuver = Maneuver()
    observer: Observer = Observer()
    noise: Noise = Noise()
    dtype: Any = None

    @property
    def max_samples(self):
        """``None``: a spec makes no minimum-range promise beyond its stated ranges."""
        return None

    @property
    def random_acceleration(self) -> bool:
        """Whether scenarios may have ``sigma_accel != 0`` (``target.sigma_accel`` not 0)."""
        return self.target.sigma_accel != fixed(0.0)

    def validate(self) -> Spec:
        """This spec, checked as a file would be (``ValueError`` naming the key)."""
        parse(to_dict(self), source=f"family {self.name!r}")
        return self

    def __call__(self, key) -> Scenario:
        """One scenario drawn from ``key`` by the spec's distributions.

        Args:
            key: PRNG key.

        Returns:
            A :class:`~jaxtma.scenario.Scenario` of the spec's dtype.
        """
        return _sample(self, key)


def _dtype(dtype):
    return jnp.dtype(dtype) if dtype is not None else jnp.dtype(jnp.result_type(float))


def _scale(name: str) -> float:
    return _DEG if name in _ANGLES else 1.0


def _draw(d: Dist, u, name: str, dt):
    """The value of ``d`` (converted to SI/radians) from the uniform ``u`` (module rules)."""
    k = _scale(name)
    if d.kind == "fixed":
        return jnp.asarray(d.values[0] * k, dt)
    if d.kind == "uniform":
        low, high = d.values[0] * k, d.values[1] * k
        return low + (high - low) * u
    if d.kind == "loguniform":
        low, high = math.log(d.values[0] * k), math.log(d.values[1] * k)
        return jnp.exp(low + (high - low) * u)
    if d.kind == "choice":
        n = len(d.values)
        table = jnp.asarray([v * k for v in d.values], dt)
        return table[jnp.clip(jnp.floor(n * u).astype(jnp.int32), 0, n - 1)]
    if d.kind == "normal":
        mean, std, low, high = (v * k for v in d.values)
        a, b = float(ndtr((low - mean) / std)), float(ndtr((high - mean) / std))
        return jnp.clip(mean + std * ndtri(a + (b - a) * u), low, high)
    raise AssertionError(d.kind)  # parse admits no other kind here


def _draw_int(d: Dist, u):
    if d.kind == "never":
        return jnp.asarray(NO_MANEUVER, jnp.int32)
    if d.kind == "fixed":
        return jnp.asarray(int(d.values[0]), jnp.int32)
    if d.kind == "choice":
        n = len(d.values)
        table = jnp.asarray([int(v) for v in d.values], jnp.int32)
        return table[jnp.clip(jnp.floor(n * u).astype(jnp.int32), 0, n - 1)]
    low, high = (int(v) for v in d.values)  # randint
    v = jnp.floor(low + (high - low + 1) * u).astype(jnp.int32)
    return jnp.clip(v, low, high)


def _onset_dist(spec: Spec) -> Dist:
    m = spec.maneuver
    if m.onset_fraction is None:
        return m.onset
    T = spec.samples
    low, high = (max(3, math.floor(f * T)) for f in m.onset_fraction)
    return Dist("randint", (low, high))


def _leg_dists(leg: Leg):
    return (leg.turn if leg.course is None else leg.course, leg.speed, leg.depth_rate,
            leg.turn_rate)  # fmt: skip


def _extras_needed(spec: Spec) -> bool:
    m, t, n = spec.maneuver, spec.target, spec.noise
    dists = [t.pitch, m.new_speed, m.speed_rate, m.new_pitch, m.pitch_rate, n.range, n.bearing,
             n.elevation, spec.dt, t.sigma_accel, *spec.observer.position]  # fmt: skip
    for leg in spec.observer.legs:
        dists += list(_leg_dists(leg))
    return any(d is not None and not d.is_fixed for d in dists)


def _straight(spec: Spec) -> bool:
    """One leg, horizontal: the single-turn observer fields (the simulator's fast path)."""
    legs = spec.observer.legs
    return len(legs) == 1 and legs[0].depth_rate in (None, fixed(0.0), fixed(0))


def _sample(spec: Spec, key) -> Scenario:
    dt = _dtype(spec.dtype)
    t, m = spec.target, spec.maneuver
    core = jax.random.uniform(key, (len(CORE_SLOTS),), dt)
    n_extra = len(EXTRA_SLOTS) + 4 * MAX_LEGS
    if _extras_needed(spec):
        extra = jax.random.uniform(jax.random.fold_in(key, EXTRA_SALT), (n_extra,), dt)
    else:
        extra = jnp.zeros((n_extra,), dt)  # never read: every such quantity is fixed

    if m.fraction >= 1.0:
        turning = jnp.asarray(True)
    elif m.fraction <= 0.0:
        turning = jnp.asarray(False)
    else:
        turning = core[0] < m.fraction
    course = _draw(t.course, core[1], "target.course", dt)
    speed = _draw(t.speed, core[8], "target.speed", dt)
    pitch = _draw(t.pitch, extra[0], "target.pitch", dt)
    zero = jnp.zeros((), dt)
    if m.turn_angle is not None:
        if m.turn_direction == "either":
            sign = jnp.where(core[2] < 0.5, 1.0, -1.0).astype(dt)
        else:
            sign = jnp.asarray(1.0 if m.turn_direction == "right" else -1.0, dt)
        turned = course + sign * _draw(m.turn_angle, core[3], "maneuver.turn_angle", dt)
        next_course = geometry.wrap_angle(jnp.where(turning, turned, course))
    elif m.new_course is not None:
        new = _draw(m.new_course, core[3], "maneuver.new_course", dt)
        next_course = jnp.where(turning, new, course)
    else:
        next_course = course
    onset = _draw_int(_onset_dist(spec), core[4])

    def after(new, value, slot, name):
        return value if new is None else jnp.where(turning, _draw(new, extra[slot], name, dt),
                                                   value)  # fmt: skip

    def rate(d, u, name):
        return jnp.where(turning, _draw(d, u, name, dt), zero)

    obs = spec.observer
    position = jnp.stack(
        [_draw(d, extra[10 + i], "observer.position", dt) for i, d in enumerate(obs.position)]
    )
    legs: list[tuple] = []  # (onset, course, speed, depth_rate, turn_rate) in SI units
    for j, leg in enumerate(obs.legs):
        base = len(EXTRA_SLOTS) + 4 * j
        if leg.course is not None:
            leg_course = _draw(leg.course, extra[base], "leg.course", dt)
        else:
            leg_course = legs[-1][1] + _draw(leg.turn, extra[base], "leg.turn", dt)
        leg_speed = (legs[-1][2] if leg.speed is None
                     else _draw(leg.speed, extra[base + 1], "leg.speed", dt))  # fmt: skip
        if leg.depth_rate is None:
            leg_depth = legs[-1][3] if legs else zero
        else:
            leg_depth = _draw(leg.depth_rate, extra[base + 2], "leg.depth_rate", dt)
        leg_rate = zero if j == 0 else _draw(leg.turn_rate, extra[base + 3], "leg.turn_rate", dt)
        legs.append((0 if j == 0 else int(leg.start), leg_course, leg_speed, leg_depth, leg_rate))
    if _straight(spec):
        leg_fields = scenario_lib.leg_fields(None, dt)
    else:
        pad = [(NO_MANEUVER, legs[-1][1], legs[-1][2], legs[-1][3], zero)]
        rows = legs + pad * (MAX_LEGS - len(legs))
        leg_fields = dict(
            observer_leg_onset=jnp.asarray([r[0] for r in rows], jnp.int32),
            observer_leg_course=jnp.stack([jnp.asarray(r[1], dt) for r in rows]),
            observer_leg_speed=jnp.stack([jnp.asarray(r[2], dt) for r in rows]),
            observer_leg_depth_rate=jnp.stack([jnp.asarray(r[3], dt) for r in rows]),
            observer_leg_turn_rate=jnp.stack([jnp.asarray(r[4], dt) for r in rows]),
        )
    fields = dict(
        observer_position=position,
        observer_speed=legs[0][2],
        observer_course=legs[0][1],
        observer_pitch=jnp.asarray(90.0 * _DEG, dt),
        observer_turn_onset=jnp.asarray(NO_MANEUVER, jnp.int32),
        observer_next_course=legs[0][1],
        observer_turn_rate=zero,
        target_range=_draw(t.range, core[5], "target.range", dt),
        target_bearing=_draw(t.bearing, core[6], "target.bearing", dt),
        target_elevation=_draw(t.elevation, core[7], "target.elevation", dt),
        target_course=course,
        target_speed=speed,
        target_pitch=pitch,
        maneuver_onset=jnp.where(turning, onset, NO_MANEUVER).astype(jnp.int32),
        next_course=next_course,
        turn_rate=rate(m.turn_rate, core[9], "maneuver.turn_rate"),
        next_speed=after(m.new_speed, speed, 1, "maneuver.new_speed"),
        speed_rate=rate(m.speed_rate, extra[2], "maneuver.speed_rate"),
        next_pitch=after(m.new_pitch, pitch, 3, "maneuver.new_pitch"),
        pitch_rate=rate(m.pitch_rate, extra[4], "maneuver.pitch_rate"),
        sigma_range=_draw(spec.noise.range, extra[5], "noise.range", dt),
        sigma_bearing=_draw(spec.noise.bearing, extra[6], "noise.bearing", dt),
        sigma_elevation=_draw(spec.noise.elevation, extra[7], "noise.elevation", dt),
        dt=_draw(spec.dt, extra[8], "dt", dt),
        sigma_accel=_draw(t.sigma_accel, extra[9], "target.sigma_accel", dt),
        **leg_fields,
    )
    out = {}
    for name in Scenario._fields:
        v = jnp.asarray(fields[name])
        out[name] = v if jnp.issubdtype(v.dtype, jnp.integer) else v.astype(dt)
    return Scenario(**out)


# --------------------------------------------------------------------------------------------
# Parsing and validation

_TOP = ("name", "description", "samples", "dt", "target", "maneuver", "observer", "noise")
_TARGET = Target._fields
_MANEUVER = Maneuver._fields
_OBSERVER = ("position", "legs")
_LEG = Leg._fields
_NOISE = Noise._fields


def _fail(where: str, msg: str):
    raise ValueError(f"{where}: {msg}")


def _keys(table, allowed, where: str, source: str):
    if not isinstance(table, dict):
        _fail(source, f"{where or 'the document'} = {_short(table)}: must be a table")
    for k in table:
        if k not in allowed:
            key = f"{where}.{k}" if where else k
            _fail(source, f"unknown key {key!r}: allowed {', '.join(allowed)}")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_number(v, key: str, name: str, source: str) -> float:
    unit, low, high, low_open = _RANGES[name]
    allowed = f"allowed {'(' if low_open else '['}{low:g}, {high:g}] {unit}"
    if not _is_number(v):
        _fail(source, f"{key} = {_short(v)}: must be a number, {allowed}")
    x = float(v)
    if not math.isfinite(x) or (x <= low if low_open else x < low) or x > high:
        _fail(source, f"{key} = {_short(v)} is out of range: {allowed}")
    return x


def _dist(v, key: str, name: str, source: str) -> Dist:
    """A float quantity: a number or a one-key table naming a distribution."""
    forms = "a number or a table {uniform|loguniform|choice|normal = [...]}"
    if _is_number(v):
        return fixed(_check_number(v, key, name, source))
    if not isinstance(v, dict) or len(v) != 1:
        _fail(source, f"{key} = {_short(v)}: must be {forms}")
    ((kind, args),) = v.items()
    if kind not in ("uniform", "loguniform", "choice", "normal"):
        _fail(source, f"{key}: unknown distribution {kind!r}: allowed uniform, loguniform, "
                      "choice, normal")  # fmt: skip
    k = f"{key}.{kind}"
    if not isinstance(args, list) or not args:
        _fail(source, f"{k} = {_short(args)}: must be a list {DISTRIBUTIONS[kind]}")
    if kind == "choice":
        return Dist("choice", tuple(_check_number(a, f"{k}[{i}]", name, source)
                                    for i, a in enumerate(args)))  # fmt: skip
    n = 4 if kind == "normal" else 2
    if len(args) != n:
        _fail(source, f"{k} = {_short(args)}: must be {DISTRIBUTIONS[kind]}")
    if kind == "normal":
        mean, std = args[0], args[1]
        if not _is_number(mean) or not math.isfinite(float(mean)):
            _fail(source, f"{k} mean = {_short(mean)}: must be a finite number")
        if not _is_number(std) or not (0.0 < float(std) < math.inf):
            _fail(source, f"{k} std = {_short(std)}: must be a number > 0")
        low = _check_number(args[2], f"{k} low", name, source)
        high = _check_number(args[3], f"{k} high", name, source)
        if not low < high:
            _fail(source, f"{k}: low = {low:g} must be below high = {high:g}")
        return Dist("normal", (float(mean), float(std), low, high))
    low = _check_number(args[0], f"{k} low", name, source)
    high = _check_number(args[1], f"{k} high", name, source)
    if low > high:
        _fail(source, f"{k}: low = {low:g} must not exceed high = {high:g}")
    if kind == "loguniform" and low <= 0.0:
        _fail(source, f"{k} low = {low:g}: must be > 0")
    return Dist(kind, (low, high))


def _int(v, key: str, low: int, high: int, source: str) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= high:
        _fail(source, f"{key} = {_short(v)}: must be an integer in [{low}, {high}]")
    return int(v)


def _onset(v, key: str, source: str) -> Dist:
    forms = 'an integer sample, "never" or a table {randint|choice = [...]}'
    high = NO_MANEUVER - 1
    if v == "never":
        return Dist("never")
    if isinstance(v, int) and not isinstance(v, bool):
        return fixed(_int(v, key, 1, high, source))
    if not isinstance(v, dict) or len(v) != 1:
        _fail(source, f"{key} = {_short(v)}: must be {forms}")
    ((kind, args),) = v.items()
    if kind not in ("randint", "choice"):
        _fail(source, f"{key}: unknown distribution {kind!r}: allowed randint, choice")
    k = f"{key}.{kind}"
    if not isinstance(args, list) or not args or (kind == "randint" and len(args) != 2):
        _fail(source, f"{k} = {_short(args)}: must be a list {DISTRIBUTIONS[kind]}")
    values = tuple(_int(a, f"{k}[{i}]", 1, high, source) for i, a in enumerate(args))
    if kind == "randint" and values[0] > values[1]:
        _fail(source, f"{k}: low = {values[0]} must not exceed high = {values[1]}")
    return Dist(kind, values)


def _text(v, key: str, source: str) -> str:
    if not isinstance(v, str) or len(v) > 200 or "\n" in v:
        _fail(source, f"{key} = {_short(v)}: must be one line of text (at most 200 characters)")
    return v


def parse(doc, source: str = "family") -> Spec:
    """A :class:`Spec` from a parsed document (the dict of a TOML or JSON family file).

    Args:
        doc: the document.
        source: where it came from, for messages (a path).

    Raises:
        ValueError: naming the key, the value and what is allowed (unknown keys list the
            allowed ones).
    """
    _keys(doc, _TOP, "", source)
    spec = Spec()
    kw: dict[str, Any] = {}
    if "name" in doc:
        kw["name"] = _text(doc["name"], "name", source)
    if "description" in doc:
        kw["description"] = _text(doc["description"], "description", source)
    if "samples" in doc:
        kw["samples"] = _int(doc["samples"], "samples", 3, _MAX_SAMPLES, source)
    if "dt" in doc:
        kw["dt"] = _dist(doc["dt"], "dt", "dt", source)
    t = doc.get("target", {})
    _keys(t, _TARGET, "target", source)
    kw["target"] = Target(**{k: _dist(v, f"target.{k}", f"target.{k}", source)
                             for k, v in t.items()})  # fmt: skip
    kw["maneuver"] = _maneuver(doc.get("maneuver", {}), source)
    kw["observer"] = _observer(doc.get("observer", {}), source)
    n = doc.get("noise", {})
    _keys(n, _NOISE, "noise", source)
    kw["noise"] = Noise(**{k: _dist(v, f"noise.{k}", f"noise.{k}", source)
                           for k, v in n.items()})  # fmt: skip
    return spec._replace(**kw)


def _maneuver(m, source: str) -> Maneuver:
    _keys(m, _MANEUVER, "maneuver", source)
    kw: dict[str, Any] = {}
    for k, v in m.items():
        key = f"maneuver.{k}"
        if k == "fraction":
            if not _is_number(v) or not 0.0 <= float(v) <= 1.0:
                _fail(source, f"{key} = {_short(v)}: must be a number in [0, 1]")
            kw[k] = float(v)
        elif k == "onset":
            kw[k] = _onset(v, key, source)
        elif k == "onset_fraction":
            ok = (isinstance(v, list) and len(v) == 2 and all(_is_number(f) for f in v)
                  and 0.0 < float(v[0]) <= float(v[1]) < 1.0)  # fmt: skip
            if not ok:
                _fail(source, f"{key} = {_short(v)}: must be [low, high] with "
                              "0 < low <= high < 1")  # fmt: skip
            kw[k] = (float(v[0]), float(v[1]))
        elif k == "turn_direction":
            if v not in _DIRECTIONS:
                _fail(source, f"{key} = {_short(v)}: allowed {', '.join(_DIRECTIONS)}")
            kw[k] = v
        else:
            kw[k] = _dist(v, key, key, source)
    if "onset" in kw and "onset_fraction" in kw:
        _fail(source, "maneuver.onset and maneuver.onset_fraction are exclusive: give one")
    if "turn_angle" in kw and "new_course" in kw:
        _fail(source, "maneuver.turn_angle and maneuver.new_course are exclusive: give one")
    return Maneuver(**kw)


def _observer(o, source: str) -> Observer:
    _keys(o, _OBSERVER, "observer", source)
    kw: dict[str, Any] = {}
    if "position" in o:
        p = o["position"]
        if not isinstance(p, list) or len(p) != 3:
            _fail(source, f"observer.position = {_short(p)}: must be 3 values [x, y, z] (m)")
        kw["position"] = tuple(_dist(v, f"observer.position[{i}]", "observer.position", source)
                               for i, v in enumerate(p))  # fmt: skip
    if "legs" in o:
        legs = o["legs"]
        if not isinstance(legs, list) or not 1 <= len(legs) <= MAX_LEGS:
            _fail(source, f"observer.legs: {_short(legs)}: must be a list of 1 to {MAX_LEGS} "
                          "tables ([[observer.legs]])")  # fmt: skip
        out = []
        last = 0
        for j, leg in enumerate(legs):
            where = f"observer.legs[{j}]"
            _keys(leg, _LEG, where, source)
            kw_leg: dict[str, Any] = {}
            for k, v in leg.items():
                if k == "start":
                    continue
                kw_leg[k] = _dist(v, f"{where}.{k}", f"leg.{k}", source)
            if j == 0:
                for k in ("start", "turn", "turn_rate"):
                    if k in leg:
                        _fail(source, f"{where}.{k}: the first leg has no turn into it "
                                      "(give course, speed, depth_rate)")  # fmt: skip
                if "course" not in leg or "speed" not in leg:
                    _fail(source, f"{where}: the first leg needs course and speed")
            else:
                if ("course" in leg) == ("turn" in leg):
                    _fail(source, f"{where}: give exactly one of course and turn")
                if "start" not in leg:
                    _fail(source, f"{where}.start: missing (the sample at which the turn "
                                  "into this leg starts)")  # fmt: skip
                kw_leg["start"] = _int(leg["start"], f"{where}.start", last + 1,
                                       NO_MANEUVER - 1, source)  # fmt: skip
                last = kw_leg["start"]
            out.append(Leg(**kw_leg))
        kw["legs"] = tuple(out)
    return Observer(**kw)


def loads(text: str, source: str = "family", fmt: str = "toml") -> Spec:
    """A :class:`Spec` from the text of a family file (``fmt``: ``"toml"`` or ``"json"``).

    Args:
        text: the file's text.
        source: what the messages call it (the file's path).
        fmt: ``"toml"`` or ``"json"``.

    Returns:
        The validated :class:`Spec`.

    Raises:
        ValueError: a syntax error (with its position) or a bad value (:func:`parse`).
    """
    try:
        doc = json.loads(text) if fmt == "json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{source}: not valid {fmt.upper()}: {err}") from None
    return parse(doc, source)


def load(path) -> Spec:
    """The :class:`Spec` of a family file (``.json``: JSON, anything else: TOML).

    Args:
        path: the file.

    Returns:
        The validated :class:`Spec`.

    Raises:
        ValueError: unreadable file, syntax error or bad value, naming the path and the key.
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{path}: is a folder, not a family file")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot read the family file: {err}") from None
    return loads(text, str(path), "json" if p.suffix.lower() == ".json" else "toml")


# --------------------------------------------------------------------------------------------
# Writing


def _plain(d: Dist | None):
    if d is None:
        return None
    if d.kind == "never":
        return "never"
    if d.kind == "fixed":
        return d.values[0]
    return {d.kind: list(d.values)}


def to_dict(spec: Spec) -> dict:
    """The document of ``spec`` (what :func:`parse` reads back to an equal spec).

    Args:
        spec: the :class:`Spec`.

    Returns:
        The JSON/TOML-ready dict.
    """
    doc: dict[str, Any] = {"name": spec.name, "description": spec.description,
                           "samples": spec.samples, "dt": _plain(spec.dt)}  # fmt: skip
    doc["target"] = {k: _plain(v) for k, v in spec.target._asdict().items()}
    m = spec.maneuver._asdict()
    man: dict[str, Any] = {"fraction": m.pop("fraction")}
    frac = m.pop("onset_fraction")
    if frac is not None:
        man["onset_fraction"] = list(frac)
        m.pop("onset")
    direction = m.pop("turn_direction")
    for k, v in m.items():
        if v is not None:
            man[k] = _plain(v)
        if k == "turn_angle" and v is not None:
            man["turn_direction"] = direction
    doc["maneuver"] = man
    legs = []
    for j, leg in enumerate(spec.observer.legs):
        row: dict[str, Any] = {}
        if j > 0:
            row["start"] = leg.start
        for k in ("course", "turn", "speed", "depth_rate"):
            if getattr(leg, k) is not None:
                row[k] = _plain(getattr(leg, k))
        if j > 0:
            row["turn_rate"] = _plain(leg.turn_rate)
        legs.append(row)
    doc["observer"] = {"position": [_plain(v) for v in spec.observer.position], "legs": legs}
    doc["noise"] = {k: _plain(v) for k, v in spec.noise._asdict().items()}
    return doc


_UNITS = {
    "samples": "run length T (samples)", "dt": "sample interval (s)",
    "range": "m", "bearing": "deg from north", "elevation": "deg from the vertical (down = 0)",
    "course": "deg from north", "speed": "m/s", "pitch": "deg from the vertical (90 = level)",
    "sigma_accel": "m/s^2, random white acceleration (0 = none)",
    "fraction": "share of runs that manoeuvre", "onset": "sample", "onset_fraction":
    "of the run length", "turn_angle": "deg", "new_course": "deg", "turn_direction":
    "either | right | left", "turn_rate": "deg/s", "new_speed": "m/s", "speed_rate": "m/s^2",
    "new_pitch": "deg", "pitch_rate": "deg/s", "position": "m (x east, y north, z down)",
    "start": "sample at which the turn into this leg starts", "turn": "deg (+ = right)",
    "depth_rate": "m/s (+ = down)",
}  # fmt: skip


def _toml_value(v) -> str:
    if isinstance(v, bool):  # pragma: no cover - no boolean in the format
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))  # pragma: no cover


def _toml_lines(table: dict, units: bool) -> list[str]:
    lines = []
    for k, v in table.items():
        line = f"{k} = {_toml_value(v)}"
        if units and k in _UNITS:
            line = f"{line:<44} # {_UNITS[k]}"
        lines.append(line)
    return lines


def to_toml(spec: Spec) -> str:
    """``spec`` as a TOML family file (comments give the units) that loads to an equal spec.

    Args:
        spec: the :class:`Spec`.

    Returns:
        The TOML text.
    """
    doc = to_dict(spec)
    lines = [f"# jaxtma engagement family {spec.name!r} (README: family files)"]
    top = {k: doc[k] for k in ("name", "description", "samples", "dt")}
    lines += _toml_lines(top, True)
    for section in ("target", "maneuver"):
        lines += ["", f"[{section}]", *_toml_lines(doc[section], True)]
    lines += ["", "[observer]", *_toml_lines({"position": doc["observer"]["position"]}, True)]
    for leg in doc["observer"]["legs"]:
        lines += ["", "[[observer.legs]]", *_toml_lines(leg, True)]
    lines += ["", "[noise]"]
    noise_units = {"range": "m", "bearing": "deg", "elevation": "deg"}
    for k, v in doc["noise"].items():
        lines.append(f"{f'{k} = {_toml_value(v)}':<44} # {noise_units[k]}, standard deviation")
    return "\n".join(lines) + "\n"

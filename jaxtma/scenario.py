"""Scenarios and the generalized simulator (paper section 3, eq. 35 corrected).

A :class:`Scenario` is a NamedTuple of array parameters (SI units, radians), so it is a pytree
that ``vmap`` maps over; the run length is a static argument of :func:`simulate`.

Conventions and choices (README, "Conventions"; decisions where the paper is silent):

* Sample numbers count from 1 (the first measurement); array index ``i`` holds sample ``i+1``.
* Motion between samples ``k`` and ``k+1`` uses the velocity at sample ``k`` (eqs. 34-39).
* A manoeuvre starts at ``maneuver_onset`` (a sample number): the course at the onset sample is
  still the initial course; from there it turns at ``turn_rate`` (rad/s, times ``dt`` per sample)
  the shorter way round to ``next_course``; the last step is shortened so the course lands
  exactly on it. Speed and pitch change the same way with ``speed_rate`` (m/s^2) towards
  ``next_speed`` and ``pitch_rate`` (rad/s) towards ``next_pitch``. A zero rate means no change.
  Scenario 2: onset 300, 3 deg/s, course 288 deg at sample 311, 290 deg at sample 312.
* The observer (default 5 m/s, course 90 deg, horizontal) may turn the same way
  (``observer_turn_onset``, ``observer_next_course``, ``observer_turn_rate``).
* Or the observer follows **legs** (``observer_leg_*``, :data:`MAX_LEGS` of them, padded):
  leg ``j`` has a course, a horizontal speed and a depth rate; the turn from leg ``j - 1``
  into leg ``j`` starts at sample ``observer_leg_onset[j]`` and ramps the course the shorter
  way round at ``observer_leg_turn_rate[j]`` exactly like the target's turn, while the new
  leg's speed and depth rate apply from the sample after the onset (the turn's first step).
  Legs are used when ``observer_leg_onset[0] == 0`` (:func:`observer_legs`); then the
  single-turn observer fields above are ignored. Padding legs repeat the last leg with the
  onset :data:`NO_MANEUVER`. A turn that has not finished when the next one starts goes on
  at the same time (their course changes add up).
* ``sigma_accel > 0`` adds random white acceleration to the target, drawn from the filter's own
  model ``v += dt w``, ``r += dt v + dt^2/2 w`` with ``w ~ N(0, sigma_accel^2 I3)``: the "matched"
  truth used for consistency tests.
* Measurement interval ``dt = 1 s`` by default (the paper does not give it; a least-squares
  velocity from N samples of ~17 m cross-range noise has sigma ~ 17 sqrt(12 / N^3) m/s, about
  0.4 m/s at N = 28, which fits Table 3). Measurements are
  ``[R, B, E] + N(0, diag(sR^2, sB^2, sE^2))``; the measured bearing is wrapped to (-pi, pi].
* The simulator does not reject geometries: a caller that needs a minimum true range (the
  scenario families do, at :data:`MIN_RANGE_M`) checks :func:`min_range` of the truth.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma import geometry
from jaxtma._checks import check_int, float_dtype
from jaxtma._checks import short as _short

__all__ = [
    "Scenario",
    "Truth",
    "Measurements",
    "MIN_RANGE_M",
    "NO_MANEUVER",
    "MAX_LEGS",
    "ramp",
    "observer_legs",
    "legs_velocity",
    "closest_ranges",
    "true_min_range",
    "make_scenario",
    "scenario1",
    "scenario2",
    "simulate",
    "maneuver_window",
    "turn_rates",
    "has_maneuver",
    "min_range",
]

#: Minimum true range the scenario families guarantee over a run (metres).
MIN_RANGE_M = 50.0
#: Onset sample used to mean "no manoeuvre".
NO_MANEUVER = 2**30
#: Number of observer legs a :class:`Scenario` holds (static shape; fewer legs are padded).
MAX_LEGS = 8


class Scenario(NamedTuple):
    """Parameters of one engagement. Every field is an array leaf (scalars unless noted).

    Attributes:
        observer_position: ``(3,)`` initial observer position (m, x east, y north, z down).
        observer_speed: observer speed (m/s).
        observer_course: observer course (rad, clockwise from north).
        observer_pitch: observer pitch from the vertical (rad; pi/2 horizontal).
        observer_turn_onset: sample number at which the observer starts to turn.
        observer_next_course: observer course after its turn (rad).
        observer_turn_rate: observer turn rate (rad/s); 0 for a straight observer.
        target_range: initial range (m).
        target_bearing: initial bearing (rad).
        target_elevation: initial elevation from the vertical (rad).
        target_course: initial target course (rad).
        target_speed: initial target speed (m/s).
        target_pitch: initial target pitch from the vertical (rad).
        maneuver_onset: sample number at which the target manoeuvre starts.
        next_course: target course after the manoeuvre (rad).
        turn_rate: target turn rate (rad/s).
        next_speed: target speed after the manoeuvre (m/s).
        speed_rate: rate of speed change (m/s^2).
        next_pitch: target pitch after the manoeuvre (rad).
        pitch_rate: rate of pitch change (rad/s).
        sigma_range: range noise standard deviation (m).
        sigma_bearing: bearing noise standard deviation (rad).
        sigma_elevation: elevation noise standard deviation (rad).
        dt: measurement interval (s).
        sigma_accel: random target acceleration standard deviation (m/s^2); 0 = deterministic.
        observer_leg_onset: ``(MAX_LEGS,)`` int32: sample number at which the turn into leg
            ``j`` starts (``[0]``: 0 when the observer follows legs, else ``NO_MANEUVER``;
            padding legs ``NO_MANEUVER``).
        observer_leg_course: ``(MAX_LEGS,)`` course of each leg (rad).
        observer_leg_speed: ``(MAX_LEGS,)`` horizontal speed of each leg (m/s).
        observer_leg_depth_rate: ``(MAX_LEGS,)`` depth rate of each leg (m/s, positive down).
        observer_leg_turn_rate: ``(MAX_LEGS,)`` rate of the turn into each leg (rad/s).
    """

    observer_position: jax.Array
    observer_speed: jax.Array
    observer_course: jax.Array
    observer_pitch: jax.Array
    observer_turn_onset: jax.Array
    observer_next_course: jax.Array
    observer_turn_rate: jax.Array
    target_range: jax.Array
    target_bearing: jax.Array
    target_elevation: jax.Array
    target_course: jax.Array
    target_speed: jax.Array
    target_pitch: jax.Array
    maneuver_onset: jax.Array
    next_course: jax.Array
    turn_rate: jax.Array
    next_speed: jax.Array
    speed_rate: jax.Array
    next_pitch: jax.Array
    pitch_rate: jax.Array
    sigma_range: jax.Array
    sigma_bearing: jax.Array
    sigma_elevation: jax.Array
    dt: jax.Array
    sigma_accel: jax.Array
    observer_leg_onset: jax.Array
    observer_leg_course: jax.Array
    observer_leg_speed: jax.Array
    observer_leg_depth_rate: jax.Array
    observer_leg_turn_rate: jax.Array


class Truth(NamedTuple):
    """True trajectory of one run, ``T`` samples.

    Attributes:
        time: ``(T,)`` time of each sample (s), starting at 0.
        target_position: ``(T, 3)``.
        target_velocity: ``(T, 3)`` velocity at each sample (used from it to the next).
        observer_position: ``(T, 3)``.
        observer_velocity: ``(T, 3)``.
        state: ``(T, 6)`` true filter state ``[v_target, target - observer]``.
        polar: ``(T, 3)`` true range, bearing, elevation.
    """

    time: jax.Array
    target_position: jax.Array
    target_velocity: jax.Array
    observer_position: jax.Array
    observer_velocity: jax.Array
    state: jax.Array
    polar: jax.Array


class Measurements(NamedTuple):
    """What the filter sees, ``T`` samples.

    Attributes:
        time: ``(T,)`` sample times (s), strictly increasing (intervals may be uneven).
        z: ``(T, 3)`` measured range (m), bearing (rad), elevation (rad); NaN = missing.
        observer_position: ``(T, 3)`` observer position from navigation (m).
    """

    time: jax.Array
    z: jax.Array
    observer_position: jax.Array


def _check(name, value, low, high, unit, *, low_open=False, high_open=False):
    lb = "(" if low_open else "["
    hb = ")" if high_open else "]"
    allowed = f"allowed {lb}{low}, {high}{hb} {unit}"
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise ValueError(f"{name} = {_short(value)}: must be a number, {allowed}")
    try:
        v = float(value)
    except OverflowError:
        v = math.inf
    bad_low = v <= low if low_open else v < low
    bad_high = v >= high if high_open else v > high
    if not math.isfinite(v) or bad_low or bad_high:
        raise ValueError(f"{name} = {_short(value)} is out of range: {allowed}")
    return v


def make_scenario(
    *,
    range_m: float = 3000.0,
    bearing_deg: float = 45.0,
    elevation_deg: float = 45.0,
    course_deg: float = 255.0,
    speed_mps: float = 10.0,
    pitch_deg: float = 90.0,
    maneuver_onset: int | None = None,
    next_course_deg: float | None = None,
    turn_rate_deg_s: float = 3.0,
    next_speed_mps: float | None = None,
    speed_rate_mps2: float = 0.0,
    next_pitch_deg: float | None = None,
    pitch_rate_deg_s: float = 0.0,
    observer_position_m=(0.0, 0.0, 0.0),
    observer_speed_mps: float = 5.0,
    observer_course_deg: float = 90.0,
    observer_pitch_deg: float = 90.0,
    observer_turn_onset: int | None = None,
    observer_next_course_deg: float | None = None,
    observer_turn_rate_deg_s: float = 0.0,
    sigma_range_m: float = 10.0,
    sigma_bearing_deg: float = 0.33,
    sigma_elevation_deg: float = 0.33,
    dt_s: float = 1.0,
    sigma_accel_mps2: float = 0.0,
    observer_legs=None,
    observer_leg_turns=None,
    dtype=None,
) -> Scenario:
    """Build a validated :class:`Scenario` from user units (degrees, metres, seconds).

    ``observer_legs``: ``None`` (the single-turn observer of the ``observer_*`` arguments) or
    up to :data:`MAX_LEGS` legs ``(course_deg, speed_mps, depth_rate_mps)``, with
    ``observer_leg_turns`` one ``(onset_sample, turn_rate_deg_s)`` per leg change (increasing
    onsets); the observer's other motion arguments are then ignored.

    Args:
        range_m: initial target range (m, > 0).
        bearing_deg: initial bearing (deg, clockwise from north).
        elevation_deg: initial elevation from the vertical (deg, [0, 180]).
        course_deg: initial target course (deg).
        speed_mps: initial target speed (m/s).
        pitch_deg: initial target pitch from the vertical (deg; 90 horizontal).
        maneuver_onset: sample at which the target manoeuvre starts (``None``: none).
        next_course_deg: target course after the manoeuvre (``None``: unchanged).
        turn_rate_deg_s: target turn rate (deg/s).
        next_speed_mps: target speed after the manoeuvre (``None``: unchanged).
        speed_rate_mps2: rate of the speed change (m/s^2).
        next_pitch_deg: target pitch after the manoeuvre (``None``: unchanged).
        pitch_rate_deg_s: rate of the pitch change (deg/s).
        observer_position_m: ``(3,)`` initial observer position (m, x east, y north, z down).
        observer_speed_mps: observer speed (m/s).
        observer_course_deg: observer course (deg).
        observer_pitch_deg: observer pitch from the vertical (deg).
        observer_turn_onset: sample at which the observer turns (``None``: never).
        observer_next_course_deg: observer course after its turn (deg).
        observer_turn_rate_deg_s: observer turn rate (deg/s).
        sigma_range_m: range noise standard deviation (m).
        sigma_bearing_deg: bearing noise standard deviation (deg).
        sigma_elevation_deg: elevation noise standard deviation (deg).
        dt_s: measurement interval (s).
        sigma_accel_mps2: random target acceleration standard deviation (m/s^2; 0: none).
        observer_legs: optional legs, as above.
        observer_leg_turns: the turns between the legs, as above.
        dtype: floating dtype of the leaves (``None``: the default float).

    Returns:
        :class:`Scenario` with scalar leaves (``(MAX_LEGS,)`` for the leg fields).

    Raises:
        ValueError: naming the field and its allowed range, before anything is traced.
    """
    _check("range_m", range_m, 0.0, 1e7, "m", low_open=True)
    _check("bearing_deg", bearing_deg, -360.0, 360.0, "deg")
    _check("elevation_deg", elevation_deg, 0.0, 180.0, "deg")
    _check("course_deg", course_deg, -360.0, 360.0, "deg")
    _check("speed_mps", speed_mps, 0.0, 1e3, "m/s")
    _check("pitch_deg", pitch_deg, 0.0, 180.0, "deg")
    _check("observer_speed_mps", observer_speed_mps, 0.0, 1e3, "m/s")
    _check("observer_course_deg", observer_course_deg, -360.0, 360.0, "deg")
    _check("observer_pitch_deg", observer_pitch_deg, 0.0, 180.0, "deg")
    _check("turn_rate_deg_s", turn_rate_deg_s, 0.0, 180.0, "deg/s")
    _check("speed_rate_mps2", speed_rate_mps2, 0.0, 100.0, "m/s^2")
    _check("pitch_rate_deg_s", pitch_rate_deg_s, 0.0, 180.0, "deg/s")
    _check("observer_turn_rate_deg_s", observer_turn_rate_deg_s, 0.0, 180.0, "deg/s")
    _check("sigma_range_m", sigma_range_m, 0.0, 1e4, "m", low_open=True)
    _check("sigma_bearing_deg", sigma_bearing_deg, 0.0, 30.0, "deg", low_open=True)
    _check("sigma_elevation_deg", sigma_elevation_deg, 0.0, 30.0, "deg", low_open=True)
    _check("dt_s", dt_s, 0.0, 3600.0, "s", low_open=True)
    _check("sigma_accel_mps2", sigma_accel_mps2, 0.0, 100.0, "m/s^2")
    try:
        position = tuple(np.asarray(observer_position_m, dtype=object).reshape(-1))
    except (TypeError, ValueError):
        position = ()
    if np.ndim(np.asarray(observer_position_m, dtype=object)) != 1 or len(position) != 3:
        raise ValueError(
            f"observer_position_m = {_short(observer_position_m)}: must have 3 components "
            "(x east, y north, z down)"
        )
    for i, c in enumerate(position):
        _check(f"observer_position_m[{i}]", c, -1e8, 1e8, "m")
    observer_position_m = [float(c) for c in position]
    # Onsets are sample numbers: integers, or None for "never".
    maneuver_onset = (
        NO_MANEUVER
        if maneuver_onset is None
        else check_int("maneuver_onset", maneuver_onset, 1, NO_MANEUVER - 1)
    )
    observer_turn_onset = (
        NO_MANEUVER
        if observer_turn_onset is None
        else check_int("observer_turn_onset", observer_turn_onset, 1, NO_MANEUVER - 1)
    )
    for name, val in (
        ("next_course_deg", next_course_deg),
        ("observer_next_course_deg", observer_next_course_deg),
    ):
        if val is not None:
            _check(name, val, -360.0, 360.0, "deg")
    if next_speed_mps is not None:
        _check("next_speed_mps", next_speed_mps, 0.0, 1e3, "m/s")
    if next_pitch_deg is not None:
        _check("next_pitch_deg", next_pitch_deg, 0.0, 180.0, "deg")

    legs = _check_legs(observer_legs, observer_leg_turns)
    dtype = float_dtype(dtype)
    rad = np.deg2rad

    def f(v):
        return jnp.asarray(v, dtype=dtype)

    return Scenario(
        observer_position=f(np.asarray(observer_position_m, dtype=float)),
        observer_speed=f(observer_speed_mps),
        observer_course=f(rad(observer_course_deg)),
        observer_pitch=f(rad(observer_pitch_deg)),
        observer_turn_onset=jnp.asarray(observer_turn_onset, dtype=jnp.int32),
        observer_next_course=f(
            rad(
                observer_next_course_deg
                if observer_next_course_deg is not None
                else observer_course_deg
            )
        ),
        observer_turn_rate=f(rad(observer_turn_rate_deg_s)),
        target_range=f(range_m),
        target_bearing=f(rad(bearing_deg)),
        target_elevation=f(rad(elevation_deg)),
        target_course=f(rad(course_deg)),
        target_speed=f(speed_mps),
        target_pitch=f(rad(pitch_deg)),
        maneuver_onset=jnp.asarray(maneuver_onset, dtype=jnp.int32),
        next_course=f(rad(next_course_deg if next_course_deg is not None else course_deg)),
        turn_rate=f(rad(turn_rate_deg_s)),
        next_speed=f(next_speed_mps if next_speed_mps is not None else speed_mps),
        speed_rate=f(speed_rate_mps2),
        next_pitch=f(rad(next_pitch_deg if next_pitch_deg is not None else pitch_deg)),
        pitch_rate=f(rad(pitch_rate_deg_s)),
        sigma_range=f(sigma_range_m),
        sigma_bearing=f(rad(sigma_bearing_deg)),
        sigma_elevation=f(rad(sigma_elevation_deg)),
        dt=f(dt_s),
        sigma_accel=f(sigma_accel_mps2),
        **leg_fields(legs, dtype),
    )


def _check_legs(legs, turns):
    """Validated legs ``[(onset, course_rad, speed, depth_rate, turn_rate_rad_s)]`` or None."""
    if legs is None:
        if turns:
            raise ValueError("observer_leg_turns given without observer_legs")
        return None
    if not isinstance(legs, (list, tuple, np.ndarray)):
        raise ValueError(
            f"observer_legs = {_short(legs)}: must be a list of (course_deg, speed_mps, "
            "depth_rate_mps)"
        )
    if turns is not None and not isinstance(turns, (list, tuple, np.ndarray)):
        raise ValueError(
            f"observer_leg_turns = {_short(turns)}: must be a list of (onset_sample, "
            "turn_rate_deg_s)"
        )
    legs = list(legs)
    turns = list(turns if turns is not None else [])
    if not 1 <= len(legs) <= MAX_LEGS:
        raise ValueError(f"observer_legs: {len(legs)} legs: allowed 1 to {MAX_LEGS}")
    if len(turns) != len(legs) - 1:
        raise ValueError(
            f"observer_legs: {len(legs)} legs need observer_leg_turns with one turn per leg "
            f"change ({len(legs) - 1}), got {len(turns)}"
        )
    out = []
    last = 0
    for j, leg in enumerate(legs):
        if not isinstance(leg, (list, tuple, np.ndarray)) or len(leg) != 3:
            raise ValueError(
                f"observer_legs[{j}] = {_short(leg)}: must be (course_deg, speed_mps, "
                "depth_rate_mps)"
            )
        course = _check(f"observer_legs[{j}] course_deg", leg[0], -360.0, 360.0, "deg")
        speed = _check(f"observer_legs[{j}] speed_mps", leg[1], 0.0, 1e3, "m/s")
        depth_rate = _check(f"observer_legs[{j}] depth_rate_mps", leg[2], -1e2, 1e2, "m/s")
        onset, rate = 0, 0.0
        if j > 0:
            turn = turns[j - 1]
            if not isinstance(turn, (list, tuple, np.ndarray)) or len(turn) != 2:
                raise ValueError(
                    f"observer_leg_turns[{j - 1}] = {_short(turns[j - 1])}: must be "
                    "(onset_sample, turn_rate_deg_s)"
                )
            onset = check_int(f"observer_leg_turns[{j - 1}] onset", turns[j - 1][0], last + 1,
                              NO_MANEUVER - 1)  # fmt: skip
            rate = _check(f"observer_leg_turns[{j - 1}] turn_rate_deg_s", turns[j - 1][1],
                          0.0, 180.0, "deg/s", low_open=True)  # fmt: skip
            last = onset
        out.append((onset, math.radians(course), speed, depth_rate, math.radians(rate)))
    return out


def leg_fields(legs, dtype) -> dict:
    """The ``observer_leg_*`` fields of a :class:`Scenario` (padded to :data:`MAX_LEGS`).

    Args:
        legs: ``None`` (no legs: the single-turn observer) or validated legs
            ``[(onset, course_rad, speed_mps, depth_rate_mps, turn_rate_rad_s), ...]``.
        dtype: floating dtype.
    """
    if legs is None:
        rows = [(NO_MANEUVER, 0.0, 0.0, 0.0, 0.0)] * MAX_LEGS
    else:
        last = legs[-1]
        rows = list(legs) + [(NO_MANEUVER, last[1], last[2], last[3], 0.0)] * (MAX_LEGS - len(legs))
    cols = list(zip(*rows, strict=True))
    return dict(
        observer_leg_onset=jnp.asarray(np.asarray(cols[0], np.int64), jnp.int32),
        observer_leg_course=jnp.asarray(np.asarray(cols[1], float), dtype),
        observer_leg_speed=jnp.asarray(np.asarray(cols[2], float), dtype),
        observer_leg_depth_rate=jnp.asarray(np.asarray(cols[3], float), dtype),
        observer_leg_turn_rate=jnp.asarray(np.asarray(cols[4], float), dtype),
    )


def scenario1(dtype=None, **overrides) -> Scenario:
    """The paper's Table 2 (non-manoeuvring target).

    Args:
        dtype: floating dtype of the leaves (``None``: the default float).
        **overrides: :func:`make_scenario` keywords replacing the table's values.

    Returns:
        :class:`Scenario` (scalar leaves).
    """
    return make_scenario(dtype=dtype, **overrides)


def scenario2(dtype=None, **overrides) -> Scenario:
    """The paper's Table 4: scenario 1 turning at 3 deg/s from 255 to 290 deg at sample 300.

    Args:
        dtype: floating dtype of the leaves (``None``: the default float).
        **overrides: :func:`make_scenario` keywords replacing the table's values.

    Returns:
        :class:`Scenario` (scalar leaves).
    """
    kwargs: dict[str, Any] = dict(maneuver_onset=300, next_course_deg=290.0, turn_rate_deg_s=3.0)
    kwargs.update(overrides)
    return make_scenario(dtype=dtype, **kwargs)


def ramp(start, end, rate, onset, samples, dt, *, angular, relative=False):
    """A quantity ramping from ``start`` towards ``end`` at ``rate`` from sample ``onset`` on.

    The one ramp of the package: the simulator's target and observer motion
    (:func:`simulate`, :func:`jaxtma.batch_sim.simulate_batch`, observer legs) and the
    noiseless integrator :func:`closest_ranges` all evaluate it. The value at sample ``k`` is
    ``start + sign(delta) min(rate max(k - onset, 0) dt, |delta|)`` with
    ``delta = end - start`` (wrapped for an angle: the shorter way round), so the value at the
    onset sample is still ``start`` and the last step is shortened to land on ``end``.

    Args:
        start: the value before the onset; an array broadcasting with ``samples``.
        end: the value the ramp moves towards (broadcasting likewise).
        rate: the ramp's rate per second (broadcasting likewise).
        onset: int32 onset sample numbers.
        samples: int32 sample numbers (any shape broadcasting with the others).
        dt: measurement interval (s); its dtype is the computation's.
        angular: wrap ``delta`` (and the value) to (-pi, pi].
        relative: return the change from ``start`` (unwrapped) instead of the value.

    Returns:
        The value (or change) at every sample, broadcast shape.
    """
    delta = geometry.wrap_angle(end - start) if angular else end - start
    elapsed = jnp.maximum(samples - onset, 0).astype(dt.dtype) * dt
    change = jnp.sign(delta) * jnp.minimum(rate * elapsed, jnp.abs(delta))
    if relative:
        return change
    value = start + change
    return geometry.wrap_angle(value) if angular else value


def observer_legs(scenario: Scenario):
    """Whether the observer follows its legs (``observer_leg_onset[..., 0] == 0``).

    Args:
        scenario: :class:`Scenario`, any leading batch axes.

    Returns:
        Bool array of the batch shape.
    """
    return scenario.observer_leg_onset[..., 0] == 0


def legs_velocity(onsets, courses, speeds, depth_rates, turn_rates, samples, dt):
    """Observer velocity along legs at ``samples`` (the module's leg convention).

    Shared by :func:`simulate` and the batch-last simulator so both run the same operations
    in the same order (the course changes are added leg by leg, from the first).

    Each of the five leg sequences holds ``MAX_LEGS`` arrays (one per leg) broadcasting with
    ``samples``.

    Args:
        onsets: int32 sample number at which the turn into each leg starts.
        courses: course of each leg (rad).
        speeds: horizontal speed of each leg (m/s), taken after the leg's onset.
        depth_rates: depth rate of each leg (m/s), taken after the leg's onset.
        turn_rates: rate of the turn into each leg (rad/s).
        samples: int32 sample numbers, e.g. ``(T,)`` or ``(T, B)``.
        dt: measurement interval (s); its dtype is the computation's.

    Returns:
        ``(vx, vy, vz)``, each of the broadcast shape of ``samples``.
    """
    course = courses[0] + jnp.zeros(samples.shape, dt.dtype)
    speed, depth_rate = speeds[0], depth_rates[0]
    for j in range(1, len(courses)):
        course = course + ramp(
            courses[j - 1], courses[j], turn_rates[j], onsets[j], samples, dt,
            angular=True, relative=True,
        )  # fmt: skip
        after = samples > onsets[j]
        speed = jnp.where(after, speeds[j], speed)
        depth_rate = jnp.where(after, depth_rates[j], depth_rate)
    course = geometry.wrap_angle(course)
    return speed * jnp.sin(course), speed * jnp.cos(course), depth_rate + jnp.zeros_like(course)


def _velocity_profile(
    speed_,
    course_,
    pitch_,
    onset,
    next_speed,
    speed_rate,
    next_course,
    turn_rate,
    next_pitch,
    pitch_rate,
    samples,
    dt,
):
    c = ramp(course_, next_course, turn_rate, onset, samples, dt, angular=True)
    s = ramp(speed_, next_speed, speed_rate, onset, samples, dt, angular=False)
    p = ramp(pitch_, next_pitch, pitch_rate, onset, samples, dt, angular=False)
    return geometry.velocity_from_course(s, c, p)


def has_maneuver(scenario: Scenario):
    """Whether the target changes course, speed or pitch during the run.

    Args:
        scenario: :class:`Scenario`, any leading batch axes.

    Returns:
        Bool array of the batch shape.
    """
    dc = jnp.abs(geometry.wrap_angle(scenario.next_course - scenario.target_course))
    ds = jnp.abs(scenario.next_speed - scenario.target_speed)
    dp = jnp.abs(scenario.next_pitch - scenario.target_pitch)
    moving = (
        ((dc > 0) & (scenario.turn_rate > 0))
        | ((ds > 0) & (scenario.speed_rate > 0))
        | ((dp > 0) & (scenario.pitch_rate > 0))
    )
    return moving & (scenario.maneuver_onset < NO_MANEUVER)


def maneuver_window(scenario: Scenario):
    """First and last sample numbers of the target manoeuvre.

    Args:
        scenario: :class:`Scenario`, any leading batch axes.

    Returns:
        ``(onset, end)`` int32 arrays; ``end`` is the first sample at which every ramping
        quantity has reached its final value (312 for scenario 2). Both are ``NO_MANEUVER``
        when there is no manoeuvre.
    """
    dtype = jnp.result_type(scenario.dt)

    def steps(delta, rate):
        dur = jnp.where(rate > 0, jnp.abs(delta) / jnp.where(rate > 0, rate, 1) / scenario.dt, 0)
        # A tolerance keeps exact multiples (35/3 is not one) from rounding up a step: 1e-9 in
        # float64; in float32 (resolution 1.2e-7, several roundings in delta / rate / dt) 1e-5
        # relative, so a turn of 30 deg at 3 deg/s ends after 10 steps in both.
        tol = 1e-9 if dtype == jnp.float64 else 1e-5 * jnp.maximum(dur, 1.0)
        return jnp.ceil(dur - tol).astype(jnp.int32)

    n = jnp.maximum(
        jnp.maximum(
            steps(
                geometry.wrap_angle(scenario.next_course - scenario.target_course),
                scenario.turn_rate,
            ),
            steps(scenario.next_speed - scenario.target_speed, scenario.speed_rate),
        ),
        steps(scenario.next_pitch - scenario.target_pitch, scenario.pitch_rate),
    )
    active = has_maneuver(scenario)
    onset = jnp.where(active, scenario.maneuver_onset, NO_MANEUVER).astype(jnp.int32)
    end = jnp.where(active, scenario.maneuver_onset + n, NO_MANEUVER).astype(jnp.int32)
    return onset, end


def turn_rates(scenario: Scenario, num_samples: int):
    """The target's true horizontal turn rate over the interval into each sample.

    Entry ``k - 1`` (sample ``k``) is ``wrap(course_k - course_{k-1}) / dt`` with the course
    of :func:`ramp` (the simulator's), so it is the ``omega`` with which a coordinated-turn
    prediction from sample ``k - 1`` rotates the velocity onto sample ``k``'s: the turn rate
    (signed, positive for a course increasing clockwise) during the turn, its shortened last
    step included, and 0 before the onset, after the turn, for entry 0 and without a
    manoeuvre. Speed and pitch changes do not enter it.

    Args:
        scenario: :class:`Scenario` of one trajectory (scalar leaves).
        num_samples: ``T`` (static).

    Returns:
        ``(T,)`` turn rates (rad/s), the dtype of ``scenario.dt``.
    """
    num_samples = check_int("num_samples", num_samples, 1)
    dt = scenario.dt
    samples = jnp.arange(0, num_samples + 1, dtype=jnp.int32)
    change = ramp(
        scenario.target_course, scenario.next_course, scenario.turn_rate,
        scenario.maneuver_onset, samples, dt, angular=True, relative=True,
    )  # fmt: skip
    # The change is unwrapped (at most pi in size), so its differences need no wrap.
    rates = (change[1:] - change[:-1]) / dt
    return rates.at[0].set(jnp.zeros((), dt.dtype))


def simulate(
    key: jax.Array, scenario: Scenario, num_samples: int, *, random_acceleration: bool = True
) -> tuple[Truth, Measurements]:
    """Simulate one engagement of ``num_samples`` samples.

    Pure and jit/vmap friendly: ``num_samples`` is static (it fixes shapes), everything else
    is traced. The dtype follows ``scenario.dt``. The key is split into an acceleration key
    and a measurement-noise key, so skipping the acceleration draw leaves the noise as it is.

    This is the readable reference. Contract with the batch simulator:
    :func:`jaxtma.batch_sim.simulate_batch` returns, for the same keys and scenarios, every
    bit of ``jax.vmap(simulate, in_axes=(0, 0, None))`` with the batch axis moved last (on
    the CPU; elsewhere equal to rounding), for straight, turning and leg-following observers
    (``tests/test_batch_sim.py``). A change to the motion here must be made there too; both
    evaluate the one ramp (:func:`ramp`) and the one leg profile (:func:`legs_velocity`).
    A straight or single-turn observer (no legs) is computed exactly as before legs existed.

    Args:
        key: PRNG key.
        scenario: the engagement parameters.
        num_samples: run length ``T`` (static).
        random_acceleration: static. ``False`` promises ``scenario.sigma_accel == 0`` (every
            scenario family states it, :func:`jaxtma.families.random_acceleration`) and skips
            the acceleration draw; the results are then bitwise those of ``True`` (the draw
            only added signed zeros: ``v + 0`` maps ``-0`` to ``+0``, kept here, and the
            positions' cumulative sums start from ``+0``, so the sign of a zero step never
            shows). With ``True`` the draw is made whatever ``sigma_accel`` is.

    Returns:
        ``(Truth, Measurements)`` with leading axis ``T``.

    Raises:
        ValueError: if ``num_samples`` is not an integer >= 1 (before anything is traced).
    """
    num_samples = check_int("num_samples", num_samples, 1)
    dtype = scenario.dt.dtype
    dt = scenario.dt
    samples = jnp.arange(1, num_samples + 1, dtype=jnp.int32)
    time = (samples - 1).astype(dtype) * dt

    observer_velocity = _velocity_profile(
        scenario.observer_speed,
        scenario.observer_course,
        scenario.observer_pitch,
        scenario.observer_turn_onset,
        scenario.observer_speed,
        jnp.zeros_like(dt),
        scenario.observer_next_course,
        scenario.observer_turn_rate,
        scenario.observer_pitch,
        jnp.zeros_like(dt),
        samples,
        dt,
    )
    legs = [
        [leaf[j] for j in range(MAX_LEGS)]
        for leaf in (
            scenario.observer_leg_onset,
            scenario.observer_leg_course,
            scenario.observer_leg_speed,
            scenario.observer_leg_depth_rate,
            scenario.observer_leg_turn_rate,
        )
    ]
    leg_velocity = jnp.stack(
        legs_velocity(legs[0], legs[1], legs[2], legs[3], legs[4], samples, dt), axis=-1
    )
    # A select: a straight observer keeps every bit of the single-turn profile.
    observer_velocity = jnp.where(observer_legs(scenario), leg_velocity, observer_velocity)
    observer_steps = jnp.cumsum(observer_velocity[:-1] * dt, axis=0)
    observer_position = scenario.observer_position + jnp.concatenate(
        [jnp.zeros((1, 3), dtype), observer_steps], axis=0
    )

    velocity = _velocity_profile(
        scenario.target_speed,
        scenario.target_course,
        scenario.target_pitch,
        scenario.maneuver_onset,
        scenario.next_speed,
        scenario.speed_rate,
        scenario.next_course,
        scenario.turn_rate,
        scenario.next_pitch,
        scenario.pitch_rate,
        samples,
        dt,
    )
    key_accel, key_noise = jax.random.split(key)
    zero = jnp.zeros((1, 3), dtype)
    if random_acceleration:
        accel = scenario.sigma_accel * jax.random.normal(key_accel, (num_samples - 1, 3), dtype)
        velocity = velocity + jnp.concatenate([zero, jnp.cumsum(accel * dt, axis=0)], axis=0)
        target_steps = jnp.cumsum(velocity[:-1] * dt + 0.5 * dt**2 * accel, axis=0)
    else:
        velocity = jnp.where(velocity == 0, jnp.zeros((), dtype), velocity)  # = velocity + 0
        # Rounded before the sum, as v dt + 0 is (a select is not fused into an FMA).
        steps = jnp.where(jnp.isnan(velocity[:-1]), velocity[:-1], velocity[:-1] * dt)
        target_steps = jnp.cumsum(steps, axis=0)
    initial = scenario.observer_position + geometry.polar_to_cartesian(
        scenario.target_range, scenario.target_bearing, scenario.target_elevation
    )
    target_position = initial + jnp.concatenate([zero, target_steps], axis=0)

    relative = target_position - observer_position
    range_, bearing_, elevation_ = geometry.cartesian_to_polar(relative)
    polar = jnp.stack([range_, bearing_, elevation_], axis=-1)
    sigmas = jnp.stack([scenario.sigma_range, scenario.sigma_bearing, scenario.sigma_elevation])
    z = polar + sigmas * jax.random.normal(key_noise, (num_samples, 3), dtype)
    z = z.at[:, 1].set(geometry.wrap_angle(z[:, 1]))

    truth = Truth(
        time=time,
        target_position=target_position,
        target_velocity=velocity,
        observer_position=observer_position,
        observer_velocity=observer_velocity,
        state=jnp.concatenate([velocity, relative], axis=-1),
        polar=polar,
    )
    return truth, Measurements(time=time, z=z, observer_position=observer_position)


def _sin_cos_small(x):
    """Sine and cosine of small angles (|x| <= 0.2 rad) by Taylor series, errors below 2e-12."""
    x2 = x * x
    sin = x * (1.0 - x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0 * (1.0 - x2 / 72.0))))
    cos = 1.0 - x2 / 2.0 * (1.0 - x2 / 12.0 * (1.0 - x2 / 30.0 * (1.0 - x2 / 56.0)))
    return sin, cos


def _rotate(sc, inc):
    s, c = sc
    si, ci = _sin_cos_small(inc)
    return s * ci + c * si, c * ci - s * si


def closest_ranges(scen: Scenario, initial_positions, num_samples: int):
    """Noiseless closest range for several initial positions sharing one motion.

    Steps the same discrete motion as :func:`simulate` (velocity at sample ``k`` used from
    ``k`` to ``k + 1``; no random acceleration; the single-turn observer: legs are not
    followed here) with a ``lax.scan`` that carries the relative displacement and rotates
    course and pitch by their per-sample increments of :func:`ramp` (small-angle series,
    valid for steps up to 0.2 rad = 11 deg per sample; the families draw at most 6 deg), so no
    trigonometric call or ``(T, 3)`` array per sample. The initial target position in
    ``scen`` is ignored. Computed in the widest enabled float.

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

    def step_of(k, start, end, rate, onset, angular):
        # The ramp's change from sample k to k + 1.
        def change(j):
            return ramp(start, end, rate, onset, j, dt, angular=angular, relative=True)

        return change(k + 1) - change(k)

    def step(carry, k):
        d, tc, tp, oc, closest, far = carry
        closest = jnp.minimum(closest, jnp.sum((r0 + d) ** 2, axis=-1))
        far = jnp.maximum(far, jnp.sum(d**2))
        speed = ramp(s.target_speed, s.next_speed, s.speed_rate, s.maneuver_onset, k, dt,
                     angular=False)  # fmt: skip
        v_t = speed * jnp.stack([tc[0] * tp[0], tc[1] * tp[0], tp[1]])
        v_o = s.observer_speed * jnp.stack([oc[0] * obs_sp[0], oc[1] * obs_sp[0], obs_sp[1]])
        d = d + (v_t - v_o) * dt
        tc = _rotate(tc, step_of(k, s.target_course, s.next_course, s.turn_rate,
                                 s.maneuver_onset, True))  # fmt: skip
        tp = _rotate(tp, step_of(k, s.target_pitch, s.next_pitch, s.pitch_rate,
                                 s.maneuver_onset, False))  # fmt: skip
        oc = _rotate(oc, step_of(k, s.observer_course, s.observer_next_course,
                                 s.observer_turn_rate, s.observer_turn_onset, True))  # fmt: skip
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
    """Smallest noiseless true range of ``scen`` over samples ``1..num_samples`` (m).

    Args:
        scen: :class:`Scenario` of one trajectory (scalar leaves).
        num_samples: ``T`` (static).

    Returns:
        Scalar range (m).
    """
    r0 = geometry.polar_to_cartesian(scen.target_range, scen.target_bearing, scen.target_elevation)
    return closest_ranges(scen, r0[None], num_samples)[0][0]


def min_range(truth: Truth):
    """Smallest true range over the run (m).

    Args:
        truth: :class:`Truth` with ``polar (..., T, 3)`` (range first).

    Returns:
        ``(...)`` range (m).
    """
    return jnp.min(truth.polar[..., 0], axis=-1)

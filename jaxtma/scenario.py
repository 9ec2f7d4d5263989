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
    "make_scenario",
    "scenario1",
    "scenario2",
    "simulate",
    "maneuver_window",
    "has_maneuver",
    "min_range",
]

#: Minimum true range the scenario families guarantee over a run (metres).
MIN_RANGE_M = 50.0
#: Onset sample used to mean "no manoeuvre".
NO_MANEUVER = 2**30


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
    dtype=None,
) -> Scenario:
    """Build a validated :class:`Scenario` from user units (degrees, metres, seconds).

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
    )


def scenario1(dtype=None, **overrides) -> Scenario:
    """The paper's Table 2 (non-manoeuvring target)."""
    return make_scenario(dtype=dtype, **overrides)


def scenario2(dtype=None, **overrides) -> Scenario:
    """The paper's Table 4: scenario 1 turning at 3 deg/s from 255 to 290 deg at sample 300."""
    kwargs: dict[str, Any] = dict(maneuver_onset=300, next_course_deg=290.0, turn_rate_deg_s=3.0)
    kwargs.update(overrides)
    return make_scenario(dtype=dtype, **kwargs)


def _ramp(start, end, rate, onset, samples, dt, *, angular):
    """Value at each sample of a quantity ramping from ``start`` to ``end`` at ``rate``."""
    delta = geometry.wrap_angle(end - start) if angular else end - start
    elapsed = jnp.maximum(samples - onset, 0).astype(dt.dtype) * dt
    change = jnp.sign(delta) * jnp.minimum(rate * elapsed, jnp.abs(delta))
    value = start + change
    return geometry.wrap_angle(value) if angular else value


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
    c = _ramp(course_, next_course, turn_rate, onset, samples, dt, angular=True)
    s = _ramp(speed_, next_speed, speed_rate, onset, samples, dt, angular=False)
    p = _ramp(pitch_, next_pitch, pitch_rate, onset, samples, dt, angular=False)
    return geometry.velocity_from_course(s, c, p)


def has_maneuver(scenario: Scenario):
    """Whether the target changes course, speed or pitch during the run (boolean array)."""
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


def simulate(
    key: jax.Array, scenario: Scenario, num_samples: int, *, random_acceleration: bool = True
) -> tuple[Truth, Measurements]:
    """Simulate one engagement of ``num_samples`` samples.

    Pure and jit/vmap friendly: ``num_samples`` is static (it fixes shapes), everything else
    is traced. The dtype follows ``scenario.dt``. The key is split into an acceleration key
    and a measurement-noise key, so skipping the acceleration draw leaves the noise as it is.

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


def min_range(truth: Truth):
    """Smallest true range over the run (m)."""
    return jnp.min(truth.polar[..., 0], axis=-1)

"""Geometry: frames, angle conventions, polar <-> Cartesian, angle wrapping, angular means.

Frame and conventions (README, "Conventions"):

* x east, y north, **z down** (depth, positive downward). This is a *left-handed* frame. It is
  kept because it leaves the paper's formulas (eqs. 31-33, 40-42) unchanged; nothing in the
  library takes a cross product, so handedness is harmless.
* Bearing ``B = atan2(rx, ry)``: clockwise from true north, in radians. Reported in degrees in
  [0, 360) only at the edges (CLI, CSV, figures).
* Elevation ``E = atan2(sqrt(rx^2 + ry^2), rz)``: measured **from the vertical (down) axis**,
  range [0, pi]. ``E = pi/2`` is the observer's depth; ``E < pi/2`` is deeper than the observer.
* Course of a velocity ``atan2(vx, vy)`` (clockwise from north); pitch ``atan2(|v_h|, vz)``,
  from the vertical, so pitch pi/2 is horizontal motion.
* All angular differences are wrapped to (-pi, pi].

All functions are pure, dtype-preserving and broadcast over leading axes; vectors live on the
last axis (shape ``(..., 3)``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from jaxtyping import Array, ArrayLike, Float

import jax.numpy as jnp

__all__ = [
    "wrap_angle",
    "wrap_to_2pi",
    "polar_to_cartesian",
    "cartesian_to_polar",
    "polar_to_cartesian_jacobian",
    "bearing",
    "elevation",
    "course",
    "speed",
    "pitch",
    "velocity_from_course",
    "weighted_angle_mean",
]

_TWO_PI = 2.0 * jnp.pi


def wrap_angle(angle: ArrayLike) -> Float[Array, "*shape"]:
    """Wrap angles to (-pi, pi].

    ``round`` based rather than ``%`` based: it is exact for the small multiples of 2*pi seen
    here and vectorises well on XLA:CPU.

    Args:
        angle: array of angles in radians, any shape.

    Returns:
        Array of the same shape and dtype, in (-pi, pi].
    """
    angle = jnp.asarray(angle)
    wrapped = angle - _TWO_PI * jnp.round(angle / _TWO_PI)
    return jnp.where(wrapped <= -jnp.pi, wrapped + _TWO_PI, wrapped)


def wrap_to_2pi(angle: ArrayLike) -> Float[Array, "*shape"]:
    """Wrap angles to [0, 2*pi) (for reporting bearings and courses).

    Args:
        angle: angles (rad), any shape.

    Returns:
        The wrapped angles, same shape.
    """
    angle = jnp.asarray(angle)
    wrapped = angle - _TWO_PI * jnp.floor(angle / _TWO_PI)
    return jnp.where(wrapped >= _TWO_PI, wrapped - _TWO_PI, wrapped)


def polar_to_cartesian(
    range_: ArrayLike, bearing_: ArrayLike, elevation_: ArrayLike
) -> Float[Array, "*shape 3"]:
    """Range, bearing, elevation to a Cartesian vector (paper eqs. 31-33).

    Args:
        range_: ``(...)`` range in metres.
        bearing_: ``(...)`` bearing in radians, clockwise from north.
        elevation_: ``(...)`` elevation in radians, from the vertical (z down) axis.

    Returns:
        ``(..., 3)`` vector ``[x, y, z]`` (east, north, down).
    """
    sin_e = jnp.sin(elevation_)
    return jnp.stack(
        [
            range_ * sin_e * jnp.sin(bearing_),
            range_ * sin_e * jnp.cos(bearing_),
            range_ * jnp.cos(elevation_),
        ],
        axis=-1,
    )


def cartesian_to_polar(
    vector: Float[ArrayLike, "*shape 3"],
) -> tuple[Float[Array, "*shape"], Float[Array, "*shape"], Float[Array, "*shape"]]:
    """Cartesian vector to (range, bearing, elevation) (paper eqs. 40-42).

    Args:
        vector: ``(..., 3)`` relative position ``[x, y, z]``.

    Returns:
        Tuple of three ``(...)`` arrays: range (m), bearing (rad, (-pi, pi]), elevation
        (rad, [0, pi]).
    """
    vector = jnp.asarray(vector)
    x, y, z = vector[..., 0], vector[..., 1], vector[..., 2]
    horizontal = jnp.hypot(x, y)
    return jnp.sqrt(horizontal**2 + z**2), jnp.arctan2(x, y), jnp.arctan2(horizontal, z)


def polar_to_cartesian_jacobian(
    range_: ArrayLike, bearing_: ArrayLike, elevation_: ArrayLike
) -> Float[Array, "*shape 3 3"]:
    """Jacobian of :func:`polar_to_cartesian` with respect to ``(range, bearing, elevation)``.

    Used to propagate the measurement noise into the initial covariance.

    Args:
        range_: ranges (m), shape ``(...)``.
        bearing_: bearings (rad, clockwise from north), same shape.
        elevation_: elevations from the vertical (rad), same shape.

    Returns:
        ``(..., 3, 3)``: rows x, y, z; columns d/dR, d/dB, d/dE.
    """
    range_ = jnp.asarray(range_)
    sb, cb = jnp.sin(bearing_), jnp.cos(bearing_)
    se, ce = jnp.sin(elevation_), jnp.cos(elevation_)
    zero = jnp.zeros_like(range_ * sb)
    rows = [
        [se * sb, range_ * se * cb, range_ * ce * sb],
        [se * cb, -range_ * se * sb, range_ * ce * cb],
        [ce + zero, zero, -range_ * se],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def bearing(vector: Float[ArrayLike, "*shape d"]) -> Float[Array, "*shape"]:
    """Bearing ``atan2(x, y)`` of ``(..., 3)`` (or ``(..., 2)``) vectors, in (-pi, pi].

    Args:
        vector: ``(..., d)`` vectors, ``d`` = 2 or 3 (x east, y north first).

    Returns:
        ``(...)`` bearings (rad, clockwise from north).
    """
    vector = jnp.asarray(vector)
    return jnp.arctan2(vector[..., 0], vector[..., 1])


def elevation(vector: Float[ArrayLike, "*shape 3"]) -> Float[Array, "*shape"]:
    """Elevation from the vertical (down) axis of ``(..., 3)`` vectors, in [0, pi].

    Args:
        vector: ``(..., 3)`` vectors (x east, y north, z down).

    Returns:
        ``(...)`` elevations (rad).
    """
    vector = jnp.asarray(vector)
    return jnp.arctan2(jnp.hypot(vector[..., 0], vector[..., 1]), vector[..., 2])


def course(velocity: Float[ArrayLike, "*shape 3"]) -> Float[Array, "*shape"]:
    """Course ``atan2(vx, vy)`` of ``(..., 3)`` velocities, clockwise from north, (-pi, pi].

    Args:
        velocity: ``(..., 3)`` velocities.

    Returns:
        ``(...)`` courses (rad).
    """
    velocity = jnp.asarray(velocity)
    return jnp.arctan2(velocity[..., 0], velocity[..., 1])


def speed(velocity: Float[ArrayLike, "*shape 3"]) -> Float[Array, "*shape"]:
    """3-D speed ``|v|`` of ``(..., 3)`` velocities.

    Args:
        velocity: ``(..., 3)`` velocities (m/s).

    Returns:
        ``(...)`` speeds (m/s).
    """
    return jnp.sqrt(jnp.sum(jnp.asarray(velocity) ** 2, axis=-1))


def pitch(velocity: Float[ArrayLike, "*shape 3"]) -> Float[Array, "*shape"]:
    """Pitch from the vertical of ``(..., 3)`` velocities (pi/2 = horizontal), in [0, pi].

    Args:
        velocity: ``(..., 3)`` velocities (z down).

    Returns:
        ``(...)`` pitches (rad).
    """
    return elevation(velocity)


def velocity_from_course(
    speed_: ArrayLike, course_: ArrayLike, pitch_: ArrayLike
) -> Float[Array, "*shape 3"]:
    """Velocity vector from speed, course and pitch (paper eqs. 23-24, 34-36, eq. 35 fixed).

    Args:
        speed_: speeds (m/s), shape ``(...)``.
        course_: courses (rad, clockwise from north), same shape.
        pitch_: pitches from the vertical (rad; pi/2 horizontal), same shape.

    Returns:
        ``(..., 3)`` velocity ``[v sin(c) sin(p), v cos(c) sin(p), v cos(p)]``.
    """
    return polar_to_cartesian(speed_, course_, pitch_)


def weighted_angle_mean(
    angles: Float[Array, "*shape m"],
    weights: Float[ArrayLike, " m"],
    reference: Float[Array, "*shape"],
) -> Float[Array, "*shape"]:
    """Weighted mean of angles, taken as offsets about a reference angle.

    The offsets ``wrap(angles - reference)`` are averaged with ``weights`` (which must sum to
    one) and added back to ``reference``, then wrapped. This is the sigma-point mean of
    bearings the filter needs: a plain weighted mean of raw bearings of a target due north
    would flip to 180 degrees.

    Args:
        angles: ``(..., m)`` angles in radians.
        weights: ``(m,)`` or broadcastable weights summing to one.
        reference: ``(...)`` reference angle, usually the central sigma point's.

    Returns:
        ``(...)`` wrapped mean angle.
    """
    offsets = wrap_angle(angles - reference[..., None])
    return wrap_angle(reference + jnp.sum(weights * offsets, axis=-1))

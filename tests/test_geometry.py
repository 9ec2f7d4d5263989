"""Tests of jaxtma.geometry against hand-computed values, numpy references and jacfwd."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import geometry

DEG = math.pi / 180.0


def _np_wrap(a):
    """Independent reference: wrap to (-pi, pi] with numpy's mod."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


# ---------------------------------------------------------------------------- wrap_angle


def test_wrap_angle_exact_boundaries():
    vals = jnp.array([math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 2 * math.pi, 0.0, -0.0])
    out = np.asarray(geometry.wrap_angle(vals))
    np.testing.assert_allclose(out, [math.pi, math.pi, math.pi, math.pi, 0.0, 0.0, 0.0], atol=1e-12)
    # -pi is excluded: it maps to +pi, never to itself.
    assert float(geometry.wrap_angle(jnp.array(-math.pi))) == pytest.approx(math.pi, abs=1e-15)
    assert float(geometry.wrap_angle(jnp.array(-math.pi + 1e-9))) == pytest.approx(
        -math.pi + 1e-9, abs=1e-14
    )


def test_wrap_angle_range_and_reference():
    rng = np.random.default_rng(0)
    a = np.concatenate(
        [
            rng.uniform(-40.0, 40.0, 5000),
            np.arange(-10, 11) * np.pi,
            np.arange(-10, 11) * np.pi + 1e-7,
            np.arange(-10, 11) * np.pi - 1e-7,
        ]
    )
    w = np.asarray(geometry.wrap_angle(jnp.asarray(a)))
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    # Same angle modulo 2 pi, and equal to the numpy reference.
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    ref = _np_wrap(a)
    diff = np.abs(w - ref)
    # Only a rounding at exactly +-pi may put the two on opposite ends of the interval.
    assert np.all((diff < 1e-12) | (np.abs(diff - 2 * np.pi) < 1e-12))
    assert np.mean(diff < 1e-12) > 0.99


def test_wrap_to_2pi_range():
    a = jnp.array([-1e-12, 0.0, 2 * math.pi, -2 * math.pi, 7.0, -0.5, math.pi])
    w = np.asarray(geometry.wrap_to_2pi(a))
    assert np.all(w >= 0.0) and np.all(w < 2 * np.pi)
    np.testing.assert_allclose(
        w[1:], [0.0, 0.0, 0.0, 7.0 - 2 * np.pi, 2 * np.pi - 0.5, np.pi], atol=1e-12
    )
    assert w[0] == pytest.approx(2 * np.pi, abs=1e-9) or w[0] == 0.0


# -------------------------------------------------------------------- polar <-> Cartesian


@pytest.mark.parametrize(
    "r,b_deg,e_deg,expected",
    [
        (3000.0, 45.0, 45.0, (1500.0, 1500.0, 3000.0 / math.sqrt(2.0))),
        (100.0, 0.0, 90.0, (0.0, 100.0, 0.0)),  # due north, same depth
        (100.0, 90.0, 90.0, (100.0, 0.0, 0.0)),  # due east
        (100.0, 180.0, 90.0, (0.0, -100.0, 0.0)),  # due south
        (100.0, -90.0, 90.0, (-100.0, 0.0, 0.0)),  # due west
        (100.0, 30.0, 0.0, (0.0, 0.0, 100.0)),  # directly below (z down)
        (100.0, 30.0, 180.0, (0.0, 0.0, -100.0)),  # directly above
        (
            200.0,
            30.0,
            60.0,
            (
                200 * math.sin(math.pi / 3) * 0.5,
                200 * math.sin(math.pi / 3) * math.cos(math.pi / 6),
                100.0,
            ),
        ),
    ],
)
def test_polar_to_cartesian_hand_values(r, b_deg, e_deg, expected):
    v = geometry.polar_to_cartesian(jnp.array(r), jnp.array(b_deg * DEG), jnp.array(e_deg * DEG))
    chex.assert_shape(v, (3,))
    np.testing.assert_allclose(np.asarray(v), expected, atol=1e-9 * max(r, 1.0))


def test_scenario1_geometry_depth():
    # Spec: scenario 1's target is 2121 m below the observer (z down).
    v = geometry.polar_to_cartesian(3000.0, 45 * DEG, 45 * DEG)
    assert float(v[2]) == pytest.approx(2121.32, abs=0.01)


def test_polar_cartesian_round_trip():
    rng = np.random.default_rng(1)
    n = 2000
    r = rng.uniform(1.0, 1e4, n)
    b = rng.uniform(-np.pi, np.pi, n)
    e = rng.uniform(1e-3, np.pi - 1e-3, n)
    v = geometry.polar_to_cartesian(jnp.asarray(r), jnp.asarray(b), jnp.asarray(e))
    chex.assert_shape(v, (n, 3))
    r2, b2, e2 = geometry.cartesian_to_polar(v)
    np.testing.assert_allclose(np.asarray(r2), r, rtol=1e-12)
    np.testing.assert_allclose(_np_wrap(np.asarray(b2) - b), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(e2), e, atol=1e-9)
    # And the other way round, from random Cartesian vectors (eqs. 40-42 by hand).
    x = rng.normal(size=(n, 3)) * 1000.0
    rr, bb, ee = geometry.cartesian_to_polar(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(rr), np.linalg.norm(x, axis=1), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(bb), np.arctan2(x[:, 0], x[:, 1]), atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(ee), np.arccos(x[:, 2] / np.linalg.norm(x, axis=1)), atol=1e-7
    )
    back = geometry.polar_to_cartesian(rr, bb, ee)
    np.testing.assert_allclose(np.asarray(back), x, atol=1e-8)


def test_cartesian_to_polar_ranges():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(5000, 3)))
    _, b, e = geometry.cartesian_to_polar(x)
    b, e = np.asarray(b), np.asarray(e)
    assert np.all(b > -np.pi) and np.all(b <= np.pi)
    assert np.all(e >= 0.0) and np.all(e <= np.pi)


def test_elevation_near_0_90_180():
    eps = 1e-7
    cases = {
        (eps, 0.0, 1.0): eps,  # nearly straight down: elevation ~ 0
        (0.0, 0.0, 1.0): 0.0,
        (1.0, 0.0, 0.0): math.pi / 2,  # same depth
        (0.0, 1.0, eps): math.pi / 2 - eps,  # a hair deeper than the observer
        (0.0, 1.0, -eps): math.pi / 2 + eps,  # a hair shallower
        (0.0, eps, -1.0): math.pi - eps,  # nearly straight up
        (0.0, 0.0, -1.0): math.pi,
    }
    for vec, expected in cases.items():
        e = geometry.elevation(jnp.asarray(vec))
        assert float(e) == pytest.approx(expected, abs=1e-13), vec
        _, _, e2 = geometry.cartesian_to_polar(jnp.asarray(vec))
        assert float(e2) == pytest.approx(expected, abs=1e-13), vec
    # Round trip at the ends of the elevation range stays accurate (atan2, not acos).
    for e0 in (1e-6, math.pi / 2, math.pi - 1e-6):
        v = geometry.polar_to_cartesian(jnp.array(1000.0), jnp.array(0.3), jnp.array(e0))
        _, _, e1 = geometry.cartesian_to_polar(v)
        assert float(e1) == pytest.approx(e0, abs=1e-12)


def test_bearing_zero_horizontal_is_finite():
    _, b, e = geometry.cartesian_to_polar(jnp.array([0.0, 0.0, 10.0]))
    assert np.isfinite(float(b)) and float(e) == 0.0


def test_polar_to_cartesian_jacobian_vs_jacfwd():
    rng = np.random.default_rng(3)

    def f(p):
        return geometry.polar_to_cartesian(p[0], p[1], p[2])

    p = jnp.asarray(
        np.stack(
            [
                rng.uniform(10, 5000, 50),
                rng.uniform(-np.pi, np.pi, 50),
                rng.uniform(0.01, np.pi - 0.01, 50),
            ],
            axis=1,
        )
    )
    J = geometry.polar_to_cartesian_jacobian(p[:, 0], p[:, 1], p[:, 2])
    chex.assert_shape(J, (50, 3, 3))
    np.testing.assert_allclose(
        np.asarray(J), np.asarray(jax.vmap(jax.jacfwd(f))(p)), rtol=1e-12, atol=1e-9
    )
    # Batched: (..., 3, 3).
    r = jnp.asarray(rng.uniform(10, 100, (4, 5)))
    Jb = geometry.polar_to_cartesian_jacobian(r, r * 0 + 0.1, r * 0 + 1.0)
    chex.assert_shape(Jb, (4, 5, 3, 3))


def test_course_speed_pitch_closed_forms():
    for c_deg in (0.0, 45.0, 90.0, 179.0, 255.0, 290.0, 359.0):
        for p_deg in (90.0, 60.0, 120.0, 10.0):
            v = geometry.velocity_from_course(
                jnp.array(10.0), jnp.array(c_deg * DEG), jnp.array(p_deg * DEG)
            )
            c, p = c_deg * DEG, p_deg * DEG
            # Eqs. 34-36, eq. 35 corrected: vy = v cos(c) sin(p).
            expected = 10.0 * np.array([np.sin(c) * np.sin(p), np.cos(c) * np.sin(p), np.cos(p)])
            np.testing.assert_allclose(np.asarray(v), expected, atol=1e-12)
            assert float(geometry.speed(v)) == pytest.approx(10.0, abs=1e-12)
            assert _np_wrap(float(geometry.course(v)) - c) == pytest.approx(0.0, abs=1e-12)
            assert float(geometry.pitch(v)) == pytest.approx(p, abs=1e-12)
    # Hand values.
    assert float(geometry.course(jnp.array([1.0, 0.0, 0.0]))) == pytest.approx(math.pi / 2)
    assert float(geometry.course(jnp.array([0.0, -1.0, 0.0]))) == pytest.approx(math.pi)
    assert float(geometry.course(jnp.array([-1.0, 0.0, 0.0]))) == pytest.approx(-math.pi / 2)
    assert float(geometry.speed(jnp.array([3.0, 4.0, 12.0]))) == pytest.approx(13.0)
    assert float(geometry.pitch(jnp.array([1.0, 0.0, 0.0]))) == pytest.approx(math.pi / 2)
    assert float(geometry.pitch(jnp.array([0.0, 0.0, 2.0]))) == pytest.approx(0.0)
    assert float(geometry.pitch(jnp.array([0.0, 0.0, -2.0]))) == pytest.approx(math.pi)
    assert float(geometry.bearing(jnp.array([-1.0, -1.0, 5.0]))) == pytest.approx(-0.75 * math.pi)
    assert float(geometry.bearing(jnp.array([1.0, 1.0]))) == pytest.approx(0.25 * math.pi)


# ----------------------------------------------------------------- weighted_angle_mean


def test_weighted_angle_mean_around_north():
    a = jnp.array([359.0, 1.0]) * DEG
    w = jnp.array([0.5, 0.5])
    for ref in (359.0, 1.0, 0.0):
        m = float(geometry.weighted_angle_mean(a, w, jnp.array(ref * DEG)))
        assert m == pytest.approx(0.0, abs=1e-12), ref
    # The plain mean would give 180 deg.
    assert float(jnp.sum(w * a)) == pytest.approx(math.pi)


def test_weighted_angle_mean_around_south_and_sigma_weights():
    # Bearings straddling +-180 deg, with sigma-point weights (central weight large, negative).
    rng = np.random.default_rng(4)
    n = 6
    alpha = 0.1
    lam = alpha**2 * n - n
    w0 = lam / (n + lam)
    wi = 0.5 / (n + lam)
    weights = np.concatenate([[w0], np.full(2 * n, wi)])
    assert weights.sum() == pytest.approx(1.0)
    centre = np.pi - rng.uniform(0, 0.01, (20, 1))
    offsets = np.concatenate([np.zeros((20, 1)), rng.normal(0, 0.01, (20, 2 * n))], axis=1)
    angles = _np_wrap(centre + offsets)
    assert np.any(angles < 0) and np.any(angles > 0)  # the set straddles +-180 deg
    m = np.asarray(
        geometry.weighted_angle_mean(
            jnp.asarray(angles), jnp.asarray(weights), jnp.asarray(angles[:, 0])
        )
    )
    expected = _np_wrap(centre[:, 0] + np.sum(weights * offsets, axis=1))
    np.testing.assert_allclose(_np_wrap(m - expected), 0.0, atol=1e-10)
    assert np.all(m > -np.pi) and np.all(m <= np.pi)


def test_weighted_angle_mean_batched_and_positive_weights():
    rng = np.random.default_rng(5)
    base = rng.uniform(-np.pi, np.pi, (7,))
    angles = _np_wrap(base[:, None] + rng.normal(0, 0.05, (7, 5)))
    w = rng.uniform(0.1, 1.0, 5)
    w = w / w.sum()
    m = geometry.weighted_angle_mean(jnp.asarray(angles), jnp.asarray(w), jnp.asarray(base))
    chex.assert_shape(m, (7,))
    # For a small spread, the circular mean (atan2 of weighted sin/cos) is close.
    circ = np.arctan2((w * np.sin(angles)).sum(-1), (w * np.cos(angles)).sum(-1))
    np.testing.assert_allclose(_np_wrap(np.asarray(m) - circ), 0.0, atol=1e-3)


# --------------------------------------------------------------- shapes, jit, vmap, dtype


def _all_fns():
    v = jnp.array([100.0, -200.0, 300.0])
    return {
        "wrap_angle": (geometry.wrap_angle, (jnp.array(4.0),), ()),
        "wrap_to_2pi": (geometry.wrap_to_2pi, (jnp.array(-1.0),), ()),
        "polar_to_cartesian": (
            geometry.polar_to_cartesian,
            (jnp.array(10.0), jnp.array(0.2), jnp.array(1.0)),
            (3,),
        ),
        "polar_to_cartesian_jacobian": (
            geometry.polar_to_cartesian_jacobian,
            (jnp.array(10.0), jnp.array(0.2), jnp.array(1.0)),
            (3, 3),
        ),
        "bearing": (geometry.bearing, (v,), ()),
        "elevation": (geometry.elevation, (v,), ()),
        "course": (geometry.course, (v,), ()),
        "speed": (geometry.speed, (v,), ()),
        "pitch": (geometry.pitch, (v,), ()),
        "velocity_from_course": (
            geometry.velocity_from_course,
            (jnp.array(10.0), jnp.array(0.2), jnp.array(1.0)),
            (3,),
        ),
        "weighted_angle_mean": (
            geometry.weighted_angle_mean,
            (jnp.array([0.1, 0.2, -0.1]), jnp.array([0.2, 0.3, 0.5]), jnp.array(0.1)),
            (),
        ),
    }


@pytest.mark.parametrize("name", list(_all_fns()))
def test_shapes_jit_vmap_dtype(name):
    fn, args, shape = _all_fns()[name]
    out = fn(*args)
    chex.assert_shape(out, shape)
    assert out.dtype == jnp.float64
    chex.assert_trees_all_close(jax.jit(fn)(*args), out, rtol=1e-12, atol=1e-12)
    batched = [jnp.stack([a, a * 1.01, a * 0.99]) for a in args]
    outb = jax.vmap(fn)(*batched)
    chex.assert_shape(outb, (3,) + shape)
    chex.assert_trees_all_close(outb[0], out, rtol=1e-12, atol=1e-12)
    args32 = [a.astype(jnp.float32) for a in args]
    out32 = fn(*args32)
    assert out32.dtype == jnp.float32, name
    chex.assert_tree_all_finite(out32)
    chex.assert_trees_all_close(out32, out.astype(jnp.float32), rtol=1e-5, atol=1e-4)


def test_jit_no_retrace_geometry():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(r, b, e):
        v = geometry.polar_to_cartesian(r, b, e)
        return geometry.cartesian_to_polar(v)

    for val in (1.0, 2.0, 3.0):
        f(jnp.array(val), jnp.array(0.1 * val), jnp.array(0.5))


def test_float32_wrap_angle_stays_in_range():
    a = jnp.asarray(np.linspace(-20.0, 20.0, 10001), dtype=jnp.float32)
    w = geometry.wrap_angle(a)
    assert w.dtype == jnp.float32
    w = np.asarray(w, dtype=np.float64)
    assert np.all(w > -np.float32(np.pi)) and np.all(w <= np.float32(np.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(np.asarray(a, np.float64)), atol=1e-5)

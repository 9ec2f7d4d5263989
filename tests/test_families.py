"""Scenario families: stated ranges, minimum true range over the run, dtype, vmappability."""

import json
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import families, scenario
from jaxtma.families import broad_family as broad_lib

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
    with pytest.raises(ValueError, match=r"maneuver\.fraction = 1\.5"):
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
        jax.jit(jax.vmap(lambda k: broad_lib._broad_general(k, T, jnp.dtype(jnp.float64))))(keys)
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
        if field in ("maneuver_onset", "observer_turn_onset", "observer_leg_onset"):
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


# --------------------------------------------------------------------------------------------
# Family files (specs)

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from jaxtma.families import spec as spec_lib  # noqa: E402


def test_scenario_presets_are_the_scenario_module_bit_for_bit():
    # Independent construction (make_scenario) of the shipped scenario1/scenario2 files.
    for name, ref in (("scenario1", scenario.scenario1()), ("scenario2", scenario.scenario2())):
        got = families.resolve(name)(jax.random.PRNGKey(3))
        for field in scenario.Scenario._fields:
            a, b = np.asarray(getattr(got, field)), np.asarray(getattr(ref, field))
            np.testing.assert_array_equal(a, b, err_msg=field)


def _numpy_paper(u, T, fraction):
    """The documented paper transforms of the 10 core uniforms (numpy, radians)."""
    d = math.pi / 180
    turning = u[:, 0] < fraction
    course = 225 * d + (285 * d - 225 * d) * u[:, 1]
    sign = np.where(u[:, 2] < 0.5, 1.0, -1.0)
    angle = 20 * d + (50 * d - 20 * d) * u[:, 3]
    lo, hi = max(3, (5 * T) // 12), max(3, (7 * T) // 12)
    onset = np.clip(np.floor(lo + (hi - lo + 1) * u[:, 4]), lo, hi).astype(np.int32)
    nxt = np.where(turning, course + sign * angle, course)
    return dict(
        target_range=2000 + 2000 * u[:, 5],
        target_bearing=15 * d + (75 * d - 15 * d) * u[:, 6],
        target_elevation=30 * d + (60 * d - 30 * d) * u[:, 7],
        target_course=course,
        target_speed=8 + 4 * u[:, 8],
        turn_rate=np.where(turning, 2 * d + (4 * d - 2 * d) * u[:, 9], 0.0),
        maneuver_onset=np.where(turning, onset, scenario.NO_MANEUVER),
        next_course=np.angle(np.exp(1j * nxt)),
    )


@pytest.mark.parametrize("name, T, fraction", [("paper", 600, 0.5), ("mixed", 300, 0.2)])
def test_paper_file_against_numpy_transforms_of_the_same_uniforms(name, T, fraction):
    fam = families.get_family(name, T, maneuver_fraction=fraction)
    keys = jax.random.split(jax.random.PRNGKey(21), 256)
    got = jax.device_get(jax.vmap(fam)(keys))
    u = np.asarray(jax.vmap(lambda k: jax.random.uniform(k, (10,), jnp.float64))(keys))
    for field, ref in _numpy_paper(u, T, fraction).items():
        if field == "maneuver_onset":
            np.testing.assert_array_equal(got.maneuver_onset, ref)
        else:  # rounding only (numpy vs XLA evaluation order): relative 1e-12
            np.testing.assert_allclose(getattr(got, field), ref, rtol=1e-12, atol=1e-15,
                                       err_msg=field)  # fmt: skip
    np.testing.assert_array_equal(got.observer_course, np.full(256, math.pi / 2))
    assert not np.any(np.asarray(scenario.observer_legs(got)))  # the straight fast path


def test_distribution_transforms_against_numpy():
    doc = {"target": {"range": {"loguniform": [100.0, 1e4]},
                      "speed": {"choice": [3.0, 5.0, 7.0]},
                      "course": {"normal": [10.0, 30.0, -20.0, 90.0]}},
           "noise": {"range": {"uniform": [2.0, 4.0]}}}  # fmt: skip
    fam = families.parse(doc)
    keys = jax.random.split(jax.random.PRNGKey(2), 512)
    got = jax.device_get(jax.vmap(fam)(keys))
    core = np.asarray(jax.vmap(lambda k: jax.random.uniform(k, (10,), jnp.float64))(keys))
    extra = np.asarray(jax.vmap(lambda k: jax.random.uniform(
        jax.random.fold_in(k, spec_lib.EXTRA_SALT), (45,), jnp.float64))(keys))  # fmt: skip
    from scipy import stats as sps

    np.testing.assert_allclose(got.target_range, 100 * 100 ** core[:, 5], rtol=1e-12)
    np.testing.assert_array_equal(got.target_speed, np.array([3.0, 5.0, 7.0])[
        np.minimum((3 * core[:, 8]).astype(int), 2)])  # fmt: skip
    tn = sps.truncnorm((-20 - 10) / 30, (90 - 10) / 30, loc=10, scale=30)
    np.testing.assert_allclose(np.degrees(got.target_course), tn.ppf(core[:, 1]), rtol=1e-9)
    np.testing.assert_allclose(got.sigma_range, 2 + 2 * extra[:, 5], rtol=1e-12)


def test_every_named_family_round_trips_through_show():
    for name in families.names():
        fam = families.resolve(name)
        if not isinstance(fam, families.Spec):
            continue
        text = families.to_toml(fam._replace(dtype=None))
        assert families.loads(text) == fam._replace(dtype=None), name
        as_json = json.dumps(families.to_dict(fam))
        assert families.loads(as_json, fmt="json") == fam._replace(dtype=None), name
        assert hash(fam) == hash(families.loads(text)._replace(dtype=fam.dtype))


def test_load_files_and_resolve(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text(families.to_toml(families.shipped("zigzag")))
    assert families.load(p) == families.shipped("zigzag")
    fam = families.resolve(str(p), 300, jnp.float32)
    assert fam.samples == 300 and fam.dtype == jnp.float32
    with pytest.raises(ValueError, match="allowed broad, mixed, paper"):
        families.resolve("nope")
    with pytest.raises(ValueError, match="cannot read"):
        families.resolve(str(tmp_path / "missing.toml"))
    (tmp_path / "bad.toml").write_text("samples = [")
    with pytest.raises(ValueError, match="not valid TOML"):
        families.load(tmp_path / "bad.toml")


def test_random_acceleration_is_stated_by_the_spec():
    assert not families.random_acceleration(families.paper)
    assert not families.random_acceleration(families.broad)
    fam = families.parse({"target": {"sigma_accel": 0.1}})
    assert families.random_acceleration(fam)
    assert float(fam(jax.random.PRNGKey(0)).sigma_accel) == pytest.approx(0.1)


def _observer_closed_form(p0, c0, speed, onset, turn, rate, T):
    """Positions of a two-leg observer: straight, a chord polygon on a circle, straight.

    The velocity at sample k is used from k to k + 1; during the turn the course after m
    steps is c0 + m d (d = rate dt, signed), so the m-th displacement of the arc part sums
    the arithmetic progression of angles in closed form.
    """
    d = math.copysign(math.radians(rate), turn)
    n_turn = round(abs(turn) / math.radians(rate))
    out = np.zeros((T, 3))
    for n in range(1, T + 1):  # position at sample n: sum of v_k for k = 1 .. n - 1
        k_last = n - 1
        straight1 = min(k_last, onset)  # samples 1..onset at c0
        m = min(max(k_last - onset, 0), n_turn)  # turn steps m = 1..M at c0 + m d
        straight2 = max(k_last - onset - n_turn, 0)  # after the turn at c0 + turn
        x = speed * straight1 * math.sin(c0)
        y = speed * straight1 * math.cos(c0)
        if m:
            f = math.sin(m * d / 2) / math.sin(d / 2)
            x += speed * f * math.sin(c0 + (m + 1) * d / 2)
            y += speed * f * math.cos(c0 + (m + 1) * d / 2)
        x += speed * straight2 * math.sin(c0 + turn)
        y += speed * straight2 * math.cos(c0 + turn)
        out[n - 1] = p0 + np.array([x, y, 0.0])
    return out


def test_two_leg_example_observer_follows_straight_legs_and_a_circular_arc():
    fam = families.resolve("two_leg", T)
    s = fam(jax.random.PRNGKey(0))
    assert bool(scenario.observer_legs(s))
    truth, _ = scenario.simulate(jax.random.PRNGKey(1), s, T, random_acceleration=False)
    ref = _observer_closed_form(np.array([0.0, 0.0, 100.0]), math.radians(90.0), 4.0, 150,
                                math.radians(-60.0), 3.0, T)  # fmt: skip
    # rounding only: 1e-9 of the 2.4 km path
    np.testing.assert_allclose(np.asarray(truth.observer_position), ref, rtol=0, atol=2.4e-6)
    course = np.degrees(np.arctan2(truth.observer_velocity[:, 0], truth.observer_velocity[:, 1]))
    np.testing.assert_allclose(course[:150], 90.0)
    np.testing.assert_allclose(course[170:], 30.0, atol=1e-9)
    # turning to port at 3 deg/s: sample 150 (the onset) still 90, sample 170 on 30
    np.testing.assert_allclose(np.diff(course[149:170]), -3.0, atol=1e-9)


def test_zigzag_legs_and_depth_rate():
    s = families.resolve("zigzag", T)(jax.random.PRNGKey(0))
    truth, _ = scenario.simulate(jax.random.PRNGKey(1), s, T, random_acceleration=False)
    v = np.asarray(truth.observer_velocity)
    course = np.degrees(np.arctan2(v[:, 0], v[:, 1]))
    # 90 deg turns at 2 deg/s from samples 100, 200, ...: 45 samples each (index = sample - 1)
    for lo, hi, c in ((0, 100, 45.0), (145, 200, -45.0), (245, 300, 45.0), (345, 400, -45.0),
                      (445, 600, 45.0)):  # fmt: skip
        np.testing.assert_allclose(course[lo:hi], c, atol=1e-9)
    np.testing.assert_array_equal(v[:400, 2], 0.0)  # level until the turn at sample 400
    np.testing.assert_allclose(v[400:, 2], 0.5)  # then diving
    z = np.asarray(truth.observer_position[:, 2])
    np.testing.assert_allclose(z[-1], 50.0 + 0.5 * (T - 401), rtol=1e-12)


_VALID = {
    "samples": 600,
    "target": {"range": {"uniform": [2000.0, 4000.0]}, "speed": 10.0},
    "maneuver": {"fraction": 0.5, "onset": {"randint": [200, 300]}, "turn_rate": 3.0},
    "observer": {"legs": [{"course": 90.0, "speed": 5.0},
                          {"start": 100, "turn": 30.0, "turn_rate": 2.0}]},
    "noise": {"bearing": 0.5},
}  # fmt: skip
# (path, malformed value, a fragment the message must contain)
_BAD_VALUES = [
    (("samples",), 2, "samples"), (("samples",), "600", "samples"),
    (("target", "range"), -5.0, "target.range"),
    (("target", "range"), {"uniform": [4000.0, 2000.0]}, "target.range.uniform"),
    (("target", "range"), {"loguniform": [0.0, 10.0]}, "target.range.loguniform"),
    (("target", "range"), {"gamma": [1.0, 2.0]}, "target.range"),
    (("target", "range"), {"normal": [1.0, -2.0, 0.5, 3.0]}, "target.range.normal"),
    (("target", "range"), {"choice": []}, "target.range.choice"),
    (("target", "speed"), True, "target.speed"), (("target", "speed"), 2e3, "target.speed"),
    (("maneuver", "fraction"), 1.5, "maneuver.fraction"),
    (("maneuver", "onset"), {"randint": [300, 200]}, "maneuver.onset.randint"),
    (("maneuver", "onset"), 2.5, "maneuver.onset"),
    (("maneuver", "turn_rate"), {"uniform": [1.0]}, "maneuver.turn_rate.uniform"),
    (("noise", "bearing"), 0.0, "noise.bearing"), (("noise", "bearing"), "x", "noise.bearing"),
    (("observer", "legs", 1, "start"), 0, "observer.legs[1].start"),
    (("observer", "legs", 1, "turn_rate"), 0.0, "observer.legs[1].turn_rate"),
    (("observer", "legs", 0, "speed"), -1.0, "observer.legs[0].speed"),
    (("observer", "legs"), [], "observer.legs"),
    (("observer", "position"), [0.0, 0.0], "observer.position"),
]  # fmt: skip
_TABLES = [(), ("target",), ("maneuver",), ("observer",), ("noise",), ("observer", "legs", 0)]


def _put(doc, path, value):
    doc = json.loads(json.dumps(doc))
    node = doc
    for p in path[:-1]:
        node = node.setdefault(p, {}) if isinstance(p, str) else node[p]
    node[path[-1]] = value
    return doc


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    case=st.one_of(
        st.tuples(st.just("value"), st.sampled_from(_BAD_VALUES)),
        st.tuples(st.just("unknown"), st.tuples(
            st.sampled_from(_TABLES),
            st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12))),
    ),
    fmt=st.sampled_from(["toml", "json"]),
)  # fmt: skip
def test_parser_refuses_malformed_files_naming_the_key(case, fmt):
    kind, what = case
    if kind == "value":
        path, value, fragment = what
        doc = _put(_VALID, path, value)
    else:
        table, key = what
        node_keys = {
            (): spec_lib._TOP,
            ("target",): spec_lib._TARGET,
            ("maneuver",): spec_lib._MANEUVER,
            ("observer",): spec_lib._OBSERVER,
            ("noise",): spec_lib._NOISE,
            ("observer", "legs", 0): spec_lib._LEG,
        }
        if key in node_keys[table]:
            key = key + "_x"
        doc = _put(_VALID, (*table, key), 1.0)
        fragment = key
    families.parse(_VALID)  # the unmodified document is valid
    text = json.dumps(doc) if fmt == "json" else _toml(doc)
    with pytest.raises(ValueError) as err:
        families.loads(text, "f", fmt)
    assert fragment in str(err.value)
    if kind == "unknown":
        assert "allowed" in str(err.value)


def _toml(doc) -> str:
    # A small writer for the test documents (tables, arrays of tables, inline values).
    out, tables = [], []
    for k, v in doc.items():
        if isinstance(v, dict) and k != "dt":
            tables.append((k, v))
        else:
            out.append(f"{k} = {spec_lib._toml_value(v)}")
    for name, table in tables:
        out.append(f"[{name}]")
        arrays = []
        for k, v in table.items():
            if isinstance(v, list) and v and all(isinstance(x, dict) and "uniform" not in x
                                                 for x in v) and k == "legs":  # fmt: skip
                arrays.append((k, v))
            else:
                out.append(f"{k} = {spec_lib._toml_value(v)}")
        for k, rows in arrays:
            for row in rows:
                out.append(f"[[{name}.{k}]]")
                out += [f"{a} = {spec_lib._toml_value(b)}" for a, b in row.items()]
    return "\n".join(out) + "\n"

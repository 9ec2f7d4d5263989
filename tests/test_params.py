"""Tests of jaxtma.params: defaults, validation messages, pytree structure, dtypes."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import _checks, detect, params
from jaxtma import params as params_lib
from jaxtma.detect import FilterConfig
from jaxtma.filters import IMM, UKF
from jaxtma.params import FilterParams, make_params


def test_defaults():
    p = make_params()
    assert isinstance(p, FilterParams)
    assert float(p.fudge) == 10.0
    assert float(p.threshold) == pytest.approx(30.578, abs=1e-3)
    assert float(p.sigma_w) == params.DEFAULT_SIGMA_W == 0.04
    assert float(p.gate_temperature) == 1.0
    assert (float(p.alpha), float(p.beta), float(p.kappa)) == (0.5, 2.0, 0.0)
    assert float(p.sigma_range) == 10.0
    assert float(p.sigma_bearing) == pytest.approx(math.radians(0.33), rel=1e-15)
    assert float(p.sigma_elevation) == pytest.approx(math.radians(0.33), rel=1e-15)
    # The EWMA detector's leaves: forgetting and per-component weights (neutral defaults).
    assert float(p.forgetting) == 0.8
    assert (float(p.weight_range), float(p.weight_bearing), float(p.weight_elevation)) == (
        1.0,
        1.0,
        1.0,
    )
    for leaf in jax.tree.leaves(p):
        chex.assert_shape(leaf, ())
        assert leaf.dtype == jnp.float64
    assert len(jax.tree.leaves(p)) == 14


def test_threshold_defaults_follow_detector_and_probability():
    assert float(make_params(detector="bearing").threshold) == pytest.approx(15.086, abs=1e-3)
    assert float(make_params(threshold_probability=0.95).threshold) == pytest.approx(
        24.996, abs=1e-3
    )
    assert float(make_params(threshold_probability=0.9999).threshold) == pytest.approx(
        44.263, abs=1e-3
    )
    assert float(make_params(detector="bearing", threshold_probability=0.95).threshold) == (
        pytest.approx(11.070, abs=1e-3)
    )
    # Window of 1 bearing-only sample: chi2(1) 99 % = 2.5758^2.
    assert float(make_params(detector="bearing", window=1).threshold) == pytest.approx(
        2.5758293035489**2, rel=1e-9
    )
    # An explicit threshold wins.
    assert float(make_params(threshold=12.5, detector="bearing").threshold) == 12.5


def test_float32_params():
    p = make_params(dtype=jnp.float32)
    for leaf in jax.tree.leaves(p):
        assert leaf.dtype == jnp.float32
    assert float(p.threshold) == pytest.approx(30.578, abs=1e-3)


@pytest.mark.parametrize(
    "field,value",
    [
        ("fudge", 0.5),
        ("fudge", float("nan")),
        ("fudge", 2e9),
        ("threshold", -1.0),
        ("threshold", 0.0),
        ("threshold", float("inf")),
        ("sigma_w", 0.0),
        ("sigma_w", -0.1),
        ("sigma_w", float("nan")),
        ("gate_temperature", 0.0),
        ("alpha", 0.0),
        ("alpha", 11.0),
        ("beta", -0.5),
        ("beta", float("nan")),
        ("kappa", -6.0),
        ("kappa", 101.0),
        ("sigma_range_m", 0.0),
        ("sigma_bearing_deg", -1.0),
        ("sigma_bearing_deg", 31.0),
        ("sigma_elevation_deg", 0.0),
    ],
)
def test_make_params_validation_names_field(field, value):
    with pytest.raises(ValueError, match=field) as info:
        make_params(**{field: value})
    assert "allowed" in str(info.value)


def test_make_params_bad_probability_and_detector():
    with pytest.raises(ValueError, match="probability"):
        make_params(threshold_probability=1.0)
    with pytest.raises(ValueError, match="probability"):
        make_params(threshold_probability=0.0)
    with pytest.raises(ValueError, match="detector"):
        make_params(detector="nope")


def test_params_are_a_pytree_for_vmap_and_grad():
    p = make_params()
    batch = jax.tree.map(lambda a: jnp.stack([a, 2 * a]), p)
    out = jax.vmap(lambda q: q.sigma_w * q.fudge)(batch)
    chex.assert_shape(out, (2,))
    chex.assert_trees_all_close(out, jnp.array([0.4, 1.6]))
    g = jax.grad(lambda q: q.sigma_w**2 * q.threshold)(p)
    assert isinstance(g, FilterParams)
    assert float(g.sigma_w) == pytest.approx(2 * 0.04 * float(p.threshold))


def test_make_bank_grid_list_and_validation():
    bank = params_lib.make_bank(UKF(), {"fudge": [1, 10, 100], "threshold": [22.307, 30.578]})
    assert params_lib.bank_size(bank) == 6
    np.testing.assert_allclose(bank.fudge, [1, 1, 10, 10, 100, 100])
    np.testing.assert_allclose(bank.threshold, [22.307, 30.578] * 3)
    np.testing.assert_allclose(bank.sigma_w, 0.04)
    listed = params_lib.make_bank(
        UKF(), [{"fudge": 5.0}, {"sigma_bearing_deg": 1.0}], base={"sigma_w": 0.1}
    )
    np.testing.assert_allclose(listed.sigma_bearing, np.radians([0.33, 1.0]))
    np.testing.assert_allclose(listed.sigma_w, [0.1, 0.1])
    assert params_lib.to_user(params_lib.UKF_SCHEMA, listed, 1)[
        "sigma_bearing_deg"
    ] == pytest.approx(1.0)
    one = params_lib.make_bank(UKF(detector="bearing"))
    np.testing.assert_allclose(one.threshold, [15.086], atol=1e-3)
    from_params = params_lib.make_bank(UKF(), {"fudge": [2.0]}, base=make_params(sigma_w=0.2))
    np.testing.assert_allclose(from_params.sigma_w, [0.2])
    with pytest.raises(ValueError, match="fudge"):
        params_lib.make_bank(UKF(), {"fudge": [0.5]})
    with pytest.raises(ValueError, match="unknown parameter 'fudg'"):
        params_lib.make_bank(UKF(), [{"fudg": 1.0}])
    with pytest.raises(ValueError, match="sigma_w"):
        params_lib.make_bank(UKF(), {"sigma_w": [-1.0]})
    with pytest.raises(ValueError, match="empty"):
        params_lib.make_bank(UKF(), [])


def test_schema_check_validates_banks_in_place():
    bank = params_lib.make_bank(UKF(), {"fudge": [1.0, 2.0, 3.0]})
    assert params_lib.check(params_lib.UKF_SCHEMA, bank) == 3
    bad = bank._replace(sigma_bearing=jnp.array([0.01, 0.6, 0.01]))  # 34 deg: out of range
    with pytest.raises(ValueError, match=r"bank member 1: sigma_bearing_deg = .* \[0.001, 30\]"):
        params_lib.check(params_lib.UKF_SCHEMA, bad)
    with pytest.raises(ValueError, match="IMMParams"):
        params_lib.check(params_lib.IMM_SCHEMA, bank)


def test_imm_bank_and_schema_round_trip():
    imm = IMM()
    bank = params_lib.make_bank(imm, {"rate_up": [1e-4, 1e-3], "sigma_w_high": [1.0]})
    assert params_lib.bank_size(bank) == 2
    np.testing.assert_allclose(bank.rate_up, [1e-4, 1e-3])
    user = params_lib.to_user(params_lib.IMM_SCHEMA, bank, 1)
    again = imm.make_params(**user)
    for f in params_lib.IMM_SCHEMA.fields:
        np.testing.assert_allclose(getattr(again, f.name), getattr(bank, f.name)[1], rtol=1e-14)


def test_threshold_follows_the_filter_value():
    assert float(UKF(detector="bearing").default_params().threshold) == pytest.approx(
        15.086, abs=1e-3
    )
    assert float(UKF(window=3).default_params().threshold) == pytest.approx(
        detect.default_threshold("full", 0.99, 3)
    )
    assert float(UKF().make_params(threshold=20.0).threshold) == 20.0


def test_make_params_defaults_are_the_schemas():
    # Every default is the schema row's (degrees converted independently here), the threshold
    # the detector's chi-square quantile.
    p = make_params()
    for f in params_lib.UKF_SCHEMA.fields:
        want = detect.default_threshold() if f.default is None else f.default
        want = math.radians(want) if f.degrees else want
        assert float(getattr(p, f.name)) == want, f.key
    with pytest.raises(ValueError, match="unknown parameter 'fudg'"):
        make_params(fudg=1.0)


def test_make_bank_replaces_leaves_of_a_container_base_without_a_unit_round_trip():
    # A leaf whose degrees round trip is not exact: the old make_bank changed its last bit.
    rad = next(v for v in np.linspace(0.001, 0.5, 997) if math.radians(math.degrees(v)) != v)
    base = UKF().make_params()._replace(sigma_bearing=jnp.asarray(rad))
    bank = params_lib.make_bank(UKF(), [{}, {"fudge": 3.0}, {"sigma_bearing_deg": 1.0}], base=base)
    assert float(bank.sigma_bearing[0]) == rad and float(bank.sigma_bearing[1]) == rad
    assert float(bank.sigma_bearing[2]) == math.radians(1.0)
    np.testing.assert_array_equal(bank.fudge, [10.0, 3.0, 10.0])
    with pytest.raises(ValueError, match="bank member 1: unknown parameter 'fudg'"):
        params_lib.make_bank(UKF(), [{}, {"fudg": 1.0}], base=base)
    with pytest.raises(ValueError, match="bank member 0: fudge = 0.5 is out of range"):
        params_lib.make_bank(UKF(), [{"fudge": 0.5}], base=base)
    with pytest.raises(ValueError, match="base: sigma_w"):
        params_lib.make_bank(UKF(), None, base=base._replace(sigma_w=jnp.asarray(-1.0)))


def test_float_dtype_refuses_integers():
    with pytest.raises(ValueError, match="dtype"):
        _checks.float_dtype(jnp.int32)
    with pytest.raises(ValueError, match="dtype"):
        UKF().make_params(dtype=jnp.int32)


def test_make_params_threshold_follows_a_given_filter_or_refuses_a_mismatch():
    # make_params() + FilterConfig(detector="bearing") silently applied the 15-dof threshold
    # (30.578) to a 5-dof statistic (issue 10, item 12): with the filter given, it follows it.
    bearing = UKF(detector="bearing")
    assert float(make_params(filter=bearing).threshold) == pytest.approx(15.086, abs=1e-3)
    assert float(make_params(filter=FilterConfig(detector="bearing", window=4)).threshold) == (
        pytest.approx(detect.default_threshold("bearing", 0.99, 4))
    )
    assert float(make_params(filter=bearing, threshold=20.0).threshold) == 20.0
    with pytest.raises(ValueError, match="detector = 'off' contradicts filter.detector"):
        make_params(filter=bearing, detector="off")
    with pytest.raises(ValueError, match="window = 7 contradicts filter.window"):
        make_params(filter=bearing, window=7)
    with pytest.raises(ValueError, match="filter = IMM"):
        make_params(filter=IMM())
    # Every other path derives the threshold from the filter value that runs it.
    bank = params_lib.make_bank(bearing, {"fudge": [1.0, 10.0]})
    np.testing.assert_allclose(np.asarray(bank.threshold), 15.086, atol=1e-3)


def test_make_params_names_threshold_probability_and_refuses_non_numbers():
    with pytest.raises(ValueError, match=r"^threshold_probability = 1.5 is out of range"):
        make_params(threshold_probability=1.5)
    for value in ("x", [1, 2], {"a": 1}):
        with pytest.raises(ValueError, match=r"^fudge = .*must be a number, allowed \[1, 1e\+09\]"):
            make_params(fudge=value)
    with pytest.raises(ValueError, match="window = 2.5 is out of range"):
        make_params(window=2.5)
    with pytest.raises(ValueError, match="out of range"):
        make_params(fudge=10**401)  # no OverflowError


def test_make_bank_and_check_pairing_name_the_argument():
    from jaxtma.filters import IMM, UKF
    from jaxtma.params import check_pairing, make_bank

    with pytest.raises(ValueError, match=r"filter must be a filter value .*got 'ukf'"):
        make_bank("ukf", {"fudge": [1.0]})
    with pytest.raises(ValueError, match=r"bank must be FilterParams for UKF\(\) \(make_bank"):
        check_pairing(UKF(), {"fudge": 1.0}, name="bank", hint="make_bank(filter, ...)")
    with pytest.raises(ValueError, match=r"params must be IMMParams for IMM\(\)"):
        check_pairing(IMM(), make_params())
    check_pairing(UKF(), make_params())  # the right pair passes

"""The general checks (jaxtma._checks): integers, dtypes, shortened reprs and static options."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from jaxtma._checks import Option, Options, check_int, float_dtype, short


@given(st.integers(-(10**6), 10**6), st.integers(-100, 100), st.integers(0, 100))
def test_check_int_accepts_exactly_the_range(value, low, span):
    high = low + span
    if low <= value <= high:
        assert check_int("n", value, low, high) == value
        assert check_int("n", np.int64(value), low, high) == value
    else:
        with pytest.raises(ValueError, match=rf"n = {value} is out of range: allowed integer"):
            check_int("n", value, low, high)


@pytest.mark.parametrize("value", [True, 2.0, "3", None, [1]])
def test_check_int_refuses_non_integers(value):
    with pytest.raises(ValueError, match="allowed integer >= 0"):
        check_int("n", value, 0)


def test_float_dtype_and_short():
    assert float_dtype(jnp.float32) == jnp.dtype("float32")
    with pytest.raises(ValueError, match="dtype = 'int32': allowed float32, float64"):
        float_dtype(jnp.int32)
    assert short("ab") == "'ab'" and short("x" * 38) == repr("x" * 38)
    assert short(10**400) == "1" + "0" * 27 + "...(401 chars)"


@given(st.one_of(st.text(max_size=8), st.integers(), st.none()))
def test_options_check_choices_and_ranges(value):
    opts = Options((Option("form", "a", ("a", "b")), Option("count", 1, low=1, high=5)))
    assert opts.names() == ("form", "count") and opts.option("count").default == 1
    if value in ("a", "b"):
        assert opts.option("form").check(value) == value
    else:
        with pytest.raises(ValueError, match=r"form = .*: allowed \('a', 'b'\)"):
            opts.option("form").check(value)
    ok = isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= 5
    if ok:
        assert opts.option("count").check(value) == value
    else:
        with pytest.raises(ValueError, match=r"count = .* allowed integer \[1, 5\]"):
            opts.option("count").check(value)
    with pytest.raises(ValueError, match="unknown option 'size'; allowed: form, count"):
        opts.option("size")

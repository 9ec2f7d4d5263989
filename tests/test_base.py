"""The filter contract (jaxtma.filters.base): value semantics, the protocol members every
filter value has, init/step equal to run, and the measurement checks made before tracing."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import scenario
from jaxtma.detect import FilterConfig
from jaxtma.filters import EKF, IMM, UKF, Vmapped, base
from jaxtma.scenario import Measurements

DEG = math.pi / 180.0
SLOW = pytest.mark.slow
SR, SB, SE = 10.0, 0.33 * DEG, 0.33 * DEG
R = jnp.diag(jnp.array([SR**2, SB**2, SE**2]))


SR, SB, SE = 10.0, 0.33 * DEG, 0.33 * DEG


def _meas(T=10):
    t = np.arange(T, dtype=np.float64)
    z = np.tile([3000.0, 0.7, 0.8], (T, 1))
    return Measurements(jnp.asarray(t), jnp.asarray(z), jnp.zeros((T, 3)))


@pytest.mark.parametrize(
    "change, pattern",
    [
        (lambda m: m._replace(time=m.time[:-1]), r"time has shape \(9,\) but z has \(10, 3\)"),
        (lambda m: m._replace(z=m.z[:, :2]), r"z has shape \(10, 2\): allowed \(T, 3\)"),
        (
            lambda m: m._replace(observer_position=m.observer_position[:5]),
            r"observer_position has shape \(5, 3\)",
        ),
        (lambda m: m._replace(z=m.z.astype(jnp.int32)), r"z has dtype int32: allowed float32"),
        (lambda m: m._replace(time=m.time.at[4].set(jnp.nan)), r"time at sample 5 is nan"),
        (
            lambda m: m._replace(observer_position=m.observer_position.at[7, 1].set(jnp.nan)),
            r"observer_position at sample 8 .* must be finite",
        ),
        (lambda m: m._replace(time=m.time.at[3].set(1.0)), r"time at sample 4 is 1.0, not after"),
    ],
)
def test_run_refuses_bad_measurements_before_tracing(change, pattern):
    bad = change(_meas())
    for filt in (UKF(), EKF(), IMM()):
        with pytest.raises(ValueError, match=pattern):
            filt.run(filt.default_params(), bad)
    with pytest.raises(ValueError, match=pattern):
        base.validate_measurements(bad)


def test_missing_measurements_and_traced_inputs_are_allowed():
    m = _meas()
    m = m._replace(z=m.z.at[3, 1].set(jnp.nan).at[5].set(jnp.inf))  # "not measured"
    assert base.validate_measurements(m) is m
    # Under jit the values are unknown: shapes and dtypes are still checked, values are not.
    jax.jit(lambda mm: base.validate_measurements(mm).z)(m._replace(time=m.time.at[2].set(0.0)))
    with pytest.raises(ValueError, match="time has shape"):
        jax.jit(lambda mm: base.validate_measurements(mm).z)(m._replace(time=m.time[:3]))
    # Batched (histories): the trajectory is named.
    b = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), _meas())
    b = b._replace(time=b.time.at[1, 6].set(jnp.inf))
    with pytest.raises(ValueError, match=r"sample 7 of trajectory \(1,\)"):
        UKF().histories(UKF().default_params(), b)


def test_filter_values_are_hashable_and_typed():
    assert UKF() == UKF() and hash(UKF()) == hash(UKF())
    # Equal fields, other filter: never equal (jit would otherwise share compiled functions).
    assert UKF() != EKF() and hash(UKF()) != hash(EKF())
    assert UKF() != FilterConfig() and UKF(min_on=2) != UKF()
    assert len({UKF(), EKF(), IMM(), Vmapped(UKF()), Vmapped(EKF())}) == 5
    assert UKF()._replace(gate="soft") == UKF(gate="soft")
    assert isinstance(UKF()._replace(gate="soft"), UKF)
    # Static arguments: one compile per value, reused for an equal value.
    traces = []
    g = jax.jit(lambda filt, x: (traces.append(filt), x)[1], static_argnums=0)
    g(UKF(), 1.0), g(UKF(), 2.0), g(EKF(), 3.0)
    assert traces == [UKF(), EKF()]


@pytest.mark.parametrize("filt", [UKF(), EKF(), IMM()])
def test_protocol_init_step_equals_run(filt):
    _, meas = scenario.simulate(jax.random.PRNGKey(2), scenario.scenario2(), 30)
    params = filt.default_params()
    est, info = jax.jit(filt.run)(params, meas)
    state = filt.init(params, jnp.float64)
    step = jax.jit(filt.step)
    xs = []
    for k in range(30):
        state, (e, _) = step(params, state, (meas.time[k], meas.z[k], meas.observer_position[k]))
        xs.append(e.x)
    np.testing.assert_allclose(np.stack(xs), np.asarray(est.x), rtol=1e-12, atol=1e-12)


def test_every_filter_value_has_the_driven_members():
    # Driven's declared attributes and methods, read from the protocol itself.
    members = [m for m in vars(base.Driven) if not m.startswith("_")]
    members += [m for m in base.Driven.__annotations__ if not m.startswith("_")]
    members += [m for m in vars(base.Filter) if not m.startswith("_")]
    members += list(base.Filter.__annotations__)
    assert {"kind", "gate_source", "truth_margin", "summaries", "run", "schema"} <= set(members)
    for filt in (UKF(), EKF(), IMM(), Vmapped(UKF()), Vmapped(IMM())):
        missing = [m for m in members if not hasattr(filt, m)]
        assert not missing, (filt, missing)


def test_imm_run_declares_gates_and_refuses_them():
    _, meas = scenario.simulate(jax.random.PRNGKey(2), scenario.scenario2(), 20)
    p = IMM().default_params()
    a = IMM().run(p, meas, None)
    chex.assert_trees_all_equal(a, IMM().run(p, meas))
    with pytest.raises(ValueError, match="gates: the IMM has no gate to replace"):
        IMM().run(p, meas, jnp.zeros(20))

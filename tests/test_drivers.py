"""The drivers (jaxtma.filters.drivers): the scan driver, the chunked stream (bit for bit the
one-shot run), the Vmapped wrapper and the ReferenceFilter defaults."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import models, scenario
from jaxtma.detect import FilterConfig
from jaxtma.filters import EKF, IMM, UKF, Vmapped, drivers, ukf
from jaxtma.params import make_params
from jaxtma.scenario import Measurements

DEG = math.pi / 180.0
SLOW = pytest.mark.slow
SR, SB, SE = 10.0, 0.33 * DEG, 0.33 * DEG
R = jnp.diag(jnp.array([SR**2, SB**2, SE**2]))


_runs = {}


def _run(filt, params, meas):
    if filt not in _runs:
        _runs[filt] = jax.jit(lambda p, m, f=filt: f.run(p, m))
    return _runs[filt](params, meas)


def _long(T=300, dtype=jnp.float64):
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.5, 2.0, T))
    v = np.array([3.0, -7.0, 0.2])
    obs = t[:, None] * np.array([5.0, 0.0, 0.0])
    rel = np.array([1500.0, 2000.0, 800.0]) + t[:, None] * v - obs
    z = np.asarray(models.measure(jnp.asarray(np.concatenate([np.zeros((T, 3)), rel], 1))))
    z = z + np.array([SR, SB, SE]) * rng.standard_normal((T, 3))
    z[[i for i in (7, 40, 41, 150) if i < T], 1] = np.nan  # missing samples
    return Measurements(*(jnp.asarray(a, dtype) for a in (t, z, obs)))


@pytest.mark.parametrize(
    "filt, dtype",
    [
        (UKF(), jnp.float64),
        (IMM(), jnp.float64),
        pytest.param(UKF(detector="bearing", gate="soft", min_on=3), jnp.float64, marks=SLOW),
        pytest.param(EKF(), jnp.float64, marks=SLOW),
        pytest.param(UKF(), jnp.float32, marks=SLOW),
    ],
)
def test_stream_equals_one_shot_run_bit_for_bit(filt, dtype):
    meas = _long(dtype=dtype)
    L = 64  # 300 rows: 4 full chunks and a padded fifth
    params = filt.default_params(dtype)
    one = _run(filt, params, meas)
    chunks = [jax.tree_util.tree_map(lambda a, i=i: a[i : i + L], meas) for i in range(0, 300, L)]
    parts = list(drivers.stream_filter(filt, params, chunks, chunk_length=L))
    assert len(parts) == 5
    got = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)
    leaves = zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(got), strict=True)
    for a, b in leaves:
        np.testing.assert_array_equal(np.asarray(a), b)
    assert np.isnan(np.asarray(meas.z)[7, 1]) and not np.asarray(one[1].fused)[7]


def test_stream_refuses_bad_chunking():
    meas = _long(40)
    head = jax.tree_util.tree_map(lambda a: a[:10], meas)
    tail = jax.tree_util.tree_map(lambda a: a[10:30], meas)
    p = UKF().default_params()
    with pytest.raises(ValueError, match="only the last chunk may be short"):
        list(drivers.stream_filter(UKF(), p, [head, tail], chunk_length=20))
    with pytest.raises(ValueError, match="chunk 0 has 40 samples: allowed at most 20"):
        list(drivers.stream_filter(UKF(), p, [meas], chunk_length=20))


def test_vmapped_delegates_and_keeps_the_protocol():
    v = Vmapped(UKF(detector="bearing"))
    assert v.kind == "ukf" and v.schema is UKF().schema
    chex.assert_trees_all_close(v.default_params(), UKF(detector="bearing").default_params())
    assert v.with_gate("soft") == Vmapped(UKF(detector="bearing", gate="soft"))
    assert v.differentiable == v and UKF().differentiable == Vmapped(UKF())
    assert IMM().differentiable == IMM()


def test_scan_driver_and_run_agree():
    _, meas = scenario.simulate(jax.random.PRNGKey(1), scenario.scenario1(), 40)
    params = make_params()
    a = jax.jit(UKF().run)(params, meas)
    b = jax.jit(lambda p, m: ukf.run_filter(p, m, FilterConfig()))(params, meas)
    chex.assert_trees_all_equal(a, b)
    # The batched reference is vmap over trajectories of the same per-trajectory run.
    batch = jax.tree_util.tree_map(lambda v: jnp.stack([v, v]), meas)
    h = jax.jit(Vmapped(UKF()).histories)(params, batch)
    chex.assert_trees_all_close(jax.tree_util.tree_map(lambda v: v[1], h), a, rtol=1e-12)


def test_vmapped_delegates_what_it_does_not_change():
    inner = UKF(gate_source="truth", truth_margin=2, statistic="ewma")
    v = Vmapped(inner)
    assert (v.gate_source, v.truth_margin) == ("truth", 2)
    assert v.tuned_names == inner.tuned_names and v.search_names == inner.search_names
    assert v.config_options is inner.config_options and v.kind == "ukf"
    assert v.validate() is v and isinstance(v.with_gate("soft"), Vmapped)
    with pytest.raises(AttributeError):
        v.no_such_member  # noqa: B018
    import copy
    import pickle

    assert copy.deepcopy(v) == v and pickle.loads(pickle.dumps(v)) == v


def test_truth_gates_follow_the_declared_gate_source():
    scen = scenario.scenario2()
    assert drivers.truth_gates(IMM(), scen, 400, jnp.float64) is None
    assert drivers.truth_gates(UKF(), scen, 400, jnp.float64) is None
    g = np.asarray(drivers.truth_gates(UKF(gate_source="truth", truth_margin=2), scen, 400,
                                       jnp.float64))  # fmt: skip
    # On at samples onset .. end + margin - 1 (1-based) of the scenario's manoeuvre window.
    onset, end = (int(v) for v in scenario.maneuver_window(scen))
    assert np.flatnonzero(g).tolist() == list(range(onset - 1, end + 2 - 1))


def test_reference_filter_defaults():
    # IMM takes ReferenceFilter's defaults: no gate form, parameters from its schema alone.
    assert IMM().with_gate("soft") == IMM() and IMM().differentiable == IMM()
    with pytest.raises(ValueError, match="gate = 'sharp': allowed"):
        IMM().with_gate("sharp")
    chex.assert_trees_all_equal(
        IMM().default_params(), IMM().make_params(**{f.key: f.default for f in IMM().schema.fields})
    )
    with pytest.raises(ValueError, match="update = 'kf': allowed"):
        IMM(update="kf").validate()


def test_stream_validates_each_chunk_unless_the_caller_has(monkeypatch):
    # jaxtma.io.tracks.track_log passes validated=True: iter_log has checked every row.
    meas = _long(20)
    p = UKF().default_params()
    calls = []
    real = drivers.validate_measurements

    def counting(m, **kwargs):
        calls.append(kwargs.get("name"))
        return real(m, **kwargs)

    monkeypatch.setattr(drivers, "validate_measurements", counting)
    list(drivers.stream_filter(UKF(), p, [meas], chunk_length=20))
    assert calls == ["chunk 0"]
    calls.clear()
    list(drivers.stream_filter(UKF(), p, [meas], chunk_length=20, validated=True))
    assert calls == []

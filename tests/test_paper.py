"""Tests of the paper experiment (jaxtma.paper): the reproduction, its tables, its pinned bits."""

import json

import chex
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma.experiments import paper
from jaxtma.filters import UKF
from jaxtma.params import make_params


def test_sample_percentile_is_integral_where_possible_and_null_when_censored():
    samples = np.array([10, 20, 30, 40, 601])
    converged = np.array([True, True, True, True, False])
    median = paper.sample_percentile(samples, converged, 50)
    assert median == 30 and isinstance(median, int)
    assert paper.sample_percentile(samples, converged, 90) is None  # between 40 and censored
    assert paper.sample_percentile([5, 6, 9, 9], [True] * 4, 50) == 7.5


def test_reproduce_scenario_shapes_and_single_run_consistency():
    result = paper.reproduce_scenario(2, UKF(), make_params(), seed=3, runs=6, num_samples=330)
    chex.assert_shape(result.mc_sample, (6, 4))
    chex.assert_shape(result.mc_error_percentiles, (3, 330, 3))
    chex.assert_shape(result.single_errors, (330, 3))
    assert result.maneuvering and result.onset == 300
    # Percentile bands are ordered (from sample 2: no estimate, no error at sample 1).
    p5, p50, p95 = result.mc_error_percentiles[:, 1:]
    assert np.all(p5 <= p50 + 1e-12) and np.all(p50 <= p95 + 1e-12)
    # The total is the union: never earlier than any single quantity where all converged.
    conv = result.mc_converged.all(axis=1)
    assert np.all(result.mc_sample[conv, 3] == result.mc_sample[conv, :3].max(axis=1))
    # k0 for the manoeuvring scenario is the onset.
    assert np.all(result.mc_sample >= 300)
    assert result.mc_nonfinite == 0


def test_table_row_json_shape():
    result = paper.reproduce_scenario(1, UKF(), make_params(), seed=0, runs=4, num_samples=330)
    row = paper.table_row(result)
    assert row["id"] == 1 and row["maneuvering"] is False
    assert row["paper"] == {"course": 28, "speed": 25, "elevation": 3, "total": 28}
    for key in ("median", "p10", "p90", "fraction_converged"):
        assert set(row["monte_carlo"][key]) == {"course", "speed", "elevation", "total"}
    assert row["monte_carlo"]["runs"] == 4
    json.dumps(row)  # plain JSON types only


def test_paper_float32_smoke():
    params = make_params(dtype=jnp.float32)
    result = paper.reproduce_scenario(
        1, UKF(), params, seed=0, runs=3, num_samples=330, dtype=jnp.float32
    )
    assert result.mc_nonfinite == 0
    assert result.single_estimate.dtype == np.float32
    assert np.all(result.mc_converged[:, 3])


@pytest.mark.parametrize("sid", [1, 2])
def test_default_filter_converges_near_paper(sid):
    """Small Monte Carlo: medians in the documented neighbourhood of the paper's tables."""
    result = paper.reproduce_scenario(sid, UKF(), make_params(), seed=11, runs=48, num_samples=600)
    median = paper.sample_percentile(result.mc_sample[:, 3], result.mc_converged[:, 3], 50)
    if sid == 1:
        assert 28 * 0.6 <= median <= 28 * 1.4
    else:
        assert 300 < median <= 400
    assert result.mc_converged[:, 3].mean() >= 0.95


# The one regression check pinned to the code's own output: the paper reproduction at seed 0
# must stay bitwise identical (values of the first release, unchanged since).
PINNED = {
    1: ([10, 9, 3, 10], [22, 21, 19, 11, 14, 17, 21, 23, 20, 25, 21, 15],
        [-9.630593056939071, -2.557153491747914, 0.1467034145059179, -7281.18536670441,
         -45.94456562625525, 2120.755640171129]),
    2: ([384, 300, 300, 384], [377, 389, 353, 376, 451, 393, 391, 384, 388, 392, 378, 379],
        [-9.359449542522215, 3.44842662521078, 0.14853837768886308, -7206.66969786718,
         1718.6932369660678, 2120.686759618795]),
}  # fmt: skip


@pytest.mark.parametrize("sid", [1, 2])
def test_paper_reproduction_is_pinned_bitwise(sid):
    r = paper.reproduce_scenario(sid, UKF(), make_params(), seed=0, runs=12, num_samples=600)
    single, mc_total, last = PINNED[sid]
    assert r.single_sample.tolist() == single
    assert r.mc_sample[:, 3].tolist() == mc_total
    assert r.single_estimate[-1].tolist() == last  # exact floats


def test_error_percentiles_and_single_errors_exclude_sample_1():
    # No estimate exists at sample 1: it must not appear in the figures' median and band
    # (issue 10, item 13); the convergence table does not change.
    result = paper.reproduce_scenario(1, UKF(), make_params(), seed=0, runs=4, num_samples=330)
    assert np.all(np.isnan(result.mc_error_percentiles[:, 0])) and np.all(
        np.isnan(result.single_errors[0])
    )
    assert np.all(np.isfinite(result.mc_error_percentiles[:, 1:]))
    assert np.all(np.isfinite(result.single_errors[1:]))

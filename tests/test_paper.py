"""Tests of the paper experiment (jaxtma.paper): the reproduction, its tables, its pin."""

import json
import os
import subprocess
import sys
from pathlib import Path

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
    # The pinned check's shapes (12 runs of 600 samples): one compiled block serves the file.
    result = paper.reproduce_scenario(2, UKF(), make_params(), seed=3, runs=12, num_samples=600)
    chex.assert_shape(result.mc_sample, (12, 4))
    chex.assert_shape(result.mc_error_percentiles, (3, 600, 3))
    chex.assert_shape(result.single_errors, (600, 3))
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
    result = paper.reproduce_scenario(1, UKF(), make_params(), seed=5, runs=12, num_samples=600)
    row = paper.table_row(result)
    assert row["id"] == 1 and row["maneuvering"] is False
    assert row["paper"] == {"course": 28, "speed": 25, "elevation": 3, "total": 28}
    for key in ("median", "p10", "p90", "fraction_converged"):
        assert set(row["monte_carlo"][key]) == {"course", "speed", "elevation", "total"}
    assert row["monte_carlo"]["runs"] == 12
    json.dumps(row)  # plain JSON types only


@pytest.mark.slow  # its own float32 compilations (~35 s): the default run stays near 10 min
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
    # Blocks of 12: the pinned check's compiled shape.
    result = paper.reproduce_scenario(
        sid, UKF(), make_params(), seed=11, runs=48, num_samples=600, block_size=12
    )
    median = paper.sample_percentile(result.mc_sample[:, 3], result.mc_converged[:, 3], 50)
    if sid == 1:
        assert 28 * 0.6 <= median <= 28 * 1.4
    else:
        assert 300 < median <= 400
    assert result.mc_converged[:, 3].mean() >= 0.95


# The one regression check pinned to the code's own output: the paper reproduction at seed 0.
#
# What "bitwise" means here. On one machine with the same software the reproduction is bitwise
# repeatable, and every integer it reports (convergence samples, gate counts, and so the printed
# tables) is the same on every machine. Its floats are not: XLA's CPU backend compiles for the
# host's instruction set (vector width, FMA contraction), so the same program rounds differently
# on another CPU. Measured: the last estimate moves by up to about 2e-13 relative between this
# machine's native code and `XLA_FLAGS=--xla_cpu_max_isa=SSE4_2` (or AVX), with every integer
# unchanged. So integers are pinned exactly and floats to FLOAT_RTOL: far above the cross-CPU
# rounding, far below any real change of the algorithm (a changed constant, a dropped term or one
# more step moves them by 1e-6 or more). test_paper_reproduction_is_pinned_under_isa_caps runs
# this check again with the instruction set capped.
FLOAT_RTOL = 1e-10

PINNED = {
    1: {
        "single": [10, 9, 3, 10],
        "mc": [[22, 13, 3, 22], [21, 21, 3, 21], [15, 19, 3, 19], [11, 8, 3, 11],
               [14, 14, 3, 14], [17, 14, 3, 17], [21, 16, 3, 21], [23, 11, 3, 23],
               [20, 13, 3, 20], [25, 13, 3, 25], [21, 20, 3, 21], [9, 15, 3, 15]],
        "gated_samples": 50,
        "last": [-9.630593056939071, -2.557153491747914, 0.1467034145059179, -7281.18536670441,
                 -45.94456562625525, 2120.755640171129],
    },
    2: {
        "single": [384, 300, 300, 384],
        "mc": [[377, 300, 300, 377], [389, 300, 300, 389], [353, 300, 300, 353],
               [376, 300, 300, 376], [451, 300, 300, 451], [393, 300, 300, 393],
               [391, 300, 300, 391], [384, 300, 300, 384], [388, 300, 300, 388],
               [392, 300, 300, 392], [378, 300, 300, 378], [379, 300, 300, 379]],
        "gated_samples": 356,
        "last": [-9.359449542522215, 3.44842662521078, 0.14853837768886308, -7206.66969786718,
                 1718.6932369660678, 2120.686759618795],
    },
}  # fmt: skip
PINNED_RUNS, PINNED_SAMPLES = 12, 600


@pytest.mark.parametrize("sid", [1, 2])
def test_paper_reproduction_is_pinned(sid):
    r = paper.reproduce_scenario(
        sid, UKF(), make_params(), seed=0, runs=PINNED_RUNS, num_samples=PINNED_SAMPLES
    )
    pin = PINNED[sid]
    # Integers: exactly, on every CPU.
    assert r.single_sample.tolist() == pin["single"]
    assert r.mc_sample.tolist() == pin["mc"]
    assert bool(np.all(r.mc_converged)) and r.mc_repairs == 0 and r.mc_nonfinite == 0
    assert round(r.mc_gate_fraction * PINNED_RUNS * PINNED_SAMPLES) == pin["gated_samples"]
    # Floats: to FLOAT_RTOL (see above), never bit for bit across CPUs.
    np.testing.assert_allclose(r.single_estimate[-1], pin["last"], rtol=FLOAT_RTOL, atol=0)


@pytest.mark.slow
@pytest.mark.parametrize("isa", ["SSE4_2", "AVX"])
def test_paper_reproduction_is_pinned_under_isa_caps(isa):
    """The pin holds when XLA compiles for an older CPU (another machine's rounding)."""
    env = {**os.environ, "XLA_FLAGS": f"--xla_cpu_max_isa={isa}"}
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider",
         f"{__file__}::test_paper_reproduction_is_pinned"],
        env=env, capture_output=True, text=True, timeout=600, cwd=Path(__file__).parent.parent,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "2 passed" in proc.stdout


def test_error_percentiles_and_single_errors_exclude_sample_1():
    # No estimate exists at sample 1: it must not appear in the figures' median and band
    # (issue 10, item 13); the convergence table does not change.
    result = paper.reproduce_scenario(1, UKF(), make_params(), seed=0, runs=12, num_samples=600)
    assert np.all(np.isnan(result.mc_error_percentiles[:, 0])) and np.all(
        np.isnan(result.single_errors[0])
    )
    assert np.all(np.isfinite(result.mc_error_percentiles[:, 1:]))
    assert np.all(np.isfinite(result.single_errors[1:]))

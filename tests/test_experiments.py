"""The experiments package (jaxtma.experiments): built on the library, never imported by it."""

import ast
import re
import warnings
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtma
from jaxtma import experiments, montecarlo, scenario
from jaxtma.experiments import paper
from jaxtma.filters import CTUKF, EKF, UKF, Vmapped
from jaxtma.params import make_params

PACKAGE = Path(jaxtma.__file__).parent


def _imports(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            yield node.module
            yield from (f"{node.module}.{a.name}" for a in node.names)


def test_the_library_never_imports_the_experiments():
    # Only the CLI (the edge) and the package's own re-export may name them.
    library = [
        p
        for p in PACKAGE.rglob("*.py")
        if not {"experiments", "cli"} & set(p.relative_to(PACKAGE).parts)
        and p != PACKAGE / "__init__.py"
    ]
    assert len(library) > 10
    offenders = {
        str(p.relative_to(PACKAGE))
        for p in library
        for name in _imports(p)
        if name == "jaxtma.experiments" or name.startswith("jaxtma.experiments.")
    }
    assert not offenders
    assert set(experiments.__all__) == {"compare", "paper", "tuning_study"}


# --------------------------------------------------------------------------------------------
# jaxtma.experiments.paper: the Monte Carlo of a UKF on the batch-last kernel (issue 17)


def _reference_mc(sid, runs, seed, num_samples):
    """``paper._mc_block`` (vmap of the readable UKF) over the same keys, in user units."""
    scen = (scenario.scenario1 if sid == 1 else scenario.scenario2)(dtype=jnp.float64)
    keys = montecarlo.trajectory_keys(jax.random.fold_in(jax.random.PRNGKey(seed), 1), 0, runs)
    res, err, initialised = paper._mc_block(Vmapped(UKF()), keys, scen, make_params(), num_samples)
    errors = np.stack(
        [np.degrees(np.asarray(err.course)), np.asarray(err.speed),
         np.degrees(np.asarray(err.elevation))], axis=-1,
    )  # fmt: skip
    return res, errors, np.asarray(initialised)


@pytest.mark.slow  # two compiles of the 600-sample UKF (reference and kernel): ~40 s on 2 cores
@pytest.mark.parametrize("sid", [1, 2])
def test_paper_monte_carlo_on_the_fast_kernel_matches_the_reference_block(sid):
    runs, seed, T = 16, 7, 600
    fast = paper.reproduce_scenario(sid, UKF(), make_params(), seed=seed, runs=runs, num_samples=T)
    res, errors, initialised = _reference_mc(sid, runs, seed, T)
    # The tables' integers exactly: convergence samples, flags, gate count, repairs.
    np.testing.assert_array_equal(fast.mc_sample, np.asarray(res.convergence_sample))
    np.testing.assert_array_equal(fast.mc_converged, np.asarray(res.converged))
    assert fast.mc_gate_fraction == float(np.mean(res.gate_fraction))
    assert fast.mc_repairs == int(np.sum(res.repairs)) and fast.mc_nonfinite == 0
    # Percentiles over the initialised runs, recomputed with numpy from the reference's errors.
    masked = np.where(initialised[..., None], errors, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # sample 1: no run has an estimate
        expected = np.nanpercentile(masked, [5, 50, 95], axis=0)
    chex.assert_shape(fast.mc_error_percentiles, (3, T, 3))
    np.testing.assert_array_equal(np.isnan(fast.mc_error_percentiles), np.isnan(expected))
    # 1e-9: the kernel agrees with the reference to ~1e-12 relative in the state; the smallest
    # percentiles (errors near 0) amplify that (measured up to 4e-10 at 16 runs).
    np.testing.assert_allclose(fast.mc_error_percentiles, expected, rtol=1e-9, atol=0)


@pytest.mark.slow  # about 16 s of compiling: the default run stays under 10 minutes
def test_paper_fast_block_compiles_without_lapack_calls():
    # The program must run concurrently on several host devices: no LAPACK custom call (the
    # summary's NEES Cholesky is dropped as unused, as the paper does not report it).
    scen = scenario.scenario2(dtype=jnp.float64)
    fn, sharding = paper._fast_block(UKF(), 320, tuple(jax.local_devices()[:1]))
    keys = jax.device_put(montecarlo.trajectory_keys(jax.random.PRNGKey(0), 0, 4), sharding)
    lowered = fn.lower(keys, scen, make_params())
    # Custom-call targets only: the HLO's metadata names this test's function, "lapack" and all.
    linalg = r'custom_call_target="[^"]*(lapack|blas)'
    assert re.search(r"custom_call @\w*(lapack|blas)", lowered.as_text()) is None
    assert re.search(linalg, lowered.compile().as_text()) is None
    # The check sees such a call where there is one.
    nees = jax.jit(jax.vmap(jnp.linalg.cholesky)).lower(jnp.ones((4, 6, 6)))
    assert re.search(r"custom_call @\w*(lapack|blas)", nees.as_text()) is not None
    assert re.search(linalg, nees.compile().as_text()) is not None


def test_paper_fast_kernel_only_for_the_float64_ukf():
    # The float32 kernel's rounding moves the detector in a few runs (issue 17): reference there.
    assert paper._uses_fast_kernel(UKF(), jnp.float64)
    assert not paper._uses_fast_kernel(UKF(), jnp.float32)
    assert not paper._uses_fast_kernel(Vmapped(UKF()), jnp.float64)
    assert not paper._uses_fast_kernel(EKF(), jnp.float64)
    assert not paper._uses_fast_kernel(CTUKF(), jnp.float64)

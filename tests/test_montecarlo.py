"""Monte Carlo engine: bank shapes, blocking, sharding, keys, censoring (`jaxtma mc`: test_cli_mc).

Compilation dominates the cost here, so most tests share one compiled configuration
(:func:`base`): the UKF (its batch-last kernel), paper family with T = 40, a 2-member
bank, 4 trajectories per block. The 2-device run happens in a subprocess started first, in
parallel. Histories are recomputed by another program (the filter's batched histories), so
comparing them with the blocked results also checks the online summaries. Tests that need
more compilations (another block shape, the vmapped reference) or many trajectories are ``slow``.
"""

import os
import subprocess
import sys
import textwrap
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import families, scenario, stats, summary
from jaxtma import montecarlo as mc
from jaxtma.filters import EKF, IMM, UKF, Vmapped
from jaxtma.params import make_bank

T = 40
N = 10
BLOCK = 4
SEED = 3
FAMILY = families.Paper(0.5, T, jnp.float64)
GRID = {"fudge": [1.0, 10.0]}
FILTER = UKF()
# Fast kernel vs vmapped reference: equal to 1e-9; the same program on other shapes: 1e-12.
CROSS_RTOL = 1e-9

_SHARDED_SCRIPT = textwrap.dedent(
    f"""
    import sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jaxtma import families, montecarlo as mc
    from jaxtma.filters import UKF
    from jaxtma.params import make_bank
    assert len(jax.devices()) == 2, jax.devices()
    from jaxtma import runtime
    assert not runtime.linalg_safe_devices(2)  # else the IMM below would hang, not fail
    res = mc.run(jax.random.PRNGKey({SEED}), families.Paper(0.5, {T}, jnp.float64), UKF(),
                 make_bank(UKF(), {GRID!r}), num_samples={T}, num_runs={N}, block_size={BLOCK},
                 progress=False)
    assert res.num_devices == 2
    # The vmapped IMM calls LAPACK kernels, which deadlock across host devices when XLA's
    # pool has no spare thread (PJRT_NPROC=2 here): one device.
    from jaxtma.filters import IMM
    imm = mc.run(jax.random.PRNGKey(1), families.Paper(0.5, 40, jnp.float64), IMM(), None,
                 num_samples=40, num_runs=64, progress=False)
    assert imm.num_devices == 1, imm.num_devices
    np.savez(sys.argv[1], maneuvering=res.maneuvering,
             **{{f: np.asarray(getattr(res.summary, f)) for f in res.summary._fields}})
    """
)


# Two processes on this machine, one CPU device each, joined by jax.distributed (CPU
# collectives: gloo over TCP, jax's default): montecarlo.run's global-mesh path.
_MULTIPROCESS_SCRIPT = textwrap.dedent(
    f"""
    import sys
    from jaxtma.runtime import avoid_cpu_scheduler_deadlock
    avoid_cpu_scheduler_deadlock()
    import jax
    port, pid, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    jax.distributed.initialize(coordinator_address=f"localhost:{{port}}", num_processes=2,
                               process_id=pid, initialization_timeout=300)
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jaxtma import families, montecarlo as mc
    from jaxtma.filters import UKF
    from jaxtma.params import make_bank
    assert jax.process_count() == 2 and jax.device_count() == 2, jax.devices()
    assert jax.local_device_count() == 1
    res = mc.run(jax.random.PRNGKey({SEED}), families.Paper(0.5, {T}, jnp.float64), UKF(),
                 make_bank(UKF(), {GRID!r}), num_samples={T}, num_runs={N}, block_size={BLOCK},
                 progress=False, devices=jax.devices())
    assert res.num_devices == 2 and res.num_blocks == 2
    np.savez(out, maneuvering=res.maneuvering,
             **{{f: np.asarray(getattr(res.summary, f)) for f in res.summary._fields}})
    jax.distributed.shutdown()
    """
)


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    """Start the 2-host-device run in a subprocess; yields a function that waits for it."""
    out = tmp_path_factory.mktemp("sharded") / "result.npz"
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env["PJRT_NPROC"] = "2"  # XLA's default pool on 2 cores, whatever this machine has
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen(
        [sys.executable, "-c", _SHARDED_SCRIPT, str(out)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )

    def wait():
        log, _ = proc.communicate(timeout=600)
        assert proc.returncode == 0, log
        return np.load(out)

    yield wait
    if proc.poll() is None:
        proc.kill()


@pytest.fixture(scope="module")
def base(sharded):
    del sharded  # started first so that it compiles while this process does
    return _run_base()


@pytest.fixture(scope="module")
def with_histories(base):
    return mc.run(
        jax.random.PRNGKey(SEED),
        FAMILY,
        FILTER,
        make_bank(FILTER, GRID),
        num_samples=T,
        num_runs=N,
        block_size=BLOCK,
        progress=False,
        history_indices=(1, 6),
        devices=jax.local_devices()[:1],
    )


def test_bank_output_shapes(base):
    F = 2
    s = base.summary
    chex.assert_shape(s.convergence_sample, (F, N, 4))
    chex.assert_shape(s.converged, (F, N, 4))
    chex.assert_shape(s.soft_convergence, (F, N, 4))
    for field in ("k0", "position_rmse", "mean_nis", "gate_fraction", "detected", "repairs"):
        chex.assert_shape(getattr(s, field), (F, N))
    chex.assert_shape(base.maneuvering, (N,))
    assert base.num_blocks == 3 and base.block_size == BLOCK and base.num_devices == 1
    assert base.filter == FILTER and base.dtype == "float64"
    assert s.position_rmse.dtype == np.float64
    np.testing.assert_array_equal(np.asarray(base.bank.fudge), [1.0, 10.0])
    # The two members differ where the gate was ever on (fudge 1 vs 10), equal elsewhere.
    gate_on = s.gate_fraction[1] > 0
    assert np.any(gate_on)
    assert np.all(s.position_rmse[0][gate_on] != s.position_rmse[1][gate_on])


def test_trajectory_result_independent_of_batch_cut(base):
    # The same compiled blocks, shifted by one index: every trajectory lands in another slot
    # of another block, and its result is bitwise the same.
    traces = mc.trace_count()
    r = mc.run(
        jax.random.PRNGKey(SEED),
        FAMILY,
        FILTER,
        make_bank(FILTER, GRID),
        num_samples=T,
        num_runs=N - 1,
        first_index=1,
        block_size=BLOCK,
        progress=False,
        devices=jax.local_devices()[:1],
    )
    assert r.block_size == BLOCK and mc.trace_count() == traces
    for name in summary.TrajectorySummary._fields:
        np.testing.assert_array_equal(
            getattr(r.summary, name), getattr(base.summary, name)[:, 1:], err_msg=name
        )
    # Scenario key = fold_in(fold_in(base, i), SCENARIO_SALT).
    keys = mc.trajectory_keys(jax.random.PRNGKey(SEED), 0, N)
    skeys = jax.vmap(lambda k: jax.random.fold_in(k, mc.SCENARIO_SALT))(keys)
    scens = jax.jit(jax.vmap(lambda k: FAMILY(k)))(skeys)
    np.testing.assert_array_equal(base.maneuvering, jax.vmap(scenario.has_maneuver)(scens))


@pytest.mark.slow
def test_histories_follow_the_global_index(base, with_histories):
    base = with_histories
    h = base.histories
    np.testing.assert_array_equal(h.indices, [1, 6])
    chex.assert_shape(h.truth.state, (2, T, 6))
    chex.assert_shape(h.estimates.x, (2, 2, T, 6))
    chex.assert_shape(h.info.gate, (2, 2, T))
    # Histories are recomputed by another program (the filter's batched histories) from
    # fold_in(base_key, i) alone; their summaries must equal the blocked results there.
    h = base.histories
    per_member = jax.vmap(summary.summarise, in_axes=(0, 0, 0, 0))
    ref = jax.jit(jax.vmap(per_member, in_axes=(None, 0, 0, None)))(
        h.truth, h.estimates, h.info, h.scenarios
    )
    got = jax.tree_util.tree_map(lambda a: a[:, h.indices], base.summary)
    cmp = stats.compare_summaries(ref, got)
    assert cmp["gate_differences"] == 0 and cmp["discrete_differences"] == 0, cmp
    assert cmp["max_rel_diff"] <= CROSS_RTOL, cmp
    # Scenario key = fold_in(fold_in(base, i), SCENARIO_SALT), noise key = fold_in(base, i).
    keys = mc.trajectory_keys(jax.random.PRNGKey(SEED), 0, N)
    skeys = jax.vmap(lambda k: jax.random.fold_in(k, mc.SCENARIO_SALT))(keys)
    scens = jax.jit(jax.vmap(lambda k: FAMILY(k)))(skeys)
    np.testing.assert_array_equal(base.maneuvering, jax.vmap(scenario.has_maneuver)(scens))
    # (another program: equal to rounding)
    np.testing.assert_allclose(h.scenarios.target_range, scens.target_range[h.indices], rtol=1e-14)
    truth, _ = jax.jit(scenario.simulate, static_argnums=2)(
        keys[6], jax.tree_util.tree_map(lambda a: a[6], scens), T
    )
    np.testing.assert_allclose(h.truth.state[1], truth.state, rtol=1e-12, atol=1e-9)


def test_fixed_block_shape_any_number_of_blocks_bitwise_and_no_retrace(base):
    traces = mc.trace_count()
    bank = make_bank(FILTER, GRID)
    for n in (4, 7, 9):  # 1, 2 and 3 blocks, padded to the same compiled shape
        r = mc.run(
            jax.random.PRNGKey(SEED),
            FAMILY,
            FILTER,
            bank,
            num_samples=T,
            num_runs=n,
            block_size=BLOCK,
            progress=False,
            devices=jax.local_devices()[:1],
        )
        assert r.compile_time_s == 0.0 and r.block_size == BLOCK
        for name in summary.TrajectorySummary._fields:
            np.testing.assert_array_equal(
                getattr(r.summary, name), getattr(base.summary, name)[:, :n], err_msg=name
            )
        np.testing.assert_array_equal(r.maneuvering, base.maneuvering[:n])
    assert mc.trace_count() == traces  # one compiled function served every block


@pytest.mark.slow  # ~20 s: the default run stays under 10 minutes on 2 cores
def test_automatic_block_is_another_shape_with_the_same_bits(base):
    # block_size=None: one block of all N = 10 (another compiled shape, no padding). The
    # batch-last kernel is elementwise across the block, so every bit is the same.
    r = mc.run(
        jax.random.PRNGKey(SEED),
        FAMILY,
        FILTER,
        make_bank(FILTER, GRID),
        num_samples=T,
        num_runs=N,
        progress=False,
        devices=jax.local_devices()[:1],
    )
    assert r.num_blocks == 1 and r.block_size == N and r.padding_fraction == 0.0
    assert base.padding_fraction == pytest.approx(2 / 12)
    for name in summary.TrajectorySummary._fields:
        np.testing.assert_array_equal(
            getattr(r.summary, name), getattr(base.summary, name), err_msg=name
        )


@pytest.mark.slow
def test_third_block_shape_bitwise(base):
    r = mc.run(
        jax.random.PRNGKey(SEED),
        FAMILY,
        FILTER,
        make_bank(FILTER, GRID),
        num_samples=T,
        num_runs=N,
        block_size=3,
        progress=False,
        devices=jax.local_devices()[:1],
    )
    assert r.num_blocks == 4 and r.block_size == 3
    for name in summary.TrajectorySummary._fields:
        np.testing.assert_array_equal(
            getattr(r.summary, name), getattr(base.summary, name), err_msg=name
        )


def test_auto_block_padding_at_most_five_percent():
    for devices in (1, 2, 3, 8):
        for n in (1, 2, 3, 7, 39, 40, 41, 1000, 4097, 8193, 10_000, 12_345, 10**6, 10**6 + 1):
            block, used = mc.auto_block(n, devices, 4096)
            assert 1 <= used <= devices and 1 <= block <= 4096
            steps = -(-n // (block * used))
            computed = steps * block * used
            assert computed >= n
            assert (computed - n) / computed <= mc.MAX_PADDING, (n, devices, block, used)
            if n >= 20 * devices:
                assert used == devices, (n, devices)
    # The case: 10 000 runs on 2 devices take 2 x 2500 per step, not 2 x 4096.
    assert mc.auto_block(10_000, 2, 4096) == (2500, 2)
    assert mc.auto_block(10**6, 2, 4096) == (4066, 2)


class _Lying(NamedTuple):
    """A family that states random_acceleration = False but draws sigma_accel > 0."""

    random_acceleration = False

    def __call__(self, key):
        return FAMILY(key)._replace(sigma_accel=jnp.asarray(0.1, jnp.float64))


@pytest.mark.slow  # ~25 s (its own compilation): the default run stays under 10 min
def test_random_acceleration_promise_is_checked():
    assert not families.random_acceleration(FAMILY)
    assert families.random_acceleration(_Lying()) is False
    with pytest.raises(ValueError, match="random_acceleration"):
        mc.run(jax.random.PRNGKey(0), _Lying(), FILTER, None, num_samples=T, num_runs=3,
               block_size=BLOCK, progress=False, devices=jax.local_devices()[:1])  # fmt: skip


def test_sharded_equals_unsharded_bitwise(base, sharded):
    two = sharded()
    for name in summary.TrajectorySummary._fields:
        np.testing.assert_array_equal(
            two[name], np.asarray(getattr(base.summary, name)), err_msg=name
        )
    np.testing.assert_array_equal(two["maneuvering"], base.maneuvering)


@pytest.mark.slow
def test_two_processes_global_mesh_bitwise(base, tmp_path):
    """2 processes x 1 device (jax.distributed, gloo) equal 1 process x 1 device, bit for bit."""
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    env["XLA_FLAGS"] = " ".join(
        f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    port = str(_free_port())
    outs = [tmp_path / f"process{p}.npz" for p in (0, 1)]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _MULTIPROCESS_SCRIPT, port, str(p), str(outs[p])],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for p in (0, 1)
    ]
    try:
        logs = [proc.communicate(timeout=900)[0] for proc in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    for proc, log in zip(procs, logs, strict=True):
        assert proc.returncode == 0, log[-3000:]
    for out in outs:  # every process ends with the full, all-gathered result
        got = np.load(out)
        for name in summary.TrajectorySummary._fields:
            np.testing.assert_array_equal(
                got[name], np.asarray(getattr(base.summary, name)), err_msg=name
            )
        np.testing.assert_array_equal(got["maneuvering"], base.maneuvering)


@pytest.mark.slow
def test_fast_kernel_matches_vmapped_reference(base):
    r = mc.run(
        jax.random.PRNGKey(SEED),
        FAMILY,
        Vmapped(FILTER),
        make_bank(FILTER, GRID),
        num_samples=T,
        num_runs=N,
        block_size=BLOCK,
        progress=False,
        devices=jax.local_devices()[:1],
    )
    assert r.filter == Vmapped(FILTER)
    cmp = stats.compare_summaries(r.summary, base.summary)
    assert cmp["gate_differences"] <= 1, cmp
    assert cmp["max_rel_diff"] <= 1e-9, cmp


def test_run_validates_before_tracing():
    bank = make_bank(FILTER)
    key = jax.random.PRNGKey(0)
    traces = mc.trace_count()
    cases = [
        (dict(num_runs=0), "num_runs"),
        (dict(num_samples=2), "num_samples"),
        (dict(block_size=0), "block_size"),
        (dict(temperatures=(0.1, -1.0, 0.1)), "temperatures"),
        (dict(history_indices=(10,)), "history_indices"),
        (dict(horizon=0), "horizon"),
        (dict(dtype=jnp.int32), "dtype"),
    ]
    for kwargs, field in cases:
        args = dict(num_samples=T, num_runs=10, progress=False)
        args.update(kwargs)
        with pytest.raises(ValueError, match=field):
            mc.run(key, FAMILY, FILTER, bank, **args)
    with pytest.raises(ValueError, match="max_samples"):
        mc.run(key, families.Broad(num_samples=100), FILTER, bank, num_samples=200, num_runs=2)
    bad = bank._replace(fudge=jnp.array([0.5]))
    with pytest.raises(ValueError, match="fudge"):
        mc.run(key, FAMILY, FILTER, bad, num_samples=T, num_runs=2)
    with pytest.raises(ValueError, match="different lengths"):
        mc.run(
            key,
            FAMILY,
            FILTER,
            bank._replace(fudge=jnp.array([1.0, 2.0]), threshold=jnp.array([20.0, 25.0, 30.0])),
            num_samples=T,
            num_runs=2,
        )
    # A filter is a value, never a name; the bank must be that filter's params.
    with pytest.raises(ValueError, match="filter value"):
        mc.run(key, FAMILY, "ukf", bank, num_samples=T, num_runs=2)
    from jaxtma.filters import IMM

    with pytest.raises(ValueError, match="IMMParams"):
        mc.run(key, FAMILY, IMM(), bank, num_samples=T, num_runs=2)
    with pytest.raises(ValueError, match="detector"):
        mc.run(key, FAMILY, UKF(detector="both"), bank, num_samples=T, num_runs=2)
    assert mc.trace_count() == traces


@pytest.mark.parametrize(
    "dtype, n",
    [
        pytest.param(jnp.float64, 20_000, marks=pytest.mark.slow),
        pytest.param(jnp.float32, 10_000, marks=pytest.mark.slow),
        pytest.param(jnp.float32, 1_000, marks=pytest.mark.slow),  # ~30 s: default under 10 min
    ],
)
def test_broad_family_no_nonfinite(dtype, n):
    """No NaN/inf over 20,000 ``broad`` trajectories in float64 and 10,000 in float32."""
    r = mc.run(
        jax.random.PRNGKey(2026),
        families.Broad(dtype=dtype),
        FILTER,
        None,
        num_samples=600,
        num_runs=n,
        block_size=2048,
        progress=False,
        dtype=dtype,
    )
    s = r.summary
    assert int(np.sum(s.nonfinite)) == 0
    assert not np.any(np.asarray(s.converged) & (np.asarray(s.nonfinite) > 0)[..., None])
    for name in ("position_rmse", "velocity_rmse", "mean_nis", "gate_fraction", "soft_convergence"):
        assert np.all(np.isfinite(getattr(s, name))), name
    print(
        f"\n{jnp.dtype(dtype).name}: {n} broad runs, filter {r.filter!r}, "
        f"{r.wall_time_s:.1f} s (compile {r.compile_time_s:.1f} s), "
        f"repairs {int(np.sum(s.repairs))} in {int(np.sum(s.repairs > 0))} runs"
    )


class _OverheadHold(NamedTuple):
    """Targets held straight below or above the observer: depth U(50, 3000) m either way, the
    observer's course and speed give or take 5 mm/s, starting within 0.5 m of the vertical, so
    the horizontal range stays below 1 m for at least the first 100 samples. A quarter start
    exactly on the vertical with noise-free angles: every measured elevation is exactly 0 or
    180 and every bearing atan2(0, 0) = 0 (the singular two-point start)."""

    dtype: Any = jnp.float64

    @property
    def max_samples(self):
        return None

    def __call__(self, key):
        dt = jnp.dtype(self.dtype)
        u = jax.random.uniform(key, (6,), dt)
        depth = 50.0 + 2950.0 * u[0]
        above = u[1] < 0.5
        rho0 = jnp.where(u[2] < 0.25, 0.0, 0.5 * u[2])
        course = 2.0 * jnp.pi * u[3]
        elevation = jnp.arctan2(rho0, depth)
        base = scenario.scenario1(dtype=dt)
        return base._replace(
            observer_course=course,
            target_range=jnp.hypot(depth, rho0),
            target_bearing=2.0 * jnp.pi * u[4],
            target_elevation=jnp.where(above, jnp.pi - elevation, elevation),
            target_course=course,
            next_course=course,
            target_speed=jnp.where(rho0 == 0, 5.0, 5.0 + 0.01 * (u[5] - 0.5)),
            next_speed=jnp.where(rho0 == 0, 5.0, 5.0 + 0.01 * (u[5] - 0.5)),
            sigma_elevation=jnp.where(rho0 == 0, 0.0, base.sigma_elevation),
            sigma_bearing=jnp.where(rho0 == 0, 0.0, base.sigma_bearing),
        )


def _stress(filt, dtype, runs):
    family = _OverheadHold(dtype)
    keys = mc.trajectory_keys(jax.random.PRNGKey(10), 0, 8)
    scens = jax.vmap(family)(keys)
    truth, _ = jax.vmap(scenario.simulate, in_axes=(0, 0, None))(keys, scens, 300)
    horizontal = np.hypot(*np.moveaxis(np.asarray(truth.state)[..., 3:5], -1, 0))
    assert np.all(np.sum(horizontal < 1.0, axis=1) >= 100)
    r = mc.run(
        jax.random.PRNGKey(7), family, filt, None, num_samples=300,
        num_runs=runs, block_size=runs, progress=False, dtype=dtype,
    )  # fmt: skip
    s = r.summary
    assert int(np.sum(s.nonfinite)) == 0, filt
    assert not np.any(np.asarray(s.converged)[..., 3] & (np.asarray(s.nonfinite) > 0))


@pytest.mark.slow  # over 30 s on 2 cores: the default run stays under 10 min
def test_geometry_stress_long_overhead_passes():
    # 0 non-finite estimates, and never a run reported converged while its estimates are not
    # finite (issue 10): overhead passes with the horizontal range below 1 m for >= 100 samples
    # (the broad family's passes are checked by test_broad_family_no_nonfinite). The engine's
    # kernel in float32 here (it went NaN before); every filter and dtype under -m slow.
    _stress(UKF(), jnp.float32, 64)


@pytest.mark.slow
@pytest.mark.parametrize(
    "filt, dtype",
    [(UKF(), jnp.float64), (UKF(), jnp.float32), (Vmapped(UKF()), jnp.float64),
     (Vmapped(UKF()), jnp.float32), (EKF(), jnp.float64), (EKF(), jnp.float32),
     (IMM(), jnp.float64), (IMM(), jnp.float32)],
)  # fmt: skip
def test_geometry_stress_long_overhead_passes_all_filters(filt, dtype):
    _stress(filt, dtype, 1024)


# --------------------------------------------------------------------------------------------
# Checkpoints, the memory check and the bank's type (issue 18)


def _run_base(n=N, **kwargs):
    return mc.run(
        jax.random.PRNGKey(SEED),
        FAMILY,
        FILTER,
        make_bank(FILTER, GRID),
        num_samples=T,
        num_runs=n,
        block_size=BLOCK,
        progress=False,
        devices=jax.local_devices()[:1],
        **kwargs,
    )


def _assert_same_bits(r, ref, n=N):
    for name in summary.TrajectorySummary._fields:
        np.testing.assert_array_equal(
            getattr(r.summary, name), getattr(ref.summary, name)[:, :n], err_msg=name
        )
    np.testing.assert_array_equal(r.maneuvering, ref.maneuvering[:n])


def test_checkpoint_resume_and_corrupt_block_recomputed_bitwise(base, tmp_path):
    ck = tmp_path / "ck"
    first = _run_base(checkpoint=ck)
    _assert_same_bits(first, base)
    blocks = sorted(p.name for p in ck.glob("*.blk"))
    assert blocks == ["block-0000000000.blk", "block-0000000004.blk", "block-0000000008.blk"]
    assert first.resumed_blocks == 0
    # Resume: every block is read back, nothing computed, the same bits.
    again = _run_base(checkpoint=ck, resume=True)
    assert again.resumed_blocks == 3 and again.corrupt_blocks == 0
    _assert_same_bits(again, base)
    # A truncated block and a block with one flipped byte are detected, deleted, recomputed.
    p0, p1 = ck / blocks[0], ck / blocks[1]
    p0.write_bytes(p0.read_bytes()[:-50])
    raw = bytearray(p1.read_bytes())
    raw[-100] ^= 0xFF
    p1.write_bytes(bytes(raw))
    fixed = _run_base(checkpoint=ck, resume=True)
    assert fixed.resumed_blocks == 1 and fixed.corrupt_blocks == 2
    _assert_same_bits(fixed, base)
    assert sorted(p.name for p in ck.glob("*.blk")) == blocks  # rewritten, whole
    # A longer run reuses the blocks of the same global indices (the last one is cut anew).
    longer = _run_base(n=N, checkpoint=ck, resume=True)
    assert longer.resumed_blocks == 3


def test_checkpoint_manifest_mismatch_is_refused_naming_the_field(base, tmp_path):
    ck = tmp_path / "ck"
    _run_base(n=4, checkpoint=ck)
    with pytest.raises(ValueError, match="holds a checkpoint already; add --resume"):
        _run_base(n=4, checkpoint=ck)
    traces = mc.trace_count()
    with pytest.raises(ValueError, match=r"differs in params: .*fudge"):
        mc.run(jax.random.PRNGKey(SEED), FAMILY, FILTER, make_bank(FILTER, {"fudge": [1.0, 5.0]}),
               num_samples=T, num_runs=4, block_size=BLOCK, progress=False,
               devices=jax.local_devices()[:1], checkpoint=ck, resume=True)  # fmt: skip
    with pytest.raises(ValueError, match=r"differs in seed: checkpoint \[0, 3\], now \[0, 4\]"):
        mc.run(jax.random.PRNGKey(SEED + 1), FAMILY, FILTER, make_bank(FILTER, GRID),
               num_samples=T, num_runs=4, block_size=BLOCK, progress=False,
               devices=jax.local_devices()[:1], checkpoint=ck, resume=True)  # fmt: skip
    assert mc.trace_count() == traces


def test_memory_is_checked_before_anything_is_allocated():
    bank = make_bank(FILTER)
    key = jax.random.PRNGKey(0)
    traces = mc.trace_count()
    # Independent arithmetic: 2 copies of N x F x (10 float64 + 12 int32 + 5 bool) + N bytes.
    est = mc.memory_estimate(1000, T, 2, 4, 1, jnp.float64)
    assert est["summaries"] == 2 * 1000 * (2 * (80 + 48 + 5) + 1)
    with pytest.raises(ValueError, match=r"needs about .* of memory .* but 1\.0 MiB is available"):
        mc.run(key, FAMILY, FILTER, bank, num_samples=T, num_runs=100_000, block_size=4,
               progress=False, memory_limit=2**20)  # fmt: skip
    with pytest.raises(ValueError, match="num_samples = 100001"):
        mc.run(key, FAMILY, FILTER, bank, num_samples=100_001, num_runs=2, progress=False)
    assert mc.trace_count() == traces
    # An automatic block that would not fit is made smaller, with a note; an explicit one is
    # refused.
    need = mc.memory_estimate(10, 600, 1, 2, 1, jnp.float64)["total"]
    with pytest.warns(mc.MemoryNote, match="block of 8 .* running blocks of 2"):
        assert mc._fit_memory(10, 600, 1, 8, 1, jnp.float64, 0, need, True) == 2
    with pytest.raises(ValueError, match="block_size"):
        mc._fit_memory(10, 600, 1, 8, 1, jnp.float64, 0, need, False)


def test_bank_of_the_wrong_type_names_the_argument():
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError) as err:
        mc.run(key, FAMILY, FILTER, {"fudge": 1.0}, num_samples=T, num_runs=2)
    assert str(err.value) == (
        "bank must be FilterParams for UKF() (make_bank(filter, ...)), got dict"
    )
    with pytest.raises(ValueError, match="bank must be IMMParams for IMM()"):
        mc.run(key, FAMILY, IMM(), make_bank(FILTER), num_samples=T, num_runs=2)


def test_host_linalg_probe_finds_lapack_in_the_vmapped_filters_only():
    from jaxtma import params as params_lib
    from jaxtma.filters import CTUKF, EKF, MixedIMM, Vmapped

    fam = families.Paper(0.5, 40, jnp.float64)
    devices = jax.local_devices()[:1]

    def probe(filt):
        bank = params_lib.stack_broadcast(filt.default_params(jnp.float64), 1, jnp.float64)
        return mc._calls_host_linalg(
            fam, filt, bank, 40, summary.DEFAULT_TEMPERATURES, None, jnp.float64, devices
        )

    assert probe(IMM()) is True  # Cholesky through LAPACK
    assert probe(UKF()) is False  # the batch-last kernel: elementwise algebra only
    # Each shipped filter declares what its program does (the CLI sizes its pool on the
    # declaration alone, before JAX starts): the lowering gives the same answer.
    for filt in (UKF(), EKF(), IMM(), CTUKF(), MixedIMM(), Vmapped(UKF())):
        assert probe(filt) is filt.host_linalg, filt


_POOLED_SCRIPT = textwrap.dedent(
    """
    import sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jaxtma import families, montecarlo as mc
    from jaxtma.filters import IMM
    assert len(jax.devices()) == 2, jax.devices()
    fam = families.Paper(0.5, 40, jnp.float64)
    # 4 blocks per device: 2 executions in flight on each
    two = mc.run(jax.random.PRNGKey(1), fam, IMM(), None, num_samples=40, num_runs=64,
                 block_size=8, progress=False)
    one = mc.run(jax.random.PRNGKey(1), fam, IMM(), None, num_samples=40, num_runs=64,
                 progress=False, devices=jax.devices()[:1])
    assert two.num_devices == 2 and one.num_devices == 1, (two.num_devices, one.num_devices)
    assert two.num_blocks == 4, two.num_blocks
    for f in two.summary._fields:
        a, b = np.asarray(getattr(two.summary, f)), np.asarray(getattr(one.summary, f))
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=f)
        else:
            np.testing.assert_array_equal(a, b, err_msg=f)
    print("ok")
    """
)


def test_vmapped_imm_runs_on_every_device_when_the_pool_has_a_spare_thread():
    # With a spare pool thread beyond the 2 executions each device may have in flight (5, the
    # smallest pool runtime.linalg_safe_devices accepts for 2 devices; the CLI sets cores + 4),
    # the IMM keeps both devices (it hung in a quick study with XLA's default pool of 2) and
    # agrees with one device.
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env["PJRT_NPROC"] = "5"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-c", _POOLED_SCRIPT], env=env, timeout=600,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stdout


@pytest.mark.slow  # two compilations (about 30 s): the default run stays under 10 minutes
def test_compile_ahead_fills_the_cache_that_run_reads():
    key = jax.random.PRNGKey(SEED)
    bank = make_bank(FILTER, {"fudge": [2.0, 3.0, 4.0]})  # a shape no other test compiles
    imm = IMM()
    calls = [((key, FAMILY, FILTER, bank, T, 7), {"progress": False}), ((key, FAMILY, imm), {
        "num_samples": T, "num_runs": 7})]  # fmt: skip
    assert mc.compile_ahead(calls) > 0
    # Compiled already: neither precompile nor run compiles again, and run's results are its own.
    assert mc.precompile(key, FAMILY, FILTER, bank, T, 7) == 0.0
    res = mc.run(key, FAMILY, FILTER, bank, T, 7, progress=False)
    assert res.compile_time_s == 0.0
    assert mc.run(key, FAMILY, imm, None, T, 7, progress=False).compile_time_s == 0.0
    assert res.summary.convergence_sample.shape[:2] == (3, 7)
    with pytest.raises(ValueError, match="num_runs"):
        mc.precompile(key, FAMILY, FILTER, bank, T, 0)


def test_compile_ahead_drops_the_compiles_not_started_when_one_fails(monkeypatch):
    import threading
    import time

    started, lock = [], threading.Lock()

    def fake_precompile(index):
        with lock:
            started.append(index)
        if index == 0:
            raise RuntimeError("compile failed")
        time.sleep(0.5)
        return 0.0

    monkeypatch.setattr(mc, "precompile", fake_precompile)
    with pytest.raises(RuntimeError, match="compile failed"):
        mc.compile_ahead([((i,), {}) for i in range(6)], max_workers=2)
    time.sleep(0.6)  # long enough for a compile left queued to have started
    # Job 0's worker takes one more job before the failure reaches the caller; the rest are
    # cancelled (a stop by Ctrl-C waits for the compiles running, not for the whole queue).
    assert len(started) <= 3, started

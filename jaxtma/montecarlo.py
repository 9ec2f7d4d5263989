"""Monte Carlo engine: trajectories of a scenario family through a filter bank, in blocks.

:func:`run` runs ``num_runs`` trajectories drawn from a scenario family through every member of
a filter bank in fixed-size blocks, one compiled function for every block, sharded over the
devices, and returns per-trajectory, per-member summaries (:class:`BankResult`). It receives a
filter value (:mod:`jaxtma.filters`) and calls its batched ``summaries``; it never looks a
filter up by name. Statistics of the results are in :mod:`jaxtma.stats`.

Keys and reproducibility:

* Trajectory ``i`` (global index, from 0) has key ``key_i = fold_in(base_key, i)``
  (:func:`trajectory_keys`). Its scenario is ``family(fold_in(key_i, SCENARIO_SALT))`` and its
  noise is simulated from ``key_i`` itself (:func:`draw`). Nothing depends on the block a
  trajectory falls in, on the block size or on the device that runs it.
* ``block_size`` is the number of trajectories **per device** in one compiled call (the
  compiled shape); a step covers ``block_size * num_devices`` consecutive indices, device
  ``d`` taking the ``d``-th slice. Every trajectory therefore runs a program of the same
  per-device shape whatever the device count and whichever slot it lands in: with an explicit
  ``block_size`` results are bitwise identical for any number of blocks, for any
  ``first_index`` offset, and (the UKF's fast kernel, tested) for 1 and 2 devices and for 1
  and 2 processes. When ``num_runs < block_size`` the block shrinks to ``num_runs``
  (independently of the device count).
* **Automatic block** (``block_size=None``, the default): the per-device block is chosen from
  ``num_runs`` and the device count so that at most 5 % of the computed trajectories are
  padding (:func:`auto_block`; capped by :data:`MAX_AUTO_BLOCK` per backend, for memory).
  The UKF's batch-last kernel computes every trajectory elementwise across the block, so its
  results do not depend on the block shape at all (tested bitwise for 3 shapes): the automatic
  block gives exactly what any explicit block gives. The vmapped filters (``Vmapped``,
  ``EKF``, ``IMM``) reduce over time with ``jnp.sum``/``cumsum``, which XLA compiles
  differently for another block shape or device count: there results agree to about 1e-13
  relative (see :func:`jaxtma.stats.compare_summaries`), and an explicit ``block_size`` is
  what makes runs bitwise reproducible across ``num_runs``.
* Several hosts: ``devices=jax.devices()`` after ``jax.distributed.initialize()`` builds one
  global mesh (every process calls :func:`run` with the same arguments; results are
  all-gathered to every process), or each process runs its own share with
  ``devices=jax.local_devices()`` and ``first_index`` (README, "Running on several hosts").
* The last step is padded with the next indices (real keys, valid computations) and the
  padded rows are dropped (``BankResult.padding_fraction``); at most two steps are in
  flight, so memory is flat in ``num_runs`` (apart from the ``(F, N)`` summaries themselves,
  about 110 bytes per trajectory and member).
* Simulation: a family that states ``random_acceleration = False``
  (:func:`jaxtma.families.random_acceleration`; every shipped family does) lets the filters
  skip the acceleration draw, which changes nothing in the results (its key is separate from
  the measurement noise's and ``sigma_accel = 0`` only adds zeros); the engine checks the
  promise on every block and raises if a scenario has ``sigma_accel != 0``.

The bank is looped over with ``lax.map`` (one member's kernel is compiled once). Histories
requested with ``history_indices`` come from the filter's batched ``histories``.
"""

from __future__ import annotations

import inspect
import math
import re
import time
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxtma import _limits, runtime, summary
from jaxtma import families as families_lib
from jaxtma import params as params_lib
from jaxtma import scenario as scenario_lib
from jaxtma._checks import check_int, float_dtype

__all__ = [
    "SCENARIO_SALT",
    "MAX_AUTO_BLOCK",
    "MAX_PADDING",
    "auto_block",
    "BankResult",
    "Histories",
    "trajectory_keys",
    "scenario_keys",
    "simulate_vmapped",
    "draw",
    "run",
    "precompile",
    "compile_ahead",
    "trace_count",
    "MemoryNote",
    "memory_estimate",
    "manifest_fields",
]

#: ``fold_in`` constant that derives a trajectory's scenario key from its key.
SCENARIO_SALT = 0x5CE7A
#: Largest automatic per-device block, by platform (memory: the fast kernel holds about
#: ``T * 16`` floats of simulated inputs per trajectory; 4096 x 600 in float64 is 315 MB).
#: On the CPU, larger blocks gain nothing (the step is bound by per-kernel dispatch, which a
#: block of a few thousand already amortises) and leave the caches.
MAX_AUTO_BLOCK = {"cpu": 4096, "gpu": 32768, "cuda": 32768, "rocm": 32768, "tpu": 32768}
#: Largest share of padding the automatic block allows.
MAX_PADDING = 0.05


def auto_block(num_runs: int, num_devices: int, max_block: int = 4096) -> tuple[int, int]:
    """Per-device block and device count for ``num_runs`` trajectories with little padding.

    The fewest steps of at most ``max_block`` trajectories per device, then the smallest
    block that covers ``num_runs`` in that many steps: the padding is less than one
    trajectory per device and step. If that is still more than :data:`MAX_PADDING` of the
    computed trajectories (``num_runs`` below about 20 per device), fewer devices are used.

    Args:
        num_runs: trajectories to run, ``N >= 1``.
        num_devices: devices available.
        max_block: largest block of trajectories per device and compiled call.

    Returns:
        ``(block, devices_used)``.
    """
    num_runs = check_int("num_runs", num_runs, 1)
    best: tuple[int, int, float] | None = None
    for d in range(num_devices, 0, -1):
        steps = -(-num_runs // (max_block * d))
        block = -(-num_runs // (steps * d))
        computed = steps * d * block
        padding = (computed - num_runs) / computed
        if best is None or padding < best[2]:
            best = (block, d, padding)
        if padding <= MAX_PADDING:
            return block, d
    assert best is not None  # num_devices >= 1: the loop ran
    return best[0], best[1]


def trajectory_keys(base_key, start: int, count: int):
    """Keys ``fold_in(base_key, i)`` for ``i in [start, start + count)``.

    Args:
        base_key: the run's PRNG key (``PRNGKey(seed)``).
        start: global index of the first trajectory.
        count: number of trajectories ``B``.

    Returns:
        ``(B,)`` keys (``(B, 2)`` uint32 for raw keys).
    """
    idx = jnp.arange(start, start + count, dtype=jnp.uint32)
    return jax.vmap(lambda i: jax.random.fold_in(base_key, i))(idx)


def scenario_keys(keys):
    """Scenario keys ``fold_in(key_i, SCENARIO_SALT)`` of trajectory keys.

    Args:
        keys: ``(B,)`` trajectory keys (:func:`trajectory_keys`).

    Returns:
        ``(B,)`` keys from which a scenario family draws each trajectory's scenario.
    """
    return jax.vmap(lambda k: jax.random.fold_in(k, SCENARIO_SALT))(keys)


def _cast_floats(tree, dtype):
    return jax.tree_util.tree_map(
        lambda v: v.astype(dtype) if jnp.issubdtype(v.dtype, jnp.floating) else v, tree
    )


def simulate_vmapped(keys, scenarios, num_samples: int):
    """``vmap`` of :func:`jaxtma.scenario.simulate` over a batch of keys and scenarios.

    Batch axis first (leaves ``(B, T, ...)``); :func:`jaxtma.batch_sim.simulate_batch` is the
    same simulation, bit for bit, with the batch axis last.

    Args:
        keys: ``(B,)`` trajectory keys.
        scenarios: :class:`jaxtma.scenario.Scenario` with ``(B, ...)`` leaves.
        num_samples: ``T``, samples per trajectory (static).

    Returns:
        ``(Truth, Measurements)`` with leaves ``(B, T, ...)``.
    """
    return jax.vmap(scenario_lib.simulate, in_axes=(0, 0, None))(keys, scenarios, num_samples)


def draw(keys, family, num_samples: int, dtype=None):
    """Scenarios, truths and measurements of a batch of trajectories (the key convention).

    Args:
        keys: ``(B,)`` trajectory keys (:func:`trajectory_keys`).
        family: ``key -> Scenario``.
        num_samples: run length ``T`` (static).
        dtype: cast the scenarios' floating leaves to it (default: as the family draws them).

    Returns:
        ``(scenarios, truth, measurements)`` with leading axis ``B``.
    """
    scen = jax.vmap(family)(scenario_keys(keys))
    if dtype is not None:
        scen = _cast_floats(scen, dtype)
    truth, meas = simulate_vmapped(keys, scen, num_samples)
    return scen, truth, meas


# --------------------------------------------------------------------------------------------
# Results


class Histories(NamedTuple):
    """Full histories of a few chosen trajectories.

    Attributes:
        indices: ``(H,)`` global trajectory indices.
        scenarios: :class:`jaxtma.scenario.Scenario`, leaves ``(H, ...)``.
        truth: :class:`jaxtma.scenario.Truth`, leaves ``(H, T, ...)``.
        measurements: :class:`jaxtma.scenario.Measurements`, leaves ``(H, T, ...)``.
        estimates: :class:`jaxtma.filters.Estimates`, leaves ``(F, H, T, ...)``.
        info: :class:`jaxtma.filters.StepInfo`, leaves ``(F, H, T, ...)``.
    """

    indices: np.ndarray
    scenarios: Any
    truth: Any
    measurements: Any
    estimates: Any
    info: Any


class BankResult(NamedTuple):
    """Output of :func:`run`.

    Attributes:
        summary: :class:`jaxtma.summary.TrajectorySummary` of numpy arrays, leaves
            ``(F, N, ...)`` (bank member, trajectory).
        maneuvering: ``(N,)`` bool, the trajectory's target manoeuvres.
        histories: :class:`Histories` for ``history_indices``, or ``None``.
        filter: the filter value that ran.
        bank: the bank actually run (the filter's params container with ``(F,)`` leaves).
        num_runs, num_samples: ``N`` and ``T``.
        first_index: global index of trajectory 0 of ``summary``.
        block_size: trajectories per device per compiled call (after shrinking).
        num_blocks: compiled calls made.
        num_devices: devices the blocks were sharded over.
        padding_fraction: share of the computed trajectories that were padding (dropped).
        dtype: the dtype's name.
        wall_time_s: total time of :func:`run`. compile_time_s: lowering and compilation
            (0 when the compiled function was cached from an earlier call).
        resumed_blocks: blocks read from the checkpoint instead of computed.
        corrupt_blocks: checkpoint block files found corrupt (deleted and recomputed).
    """

    summary: summary.TrajectorySummary
    maneuvering: np.ndarray
    histories: Histories | None
    filter: Any
    bank: Any
    num_runs: int
    num_samples: int
    first_index: int
    block_size: int
    num_blocks: int
    num_devices: int
    padding_fraction: float
    dtype: str
    wall_time_s: float
    compile_time_s: float
    resumed_blocks: int = 0
    corrupt_blocks: int = 0

    @property
    def config(self):
        """The filter value (kept for code written against ``BankResult.config``)."""
        return self.filter


# --------------------------------------------------------------------------------------------
# Engine


_TRACES = {"block": 0}


def trace_count() -> int:
    """Times the block function has been traced in this process (for no-retrace tests)."""
    return _TRACES["block"]


def _block_function(family, filt, num_samples, block, temperatures, horizon, dtype):
    random_acceleration = families_lib.random_acceleration(family)

    def fn(base_key, start, bank):
        _TRACES["block"] += 1
        offset = start + jax.lax.axis_index("batch").astype(jnp.uint32) * jnp.uint32(block)
        keys = jax.vmap(lambda i: jax.random.fold_in(base_key, i))(
            offset + jnp.arange(block, dtype=jnp.uint32)
        )
        scen = _cast_floats(jax.vmap(family)(scenario_keys(keys)), dtype)
        maneuvering = jax.vmap(scenario_lib.has_maneuver)(scen)

        def member(params):
            return filt.summaries(
                keys, scen, params, num_samples, temperatures, horizon,
                random_acceleration=random_acceleration,
            )  # fmt: skip

        # The family's promise behind random_acceleration=False, checked on every trajectory.
        broken = jnp.zeros_like(maneuvering) if random_acceleration else scen.sigma_accel != 0
        return jax.lax.map(member, bank), maneuvering, broken

    return fn


# Compiled block functions, keyed on hashable values only (the family, the filter value, ...).
_COMPILED: dict = {}


#: ``(family, filter, ...) -> bool`` answers of :func:`_calls_host_linalg`.
_LINALG: dict = {}


def _calls_host_linalg(family, filt, bank, num_samples, temperatures, horizon, dtype,
                       devices) -> bool:  # fmt: skip
    """Whether the block program calls LAPACK/BLAS kernels on several CPU devices of one process.

    jaxlib's CPU LAPACK kernels (Cholesky, LU, triangular solves: the vmapped filters' linear
    algebra) split their batch over XLA's intra-op thread pool and wait for it. With several
    host devices, each device's execution occupies a thread of that same pool, and when the
    pool has no spare thread the executions wait for each other for good (jaxlib 0.10.2, 2
    cores, 2 devices, XLA's default pool of 2: the IMM and the EKF hung in ``dpotrf`` every
    time; ``--xla_cpu_multi_thread_eigen=false`` does not help). The CLI, for the commands that
    run such filters, and :func:`jaxtma.runtime.use_all_cores` with ``linalg=True`` give the
    pool 2 threads per device beyond the cores; where the pool is too small
    (:func:`jaxtma.runtime.linalg_safe_devices`), such programs run on one device, where the
    kernels still use the pool's threads across the batch. The UKF's batch-last kernel has no
    such call and keeps every device. Answered from the whole program's lowering on one
    device (``custom_call`` targets), cached per program, not from the filter's declared
    ``host_linalg``: the family and the summaries are in the program too (a Python family may
    draw with a Cholesky). Only CPU devices of this process are concerned (a multi-process
    mesh keeps its devices).
    """
    if devices[0].platform != "cpu" or any(
        getattr(d, "process_index", 0) != jax.process_index() for d in devices
    ):
        return False
    key = (family, filt, type(bank).__name__, params_lib.bank_size(bank), num_samples,
           temperatures, horizon, jnp.dtype(dtype).name)  # fmt: skip
    if key not in _LINALG:
        fn = _block_function(family, filt, num_samples, 1, temperatures, horizon, dtype)
        mesh = Mesh(np.asarray(devices[:1]), ("batch",))
        sharded = jax.shard_map(
            fn, mesh=mesh, check_vma=False,
            in_specs=(PartitionSpec(), PartitionSpec(), PartitionSpec()),
            out_specs=(PartitionSpec(None, "batch"), PartitionSpec("batch"),
                       PartitionSpec("batch")),
        )  # fmt: skip
        traces = _TRACES["block"]
        text = (
            jax.jit(sharded).lower(jax.random.PRNGKey(0), jnp.zeros((), jnp.uint32), bank).as_text()
        )
        _TRACES["block"] = traces  # a probe, not a block trace
        _LINALG[key] = re.search(r"custom_call @(lapack|blas)_", text) is not None
    return _LINALG[key]


def _compiled_block(base_key, family, filt, bank, num_samples, block, temperatures, horizon,
                    dtype, devices):  # fmt: skip
    mesh = Mesh(np.asarray(devices), ("batch",))
    F = params_lib.bank_size(bank)
    cache_key = (
        family,
        filt,
        type(bank).__name__,
        num_samples,
        block,
        temperatures,
        horizon,
        jnp.dtype(dtype).name,
        F,
        tuple(base_key.shape),
        str(base_key.dtype),
        tuple(d.id for d in devices),
    )
    hit = _COMPILED.get(cache_key)
    if hit is not None:
        return hit + (0.0,)
    fn = _block_function(family, filt, num_samples, block, temperatures, horizon, dtype)
    sharded = jax.shard_map(
        fn,
        mesh=mesh,
        check_vma=False,
        in_specs=(PartitionSpec(), PartitionSpec(), PartitionSpec()),
        out_specs=(PartitionSpec(None, "batch"), PartitionSpec("batch"), PartitionSpec("batch")),
    )
    replicated = NamedSharding(mesh, PartitionSpec())
    t0 = time.perf_counter()
    compiled = (
        jax.jit(sharded)
        .lower(
            jax.device_put(base_key, replicated),
            jax.device_put(jnp.zeros((), jnp.uint32), replicated),
            jax.device_put(bank, replicated),
        )
        .compile()
    )
    seconds = time.perf_counter() - t0
    if len(_COMPILED) > 32:
        _COMPILED.clear()
    _COMPILED[cache_key] = (compiled, replicated)
    return compiled, replicated, seconds


def _fetch(x):
    """Host copy of a block output; all-gathered when it spans other processes' devices."""
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(jax.device_get(x))
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def _resolve_dtype(dtype, family, base_key):
    if dtype is None:
        out = jax.eval_shape(lambda k: family(k), jax.random.fold_in(base_key, 0))
        return jnp.dtype(out.dt.dtype)
    dtype = float_dtype(dtype)
    if dtype == jnp.dtype(jnp.float64) and not jax.config.jax_enable_x64:
        raise ValueError(
            "dtype = 'float64' needs jax_enable_x64 (jax.config.update('jax_enable_x64', True))"
        )
    return dtype


def _check_temperatures(temperatures) -> tuple:
    try:
        temps = tuple(float(t) for t in np.asarray(temperatures, float).reshape(-1))
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"temperatures = {temperatures!r}: need 3 positive numbers") from None
    if len(temps) != 3 or not all(math.isfinite(t) and t > 0 for t in temps):
        raise ValueError(f"temperatures = {temperatures!r}: need 3 positive numbers")
    return temps


class MemoryNote(UserWarning):
    """:func:`run` chose a smaller block than asked for, to fit the available memory."""


def memory_estimate(num_runs, num_samples, bank_size, block, num_devices, dtype,
                    num_histories=0) -> dict:  # fmt: skip
    """Peak memory of a :func:`run`, by part, in bytes (:func:`jaxtma._limits.mc_memory`).

    Args:
        num_runs: ``N``, Monte Carlo trajectories.
        num_samples: ``T``, samples per trajectory.
        bank_size: ``F``, filter settings in the bank.
        block: trajectories per device per compiled call.
        num_devices: devices used.
        dtype: the float dtype of the run (float32 or float64).
        num_histories: trajectories whose full per-sample histories are kept.

    Returns:
        ``{"summaries", "block", "histories", "total"}`` in bytes.
    """
    itemsize = np.dtype(jnp.dtype(dtype).name).itemsize
    return _limits.mc_memory(
        num_runs, num_samples, bank_size, block, num_devices, itemsize, num_histories
    )


def _memory_message(est: dict, available: int) -> str:
    f = _limits.format_bytes
    return (
        f"needs about {f(est['total'])} of memory (summaries {f(est['summaries'])}, blocks "
        f"{f(est['block'])}, histories {f(est['histories'])}) but {f(available)} is available"
    )


def _fit_memory(num_runs, num_samples, F, block, n_dev, dtype, n_hist, limit, auto):
    """The block to run with, after checking the estimate against ``limit`` bytes.

    An automatic block is halved until it fits (with a :class:`MemoryNote`); anything else
    that does not fit is refused, before any allocation, naming the estimate and the
    arguments (flags) that reduce it.
    """
    if limit is None:
        return block
    est = memory_estimate(num_runs, num_samples, F, block, n_dev, dtype, n_hist)
    if est["total"] <= limit:
        return block
    if auto:
        b = block
        while b > 1 and est["total"] > limit:
            b = max(b // 2, 1)
            est = memory_estimate(num_runs, num_samples, F, b, n_dev, dtype, n_hist)
        if est["total"] <= limit:
            warnings.warn(
                MemoryNote(
                    f"block of {block} trajectories per device would not fit the available "
                    f"memory ({_limits.format_bytes(limit)}); running blocks of {b}"
                ),
                stacklevel=3,
            )
            return b
    raise ValueError(
        _memory_message(est, limit)
        + ": reduce num_runs (--runs; or split the run with first_index), num_samples "
        "(--samples), the bank size (--bank), the history count or block_size (--block-size)"
    )


def manifest_fields(base_key, family, filt, bank, num_samples, block, n_dev, temperatures,
                    horizon, dtype) -> dict:  # fmt: skip
    """What a run's results depend on, as JSON values (the checkpoint manifest).

    ``num_runs`` and ``first_index`` are not part of it: block files are named by the global
    index of their first trajectory, so a resumed run may be longer or another share.

    Args:
        base_key: the run's PRNG key (raw or typed).
        family: the scenario family (recorded by ``repr``).
        filt: the filter value (recorded by ``repr``).
        bank: the params bank, ``(F,)`` or scalar leaves.
        num_samples: ``T``.
        block: trajectories per device per call.
        n_dev: devices used.
        temperatures: the 3 soft-violation temperatures.
        horizon: the soft convergence's horizon (or ``None``).
        dtype: the run's float dtype.

    Returns:
        A JSON-ready dict (engine, filter, params, family, seed, sizes, dtype and versions).
    """
    import jaxtma

    key = base_key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return {
        "engine": "montecarlo.run",
        "filter": repr(filt),
        "params": {k: np.asarray(v, np.float64).tolist() for k, v in bank._asdict().items()},
        "family": repr(family),
        "seed": np.asarray(key).tolist(),
        "num_samples": int(num_samples),
        "block_size": int(block),
        "num_devices": int(n_dev),
        "num_processes": int(jax.process_count()),
        "temperatures": list(temperatures),
        "horizon": horizon,
        "dtype": jnp.dtype(dtype).name,
        "version": jaxtma.__version__,
        "jax": jax.__version__,
    }


class _Plan(NamedTuple):
    """What :func:`run` decided before compiling (validated arguments, devices, block)."""

    base_key: Any
    num_runs: int
    first_index: int
    num_samples: int
    temperatures: tuple
    horizon: int | None
    history_indices: np.ndarray
    devices: list
    dtype: Any
    bank: Any
    F: int
    block: int
    n_dev: int
    step: int
    num_blocks: int
    padding: float


def _plan(
    base_key, family, filter, bank, num_samples, num_runs, *, block_size, temperatures, horizon,
    history_indices, dtype, devices, first_index, memory_limit,
) -> _Plan:  # fmt: skip
    """:func:`run`'s validation and choices, before anything is compiled (its docstring)."""
    num_runs = check_int("num_runs", num_runs, 1, 2**32 - 1)
    first_index = check_int("first_index", first_index, 0, 2**32 - 1 - num_runs)
    num_samples = check_int("num_samples", num_samples, 3, _limits.MAX_SAMPLES)
    if block_size is not None:
        block_size = check_int("block_size", block_size, 1)
    if not callable(family):
        raise ValueError("family must be a callable key -> Scenario (see jaxtma.families)")
    try:
        hash(family)
    except TypeError:
        raise ValueError("family must be hashable (a NamedTuple of jaxtma.families)") from None
    limit = getattr(family, "max_samples", None)
    if limit is not None and num_samples > limit:
        raise ValueError(
            f"num_samples = {num_samples} exceeds the family's max_samples = "
            f"{limit} (its minimum-range guarantee); build the family for it"
        )
    if not hasattr(filter, "summaries") or not hasattr(filter, "schema"):
        raise ValueError(
            f"filter must be a filter value (jaxtma.filters.UKF(), EKF(), IMM(), ...), "
            f"got {type(filter).__name__}"
        )
    filter.validate()
    temperatures = _check_temperatures(temperatures)
    if horizon is not None:
        horizon = check_int("horizon", horizon, 1)
    history_indices = np.asarray(history_indices, dtype=np.int64).reshape(-1)
    last = first_index + num_runs
    if history_indices.size and (
        history_indices.min() < first_index or history_indices.max() >= last
    ):
        raise ValueError(
            f"history_indices must lie in [{first_index}, {last}) "
            "(first_index, first_index + num_runs)"
        )
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices is empty")
    if not isinstance(base_key, jax.Array):
        base_key = jnp.asarray(base_key)
    dtype = _resolve_dtype(dtype, family, base_key)
    if bank is None:
        bank = filter.default_params(dtype)
    params_lib.check_pairing(filter, bank, name="bank", hint="make_bank(filter, ...)")
    F = params_lib.check(filter.schema, bank)
    bank = params_lib.stack_broadcast(bank, F, dtype)

    if (len(devices) > 1 and not runtime.linalg_safe_devices(len(devices))
            and _calls_host_linalg(family, filter, bank, num_samples, temperatures, horizon,
                                   dtype, devices)):  # fmt: skip
        devices = devices[:1]
    if block_size is None:
        platform = devices[0].platform
        block, used = auto_block(num_runs, len(devices), MAX_AUTO_BLOCK.get(platform, 4096))
        if all(getattr(d, "process_index", 0) == jax.process_index() for d in devices):
            devices = devices[:used]  # fewer local devices for a very small run
    else:
        block = min(block_size, num_runs)
    n_dev = len(devices)
    if memory_limit == "auto":
        memory_limit = _limits.available_memory()
    block = _fit_memory(
        num_runs, num_samples, F, block, n_dev, dtype, int(history_indices.size),
        memory_limit, block_size is None,
    )  # fmt: skip
    step = block * n_dev
    num_blocks = -(-num_runs // step)
    padding = (num_blocks * step - num_runs) / (num_blocks * step)
    return _Plan(base_key, num_runs, first_index, num_samples, temperatures, horizon,
                 history_indices, devices, dtype, bank, F, block, n_dev, step, num_blocks,
                 padding)  # fmt: skip


def precompile(
    base_key,
    family,
    filter,
    bank=None,
    num_samples: int = 600,
    num_runs: int = 1000,
    *,
    block_size: int | None = None,
    temperatures=summary.DEFAULT_TEMPERATURES,
    horizon: int | None = None,
    history_indices=(),
    dtype=None,
    devices=None,
    first_index: int = 0,
    memory_limit: int | None | str = "auto",
) -> float:
    """Compile the block program that :func:`run` with the same arguments will call.

    The program goes into the in-process cache that :func:`run` reads, so the run that
    follows does not compile. Its use is :func:`compile_ahead`: XLA compiles on one core, with
    Python's lock released, so several runs' programs compile at once on several cores.

    Args:
        base_key: as :func:`run`.
        family: as :func:`run`.
        filter: as :func:`run`.
        bank: as :func:`run`.
        num_samples: as :func:`run`.
        num_runs: as :func:`run` (with the devices, it fixes the block).
        block_size: as :func:`run`.
        temperatures: as :func:`run`.
        horizon: as :func:`run`.
        history_indices: as :func:`run`.
        dtype: as :func:`run`.
        devices: as :func:`run`.
        first_index: as :func:`run`.
        memory_limit: as :func:`run`.

    Returns:
        Seconds spent compiling (0 when the program was compiled already).

    Raises:
        ValueError: for bad arguments, as :func:`run`.
    """
    pl = _plan(base_key, family, filter, bank, num_samples, num_runs, block_size=block_size,
               temperatures=temperatures, horizon=horizon, history_indices=history_indices,
               dtype=dtype, devices=devices, first_index=first_index,
               memory_limit=memory_limit)  # fmt: skip
    _, _, seconds = _compiled_block(
        pl.base_key, family, filter, pl.bank, pl.num_samples, pl.block, pl.temperatures,
        pl.horizon, pl.dtype, pl.devices,
    )  # fmt: skip
    return seconds


def compile_ahead(calls, max_workers: int | None = None) -> float:
    """:func:`precompile` several runs at once, one thread per core.

    Args:
        calls: ``(args, kwargs)`` pairs, each the arguments of one :func:`run` to come (only
            what :func:`precompile` takes; others such as ``progress`` are ignored).
        max_workers: threads (default: the usable cores, :func:`jaxtma.runtime.usable_cores`).

    Returns:
        Wall seconds of the whole.
    """
    from concurrent.futures import ThreadPoolExecutor

    from jaxtma import runtime

    keep = set(inspect.signature(precompile).parameters)
    jobs = [(a, {k: v for k, v in kw.items() if k in keep}) for a, kw in calls]
    t0 = time.perf_counter()
    workers = max_workers or runtime.usable_cores()
    if len(jobs) < 2 or workers < 2:
        for a, kw in jobs:
            precompile(*a, **kw)
    else:
        pool = ThreadPoolExecutor(max_workers=min(workers, len(jobs)))
        try:
            for f in [pool.submit(precompile, *a, **kw) for a, kw in jobs]:
                f.result()
        finally:
            # On an error or a stop (Ctrl-C) the compiles not yet started are dropped: only
            # those running (one per core; XLA cannot be interrupted) delay the exit.
            pool.shutdown(wait=False, cancel_futures=True)
    return time.perf_counter() - t0


def run(
    base_key,
    family,
    filter,
    bank=None,
    num_samples: int = 600,
    num_runs: int = 1000,
    *,
    block_size: int | None = None,
    temperatures=summary.DEFAULT_TEMPERATURES,
    horizon: int | None = None,
    history_indices=(),
    progress: bool = True,
    dtype=None,
    devices=None,
    first_index: int = 0,
    checkpoint=None,
    resume: bool = False,
    memory_limit: int | None | str = "auto",
) -> BankResult:
    """Run ``num_runs`` trajectories of ``family`` through every member of ``bank``.

    Args:
        base_key: PRNG key; trajectory ``i`` uses ``fold_in(base_key, i)`` (module docstring).
        family: hashable callable ``key -> Scenario`` (:mod:`jaxtma.families`); it may
            state ``max_samples``, the longest run its minimum-range guarantee covers.
        filter: the filter value (:mod:`jaxtma.filters`): ``UKF()`` runs its batch-last
            kernel, ``Vmapped(UKF())`` the vmapped readable reference, ``EKF()``, ``IMM()``.
        bank: the filter's params container with scalar or ``(F,)`` leaves
            (:func:`jaxtma.params.make_bank`); ``None`` = the filter's defaults.
        num_samples: run length ``T``.
        num_runs: ``N``.
        block_size: trajectories per device per compiled call (memory and compiled shape);
            ``None``: chosen from ``num_runs`` and the devices for at most 5 % padding
            (:func:`auto_block`, module docstring).
        temperatures: 3 soft-violation temperatures (course rad, speed m/s, elevation rad).
        horizon: optional bound on the samples the soft convergence counts.
        history_indices: global indices whose full histories to return.
        progress: progress bar (tqdm) on stderr between blocks.
        dtype: ``float32``/``float64``; default: the family's dtype. Scenario and bank are
            cast to it.
        devices: devices to shard over (default ``jax.local_devices()``).
        first_index: global index of the first trajectory: the run covers indices
            ``first_index .. first_index + num_runs - 1`` (one host's share of a multi-host
            run; the results equal the same indices of a single larger run).
        checkpoint: a folder: every finished block's summaries are written there atomically,
            with a checksum, under a manifest of everything the results depend on
            (:func:`manifest_fields`, :mod:`jaxtma.checkpoint`). With several processes each
            writes its own ``process-<i>`` sub-folder.
        resume: continue the checkpoint in ``checkpoint``: its complete blocks are read, not
            computed (the results are the same bits); a corrupt block file is recomputed. A
            checkpoint of another job is refused naming what differs. Without ``resume`` a
            folder that holds a checkpoint is refused.
        memory_limit: bytes the run may use; ``"auto"`` (default): the cgroup limit or free
            memory (:func:`jaxtma._limits.available_memory`); ``None``: no check. The
            estimate (:func:`memory_estimate`) is checked before anything is allocated: an
            automatic block is made smaller to fit (:class:`MemoryNote`), anything else is
            refused with a ``ValueError`` giving the estimate.

    Returns:
        :class:`BankResult` with summaries ``(F, N, ...)``.

    Raises:
        ValueError: for bad arguments, before anything is traced.
    """
    t_start = time.perf_counter()
    pl = _plan(base_key, family, filter, bank, num_samples, num_runs, block_size=block_size,
               temperatures=temperatures, horizon=horizon, history_indices=history_indices,
               dtype=dtype, devices=devices, first_index=first_index,
               memory_limit=memory_limit)  # fmt: skip
    (base_key, num_runs, first_index, num_samples, temperatures, horizon, history_indices,
     devices, dtype, bank, F, block, n_dev, step, num_blocks, padding) = pl  # fmt: skip
    ckpt = None
    if checkpoint is not None:
        from jaxtma.checkpoint import Checkpoint

        folder = checkpoint
        if jax.process_count() > 1:
            import os

            folder = os.path.join(os.fspath(checkpoint), f"process-{jax.process_index()}")
        fields = manifest_fields(base_key, family, filter, bank, num_samples, block, n_dev,
                                 temperatures, horizon, dtype)  # fmt: skip
        ckpt = Checkpoint(folder, "mc", fields, resume=resume)
    compiled, replicated, compile_s = _compiled_block(
        base_key, family, filter, bank, num_samples, block, temperatures, horizon, dtype, devices
    )
    key_d = jax.device_put(base_key, replicated)
    bank_d = jax.device_put(bank, replicated)

    from tqdm import tqdm

    bar = tqdm(
        total=num_runs, desc=f"mc {filter.kind}", unit="traj", disable=not progress,
        dynamic_ncols=True,
    )  # fmt: skip
    parts: list = [None] * num_blocks
    man_parts: list = [None] * num_blocks
    leaf_names = summary.TrajectorySummary._fields

    def block_name(start):
        return f"block-{first_index + start:010d}"

    def collect(out, b, start):
        summ, man, broken = jax.tree_util.tree_map(_fetch, out)
        count = min(step, num_runs - start)
        if np.any(broken[:count]):
            i = first_index + start + int(np.argmax(broken[:count]))
            raise ValueError(
                f"family {family!r} states random_acceleration = False but trajectory {i} "
                "has sigma_accel != 0: set random_acceleration = True on the family"
            )
        parts[b] = jax.tree_util.tree_map(lambda a: a[:, :count], summ)
        man_parts[b] = man[:count]
        if ckpt is not None:
            arrays = {f: getattr(parts[b], f) for f in leaf_names}
            arrays.update(maneuvering=man_parts[b], start=first_index + start, count=count)
            ckpt.save(block_name(start), arrays)
        bar.update(count)

    def restore(b, start):
        data = ckpt.load(block_name(start)) if ckpt is not None else None
        count = min(step, num_runs - start)
        if data is None or int(data["start"]) != first_index + start or int(data["count"]) != count:
            return False  # missing, corrupt, or another cut of the indices: computed again
        parts[b] = summary.TrajectorySummary(*(data[f] for f in leaf_names))
        man_parts[b] = data["maneuvering"]
        bar.update(count)
        return True

    done = np.zeros(num_blocks, bool)
    if ckpt is not None and resume:
        done = np.array([restore(b, b * step) for b in range(num_blocks)], bool)
        if not all(getattr(d, "process_index", 0) == jax.process_index() for d in devices):
            # One global mesh: every process must skip the same blocks (they run together).
            from jax.experimental import multihost_utils

            agreed = np.all(multihost_utils.process_allgather(done), axis=0)
            for i in np.flatnonzero(done & ~agreed):
                parts[i] = man_parts[i] = None
            done = agreed
    resumed = int(done.sum())

    pending = None
    try:
        for b in range(num_blocks):
            if done[b]:
                continue
            start = b * step
            out = compiled(
                key_d,
                jax.device_put(jnp.asarray(first_index + start, jnp.uint32), replicated),
                bank_d,
            )
            if pending is not None:
                collect(*pending)
            pending = (out, b, start)
        if pending is not None:
            collect(*pending)
    finally:
        bar.close()
    result_summary = jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=1), *parts)
    maneuvering = np.concatenate(man_parts)

    histories = None
    if history_indices.size:
        histories = _histories(base_key, family, filter, bank, num_samples, history_indices, dtype)
    return BankResult(
        summary=result_summary,
        maneuvering=maneuvering,
        histories=histories,
        filter=filter,
        bank=jax.device_get(bank),
        num_runs=num_runs,
        num_samples=num_samples,
        first_index=first_index,
        block_size=block,
        num_blocks=num_blocks,
        num_devices=n_dev,
        padding_fraction=padding,
        dtype=jnp.dtype(dtype).name,
        wall_time_s=time.perf_counter() - t_start,
        compile_time_s=compile_s,
        resumed_blocks=resumed,
        corrupt_blocks=len(ckpt.corrupt) if ckpt is not None else 0,
    )


def _histories(base_key, family, filt, bank, num_samples, indices, dtype):
    @jax.jit
    def fn(base_key, idx, bank):
        keys = jax.vmap(lambda i: jax.random.fold_in(base_key, i))(idx)
        scen, truth, meas = draw(keys, family, num_samples, dtype)
        est, info = jax.lax.map(lambda p: filt.histories(p, meas), bank)
        return scen, truth, meas, est, info

    scen, truth, meas, est, info = jax.device_get(
        fn(base_key, jnp.asarray(indices, jnp.uint32), bank)
    )
    return Histories(
        indices=np.asarray(indices),
        scenarios=scen,
        truth=truth,
        measurements=meas,
        estimates=est,
        info=info,
    )

"""Monte Carlo layer: the one place where trajectories are batched.

:func:`run` runs ``num_runs`` trajectories drawn from a scenario family through a filter bank
in fixed-size blocks, one compiled function for every block, sharded over the local devices,
and returns per-trajectory, per-filter summaries (:class:`BankResult`);
:func:`summarise_bank` turns them into statistics per bank member.

Keys and reproducibility:

* Trajectory ``i`` (global index, from 0) has key ``key_i = fold_in(base_key, i)``
  (:func:`trajectory_keys`). Its scenario is ``family(fold_in(key_i, SCENARIO_SALT))`` and its
  noise is simulated from ``key_i`` itself, exactly as :func:`run_one` and :func:`run_batch`
  do, so ``run`` over a fixed preset reproduces ``run_batch``. Nothing depends on the block a
  trajectory falls in, on the block size or on the device that runs it.
* ``block_size`` is the number of trajectories **per device** in one compiled call (the
  compiled shape); a step covers ``block_size * num_devices`` consecutive indices, device
  ``d`` taking the ``d``-th slice. Every trajectory therefore runs a program of the same
  per-device shape whatever the device count and whichever slot it lands in: results are
  bitwise identical for any number of blocks at a fixed block size, for any ``first_index``
  offset, and (fast backend, measured) for 1 and 2 devices. The reference backend's
  summaries reduce over time with ``jnp.sum``/``cumsum``, which XLA compiles differently in
  the multi-device program: they agree across device counts to about 1e-13 relative, not
  bitwise. When ``num_runs < block_size`` the block shrinks to ``num_runs`` (independently
  of the device count). Different block sizes compile different programs: results agree to
  rounding (see :func:`compare_summaries`).
* Several hosts: ``devices=jax.devices()`` after ``jax.distributed.initialize()`` builds one
  global mesh (every process calls :func:`run` with the same arguments; results are
  all-gathered to every process), or each process runs its own share with
  ``devices=jax.local_devices()`` and ``first_index`` (README, "Running on several hosts").
* The last step is padded with the next indices (real keys, valid computations) and the
  padded rows are dropped; at most two steps are in flight, so memory is flat in ``num_runs``
  (apart from the ``(F, N)`` summaries themselves, about 110 bytes per trajectory and member).

Backends: ``"fast"`` calls :func:`jaxtma.fast.run_summaries` (imported lazily);
``"reference"`` simulates with :func:`jaxtma.scenario.simulate`, filters with
``FILTERS[filter]`` and summarises with :func:`jaxtma.summary.summarise` under ``vmap``, in
sub-batches of at most :data:`REFERENCE_SUB_BATCH` trajectories (``lax.map``) to bound the
memory of the full histories. The bank is looped over with ``lax.map`` (one member's kernel is
compiled once). Histories requested with ``history_indices`` are recomputed with the
reference path for those few trajectories.
"""

from __future__ import annotations

import itertools
import math
import sys
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxtma import scenario as scenario_lib
from jaxtma import summary, ukf
from jaxtma.params import FilterConfig, FilterParams, make_params

__all__ = [
    "run_one",
    "trajectory_keys",
    "run_batch",
    "run",
    "BankResult",
    "Histories",
    "FILTERS",
    "register_filter",
    "make_bank",
    "bank_size",
    "bank_settings",
    "params_to_user",
    "summarise_bank",
    "censored_percentile",
    "compare_summaries",
    "fast_available",
    "resolve_backend",
    "SCENARIO_SALT",
    "USER_FIELDS",
    "QUANTITIES",
]

#: ``fold_in`` constant that derives a trajectory's scenario key from its key.
SCENARIO_SALT = 0x5CE7A
#: Largest sub-batch the reference backend vmaps over at once.
REFERENCE_SUB_BATCH = 256
#: Quantities of ``TrajectorySummary.convergence_sample`` (last axis), in order.
QUANTITIES = ("course", "speed", "elevation", "total")
#: Bank fields in user units (as :func:`jaxtma.params.make_params` takes them) and the
#: :class:`FilterParams` field each sets.
USER_FIELDS = {
    "fudge": "fudge",
    "threshold": "threshold",
    "sigma_w": "sigma_w",
    "gate_temperature": "gate_temperature",
    "alpha": "alpha",
    "beta": "beta",
    "kappa": "kappa",
    "sigma_range_m": "sigma_range",
    "sigma_bearing_deg": "sigma_bearing",
    "sigma_elevation_deg": "sigma_elevation",
}
_DEGREE_FIELDS = ("sigma_bearing_deg", "sigma_elevation_deg")

#: Per-trajectory filters of the reference backend: ``fn(params, measurements, config) ->
#: (Estimates, StepInfo)`` with the signature of :func:`jaxtma.ukf.run_filter`.
FILTERS = {"ukf": ukf.run_filter}


def register_filter(name: str, fn) -> None:
    """Register a per-trajectory filter for the reference backend (``run(filter=name)``).

    Args:
        name: a non-empty identifier.
        fn: ``fn(params, measurements, config) -> (Estimates, StepInfo)`` like
            :func:`jaxtma.ukf.run_filter`.
    """
    if not (isinstance(name, str) and name.isidentifier()):
        raise ValueError(f"filter name = {name!r}: must be a non-empty identifier")
    if not callable(fn):
        raise ValueError(f"filter {name!r}: fn must be callable")
    FILTERS[name] = fn  # compiled blocks are cached per function object, so no stale reuse


# --------------------------------------------------------------------------------------------
# Single trajectory and plain vmap (the reference used by ``jaxtma paper``)


def run_one(
    key,
    scen,
    params: FilterParams,
    config: FilterConfig,
    num_samples: int,
    temperatures=summary.DEFAULT_TEMPERATURES,
    return_history: bool = False,
    horizon=None,
):
    """Simulate and filter one trajectory with the reference UKF.

    Returns:
        :class:`jaxtma.summary.TrajectorySummary`, and with ``return_history`` also
        ``(truth, measurements, estimates, info)``.
    """
    truth, meas = scenario_lib.simulate(key, scen, num_samples)
    est, info = ukf.run_filter(params, meas, config)
    result = summary.summarise(truth, est, info, scen, temperatures, horizon)
    if return_history:
        return result, (truth, meas, est, info)
    return result


def trajectory_keys(base_key, start: int, count: int):
    """Keys ``fold_in(base_key, i)`` for ``i in [start, start + count)``."""
    idx = jnp.arange(start, start + count, dtype=jnp.uint32)
    return jax.vmap(lambda i: jax.random.fold_in(base_key, i))(idx)


def run_batch(
    base_key,
    scen,
    params: FilterParams,
    config: FilterConfig,
    num_samples: int,
    num_runs: int,
    return_history: bool = False,
):
    """Plain ``vmap`` over ``num_runs`` trajectories of one scenario (one compiled pass)."""
    keys = trajectory_keys(base_key, 0, num_runs)

    @jax.jit
    def fn(keys, scen, params):
        return jax.vmap(
            lambda k: run_one(k, scen, params, config, num_samples, return_history=return_history)
        )(keys)

    return fn(keys, scen, params)


# --------------------------------------------------------------------------------------------
# Filter banks


def params_to_user(params: FilterParams, index: int | None = None) -> dict:
    """User-unit dict (the ``make_params`` keywords, degrees) of one setting.

    Args:
        params: scalar leaves, or ``(F,)`` leaves with ``index`` choosing the member.
    """
    out = {}
    for user, field in USER_FIELDS.items():
        v = np.asarray(getattr(params, field))
        v = float(v if index is None else np.broadcast_to(v, (max(v.size, index + 1),))[index])
        out[user] = math.degrees(v) if user in _DEGREE_FIELDS else v
    return out


def bank_size(bank: FilterParams) -> int:
    """Number of members ``F`` of a bank (1 for scalar leaves).

    Raises:
        ValueError: if leaves are not scalars or ``(F,)`` of one common ``F``.
    """
    sizes = set()
    for field in FilterParams._fields:
        shape = np.shape(getattr(bank, field))
        if len(shape) > 1:
            raise ValueError(f"bank.{field} has shape {shape}: allowed scalar or (F,)")
        if len(shape) == 1:
            sizes.add(shape[0])
    if len(sizes) > 1:
        raise ValueError(f"bank leaves have different lengths {sorted(sizes)}: need one F")
    size = sizes.pop() if sizes else 1
    if size < 1:
        raise ValueError("bank is empty: need at least one filter setting")
    return size


def bank_settings(bank: FilterParams) -> list[dict]:
    """User-unit dict of every member of a bank."""
    return [params_to_user(bank, i) for i in range(bank_size(bank))]


def make_bank(
    settings=None, *, base=None, detector: str = "full", window: int = 5, dtype=None
) -> FilterParams:
    """Validated filter bank: :class:`FilterParams` with ``(F,)`` leaves.

    Args:
        settings: ``None`` (one default member); a grid ``{field: [values...]}`` (Cartesian
            product, last field varying fastest); or a list of dicts ``[{field: value}, ...]``.
            Fields are the user-unit keywords of :func:`jaxtma.params.make_params`
            (:data:`USER_FIELDS`: ``fudge``, ``threshold``, ``sigma_w``, ..., degrees for
            ``sigma_bearing_deg``/``sigma_elevation_deg``).
        base: values for the fields a setting does not give: a dict of the same keywords, or
            a :class:`FilterParams` with scalar leaves (e.g. from ``jaxtma tune``).
        detector, window: used for the default threshold (chi-square 99 %).
        dtype: leaf dtype (default: the default float).

    Raises:
        ValueError: naming the field (and the member) for unknown fields or bad values.
    """
    if base is None:
        base = {}
    elif isinstance(base, FilterParams):
        base = params_to_user(base)
    elif not isinstance(base, dict):
        raise ValueError(f"base must be a dict or FilterParams, got {type(base).__name__}")
    if settings is None:
        members = [{}]
    elif isinstance(settings, dict):
        for name, values in settings.items():
            if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
                settings = {**settings, name: [values]}
        names = list(settings)
        grids = [list(settings[n]) for n in names]
        for n, g in zip(names, grids, strict=True):
            if not g:
                raise ValueError(f"bank field {n!r} has no values")
        members = [dict(zip(names, combo, strict=True)) for combo in itertools.product(*grids)]
    elif isinstance(settings, (list, tuple)):
        members = list(settings)
        if not members:
            raise ValueError("bank is empty: need at least one filter setting")
    else:
        raise ValueError(
            f"bank settings must be a dict (grid) or a list of dicts, got {type(settings).__name__}"
        )
    params = []
    for i, member in enumerate(members):
        if not isinstance(member, dict):
            raise ValueError(f"bank member {i} must be a dict, got {type(member).__name__}")
        merged = {**base, **member}
        unknown = sorted(set(merged) - set(USER_FIELDS))
        if unknown:
            raise ValueError(
                f"bank member {i}: unknown field {unknown[0]!r}; allowed: {', '.join(USER_FIELDS)}"
            )
        for name, value in merged.items():
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
                raise ValueError(f"bank member {i}: {name} = {value!r} must be a number")
        try:
            params.append(
                make_params(
                    detector=detector,
                    window=window,
                    dtype=dtype,
                    **{k: float(v) for k, v in merged.items()},
                )
            )
        except ValueError as err:
            raise ValueError(f"bank member {i}: {err}") from None
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *params)


def _validate_bank(bank: FilterParams, dtype) -> FilterParams:
    """Broadcast a bank to ``(F,)`` leaves of ``dtype``, validating every member's values."""
    if not isinstance(bank, FilterParams):
        raise ValueError(f"bank must be FilterParams (see make_bank), got {type(bank).__name__}")
    F = bank_size(bank)
    for i in range(F):
        try:
            make_params(**params_to_user(bank, i))
        except ValueError as err:
            raise ValueError(f"bank member {i}: {err}") from None
    return jax.tree_util.tree_map(lambda v: jnp.broadcast_to(jnp.asarray(v, dtype), (F,)), bank)


# --------------------------------------------------------------------------------------------
# Results


class Histories(NamedTuple):
    """Full histories of a few chosen trajectories (reference path).

    Attributes:
        indices: ``(H,)`` global trajectory indices.
        scenarios: :class:`jaxtma.scenario.Scenario`, leaves ``(H, ...)``.
        truth: :class:`jaxtma.scenario.Truth`, leaves ``(H, T, ...)``.
        measurements: :class:`jaxtma.scenario.Measurements`, leaves ``(H, T, ...)``.
        estimates: :class:`jaxtma.ukf.Estimates`, leaves ``(F, H, T, ...)``.
        info: :class:`jaxtma.ukf.StepInfo`, leaves ``(F, H, T, ...)``.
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
        bank: the bank actually run, :class:`FilterParams` with ``(F,)`` leaves.
        config: the :class:`FilterConfig`.
        num_runs, num_samples: ``N`` and ``T``.
        first_index: global index of trajectory 0 of ``summary``.
        block_size: trajectories per device per compiled call (after shrinking).
        num_blocks: compiled calls made.
        num_devices: devices the blocks were sharded over.
        backend: ``"fast"`` or ``"reference"``. filter: the filter name. dtype: its name.
        wall_time_s: total time of :func:`run`. compile_time_s: lowering and compilation
            (0 when the compiled function was cached from an earlier call).
    """

    summary: summary.TrajectorySummary
    maneuvering: np.ndarray
    histories: Histories | None
    bank: FilterParams
    config: FilterConfig
    num_runs: int
    num_samples: int
    first_index: int
    block_size: int
    num_blocks: int
    num_devices: int
    backend: str
    filter: str
    dtype: str
    wall_time_s: float
    compile_time_s: float


# --------------------------------------------------------------------------------------------
# Engine


def fast_available() -> bool:
    """Whether :mod:`jaxtma.fast` imports (the default backend is ``"fast"`` if so)."""
    try:
        from jaxtma import fast  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_backend(backend: str | None, filter: str = "ukf") -> str:
    """The backend :func:`run` uses: ``None`` means fast for the UKF if importable.

    Raises:
        ValueError: for an unknown backend, or ``"fast"`` with another filter or missing.
    """
    if backend is None:
        return "fast" if (filter == "ukf" and fast_available()) else "reference"
    if backend not in ("fast", "reference"):
        raise ValueError(f"backend = {backend!r}: allowed 'fast', 'reference' or None")
    if backend == "fast":
        if filter != "ukf":
            raise ValueError(
                f"backend = 'fast' runs the UKF only; filter = {filter!r} needs "
                "backend = 'reference'"
            )
        if not fast_available():
            raise ValueError("backend = 'fast': jaxtma.fast is not importable")
    return backend


_COMPILED: dict = {}
_TRACES = {"block": 0}


def trace_count() -> int:
    """Times the block function has been traced in this process (for no-retrace tests)."""
    return _TRACES["block"]


def _cast_floats(tree, dtype):
    return jax.tree_util.tree_map(
        lambda v: v.astype(dtype) if jnp.issubdtype(v.dtype, jnp.floating) else v, tree
    )


def _scenario_keys(keys):
    return jax.vmap(lambda k: jax.random.fold_in(k, SCENARIO_SALT))(keys)


def _reference_member(keys, scen, params, config, num_samples, filt, temperatures, horizon):
    def one(args):
        key, s = args
        truth, meas = scenario_lib.simulate(key, s, num_samples)
        est, info = filt(params, meas, config)
        return summary.summarise(truth, est, info, s, temperatures, horizon)

    B = keys.shape[0]
    return jax.lax.map(one, (keys, scen), batch_size=min(B, REFERENCE_SUB_BATCH))


def _block_function(
    family, config, num_samples, block, backend, filter_name, temperatures, horizon, dtype
):
    filt = FILTERS[filter_name]
    if backend == "fast":
        from jaxtma import fast

    def fn(base_key, start, bank):
        _TRACES["block"] += 1
        offset = start + jax.lax.axis_index("batch").astype(jnp.uint32) * jnp.uint32(block)
        idx = offset + jnp.arange(block, dtype=jnp.uint32)
        keys = jax.vmap(lambda i: jax.random.fold_in(base_key, i))(idx)
        scen = _cast_floats(jax.vmap(lambda k: family(k))(_scenario_keys(keys)), dtype)
        maneuvering = jax.vmap(scenario_lib.has_maneuver)(scen)

        def member(params):
            if backend == "fast":
                return fast.run_summaries(
                    keys, scen, params, config, num_samples, temperatures, horizon
                )
            return _reference_member(
                keys, scen, params, config, num_samples, filt, temperatures, horizon
            )

        return jax.lax.map(member, bank), maneuvering

    return fn


def _compiled_block(
    base_key,
    family,
    bank,
    config,
    num_samples,
    block,
    backend,
    filter_name,
    temperatures,
    horizon,
    dtype,
    devices,
):
    mesh = Mesh(np.asarray(devices), ("batch",))
    F = bank.fudge.shape[0]
    key_aval = jax.ShapeDtypeStruct(base_key.shape, base_key.dtype)
    try:
        hash(family)
        family_key = family
    except TypeError:
        family_key = ("id", id(family))
    cache_key = (
        family_key,
        config,
        num_samples,
        block,
        backend,
        filter_name,
        temperatures,
        horizon,
        jnp.dtype(dtype).name,
        F,
        key_aval.shape,
        str(key_aval.dtype),
        tuple(d.id for d in devices),
        id(FILTERS[filter_name]),
    )
    hit = _COMPILED.get(cache_key)
    if hit is not None:
        return hit + (0.0,)
    fn = _block_function(
        family, config, num_samples, block, backend, filter_name, temperatures, horizon, dtype
    )
    spec_f_batch = PartitionSpec(None, "batch")
    sharded = jax.shard_map(
        fn,
        mesh=mesh,
        check_vma=False,
        in_specs=(PartitionSpec(), PartitionSpec(), PartitionSpec()),
        out_specs=(spec_f_batch, PartitionSpec("batch")),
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


class _Progress:
    def __init__(self, total, enabled, desc):
        self.total, self.done, self.enabled, self.bar = total, 0, enabled, None
        if not enabled:
            return
        try:
            from tqdm.auto import tqdm

            self.bar = tqdm(
                total=total, desc=desc, unit="traj", file=sys.stderr, dynamic_ncols=True
            )
        except ImportError:
            self.bar = None
        self.desc = desc

    def update(self, n):
        self.done += n
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(n)
        else:
            pct = 100.0 * self.done / self.total
            print(
                f"\r{self.desc}: {self.done}/{self.total} trajectories ({pct:.0f} %)",
                end="",
                file=sys.stderr,
                flush=True,
            )

    def close(self):
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.close()
        else:
            print(file=sys.stderr)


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
    dtype = jnp.dtype(dtype)
    if dtype not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
        raise ValueError(f"dtype = {dtype.name!r}: allowed float32, float64")
    if dtype == jnp.dtype(jnp.float64) and not jax.config.jax_enable_x64:
        raise ValueError(
            "dtype = 'float64' needs jax_enable_x64 (jax.config.update('jax_enable_x64', True))"
        )
    return dtype


def _check_int(name, value, low, high=None):
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, np.integer))
        or value < low
        or (high is not None and value > high)
    ):
        allowed = f"integer >= {low}" if high is None else f"integer [{low}, {high}]"
        raise ValueError(f"{name} = {value!r} is out of range: allowed {allowed}")
    return int(value)


def run(
    base_key,
    family,
    bank: FilterParams,
    config: FilterConfig = FilterConfig(),
    num_samples: int = 600,
    num_runs: int = 1000,
    *,
    block_size: int = 4096,
    backend: str | None = None,
    filter: str = "ukf",
    temperatures=summary.DEFAULT_TEMPERATURES,
    horizon: int | None = None,
    history_indices=(),
    progress: bool = True,
    dtype=None,
    devices=None,
    first_index: int = 0,
) -> BankResult:
    """Run ``num_runs`` trajectories of ``family`` through every member of ``bank``.

    Args:
        base_key: PRNG key; trajectory ``i`` uses ``fold_in(base_key, i)`` (module docstring).
        family: hashable callable ``key -> Scenario`` (:mod:`jaxtma.families`); it may
            state ``max_samples``, the longest run its minimum-range guarantee covers.
        bank: :class:`FilterParams` with scalar or ``(F,)`` leaves (:func:`make_bank`).
        config: static filter choices.
        num_samples: run length ``T``.
        num_runs: ``N``.
        block_size: trajectories per device per compiled call (memory and compiled shape).
        backend: ``"fast"``, ``"reference"`` or ``None`` (fast if importable and ``filter``
            is ``"ukf"``, else reference).
        filter: name in :data:`FILTERS` (reference backend for anything but ``"ukf"``).
        temperatures: 3 soft-violation temperatures (course rad, speed m/s, elevation rad).
        horizon: optional bound on the samples the soft convergence counts.
        history_indices: global indices whose full histories to return.
        progress: progress bar on stderr between blocks.
        dtype: ``float32``/``float64``; default: the family's dtype. Scenario and bank are
            cast to it.
        devices: devices to shard over (default ``jax.local_devices()``).
        first_index: global index of the first trajectory: the run covers indices
            ``first_index .. first_index + num_runs - 1`` (one host's share of a multi-host
            run; the results equal the same indices of a single larger run).

    Returns:
        :class:`BankResult` with summaries ``(F, N, ...)``.

    Raises:
        ValueError: for bad arguments, before anything is traced.
    """
    t_start = time.perf_counter()
    num_runs = _check_int("num_runs", num_runs, 1, 2**32 - 1)
    first_index = _check_int("first_index", first_index, 0, 2**32 - 1 - num_runs)
    num_samples = _check_int("num_samples", num_samples, 3)
    block_size = _check_int("block_size", block_size, 1)
    limit = getattr(family, "max_samples", None)
    if limit is not None and num_samples > limit:
        raise ValueError(
            f"num_samples = {num_samples} exceeds the family's max_samples = "
            f"{limit} (its minimum-range guarantee); build the family for it"
        )
    if not callable(family):
        raise ValueError("family must be a callable key -> Scenario (see jaxtma.families)")
    config = config.validate()
    if filter not in FILTERS:
        raise ValueError(f"filter = {filter!r}: allowed {sorted(FILTERS)}")
    backend = resolve_backend(backend, filter)
    try:
        temperatures = tuple(float(t) for t in np.asarray(temperatures, float).reshape(-1))
    except (TypeError, ValueError):
        raise ValueError(f"temperatures = {temperatures!r}: need 3 positive numbers") from None
    if len(temperatures) != 3 or not all(math.isfinite(t) and t > 0 for t in temperatures):
        raise ValueError(f"temperatures = {temperatures!r}: need 3 positive numbers")
    if horizon is not None:
        horizon = _check_int("horizon", horizon, 1)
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
    bank = _validate_bank(bank, dtype)

    n_dev = len(devices)
    block = min(block_size, num_runs)
    step = block * n_dev
    num_blocks = -(-num_runs // step)
    compiled, replicated, compile_s = _compiled_block(
        base_key,
        family,
        bank,
        config,
        num_samples,
        block,
        backend,
        filter,
        temperatures,
        horizon,
        dtype,
        devices,
    )
    key_d = jax.device_put(base_key, replicated)
    bank_d = jax.device_put(bank, replicated)

    bar = _Progress(num_runs, progress, f"mc {backend}")
    parts, man_parts = [], []

    def collect(out, start):
        summ, man = jax.tree_util.tree_map(_fetch, out)
        count = min(step, num_runs - start)
        parts.append(jax.tree_util.tree_map(lambda a: a[:, :count], summ))
        man_parts.append(man[:count])
        bar.update(count)

    pending = None
    try:
        for b in range(num_blocks):
            start = b * step
            out = compiled(
                key_d,
                jax.device_put(jnp.asarray(first_index + start, jnp.uint32), replicated),
                bank_d,
            )
            if pending is not None:
                collect(*pending)
            pending = (out, start)
        collect(*pending)
    finally:
        bar.close()
    result_summary = jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=1), *parts)
    maneuvering = np.concatenate(man_parts)

    histories = None
    if history_indices.size:
        histories = _histories(
            base_key, family, bank, config, num_samples, filter, history_indices, dtype
        )
    return BankResult(
        summary=result_summary,
        maneuvering=maneuvering,
        histories=histories,
        bank=jax.device_get(bank),
        config=config,
        num_runs=num_runs,
        num_samples=num_samples,
        first_index=first_index,
        block_size=block,
        num_blocks=num_blocks,
        num_devices=n_dev,
        backend=backend,
        filter=filter,
        dtype=jnp.dtype(dtype).name,
        wall_time_s=time.perf_counter() - t_start,
        compile_time_s=compile_s,
    )


def _histories(base_key, family, bank, config, num_samples, filter_name, indices, dtype):
    filt = FILTERS[filter_name]

    @jax.jit
    def fn(base_key, idx, bank):
        keys = jax.vmap(lambda i: jax.random.fold_in(base_key, i))(idx)
        scen = _cast_floats(jax.vmap(lambda k: family(k))(_scenario_keys(keys)), dtype)
        truth, meas = jax.vmap(scenario_lib.simulate, in_axes=(0, 0, None))(keys, scen, num_samples)
        est, info = jax.vmap(lambda p: jax.vmap(lambda m: filt(p, m, config))(meas))(bank)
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


# --------------------------------------------------------------------------------------------
# Statistics


def censored_percentile(samples, converged, q):
    """Percentile ``q`` (0..100) of right-censored samples; ``None`` where it is censored.

    Censored runs (``converged`` False) count as ``+inf``. The percentile interpolates
    linearly between order statistics (numpy's default); if an order statistic it uses is
    censored, the percentile is unknown and ``None`` is returned. ``None`` for no samples.

    Args:
        samples: ``(n,)`` values (those of censored runs are ignored).
        converged: ``(n,)`` bool.
        q: percentile in [0, 100].

    Returns:
        float or ``None``.
    """
    if not 0.0 <= float(q) <= 100.0:
        raise ValueError(f"q = {q!r} is out of range: allowed [0, 100]")
    samples = np.asarray(samples, dtype=float).reshape(-1)
    converged = np.asarray(converged, dtype=bool).reshape(-1)
    if samples.shape != converged.shape:
        raise ValueError(f"samples {samples.shape} and converged {converged.shape} differ")
    n = samples.size
    if n == 0:
        return None
    values = np.sort(np.where(converged, samples, np.inf))
    pos = float(q) / 100.0 * (n - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, n - 1)
    frac = pos - lo
    if not np.isfinite(values[lo]) or (frac > 0 and not np.isfinite(values[hi])):
        return None
    if frac == 0:
        return float(values[lo])
    return float(values[lo] + frac * (values[hi] - values[lo]))


def _percentiles(samples, converged, prefix):
    return {
        f"{prefix}_{name}": censored_percentile(samples, converged, q)
        for name, q in (("p10", 10), ("median", 50), ("p90", 90))
    }


def _mean(x):
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if x.size else None


def summarise_bank(result: BankResult) -> list[dict]:
    """Statistics per bank member (JSON-ready: floats, ints, ``None``).

    Per member: ``params`` (user units) and, for each quantity ``q`` of :data:`QUANTITIES`,
    ``q`` -> ``{sample_p10, sample_median, sample_p90, delay_p10, delay_median, delay_p90,
    fraction_converged, soft_mean}`` (censored runs as +inf: a percentile among them is
    ``None``; delay = sample - k0); ``position_rmse_mean`` (m), ``velocity_rmse_mean`` (m/s),
    ``mean_nis`` (means over trajectories of the per-trajectory values, non-finite values
    left out), ``gate_fraction``; ``maneuvering_runs``, ``fraction_detected`` (among
    manoeuvring runs, ``None`` if none), ``detection_delay_median``/``_p90`` (among detected
    runs); ``false_alarm_rate`` (pooled: sum of alarms / sum of counted samples);
    ``repairs`` (total), ``runs_with_repairs``; ``nonfinite`` (total count), ``runs_nonfinite``.
    """
    s = result.summary
    man = np.asarray(result.maneuvering, bool)
    out = []
    for f, params in enumerate(bank_settings(result.bank)):
        entry = {"params": params}
        samples = np.asarray(s.convergence_sample[f])
        conv = np.asarray(s.converged[f])
        k0 = np.asarray(s.k0[f])
        soft = np.asarray(s.soft_convergence[f])
        for qi, name in enumerate(QUANTITIES):
            d = {"fraction_converged": float(np.mean(conv[:, qi]))}
            d.update(_percentiles(samples[:, qi], conv[:, qi], "sample"))
            d.update(_percentiles(samples[:, qi] - k0, conv[:, qi], "delay"))
            d["soft_mean"] = _mean(soft[:, qi])
            entry[name] = d
        detected = np.asarray(s.detected[f]) & man
        delays = np.asarray(s.detection_delay[f])[detected]
        fa = int(np.sum(s.false_alarms[f]))
        fa_n = int(np.sum(s.false_alarm_samples[f]))
        entry.update(
            position_rmse_mean=_mean(s.position_rmse[f]),
            velocity_rmse_mean=_mean(s.velocity_rmse[f]),
            mean_nis=_mean(s.mean_nis[f]),
            gate_fraction=_mean(s.gate_fraction[f]),
            maneuvering_runs=int(man.sum()),
            fraction_detected=float(detected.sum() / man.sum()) if man.any() else None,
            detection_delay_median=float(np.median(delays)) if delays.size else None,
            detection_delay_p90=float(np.percentile(delays, 90)) if delays.size else None,
            false_alarms=fa,
            false_alarm_samples=fa_n,
            false_alarm_rate=fa / fa_n if fa_n else None,
            repairs=int(np.sum(s.repairs[f])),
            runs_with_repairs=int(np.sum(np.asarray(s.repairs[f]) > 0)),
            nonfinite=int(np.sum(s.nonfinite[f])),
            runs_nonfinite=int(np.sum(np.asarray(s.nonfinite[f]) > 0)),
        )
        out.append(entry)
    return out


_DISCRETE = (
    "convergence_sample",
    "converged",
    "k0",
    "detection_delay",
    "detected",
    "false_alarms",
    "false_alarm_samples",
    "repairs",
    "nonfinite",
)
_GATE_FIELDS = ("detection_delay", "detected", "false_alarms")


def compare_summaries(a: summary.TrajectorySummary, b: summary.TrajectorySummary) -> dict:
    """Compare two summaries of the same trajectories (leaves ``(..., N, ...)``).

    A trajectory (per member) has a *gate-decision difference* if its ``gate_fraction`` or
    any gate-driven count (detection delay, detected, false alarms) differs; its float
    fields can then legitimately differ by much more than rounding, so the relative
    difference is taken over the other trajectories only.

    Returns:
        dict: ``gate_differences`` (count of member-trajectory pairs), ``discrete_differences``
        (pairs with any integer/bool field different, gate differences excluded),
        ``max_rel_diff`` (largest ``|a - b| / max(|a|, |b|, tiny)`` of float fields over
        pairs without a gate difference), ``pairs``.
    """
    ga, gb = np.asarray(a.gate_fraction), np.asarray(b.gate_fraction)
    gate = ga != gb
    for field in _GATE_FIELDS:
        gate = gate | (np.asarray(getattr(a, field)) != np.asarray(getattr(b, field)))
    discrete = np.zeros_like(gate)
    max_rel = 0.0
    for field in summary.TrajectorySummary._fields:
        x, y = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
        extra = x.ndim - gate.ndim
        g = gate.reshape(gate.shape + (1,) * extra)
        if field in _DISCRETE:
            diff = x != y
            discrete = discrete | np.any(diff & ~g, axis=tuple(range(gate.ndim, x.ndim)))
            continue
        x, y = x.astype(float), y.astype(float)
        both_nan = np.isnan(x) & np.isnan(y)
        scale = np.maximum(np.maximum(np.abs(x), np.abs(y)), 1e-300)
        rel = np.where(both_nan | g, 0.0, np.abs(x - y) / scale)
        rel = np.where(np.isnan(rel), np.inf, rel)
        if rel.size:
            max_rel = max(max_rel, float(np.max(rel)))
    return {
        "gate_differences": int(np.sum(gate)),
        "discrete_differences": int(np.sum(discrete)),
        "max_rel_diff": max_rel,
        "pairs": int(gate.size),
    }

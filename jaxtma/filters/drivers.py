"""Drivers of a filter value: the scan, the streaming and batching drivers, and their defaults.

* :func:`scan_filter`: the ``lax.scan`` of a one-sample step over a measurement sequence (every
  ``run`` is one); :func:`stream_filter`: the same over a long sequence given in chunks, the
  carry carried across.
* :func:`simulate_and_summarise`, :func:`vmap_summaries`, :func:`vmap_histories`: the
  reference batching, ``vmap`` of a filter's ``run``. Batching happens here and in the UKF's
  batch-last kernel (:mod:`jaxtma.filters.fast_ukf`), nowhere else.
* :class:`ReferenceFilter`: the defaults of every :class:`jaxtma.filters.base.Driven` member
  from a filter's algorithm (batches by ``vmap``); :class:`Vmapped`: any filter with its
  batched methods replaced by those ``vmap`` ones, everything else delegated.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma import detect, summary
from jaxtma import params as params_lib
from jaxtma import scenario as scenario_lib
from jaxtma._checks import Options, check_int
from jaxtma.filters.base import validate_measurements, value_semantics

if TYPE_CHECKING:
    from jaxtma.params import Schema
    from jaxtma.scenario import Measurements

__all__ = [
    "REFERENCE_SUB_BATCH",
    "ReferenceFilter",
    "Vmapped",
    "cast_params",
    "scan_filter",
    "stream_filter",
    "truth_gates",
    "simulate_and_summarise",
    "vmap_summaries",
    "vmap_histories",
]

#: Largest sub-batch the vmapped reference path runs at once (bounds its history memory).
REFERENCE_SUB_BATCH = 256


def cast_params(params, dtype):
    """Every leaf of ``params`` as an array of ``dtype``.

    Args:
        params: a params container (any pytree of scalars or arrays).
        dtype: the target dtype.

    Returns:
        The same container with ``dtype`` leaves.
    """
    return jax.tree_util.tree_map(lambda p: jnp.asarray(p, dtype), params)


def scan_filter(step, carry, measurements: Measurements, gates=None):
    """``lax.scan`` of ``step(carry, (time, z, observer[, gate]))`` over a measurement sequence.

    Time and observer positions are cast to the dtype of ``measurements.z``.

    Args:
        step: one-sample step.
        carry: initial carry.
        measurements: ``(T, ...)`` leaves.
        gates: optional ``(T,)`` external gate sequence (passed as the fourth input).

    Returns:
        The stacked per-sample outputs of ``step``.
    """
    dtype = measurements.z.dtype
    xs: tuple = (
        measurements.time.astype(dtype),
        measurements.z,
        measurements.observer_position.astype(dtype),
    )
    if gates is not None:
        xs = xs + (jnp.asarray(gates, dtype),)
    _, outputs = jax.lax.scan(step, carry, xs)
    return outputs


def truth_gates(filter, scen, num_samples: int, dtype):
    """The clairvoyant gates ``(T,)`` of ``scen`` (a filter's ``truth_inputs``), or ``None``.

    Args:
        filter: the filter value; only one with ``gate_source="truth"`` gets gates (and a
            filter with truth inputs of its own, :attr:`ReferenceFilter.uses_truth`, those).
        scen: the scenario (its manoeuvre window).
        num_samples: ``T``.
        dtype: floating dtype of the gates.

    Returns:
        ``(T,)`` gates from :func:`jaxtma.detect.clairvoyant_gates` (on at samples
        ``onset .. end + filter.truth_margin - 1``), or ``None`` for any other filter.
    """
    return filter.truth_inputs(scen, num_samples, dtype)


@functools.partial(jax.jit, static_argnums=(0, 2))
def _start_stream(filter, params, dtype):
    params = cast_params(params, dtype)
    return params, filter.init(params, dtype)


@functools.partial(jax.jit, static_argnums=0)
def _scan_chunk(filter, params, carry, xs):
    def step(state, inputs):
        return filter.step(params, state, inputs)

    return jax.lax.scan(step, carry, xs)


def stream_filter(filter, params, chunks, *, chunk_length: int = 4096, validated: bool = False):
    """Run ``filter`` over a long sequence given in chunks, the scan carry carried across.

    One compiled function serves every chunk (a ``lax.scan`` of ``filter.step`` over
    ``chunk_length`` samples, from ``filter.init``); a shorter chunk is padded to that length
    by repeating its last sample and its padded outputs dropped, so only the *last* chunk may
    be shorter. The outputs equal ``filter.run`` over the concatenated chunks bit for bit
    (tested), and memory stays that of one chunk whatever the length.

    Args:
        filter: a filter value (``init``, ``step``).
        params: its parameters (scalar leaves; cast to the dtype of the first chunk's ``z``).
        chunks: iterable of :class:`Measurements`, each ``(n, ...)`` with
            ``1 <= n <= chunk_length``, of one dtype.
        chunk_length: the compiled length (static).
        validated: the caller has already checked every chunk (as
            :func:`jaxtma.io.logs.iter_log` checks every row it reads), so the per-chunk
            :func:`validate_measurements` is skipped rather than done twice.

    Yields:
        ``(Estimates, StepInfo)`` of each chunk as numpy arrays, leading axis ``n``. Chunk
        ``k`` is yielded once chunk ``k + 1`` has been dispatched (JAX runs it asynchronously),
        so that the consumer's work on ``k`` (formatting, writing) overlaps the filter's.

    Raises:
        ValueError: for a chunk longer than ``chunk_length``, a short chunk that is not the
            last, or bad measurements (:func:`validate_measurements`).
    """
    filter.validate()
    chunk_length = check_int("chunk_length", chunk_length, 1)
    carry, dtype, short, pending = None, None, None, None
    for index, chunk in enumerate(chunks):
        if not validated:
            validate_measurements(chunk, name=f"chunk {index}")
        n = int(np.shape(chunk.z)[0])
        if n > chunk_length:
            raise ValueError(f"chunk {index} has {n} samples: allowed at most {chunk_length}")
        if short is not None:
            raise ValueError(
                f"chunk {short} had fewer than chunk_length = {chunk_length} samples but was "
                "not the last: only the last chunk may be short"
            )
        if carry is None:
            dtype = np.dtype(chunk.z.dtype)
            params, carry = _start_stream(filter, params, dtype)
        elif np.dtype(chunk.z.dtype) != dtype:
            raise ValueError(f"chunk {index} has dtype {chunk.z.dtype}: allowed {dtype}")
        # Host arrays, padded with numpy: no eager device op (each would compile) per chunk.
        xs = tuple(np.asarray(a).astype(dtype, copy=False) for a in chunk)
        if n < chunk_length:
            short = index
            xs = tuple(np.concatenate([a, np.repeat(a[-1:], chunk_length - n, axis=0)]) for a in xs)
        carry, outputs = _scan_chunk(filter, params, carry, xs)  # dispatched, not awaited
        if pending is not None:
            yield _host(*pending)  # the previous chunk, while this one computes
        pending = (outputs, n)
    if pending is not None:
        yield _host(*pending)


def _host(outputs, n):
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:n], outputs)


def simulate_and_summarise(
    filter, key, scen, params, num_samples: int, temperatures=None, horizon=None,
    return_history: bool = False, *, random_acceleration: bool = True,
):  # fmt: skip
    """Simulate one trajectory, run ``filter`` over it and summarise it (reference path).

    Args:
        filter: a filter value (its ``run`` is used).
        key: the trajectory's PRNG key.
        scen: :class:`jaxtma.scenario.Scenario` of one trajectory (scalar leaves).
        params: the filter's params container (scalar leaves).
        num_samples: ``T``, samples to simulate (static).
        temperatures: 3 soft-violation temperatures (``None``:
            :data:`jaxtma.summary.DEFAULT_TEMPERATURES`).
        horizon: optional bound on the samples counted by the soft convergence.
        return_history: also return the histories (static).
        random_acceleration: passed to :func:`jaxtma.scenario.simulate` (static).

    Returns:
        :class:`jaxtma.summary.TrajectorySummary`, and with ``return_history`` also
        ``(truth, measurements, estimates, info)`` with leading axis ``T``.
    """
    temperatures = summary.DEFAULT_TEMPERATURES if temperatures is None else temperatures
    truth, meas = scenario_lib.simulate(
        key, scen, num_samples, random_acceleration=random_acceleration
    )
    gates = truth_gates(filter, scen, num_samples, meas.z.dtype)
    est, info = filter.run(params, meas, gates)
    result = summary.summarise(truth, est, info, scen, temperatures, horizon)
    if return_history:
        return result, (truth, meas, est, info)
    return result


def vmap_summaries(
    filter, keys, scenarios, params, num_samples, temperatures=None, horizon=None, *,
    random_acceleration: bool = True,
):  # fmt: skip
    """Summaries of a batch through ``filter.run`` under ``vmap`` (the reference path).

    The batch runs in sub-batches of at most :data:`REFERENCE_SUB_BATCH` trajectories
    (``lax.map``) to bound the histories' memory.

    Args:
        filter: any filter value (its ``run`` is the per-trajectory function).
        keys: ``(B,)`` trajectory keys.
        scenarios: :class:`~jaxtma.scenario.Scenario` with ``(B, ...)`` leaves.
        params: scalar leaves (one setting for the whole batch).
        num_samples: ``T``, samples per trajectory (static).
        temperatures: 3 soft-violation temperatures (``None``:
            :data:`jaxtma.summary.DEFAULT_TEMPERATURES`).
        horizon: optional bound on the samples counted by the soft convergence.
        random_acceleration: static (:func:`simulate_and_summarise`).

    Returns:
        :class:`~jaxtma.summary.TrajectorySummary` with leading axis ``B``.
    """

    def one(args):
        key, scen = args
        return simulate_and_summarise(
            filter, key, scen, params, num_samples, temperatures, horizon,
            random_acceleration=random_acceleration,
        )  # fmt: skip

    B = keys.shape[0]
    return jax.lax.map(one, (keys, scenarios), batch_size=min(B, REFERENCE_SUB_BATCH))


def vmap_histories(filter, params, measurements: Measurements):
    """``(Estimates, StepInfo)`` with leading axes ``(B, T)`` from ``vmap(filter.run)``.

    Args:
        filter: a filter value.
        params: its params container (scalar leaves, shared by the batch).
        measurements: :class:`jaxtma.scenario.Measurements` with ``(B, T, ...)`` leaves.

    Returns:
        ``(Estimates, StepInfo)``, every leaf with leading axes ``(B, T)``.
    """
    validate_measurements(measurements)
    return jax.vmap(lambda m: filter.run(params, m))(measurements)


class ReferenceFilter:
    """Mixin: every driver-facing member of a filter, defaulted from its algorithm.

    A filter class lists its configuration ``NamedTuple`` first and this mixin after it (so
    that these class-level defaults never shadow a field of the same name, e.g. the
    ``gate_source`` of :class:`jaxtma.detect.FilterConfig`), sets ``kind``, ``schema`` and
    ``config_options``, writes ``init``, ``step`` and ``run``, and overrides only what it does
    differently. The defaults: validation by ``config_options``; parameters from ``schema``
    (its defaults, no derived ones); no gate to relax (``with_gate`` checks the name and returns
    the filter) and no clairvoyant gate (``gate_source = "detector"``); ``differentiable`` the
    filter itself; nothing tuned by default; every field with a ``search`` range searched; the
    batched methods ``vmap`` its ``run``.
    """

    __slots__ = ()
    schema: Schema
    config_options: Options = Options(())
    gate_source: str = "detector"
    truth_margin: int = 0
    tuned_names: tuple[str, ...] = ()
    # vmap of run: its Cholesky factors and triangular solves are LAPACK calls on the CPU. A
    # filter whose batched methods are a kernel without them (the UKF's) sets False.
    host_linalg: bool = True

    def validate(self):
        """Check every static field (``config_options``); returns ``self``."""
        self.config_options.check(self)
        return self

    @property
    def uses_truth(self) -> bool:
        """Whether the drivers must give ``run`` inputs from the truth (:meth:`truth_inputs`)."""
        return self.gate_source == "truth"

    def truth_inputs(self, scen, num_samples: int, dtype):
        """The external inputs ``run`` takes from the truth: the clairvoyant gates, or ``None``.

        Args:
            scen: the scenario of one trajectory (its manoeuvre window).
            num_samples: ``T``.
            dtype: floating dtype of the inputs.

        Returns:
            ``(T,)`` gates of :func:`jaxtma.detect.clairvoyant_gates` (on at samples
            ``onset .. end + truth_margin - 1``) when ``gate_source = "truth"``, else ``None``.
        """
        if self.gate_source != "truth":
            return None
        onset, end = scenario_lib.maneuver_window(scen)
        return detect.clairvoyant_gates(onset, end, num_samples, self.truth_margin, dtype)

    def make_params(self, *, dtype=None, prefix: str = "", **values):
        """Validated params container from user-unit keywords (``schema``).

        Args:
            dtype: floating dtype of the leaves (``None``: the default float).
            prefix: prepended to error messages.
            **values: user-unit values by key; a key left out (or ``None``) takes its default.

        Returns:
            The schema's params container (scalar leaves).

        Raises:
            ValueError: for an unknown key or a value out of range (naming the key).
        """
        self.validate()
        return params_lib.from_user(self.schema, values, dtype=dtype, prefix=prefix)

    def default_params(self, dtype=None):
        """``make_params()``: every parameter at its default.

        Args:
            dtype: floating dtype of the leaves (``None``: the default float).

        Returns:
            The schema's params container (scalar leaves).
        """
        return self.make_params(dtype=dtype)

    def with_gate(self, gate: str):
        """This filter: it has no gate form to relax.

        Args:
            gate: a name of :data:`jaxtma.detect.GATES`.

        Returns:
            ``self``.

        Raises:
            ValueError: for a gate name outside :data:`jaxtma.detect.GATES`.
        """
        if gate not in detect.GATES:
            raise ValueError(f"gate = {gate!r}: allowed {detect.GATES}")
        return self

    @property
    def differentiable(self):
        """The filter value tuning differentiates in this one's place: itself."""
        return self

    @property
    def search_names(self) -> tuple[str, ...]:
        """Keys :func:`jaxtma.tune.search` searches: every field with a ``search`` range."""
        return tuple(f.key for f in self.schema.fields if f.search is not None)

    def summaries(
        self, keys, scenarios, params, num_samples: int, temperatures=None, horizon=None, *,
        random_acceleration: bool = True,
    ) -> summary.TrajectorySummary:  # fmt: skip
        """:func:`vmap_summaries` of this filter.

        Args:
            keys: ``(B,)`` trajectory keys.
            scenarios: :class:`jaxtma.scenario.Scenario` with ``(B, ...)`` leaves.
            params: params container (scalar leaves, one setting for the batch).
            num_samples: ``T`` (static).
            temperatures: 3 soft-violation temperatures (``None``: the default).
            horizon: optional bound on the samples counted by the soft convergence.
            random_acceleration: whether the truth's random acceleration is simulated (static).

        Returns:
            :class:`jaxtma.summary.TrajectorySummary` with leading axis ``B``.
        """
        return vmap_summaries(
            self, keys, scenarios, params, num_samples, temperatures, horizon,
            random_acceleration=random_acceleration,
        )  # fmt: skip

    def histories(self, params, measurements):
        """:func:`vmap_histories` of this filter.

        Args:
            params: params container (scalar leaves).
            measurements: :class:`jaxtma.scenario.Measurements` with ``(B, T, ...)`` leaves.

        Returns:
            ``(Estimates, StepInfo)`` with leading axes ``(B, T)``.
        """
        return vmap_histories(self, params, measurements)


class _VmappedFields(NamedTuple):
    filter: Any


@value_semantics
class Vmapped(_VmappedFields):
    """A filter whose batched methods ``vmap`` its per-trajectory ``run``.

    ``Vmapped(UKF())`` is the readable reference of the UKF's batch-last kernel (the tests
    compare them); ``Vmapped`` of a filter without a fast kernel is that filter. It overrides
    what it changes (``summaries``, ``histories``, and ``validate``, ``with_gate`` and
    ``differentiable``, which return a ``Vmapped``); every other attribute is the wrapped
    filter's.
    """

    def __getattr__(self, name: str):
        # Only reached for names the wrapper does not define; dunder lookups (copy, pickle)
        # must not recurse into a half-built value.
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.filter, name)

    #: The batched methods are the ``vmap``-ed reference, whatever the wrapped filter's are.
    host_linalg = True

    def validate(self):
        """Validate the wrapped filter; returns ``self``."""
        self.filter.validate()
        return self

    def with_gate(self, gate: str):
        """``Vmapped`` of the wrapped filter with another gate form.

        Args:
            gate: a name of :data:`jaxtma.detect.GATES`.

        Returns:
            :class:`Vmapped`.
        """
        return Vmapped(self.filter.with_gate(gate))

    @property
    def differentiable(self):
        """Itself: tuning differentiates the reference."""
        return self

    def summaries(
        self, keys, scenarios, params, num_samples, temperatures=None, horizon=None, *,
        random_acceleration: bool = True,
    ):  # fmt: skip
        """:func:`vmap_summaries` of the wrapped filter.

        Args:
            keys: ``(B,)`` trajectory keys.
            scenarios: :class:`jaxtma.scenario.Scenario` with ``(B, ...)`` leaves.
            params: params container (scalar leaves, one setting for the batch).
            num_samples: ``T`` (static).
            temperatures: 3 soft-violation temperatures (``None``: the default).
            horizon: optional bound on the samples counted by the soft convergence.
            random_acceleration: whether the truth's random acceleration is simulated (static).

        Returns:
            :class:`jaxtma.summary.TrajectorySummary` with leading axis ``B``.
        """
        return vmap_summaries(
            self.filter, keys, scenarios, params, num_samples, temperatures, horizon,
            random_acceleration=random_acceleration,
        )  # fmt: skip

    def histories(self, params, measurements):
        """:func:`vmap_histories` of the wrapped filter.

        Args:
            params: params container (scalar leaves).
            measurements: :class:`jaxtma.scenario.Measurements` with ``(B, T, ...)`` leaves.

        Returns:
            ``(Estimates, StepInfo)`` with leading axes ``(B, T)``.
        """
        return vmap_histories(self.filter, params, measurements)

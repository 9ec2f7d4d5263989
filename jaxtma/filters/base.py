"""The filter contract: what a filter is, what drivers may ask of it, and its outputs.

A *filter* is a hashable value (a ``NamedTuple`` of static configuration: detector form, gate,
window, ...) that drivers receive; they never look one up by name (the CLI is the one place
where a name becomes a filter value). Its tunable parameters are a separate params container
of array leaves (:mod:`jaxtma.params`). The contract comes in two parts:

* :class:`Filter`, the algorithm: its parameter ``schema`` and, for one trajectory,
  ``init(params, dtype) -> state``, ``step(params, state, inputs) -> (state, (Estimates,
  StepInfo))`` for one sample and ``run(params, measurements, gates=None) -> (Estimates,
  StepInfo)``, a ``lax.scan`` of ``step`` over time (:func:`jaxtma.filters.drivers.scan_filter`;
  ``gates``, an optional ``(T,)`` sequence that replaces the filter's own gate decisions, is
  what the clairvoyant bound feeds; a filter without a gate rejects it).
* :class:`Driven`, what drivers (Monte Carlo, tuning, paper, compare, CLI) may ask of it on
  top: its ``kind`` (the name of its serialised form), ``config_options`` (the
  :class:`jaxtma._checks.Options` rows of its static fields, from which ``validate`` and the
  CLI's flags come), ``make_params`` / ``default_params``, ``gate_source`` and
  ``truth_margin`` (``"truth"``: the driver builds the clairvoyant ``gates`` from the
  scenario), ``with_gate`` (the relaxed filter of tuning), ``differentiable`` (the filter value
  tuning differentiates in its place), ``tuned_names`` / ``search_names`` (the keys tuning
  tunes by default), the batched ``summaries`` / ``histories``, and ``host_linalg`` (whether
  those call LAPACK kernels on the CPU, which decides the CLI's thread pool,
  :func:`jaxtma.runtime.use_all_cores`).

:class:`jaxtma.filters.drivers.ReferenceFilter` gives every :class:`Driven` member a default
from the :class:`Filter` part (batches by ``vmap`` of ``run``), so a new filter writes its
algorithm, its schema and its options and overrides only what it does differently (README,
"Adding a filter").
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

if TYPE_CHECKING:
    from jaxtma._checks import Options
    from jaxtma.params import Schema
    from jaxtma.scenario import Measurements
    from jaxtma.summary import TrajectorySummary

__all__ = [
    "Filter",
    "Driven",
    "Estimates",
    "StepInfo",
    "value_semantics",
    "validate_measurements",
]

# --------------------------------------------------------------------------------------------
# Outputs


class Estimates(NamedTuple):
    """Per-sample estimates: ``x`` ``(T, 6)`` and ``P`` ``(T, 6, 6)`` (posterior)."""

    x: jax.Array
    P: jax.Array


class StepInfo(NamedTuple):
    """Per-sample diagnostics (leading axis ``T``).

    Attributes:
        innovation: ``(T, 3)`` wrapped innovation (zero where not fused).
        innovation_cov: ``(T, 3, 3)`` ``Pyy`` (identity where not fused).
        nis: ``(T,)`` NIS of the sample for the configured detector (zero where not fused).
        statistic: ``(T,)`` window statistic after the sample.
        gate: ``(T,)`` gate decided after the sample (drives the next prediction); for the
            IMM, the posterior probability of the high-noise model.
        fused: ``(T,)`` bool, the sample was used in an update.
        initialised: ``(T,)`` bool, an estimate exists at this sample.
        repaired: ``(T,)`` bool, the covariance update needed a repair.
    """

    innovation: jax.Array
    innovation_cov: jax.Array
    nis: jax.Array
    statistic: jax.Array
    gate: jax.Array
    fused: jax.Array
    initialised: jax.Array
    repaired: jax.Array


# --------------------------------------------------------------------------------------------
# The contract


class Filter(Protocol):
    """The algorithm: its parameter schema and the per-trajectory ``init``, ``step``, ``run``."""

    schema: Schema

    def init(self, params, dtype) -> Any:
        """The scan carry before the first sample.

        Args:
            params: the params container (scalar leaves).
            dtype: floating dtype of the carry.

        Returns:
            The filter's state pytree.
        """

    def step(self, params, state, inputs) -> tuple[Any, tuple[Estimates, StepInfo]]:
        """One sample: the ``lax.scan`` body of :meth:`run`.

        Args:
            params: the params container (scalar leaves).
            state: the carry from :meth:`init` or the previous step.
            inputs: ``(time, z (3,), observer_position (3,))`` of the sample, and the external
                gate as a fourth entry when ``gates`` is given
                (:func:`jaxtma.filters.drivers.scan_filter`).

        Returns:
            ``(state, (Estimates, StepInfo))``: the new carry and the sample's outputs (no
            leading ``T`` axis).
        """

    def run(self, params, measurements: Measurements, gates=None) -> tuple[Estimates, StepInfo]:
        """One trajectory: :meth:`step` scanned over time from :meth:`init`.

        Args:
            params: the params container (scalar leaves).
            measurements: ``(T, ...)`` leaves of one trajectory.
            gates: optional ``(T,)`` gate sequence replacing the filter's own decisions (the
                clairvoyant bound); a filter without a gate rejects it.

        Returns:
            ``(Estimates, StepInfo)`` with leading axis ``T``.
        """


class Driven(Filter, Protocol):
    """What drivers may ask of a filter on top of its algorithm (see the module docstring)."""

    kind: str
    config_options: Options
    gate_source: str
    truth_margin: int
    tuned_names: tuple[str, ...]
    search_names: tuple[str, ...]
    #: Whether the batched methods call LAPACK kernels on the CPU (the ``vmap``-ed reference
    #: does: Cholesky, triangular solves). The CLI gives XLA:CPU's pool the threads that
    #: running them on several host devices needs (:func:`jaxtma.cli.options.runs_linalg`).
    host_linalg: bool

    def validate(self) -> Any:
        """Check every static field against ``config_options``.

        Returns:
            The filter itself.

        Raises:
            ValueError: naming the field and its allowed values.
        """

    def make_params(self, *, dtype=None, prefix: str = "", **values) -> Any:
        """A validated params container from user-unit keywords (keys of ``schema``).

        Args:
            dtype: floating dtype of the leaves (``None``: the default float).
            prefix: prepended to error messages.
            **values: user-unit values; a key left out (or ``None``) takes its default.

        Returns:
            The filter's params container with scalar leaves.

        Raises:
            ValueError: for an unknown key or a value out of range (naming the key).
        """

    def default_params(self, dtype=None) -> Any:
        """``make_params(dtype=dtype)``: every parameter at its default.

        Args:
            dtype: floating dtype of the leaves (``None``: the default float).

        Returns:
            The filter's params container (scalar leaves).
        """

    def with_gate(self, gate: str) -> Any:
        """The same filter with gate form ``gate`` (tuning relaxes the hard gate).

        Args:
            gate: a name of :data:`jaxtma.detect.GATES`.

        Returns:
            A filter value (the filter itself where it has no gate form to change).
        """

    @property
    def differentiable(self) -> Any:
        """The filter value tuning differentiates in this one's place."""

    def summaries(
        self, keys, scenarios, params, num_samples: int, temperatures=..., horizon=None, *,
        random_acceleration: bool = True,
    ) -> TrajectorySummary:  # fmt: skip
        """Simulate, filter and summarise a batch of trajectories.

        Args:
            keys: ``(B,)`` trajectory keys.
            scenarios: :class:`~jaxtma.scenario.Scenario` with ``(B, ...)`` leaves.
            params: the params container (scalar leaves).
            num_samples: ``T``, samples per trajectory (static).
            temperatures: 3 soft-violation temperatures (course rad, speed m/s, elevation
                rad).
            horizon: optional bound on the samples counted by the soft convergence.
            random_acceleration: static: whether a scenario may have ``sigma_accel != 0``.

        Returns:
            :class:`~jaxtma.summary.TrajectorySummary` with leading axis ``B``.
        """

    def histories(self, params, measurements: Measurements) -> tuple[Estimates, StepInfo]:
        """Full per-sample outputs of a batch of trajectories.

        Args:
            params: the params container (scalar leaves).
            measurements: :class:`~jaxtma.scenario.Measurements` with ``(B, T, ...)`` leaves.

        Returns:
            ``(Estimates, StepInfo)`` with leading axes ``(B, T)``.
        """


def value_semantics(cls):
    """Class decorator: equality and hash include the class, not only the fields.

    Filters are ``NamedTuple`` s, whose tuple equality ignores the type: ``UKF() == EKF()``
    would hold, and ``jax.jit`` would share a compiled function between them. This makes two
    filter values equal only if they are of the same class with the same fields.
    """

    def __eq__(self, other):
        return type(self) is type(other) and tuple.__eq__(self, other)

    def __ne__(self, other):
        return not __eq__(self, other)

    def __hash__(self):
        return hash((type(self).__qualname__, tuple(self)))

    cls.__eq__, cls.__ne__, cls.__hash__ = __eq__, __ne__, __hash__
    return cls


# --------------------------------------------------------------------------------------------
# The inputs


def _concrete(*arrays) -> bool:
    return not any(isinstance(a, jax.core.Tracer) for a in arrays)


def validate_measurements(measurements: Measurements, *, name: str = "measurements"):
    """Check a measurement sequence before anything is traced; returns it unchanged.

    Always (shapes and dtypes are known even under ``jit``): ``z`` is ``(..., T, 3)`` with
    ``T >= 1`` and a floating dtype (float32 or float64: an integer ``z`` would be truncated),
    ``time`` is ``(..., T)`` and ``observer_position`` ``(..., T, 3)``, both real (integer or
    floating). Where the arrays are concrete (not traced), also their values: ``time`` and
    ``observer_position`` finite (a NaN there is no "missing sample" but a broken log) and
    ``time`` strictly increasing along ``T``. A NaN (or infinite) component of ``z`` means
    "not measured" and is allowed. The run entry points (``UKF.run``, ``EKF.run``, ``IMM.run``,
    ``histories``) call this; inside a traced function only the static checks run.

    Args:
        measurements: :class:`jaxtma.scenario.Measurements` with ``time (..., T)``,
            ``z (..., T, 3)`` and ``observer_position (..., T, 3)``.
        name: what the messages call it.

    Returns:
        ``measurements``, unchanged.

    Raises:
        ValueError: naming the field, the sample (1-based, and the batch index if any) and
            what is allowed.
    """
    try:
        time, z, observer = measurements
    except (TypeError, ValueError):
        raise ValueError(
            f"{name} must be a Measurements(time, z, observer_position), got "
            f"{type(measurements).__name__}"
        ) from None
    shapes = [jnp.shape(a) for a in (time, z, observer)]
    if len(shapes[1]) < 2 or shapes[1][-1] != 3 or shapes[1][-2] < 1:
        raise ValueError(f"{name}.z has shape {shapes[1]}: allowed (T, 3) with T >= 1")
    lead = shapes[1][:-1]
    if shapes[0] != lead:
        raise ValueError(
            f"{name}.time has shape {shapes[0]} but z has {shapes[1]}: allowed {lead} "
            "(one time per measurement)"
        )
    if shapes[2] != shapes[1]:
        raise ValueError(
            f"{name}.observer_position has shape {shapes[2]} but z has {shapes[1]}: allowed "
            f"{shapes[1]}"
        )
    z_dtype = jnp.result_type(z)
    if z_dtype not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
        raise ValueError(
            f"{name}.z has dtype {z_dtype.name}: allowed float32, float64 (the filter runs in "
            "the dtype of z; cast integer measurements first)"
        )
    for field, a in (("time", time), ("observer_position", observer)):
        kind = jnp.result_type(a).kind
        if kind not in "iuf":
            raise ValueError(
                f"{name}.{field} has dtype {jnp.result_type(a).name}: allowed a real "
                "(integer or floating) dtype"
            )
    if not _concrete(time, observer):
        return measurements
    t = np.asarray(time, dtype=np.float64)
    o = np.asarray(observer, dtype=np.float64)

    def where(index) -> str:
        *batch, k = (int(i) for i in index)
        return f"sample {k + 1}" + (f" of trajectory {tuple(batch)}" if batch else "")

    bad = ~np.isfinite(t)
    if bad.any():
        index = np.unravel_index(int(np.argmax(bad)), t.shape)
        raise ValueError(
            f"{name}.time at {where(index)} is {float(t[index])!r}: times must be finite "
            "(a missing measurement is a NaN in z, not in time)"
        )
    bad = ~np.all(np.isfinite(o), axis=-1)
    if bad.any():
        index = np.unravel_index(int(np.argmax(bad)), bad.shape)
        raise ValueError(
            f"{name}.observer_position at {where(index)} is {o[index].tolist()!r}: observer "
            "positions must be finite"
        )
    bad = ~(np.diff(t, axis=-1) > 0)
    if bad.any():
        index = np.unravel_index(int(np.argmax(bad)), bad.shape)
        after = (*index[:-1], index[-1] + 1)
        raise ValueError(
            f"{name}.time at {where(after)} is {float(t[after])!r}, not after the previous "
            f"{float(t[index])!r}: times must be strictly increasing"
        )
    return measurements

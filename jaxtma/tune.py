"""Gradient-based tuning of any filter's parameters with optax: losses, gradients, the loop.

Pipeline: unconstrained parameters ``theta`` -> the filter's params container -> a batch of
simulated trajectories from a scenario family, run through the *relaxed* filter
(``filter.with_gate("soft")`` or ``"straight_through"``; the IMM's mode probabilities are smooth
already) -> soft convergence delays -> a scalar loss -> its gradient (forward or reverse mode)
-> an optax ``GradientTransformation``. The filter is a value the functions receive
(:mod:`jaxtma.filters`); the study that evaluates tuned settings on held-out runs is
:mod:`jaxtma.experiments.tuning_study`.

Choices made where the paper is silent:

* **Parametrisation** (``theta``, one entry per tuned key of the filter's schema, in the given
  order), derived from each :class:`jaxtma.params.Field`: a ``"log"``-scale field with lower
  bound ``low`` is tuned as ``log(x - low)`` (``log(fudge - 1)`` keeps ``f > 1`` and switches
  inflation off smoothly as ``f -> 1``; ``log(threshold)``, ``log(sigma_w)``, the IMM's
  ``log(rate_up)`` and ``log(rate_down)``, so a gradient can reach ``1e-4`` from ``0.02``); a
  linear field bounded on both sides as the logit of its position in the range (the IMM's
  initial probability); ``alpha`` as ``logit(alpha / sqrt(beta))``, which keeps
  ``beta >= alpha^2`` so the centred innovation covariance stays positive definite.
* **Loss** (``LossSettings.kind``): ``"mean"`` the batch mean of the soft total convergence
  delay (soft convergence sample - k0); ``"quantile"`` a quantile of it (``jnp.quantile``,
  linear interpolation: differentiable almost everywhere); ``"post_maneuver"`` the mean over
  the manoeuvring trajectories only. ``censor_penalty`` adds ``penalty * mean(sigmoid((d -
  0.9 H) / 5))``, a soft count of delays near the counted span ``H`` (censored runs).
* **Surrogate bias.** The soft delay is biased upwards by the residual violation probability
  in the converged tail (see :mod:`jaxtma.metrics`). Measured on 128 runs each of the paper's
  scenarios (default settings, float64), soft mean vs hard mean delay and Spearman over runs:

  ============================  ======================  ======================
  temperatures, horizon         scenario 1              scenario 2
  ============================  ======================  ======================
  bound/10, none                187.5 vs 17.3, 0.10     122.6 vs 79.8, 0.37
  bound/10, 150                 27.0 vs 17.3, 0.56      91.6 vs 79.8, 0.77
  bound/30, 200 (300)           17.7 vs 17.3, 0.96      81.5 vs 79.8, 0.96
  bound/50, none                17.9 vs 17.3, 0.97      80.3 vs 79.8, 0.99
  bound/100, none               17.4 vs 17.3, 0.99      80.0 vs 79.8, 0.99
  ============================  ======================  ======================

  Default: bound/50 (:data:`jaxtma.summary.DEFAULT_TEMPERATURE_SCALE`, used everywhere) and
  **no horizon**: the hard metric counts a late excursion up to the last sample, and a horizon
  hides it from the loss. Measured: with bound/30 and a horizon of 200 the optimiser drove the
  threshold to 16 (below the chi-square 90 % quantile) and the tuned settings were 22 % *worse*
  on held-out data (false-alarm rate 0.37); with bound/50 and no horizon they were 8.5 % better.
* **Soft gate temperature** ``tau = 1`` (statistic units; the 15-dof statistic has standard
  deviation 5.5) by default. Optional annealing (geometric, from ``anneal_from`` to the final
  values over the run) of both the violation temperatures and ``tau``.
* **Gradients**: ``mode="forward"`` pushes the identity basis through ``jax.jvp`` under
  ``vmap`` (one primal pass, ``n`` tangents, nothing stored per step); ``mode="reverse"`` is
  ``jax.value_and_grad`` through the scan (stores the step history). Forward is the default.
  The loss differentiates whatever filter it is given; the search differentiates
  ``filter.differentiable``: ``Vmapped(UKF())`` (the reference, cheaper to compile at the
  refinement's small batches) for the UKF, the EKF and the IMM themselves. ``UKF()`` (the
  batch-last kernel) differentiates too, with equal gradients.
* **Key convention** of a trajectory as :mod:`jaxtma.montecarlo`: the scenario is
  ``family(fold_in(key, SCENARIO_SALT))``, the noise ``simulate(key, ...)``; so a training
  batch and :func:`jaxtma.montecarlo.run` over the same keys see the same trajectories.
* **Compute** is counted in trajectory-steps (trajectories x samples) of filtering; a gradient
  evaluation counts at its measured cost in forward passes (``grad_cost``).
"""

from __future__ import annotations

import math
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxtma import metrics, montecarlo, stats
from jaxtma import params as params_lib
from jaxtma import scenario as scenario_lib
from jaxtma._checks import check_int
from jaxtma.params import Field, Schema

__all__ = [
    "LossSettings",
    "DEFAULT_LOSS",
    "TuneResult",
    "check_names",
    "to_unconstrained",
    "from_unconstrained",
    "violation_temperatures",
    "batch_summaries",
    "make_loss",
    "value_and_grad",
    "default_optimizer",
    "optimise",
    "multistart",
    "Axis",
    "search_axes",
    "sobol_points",
    "search_coordinates",
    "Constraints",
    "DEFAULT_CONSTRAINTS",
    "consistency_excess",
    "parse_budget",
    "objective",
    "constrained_figures",
    "DEFAULT_INFLATIONS",
    "inflate_process_noise",
    "Candidate",
    "SearchResult",
    "search",
]

LOSS_KINDS = ("mean", "quantile", "post_maneuver")
MODES = ("forward", "reverse")


# --------------------------------------------------------------------------------------------
# Settings and parametrisation


class LossSettings(NamedTuple):
    """Static settings of the relaxed loss.

    Attributes:
        kind: ``"mean"``, ``"quantile"`` or ``"post_maneuver"``.
        quantile: the quantile for ``kind="quantile"``, in (0, 1).
        temperature_scale: soft-violation temperatures are ``metrics.BOUNDS / scale``.
        gate_temperature: ``tau`` of the soft gate (statistic units).
        horizon: samples counted from ``k0`` by the soft convergence (None = to the end).
        censor_penalty: weight of the soft censoring count (0 = off).
        gate: ``"soft"`` or ``"straight_through"`` (hard forward, soft backward).
        anneal_from: None, or ``(temperature_scale, gate_temperature)`` at the first step,
            annealed geometrically to the final values.
    """

    kind: str = "mean"
    quantile: float = 0.9
    temperature_scale: float = 50.0
    gate_temperature: float = 1.0
    horizon: int | None = None
    censor_penalty: float = 0.0
    gate: str = "soft"
    anneal_from: tuple | None = None

    def validate(self) -> LossSettings:
        """Check the fields (``ValueError`` naming the field and the allowed values)."""
        if self.kind not in LOSS_KINDS:
            raise ValueError(f"kind = {self.kind!r}: allowed {LOSS_KINDS}")
        if not 0.0 < float(self.quantile) < 1.0:
            raise ValueError(f"quantile = {self.quantile!r} is out of range: allowed (0, 1)")
        for name in ("temperature_scale", "gate_temperature"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} = {v!r} is out of range: allowed (0, inf)")
        if self.horizon is not None and not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"horizon = {self.horizon!r}: allowed None or an integer >= 1")
        if not (math.isfinite(float(self.censor_penalty)) and self.censor_penalty >= 0):
            raise ValueError(f"censor_penalty = {self.censor_penalty!r}: allowed [0, inf)")
        if self.gate not in ("soft", "straight_through"):
            raise ValueError(f"gate = {self.gate!r}: allowed ('soft', 'straight_through')")
        if self.anneal_from is not None:
            a, b = self.anneal_from
            if not (float(a) > 0 and float(b) > 0):
                raise ValueError(f"anneal_from = {self.anneal_from!r}: allowed two positives")
        return self


#: The default relaxed-loss settings.
DEFAULT_LOSS = LossSettings()


def check_names(schema: Schema, names) -> tuple[Field, ...]:
    """The schema fields of the tuned ``names`` (user keys), validated.

    Args:
        schema: the filter's :class:`jaxtma.params.Schema`.
        names: a non-empty sequence of distinct user keys of ``schema``.

    Returns:
        The :class:`jaxtma.params.Field` of each name, in the given order.

    Raises:
        ValueError: for an empty, repeated or unknown name, naming the allowed keys.
    """
    names = tuple(names)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"tuned names = {names!r}: allowed a non-empty subset of {schema.keys()}")
    out = []
    for n in names:
        if n not in schema.keys():
            raise ValueError(f"tuned name {n!r}: allowed a subset of {schema.keys()}")
        out.append(schema.field(n))
    return tuple(out)


def _bounds(field: Field) -> tuple[float, float]:
    return field.to_internal(field.low), field.to_internal(field.high)


def _forward(field: Field, value, base):
    low, high = _bounds(field)
    if field.name == "alpha":
        u = value / jnp.sqrt(base.beta)
        return jnp.log(u) - jnp.log1p(-u)
    if field.scale == "log":
        return jnp.log(jnp.maximum(value - low, 1e-12))
    if math.isfinite(low) and math.isfinite(high):
        u = (value - low) / (high - low)
        return jnp.log(u) - jnp.log1p(-u)
    return value


def _inverse(field: Field, u, base):
    low, high = _bounds(field)
    if field.name == "alpha":
        return jnp.sqrt(base.beta) * jax.nn.sigmoid(u)
    if field.scale == "log":
        return low + jnp.exp(u)
    if math.isfinite(low) and math.isfinite(high):
        return low + (high - low) * jax.nn.sigmoid(u)
    return u


def to_unconstrained(schema: Schema, params, names) -> jax.Array:
    """``(n,)`` unconstrained ``theta`` of the tuned ``names`` (see the module docstring).

    Args:
        schema: the filter's :class:`jaxtma.params.Schema`.
        params: its params container (scalar leaves).
        names: the ``n`` tuned user keys.

    Returns:
        ``(n,)`` array of the unconstrained coordinates, in ``names`` order.
    """
    fields = check_names(schema, names)
    return jnp.stack([_forward(f, getattr(params, f.name), params) for f in fields])


def from_unconstrained(schema: Schema, theta, base, names):
    """``base`` with the tuned ``names`` replaced from ``theta`` ``(n,)``.

    Args:
        schema: the filter's :class:`jaxtma.params.Schema`.
        theta: ``(n,)`` unconstrained coordinates (:func:`to_unconstrained`).
        base: params container supplying the untuned values (scalar leaves).
        names: the ``n`` tuned user keys.

    Returns:
        The params container, leaves in ``base``'s dtype.
    """
    fields = check_names(schema, names)
    dtype = jnp.asarray(getattr(base, schema.fields[0].name)).dtype
    return base._replace(
        **{f.name: jnp.asarray(_inverse(f, theta[i], base), dtype) for i, f in enumerate(fields)}
    )


def violation_temperatures(scale, dtype=None):
    """``(3,)`` soft-violation temperatures ``metrics.BOUNDS / scale``.

    Args:
        scale: the divisor of the acceptance bounds (50: a fiftieth of each bound).
        dtype: floating dtype (``None``: the default float).

    Returns:
        ``(3,)`` temperatures: course (rad), speed (m/s), elevation (rad).
    """
    return jnp.asarray(metrics.BOUNDS, dtype or jnp.result_type(float)) / scale


# --------------------------------------------------------------------------------------------
# The batched forward pass and the loss


def batch_summaries(filter, keys, family, params, num_samples: int, temperatures, horizon=None):
    """Simulate and filter a batch; per-trajectory summaries and the manoeuvre mask.

    Args:
        filter: the filter value (its batched ``summaries`` runs).
        keys: ``(B,)`` trajectory keys.
        family: ``key -> Scenario``.
        params: the filter's params (scalar leaves).
        num_samples: run length ``T`` (static).
        temperatures: ``(3,)`` soft-violation temperatures.
        horizon: soft-convergence horizon (static) or None.

    Returns:
        ``(summary, maneuvering)``: :class:`jaxtma.summary.TrajectorySummary` with leading
        axis ``B`` and a ``(B,)`` bool mask.
    """
    scens = jax.vmap(family)(montecarlo.scenario_keys(keys))
    maneuvering = jax.vmap(scenario_lib.has_maneuver)(scens)
    return filter.summaries(keys, scens, params, num_samples, temperatures, horizon), maneuvering


def reduce_delays(delay, maneuvering, settings: LossSettings, span, xp=jnp):
    """The loss of soft delays ``(B,)`` (``xp`` = ``jnp`` or ``numpy``).

    Args:
        delay: ``(B,)`` soft convergence delays (samples).
        maneuvering: ``(B,)`` bool, the runs whose target manoeuvres.
        settings: :class:`LossSettings` (``kind``: mean, quantile or manoeuvring mean, and
            the censoring penalty).
        span: the samples counted (the horizon, or ``T``), for the censoring penalty.
        xp: the array module, ``jax.numpy`` or ``numpy``.

    Returns:
        The scalar loss.
    """
    if settings.kind == "mean":
        value = xp.mean(delay)
    elif settings.kind == "quantile":
        value = xp.quantile(delay, settings.quantile)
    else:
        w = maneuvering.astype(delay.dtype)
        value = xp.sum(w * delay) / xp.maximum(xp.sum(w), 1.0)
    if settings.censor_penalty:
        value = value + settings.censor_penalty * xp.mean(
            1.0 / (1.0 + xp.exp(-(delay - 0.9 * span) / 5.0))
        )
    return value


def _relaxed_loss(filter, family, names, num_samples, settings):
    """The relaxed loss ``loss(theta, base, keys, temperatures, gate_temperature)``.

    ``base`` is traced, so one compiled loss (and its gradient) serves every starting point.
    """
    relaxed = filter.with_gate(settings.gate).validate()
    span = settings.horizon or num_samples
    has_tau = "gate_temperature" in filter.schema.container._fields

    def loss(theta, base, keys, temperatures, gate_temperature):
        params = from_unconstrained(filter.schema, theta, base, names)
        if has_tau:
            params = params._replace(
                gate_temperature=jnp.asarray(gate_temperature, params.gate_temperature.dtype)
            )
        s, maneuvering = batch_summaries(
            relaxed, keys, family, params, num_samples, temperatures, settings.horizon
        )
        delay = s.soft_convergence[:, 3] - s.k0.astype(theta.dtype)
        return reduce_delays(delay, maneuvering, settings, span)

    return loss


def make_loss(
    filter,
    family,
    base,
    *,
    names=None,
    num_samples: int = 600,
    settings: LossSettings = DEFAULT_LOSS,
):
    """The relaxed loss ``loss(theta, keys, temperatures, gate_temperature) -> scalar``.

    Args:
        filter: the filter value; the loss runs ``filter.with_gate(settings.gate)``.
        family: scenario family.
        base: the filter's params (untuned values, and the start).
        names: tuned user keys (default ``filter.tuned_names``).
        num_samples: run length.
        settings: :class:`LossSettings`.

    ``temperatures`` (3,) and ``gate_temperature`` are traced (annealing does not recompile).
    """
    names = tuple(names or filter.tuned_names)
    check_names(filter.schema, names)
    settings = settings.validate()
    loss = _relaxed_loss(filter, family, names, num_samples, settings)

    def fixed(theta, keys, temperatures, gate_temperature):
        return loss(theta, base, keys, temperatures, gate_temperature)

    return fixed


def value_and_grad(loss, mode: str = "forward"):
    """``(theta, *args) -> (value, grad)`` of a scalar loss by forward or reverse mode.

    Forward mode maps ``jax.jvp`` over the identity basis with ``vmap``: the primal is not
    batched (computed once), the ``n`` tangents ride along the scan and nothing is stored per
    step. Reverse mode is ``jax.value_and_grad`` (stores the scan's history).

    Args:
        loss: ``(theta (n,), *args) -> scalar``.
        mode: ``"forward"`` or ``"reverse"``.

    Returns:
        The function ``(theta, *args) -> (value, grad (n,))``.
    """
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r}: allowed {MODES}")
    if mode == "reverse":
        return jax.value_and_grad(loss)

    def vg(theta, *args):
        eye = jnp.eye(theta.shape[0], dtype=theta.dtype)
        value, grad = jax.vmap(
            lambda t: jax.jvp(lambda th: loss(th, *args), (theta,), (t,)), out_axes=(None, 0)
        )(eye)
        return value, grad

    return vg


# --------------------------------------------------------------------------------------------
# Optimiser loop


class TuneResult(NamedTuple):
    """Result of :func:`optimise`.

    Attributes:
        filter: the filter value that was tuned (evaluate it with its hard gate).
        params: tuned params.
        names: tuned user keys.
        theta_path: ``(S + 1, n)`` unconstrained parameters, start first.
        path: ``{key: (S + 1,)}`` the path in user units.
        loss: ``(S,)`` loss at each step (on that step's batch, before the update).
        grad_norm: ``(S,)`` gradient norm at each step.
        trajectory_steps: compute spent, trajectory-steps with gradients at ``grad_cost``.
        grad_cost: cost of one gradient evaluation in forward passes (measured or given).
        seconds: wall time of the loop.
    """

    filter: Any
    params: Any
    names: tuple
    theta_path: np.ndarray
    path: dict
    loss: np.ndarray
    grad_norm: np.ndarray
    trajectory_steps: float
    grad_cost: float
    seconds: float


def _geometric(start, end, frac):
    return start * (end / start) ** frac


def default_optimizer(
    learning_rate: float = 0.15, steps: int = 30, clip: float = 1.0
) -> optax.GradientTransformation:
    """The default optimiser chain: global-norm clipping, then Adam with a cosine decay.

    ``clip_by_global_norm(clip)`` (left out where ``clip <= 0``) then Adam whose learning rate
    decays along a cosine to 10 % of ``learning_rate`` over ``steps``.

    Args:
        learning_rate: peak learning rate (unconstrained units), positive and finite.
        steps: optimiser steps the cosine decay spans.
        clip: global-norm bound of the gradient; ``<= 0`` for no clipping.

    Returns:
        An optax ``GradientTransformation``.

    Raises:
        ValueError: if ``learning_rate`` is not positive and finite.
    """
    if not (learning_rate > 0 and math.isfinite(learning_rate)):
        raise ValueError(f"learning_rate = {learning_rate!r}: allowed (0, inf)")
    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.1))
    return optax.chain(optax.clip_by_global_norm(clip), opt) if clip > 0 else opt


def optimise(
    filter,
    family,
    base=None,
    *,
    names=None,
    num_samples: int = 600,
    runs: int = 32,
    steps: int = 30,
    key=None,
    optimizer: optax.GradientTransformation | None = None,
    learning_rate: float = 0.15,
    fresh_batches: bool = True,
    settings: LossSettings = DEFAULT_LOSS,
    mode: str = "forward",
    average_last: int | None = None,
    grad_cost: float | None = None,
    progress: bool = True,
) -> TuneResult:
    """Tune ``names`` of ``base`` by gradient descent on the relaxed loss.

    Args:
        filter: the filter value to tune (e.g. ``Vmapped(UKF())``, ``IMM()``).
        family: scenario family ``key -> Scenario``.
        base: starting params (also supplies the untuned values); default the filter's.
        names: tuned user keys (default ``filter.tuned_names``).
        num_samples: run length ``T``.
        runs: trajectories per step (batch).
        steps: optimiser steps.
        key: PRNG key of the training batches (seed 0 if None).
        optimizer: an optax ``GradientTransformation`` on ``theta``; default
            :func:`default_optimizer` ``(learning_rate, steps)``.
        learning_rate: peak learning rate of the default optimizer (unconstrained units).
        fresh_batches: new trajectories every step (True) or one fixed batch (common random
            numbers).
        settings: :class:`LossSettings`.
        mode: ``"forward"`` or ``"reverse"`` gradients.
        average_last: return the mean of the last this many iterates (default: a quarter).
        grad_cost: cost of a gradient in forward passes; measured on the second step if None.
        progress: a progress bar (tqdm) on stderr.

    Raises:
        ValueError: on bad settings, before anything is traced.
    """
    base = filter.default_params() if base is None else base
    (result,) = multistart(
        filter, family, [base], names=names, num_samples=num_samples, runs=runs, steps=steps,
        key=key, optimizer=optimizer, learning_rate=learning_rate,
        fresh_batches=fresh_batches, settings=settings, mode=mode, average_last=average_last,
        grad_cost=grad_cost, progress=progress,
    )  # fmt: skip
    return result


def multistart(
    filter,
    family,
    starts,
    *,
    names=None,
    num_samples: int = 600,
    runs: int = 32,
    steps: int = 30,
    key=None,
    optimizer: optax.GradientTransformation | None = None,
    learning_rate: float = 0.15,
    fresh_batches: bool = True,
    settings: LossSettings = DEFAULT_LOSS,
    mode: str = "forward",
    average_last: int | None = None,
    grad_cost: float | None = None,
    progress: bool = True,
) -> list[TuneResult]:
    """:func:`optimise` from several starting points, with one compiled step for all.

    Every start sees the same training batches (the keys depend on the step only), so their
    results are comparable.

    Args:
        filter: the filter value to tune (e.g. ``Vmapped(UKF())``, ``IMM()``).
        family: scenario family ``key -> Scenario``.
        starts: starting params containers (scalar leaves; they supply the untuned values).
        names: tuned user keys (default ``filter.tuned_names``).
        num_samples: run length ``T``.
        runs: trajectories per step (batch).
        steps: optimiser steps.
        key: PRNG key of the training batches (seed 0 if None).
        optimizer: an optax ``GradientTransformation`` on ``theta``; default
            :func:`default_optimizer` ``(learning_rate, steps)``.
        learning_rate: peak learning rate of the default optimizer (unconstrained units).
        fresh_batches: new trajectories every step (True) or one fixed batch.
        settings: :class:`LossSettings`.
        mode: ``"forward"`` or ``"reverse"`` gradients.
        average_last: return the mean of the last this many iterates (default: a quarter).
        grad_cost: cost of a gradient in forward passes; measured on the second step if None.
        progress: a progress bar (tqdm) on stderr.

    Returns:
        One :class:`TuneResult` per start, in order.

    Raises:
        ValueError: on bad settings, before anything is traced.
    """
    filter.validate()
    names = tuple(names or filter.tuned_names)
    fields = check_names(filter.schema, names)
    settings = settings.validate()
    for nm, v, lo in (("runs", runs, 1), ("steps", steps, 1), ("num_samples", num_samples, 10)):
        check_int(nm, v, lo)
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r}: allowed {MODES}")
    if not starts:
        raise ValueError("starts is empty: need at least one starting point")
    for b in starts:
        params_lib.check(filter.schema, b)
    key = jax.random.PRNGKey(0) if key is None else key
    dtype = jnp.asarray(getattr(starts[0], filter.schema.fields[0].name)).dtype
    tx = default_optimizer(learning_rate, steps) if optimizer is None else optimizer

    loss = _relaxed_loss(filter, family, names, num_samples, settings)
    vg = value_and_grad(loss, mode)

    @jax.jit
    def step(theta, base, opt_state, keys, temperatures, gate_temperature):
        value, grad = vg(theta, base, keys, temperatures, gate_temperature)
        updates, opt_state = tx.update(grad, opt_state, theta)
        return optax.apply_updates(theta, updates), opt_state, value, grad

    loss_jit = jax.jit(loss)
    final_scale, final_tau = settings.temperature_scale, settings.gate_temperature
    start_scale, start_tau = settings.anneal_from or (final_scale, final_tau)
    avg = max(1, steps // 4) if average_last is None else max(1, int(average_last))

    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm

    results = []
    measured_cost = grad_cost
    warm = None
    if measured_cost is None:
        # The forward loss, timed below for the gradient's cost, compiles on another core while
        # the first step compiles: a cold refinement waits for one compilation, not two. Its
        # value is not used; later calls find it compiled.
        b0 = base_cast(starts[0], dtype)
        theta0 = to_unconstrained(filter.schema, b0, names).astype(dtype)
        keys0 = montecarlo.trajectory_keys(key, 0, runs)
        temps0 = violation_temperatures(start_scale, dtype)
        args0 = (theta0, b0, keys0, temps0, jnp.asarray(start_tau, dtype))
        pool = ThreadPoolExecutor(max_workers=1)
        warm = pool.submit(lambda: jax.block_until_ready(loss_jit(*args0)))
        pool.shutdown(wait=False)  # the thread ends with its one task, whatever happens here
    with tqdm(total=steps * len(starts), desc=f"tune {filter.kind}", disable=not progress) as bar:
        for base in starts:
            base = base_cast(base, dtype)
            theta = to_unconstrained(filter.schema, base, names).astype(dtype)
            opt_state = tx.init(theta)
            step_times, path, losses, norms = [], [np.asarray(theta)], [], []
            forward_s = None
            t0 = time.perf_counter()
            for i in range(steps):
                frac = i / max(steps - 1, 1)
                scale = _geometric(start_scale, final_scale, frac)
                tau = _geometric(start_tau, final_tau, frac)
                keys = montecarlo.trajectory_keys(key, i * runs if fresh_batches else 0, runs)
                temps, tau = violation_temperatures(scale, dtype), jnp.asarray(tau, dtype)
                ts = time.perf_counter()
                theta, opt_state, value, grad = step(theta, base, opt_state, keys, temps, tau)
                value = float(value)
                step_times.append(time.perf_counter() - ts)
                if measured_cost is None and forward_s is None and i == min(1, steps - 1):
                    # Cost of one gradient in forward passes, on this machine, after compiling.
                    if warm is not None:
                        warm.result()
                    jax.block_until_ready(loss_jit(theta, base, keys, temps, tau))
                    tf = time.perf_counter()
                    jax.block_until_ready(loss_jit(theta, base, keys, temps, tau))
                    forward_s = time.perf_counter() - tf
                if not math.isfinite(value) or not bool(jnp.all(jnp.isfinite(theta))):
                    raise FloatingPointError(f"non-finite loss or parameters at step {i}")
                path.append(np.asarray(theta))
                losses.append(value)
                norms.append(float(jnp.linalg.norm(grad)))
                shown = from_unconstrained(filter.schema, theta, base, names)
                bar.set_postfix_str(
                    f"loss {value:.3f} "
                    + " ".join(
                        f"{f.key}={f.to_user(float(getattr(shown, f.name))):.4g}" for f in fields
                    )  # fmt: skip
                )
                bar.update(1)
            seconds = time.perf_counter() - t0
            if measured_cost is None:
                timed = step_times[1:] if steps > 1 else step_times
                assert forward_s is not None  # measured on step min(1, steps - 1)
                measured_cost = float(np.median(timed) / forward_s)
            theta_path = np.stack(path)
            params = from_unconstrained(
                filter.schema, jnp.asarray(theta_path[-avg:].mean(axis=0), dtype), base, names
            )
            user: dict[str, list[float]] = {f.key: [] for f in fields}
            for th in theta_path:
                p = from_unconstrained(filter.schema, jnp.asarray(th, dtype), base, names)
                for f in fields:
                    user[f.key].append(f.to_user(float(getattr(p, f.name))))
            results.append(
                TuneResult(
                    filter=filter,
                    params=params,
                    names=names,
                    theta_path=theta_path,
                    path={n: np.asarray(v) for n, v in user.items()},
                    loss=np.asarray(losses),
                    grad_norm=np.asarray(norms),
                    trajectory_steps=float(steps * runs * num_samples * measured_cost),
                    grad_cost=float(measured_cost),
                    seconds=seconds,
                )
            )
    return results


def base_cast(params, dtype):
    """Every leaf of ``params`` as a scalar array of ``dtype``.

    Args:
        params: a params container with scalar leaves.
        dtype: the target dtype.

    Returns:
        The container with ``dtype`` scalar leaves.
    """
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype), params)


# --------------------------------------------------------------------------------------------
# Global search: a filter bank over the full ranges, then gradient refinement, then selection


class Axis(NamedTuple):
    """One continuous axis of a search, in user units.

    Attributes:
        key: the schema's user key.
        low, high: the searched range.
        log: sample and measure the axis on a log scale.
    """

    key: str
    low: float
    high: float
    log: bool


def search_axes(filter, names=None, ranges=None) -> tuple[Axis, ...]:
    """Axes over the schema's full ``search`` ranges (log scale where the field spans decades).

    Args:
        filter: the filter value.
        names: keys (default ``filter.search_names``).
        ranges: ``{key: (low, high)}`` overrides, in user units.
    """
    ranges = dict(ranges or {})
    out = []
    for f in check_names(filter.schema, names or filter.search_names):
        low, high = ranges.get(f.key, f.search if f.search is not None else (f.low, f.high))
        f.check(low), f.check(high)
        out.append(Axis(f.key, float(low), float(high), f.scale == "log"))
    return tuple(out)


def sobol_points(axes, n: int, seed: int = 0) -> np.ndarray:
    """``(n, d)`` user values of a scrambled Sobol design over ``axes``.

    Log-uniform on log axes; space-filling where a grid of the same size would repeat each
    axis' few levels. The sequence is drawn as a power-of-two block (``random_base2``,
    ``2**ceil(log2 n)`` points; no scipy balance warning) and its first ``n`` points kept: the
    same points as ``random(n)``, and for ``n`` a power of two the balanced design itself.

    Args:
        axes: the ``d`` :class:`Axis` values (:func:`search_axes`).
        n: number of points.
        seed: the scrambling seed.

    Returns:
        ``(n, d)`` float array of user values, column ``j`` within ``axes[j]``'s range.
    """
    from scipy.stats import qmc

    m = max(int(n) - 1, 0).bit_length()
    u = qmc.Sobol(len(axes), scramble=True, seed=seed).random_base2(m)[:n]
    out = np.empty_like(u)
    for j, a in enumerate(axes):
        if a.log:
            out[:, j] = np.exp(np.log(a.low) + u[:, j] * (np.log(a.high) - np.log(a.low)))
        else:
            out[:, j] = a.low + u[:, j] * (a.high - a.low)
    return out


def search_coordinates(axes, values) -> np.ndarray:
    """User values ``(..., d)`` as search coordinates (log10 on log axes).

    Args:
        axes: the ``d`` search axes (each with ``log``).
        values: ``(..., d)`` user values.

    Returns:
        ``(..., d)`` float array.
    """
    values = np.asarray(values, float)
    return np.stack(
        [np.log10(values[..., j]) if a.log else values[..., j] for j, a in enumerate(axes)],
        axis=-1,
    )


class Constraints(NamedTuple):
    """What a tuned setting must respect, relative to a reference setting.

    Judged with the hard metric on the same runs as the reference (the paper's defaults).
    Consistency (:data:`jaxtma.summary.NEES_OUTLIER`): the constraint reads the NEES outlier
    fraction **pooled over all the selection runs** (:attr:`jaxtma.stats.MemberMetrics.
    nees_outlier_fraction`), not the straight and manoeuvring fractions each. Pooled, the
    family's manoeuvre fraction weighs the two kinds of run as the user's engagements do, and
    the figure rests on every counted sample: on a few hundred selection runs the straight
    runs' fraction is often near zero for the defaults (their straight ANEES is about 3), so
    a per-subset ratio would turn one unlucky run into a violation and exclude settings by
    noise. Both subsets are reported on every row, so a trade between them stays visible.

    Attributes:
        false_alarm_rate: the largest allowed false-alarm rate (gate on, or for the IMM the
            high-noise mode probability above 0.5, over straight-motion samples).
        straight_p90_ratio: the straight targets' 90th percentile of the delay may be at most
            this times the reference's.
        nees_outlier_ratio: the pooled NEES outlier fraction may be at most this times the
            reference's (1.0: no worse than the defaults'); ``None``: off.
        nees_outlier_floor: ``None`` (default) or a fraction: a pooled outlier fraction at or
            below it always respects the outlier constraint (e.g. 0.005, the nominal tail
            ``1 -`` :data:`jaxtma.summary.NEES_OUTLIER_PROBABILITY` of a consistent filter).
            Off by default since 0.4.2: on `zigzag` (the defaults consistent, at 0.42-0.50 %)
            the 0.005 floor admitted a winner whose excess was real, +0.042 ± 0.013
            percentage points on 2000 fresh runs, not sampling noise. :func:`search` instead
            tries every finalist with its process noise scaled up (``inflations``), so a
            setting that the constraint excludes by a hair has a consistent neighbour.
        nees_peak_ratio: the 99th percentile over manoeuvring runs of the post-onset NEES peak
            (``nees_peak_p99``) may be at most this times the reference's; ``None`` (default):
            off.
        penalty: the objective's cost per unit of violation (samples per relative excess):
            large, so that a violating setting never wins while any feasible one exists.
            A violated consistency constraint costs ``penalty`` on top (a step), so that a
            tiny excess still loses against every feasible setting.
    """

    false_alarm_rate: float = 0.01
    straight_p90_ratio: float = 1.05
    nees_outlier_ratio: float | None = 1.0
    nees_peak_ratio: float | None = None
    penalty: float = 1000.0
    nees_outlier_floor: float | None = None

    def validate(self) -> Constraints:
        """Check the fields (``ValueError`` naming the field and the allowed range)."""
        for name in ("false_alarm_rate", "straight_p90_ratio", "penalty"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} = {v!r} is out of range: allowed [0, inf)")
        for name in ("nees_outlier_ratio", "nees_peak_ratio"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} = {v!r} is out of range: allowed None or (0, inf)")
        v = self.nees_outlier_floor
        if v is not None and not (isinstance(v, (int, float)) and 0 <= v < 1):
            raise ValueError(f"nees_outlier_floor = {v!r} is out of range: allowed None or [0, 1)")
        return self


def _ratio_excess(value, reference, ratio) -> float:
    """Relative excess of ``value`` over ``ratio * reference`` (0 when within).

    ``None`` values (and a ``None`` ratio) have nothing to exceed. A zero reference makes any
    positive value a unit excess.
    """
    if ratio is None or value is None or reference is None:
        return 0.0
    if reference <= 0:
        return 1.0 if value > 0 else 0.0
    return max(0.0, value / reference - ratio)


def consistency_excess(
    metrics: stats.MemberMetrics, reference: stats.MemberMetrics, constraints: Constraints
) -> dict:
    """Relative excess per consistency constraint (0 when respected or off).

    Args:
        metrics: :class:`jaxtma.stats.MemberMetrics` of the setting.
        reference: :class:`jaxtma.stats.MemberMetrics` of the reference on the same runs.
        constraints: :class:`Constraints` (``nees_outlier_ratio``, ``nees_peak_ratio``).

    Returns:
        ``{"nees_outlier": ..., "nees_peak": ...}``, each ``value / reference - ratio``
        clipped at 0; the outlier excess is 0 where the fraction is at or below
        ``constraints.nees_outlier_floor``.
    """
    outliers = metrics.nees_outlier_fraction
    floor = constraints.nees_outlier_floor
    within_floor = outliers is not None and floor is not None and outliers <= floor
    return {
        "nees_outlier": 0.0
        if within_floor
        else _ratio_excess(
            outliers, reference.nees_outlier_fraction, constraints.nees_outlier_ratio
        ),
        "nees_peak": _ratio_excess(
            metrics.nees_peak_p99, reference.nees_peak_p99, constraints.nees_peak_ratio
        ),
    }


def objective(
    metrics: stats.MemberMetrics, reference: stats.MemberMetrics, constraints: Constraints
) -> float:
    """Mean delay plus exact penalties for violated constraints (and for non-finite runs).

    Args:
        metrics: :class:`jaxtma.stats.MemberMetrics` of the setting
            (:func:`jaxtma.stats.member_metrics`); the straight runs' p90 counts censored
            runs at their bound. A false-alarm rate without counted samples (``None``) has
            nothing to exceed, nor has a p90 without straight runs, nor a NEES figure without
            counted samples.
        reference: :class:`jaxtma.stats.MemberMetrics` of the reference on the same runs.
        constraints: :class:`Constraints`.

    Returns:
        The penalised mean delay (samples).

    Raises:
        ValueError: if ``metrics.delays.mean`` is ``None`` (no runs).
    """
    excess_fa = max(0.0, (metrics.false_alarm_rate or 0.0) - constraints.false_alarm_rate)
    p90_ref = max(reference.straight.p90_at_bound or 0.0, 1.0)
    p90 = metrics.straight.p90_at_bound or 0.0
    excess_p90 = max(0.0, p90 / p90_ref - constraints.straight_p90_ratio)
    bad = 1.0 if metrics.nonfinite else 0.0
    nees = sum((1.0 + e) if e > 0 else 0.0 for e in consistency_excess(
        metrics, reference, constraints).values())  # fmt: skip
    if metrics.delays.mean is None:
        raise ValueError("metrics.delays.mean is None: the objective needs at least one run")
    return metrics.delays.mean + constraints.penalty * (100.0 * excess_fa + excess_p90 + bad + nees)


def constrained_figures(metrics: stats.MemberMetrics) -> dict:
    """The figures of a :class:`jaxtma.stats.MemberMetrics` that :func:`objective` weighs.

    Args:
        metrics: the :class:`jaxtma.stats.MemberMetrics` of one setting.

    Returns:
        JSON-ready dict: ``mean`` (total delay, censored runs at their bound),
        ``maneuvering_mean``, ``straight_p90`` (censored runs at their bound),
        ``false_alarm_rate``, ``converged`` (fraction, total), ``nonfinite``,
        ``nees_outlier_fraction`` (pooled) and ``nees_peak_p99``; ``None`` where a count is
        empty.
    """
    return {
        "mean": metrics.delays.mean,
        "maneuvering_mean": metrics.maneuvering.mean,
        "straight_p90": metrics.straight.p90_at_bound,
        "false_alarm_rate": metrics.false_alarm_rate,
        "converged": metrics.total.fraction_converged,
        "nonfinite": metrics.nonfinite,
        "nees_outlier_fraction": metrics.nees_outlier_fraction,
        "nees_peak_p99": metrics.nees_peak_p99,
    }


_TIME_UNITS = {"s": 1.0 / 60.0, "sec": 1.0 / 60.0, "m": 1.0, "min": 1.0, "h": 60.0}


def parse_budget(text) -> tuple[str, float]:
    """Parse a compute budget: wall time or a number of trajectory-steps.

    ``"5m"``, ``"90s"``, ``"1.5h"`` are wall minutes; a plain number such as ``"2e9"`` counts
    trajectory-steps.

    Args:
        text: the budget as given (a string, or anything ``str`` turns into one).

    Returns:
        ``("minutes", value)`` or ``("steps", value)``.

    Raises:
        ValueError: naming the text and the allowed forms, for anything else or a value that
            is not positive and finite.
    """
    raw = str(text).strip().lower()
    allowed = "allowed minutes ('5m', '90s', '1.5h') or trajectory-steps ('2e9'), positive"
    unit = next((u for u in sorted(_TIME_UNITS, key=len, reverse=True) if raw.endswith(u)), None)
    number = raw[: -len(unit)].strip() if unit else raw
    try:
        value = float(number)
    except ValueError:
        raise ValueError(f"budget = {text!r}: {allowed}") from None
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"budget = {text!r} is out of range: {allowed}")
    if unit is None:
        return "steps", value
    return "minutes", value * _TIME_UNITS[unit]


#: Process-noise multipliers the selection tries on every finalist besides the finalist itself
#: (:func:`inflate_process_noise`; ``Q`` scales with their squares).
DEFAULT_INFLATIONS = (1.25, 1.5, 2.0, 2.5, 3.0)


def _check_factor(factor, name: str) -> None:
    if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 0):
        raise ValueError(f"{name} = {factor!r} is out of range: allowed (0, inf)")


def inflate_process_noise(filter, params, factor: float):
    """``params`` with every process-noise standard deviation multiplied by ``factor``.

    Scaling ``Q`` up (by ``factor**2``) is the textbook remedy for an overconfident filter
    (Bar-Shalom, Li & Kirubarajan, ch. 5.4): it trades a little convergence speed for a NEES
    nearer its chi-square band. The fields are those marked ``process_noise`` in the filter's
    schema (:class:`jaxtma.params.Field`: ``sigma_w``, the IMM's high-noise ``sigma_w_high``,
    the turn models' ``sigma_omega``...); each is capped at its allowed maximum. Nothing else
    changes, bit for bit.

    Args:
        filter: the filter value (its ``schema``).
        params: its params container (scalar or ``(F,)`` leaves).
        factor: the multiplier, positive.

    Returns:
        The params container with the process-noise leaves scaled.

    Raises:
        ValueError: if ``factor`` is not positive and finite.
    """
    _check_factor(factor, "factor")
    changes = {}
    for f in filter.schema.fields:
        if f.process_noise:
            leaf = jnp.asarray(getattr(params, f.name))
            changes[f.name] = jnp.minimum(leaf * factor, f.to_internal(f.high)).astype(leaf.dtype)
    return params._replace(**changes)


class Candidate(NamedTuple):
    """A setting found by :func:`search`, with its selection-set metrics.

    Attributes:
        filter: the filter value (static structure).
        params: its parameters.
        stage: ``"global"`` (a global design's cell) or ``"refined"`` (a gradient refinement).
        selection: :class:`jaxtma.stats.MemberMetrics` on the selection set.
        objective: :func:`objective` on the selection set.
        inflation: the factor the selection scaled the stage's setting's process noise by
            (:func:`inflate_process_noise`; 1: the setting as the stage found it).
    """

    filter: Any
    params: Any
    stage: str
    selection: stats.MemberMetrics
    objective: float
    inflation: float = 1.0


class SearchResult(NamedTuple):
    """Result of :func:`search`.

    Attributes:
        best: the winning :class:`Candidate` (lowest selection objective).
        candidates: every finalist, sorted by selection objective.
        reference: the reference's selection metrics.
        landscape: per structure, the global design ``{"filter", "axes", "points" (n, d),
            "metrics": [MemberMetrics], "objective" (n,)}`` (for plots).
        refinements: :class:`TuneResult` per refined start.
        cost: trajectory-steps per stage (gradients at their measured cost).
        grid_equivalent: trajectory-steps a plain grid over the same ranges would need to
            reach the winner's resolution (see :func:`search`).
        seconds: wall time per stage.
    """

    best: Candidate
    candidates: list
    reference: stats.MemberMetrics
    landscape: list
    refinements: list
    cost: dict
    grid_equivalent: float
    seconds: dict


#: The default constraints (1 % false alarms, straight p90 within 5 % of the reference, pooled
#: NEES outlier fraction no worse than the reference's, no peak constraint).
DEFAULT_CONSTRAINTS = Constraints()

#: ``fold_in`` constants deriving the stages' trajectory keys from the search key.
GLOBAL_SALT, REFINE_SALT, SELECTION_SALT = 0x61, 0x62, 0x63


def search(
    structures,
    family,
    *,
    key=None,
    num_samples: int = 600,
    points: int = 128,
    global_runs: int = 64,
    top: int = 2,
    steps: int = 20,
    refine_runs: int = 32,
    selection_runs: int = 400,
    reference=None,
    constraints: Constraints = DEFAULT_CONSTRAINTS,
    settings: LossSettings = DEFAULT_LOSS,
    ranges=None,
    budget: float | None = None,
    seed: int = 0,
    progress: bool = True,
    on_stage=None,
    records=None,
    inflations=DEFAULT_INFLATIONS,
) -> SearchResult:
    """Find the best settings of several filter structures.

    Three stages: a global bank, a gradient refinement, a selection on separate runs.

    1. **Global stage.** For each structure (a filter value: kind, detector statistic,
       window, ``min_on``...), a scrambled Sobol design of ``points`` settings over the full
       search ranges (:func:`search_axes`, log scales where a parameter spans decades) runs as
       one filter bank through :func:`jaxtma.montecarlo.run` (the UKF's batch-last kernel),
       scored by the hard metric with the constraint penalties (:func:`objective`).
    2. **Local stage.** The ``top`` best cells of each structure start a multi-start
       gradient refinement (:func:`multistart`: optax, forward mode, the relaxed loss) of the
       same parameters, differentiating ``filter.differentiable``.
    3. **Selection.** Every global starting cell and every refined point, each also with its
       process noise scaled by every factor of ``inflations`` (:func:`inflate_process_noise`),
       with the reference, is run on ``selection_runs`` other trajectories; the lowest
       penalised mean delay wins. The scaled variants give a setting that misses the
       consistency constraint by a little a consistent neighbour; they cost a little delay,
       so they win only where the setting itself is excluded (or loses on the selection runs).
       Nothing here sees a held-out evaluation set: report the winner on one
       (:func:`jaxtma.experiments.tuning_study.evaluate`).

    Args:
        structures: filter values to search (their static fields are enumerated by listing
            several).
        family: scenario family.
        key: the search's PRNG key (stages use ``fold_in(key, GLOBAL_SALT)`` etc.).
        num_samples: run length.
        points: global design size per structure.
        global_runs: trajectories per setting in the global stage.
        refine_runs: trajectories per optimiser step in the local refinement.
        selection_runs: trajectories per setting in the selection stage.
        top: refined starts per structure.
        steps: optimiser steps per start.
        reference: ``(filter, params)`` the constraints are relative to (default: the first
            structure's defaults, i.e. the paper's detector for ``UKF()``).
        constraints: :class:`Constraints`.
        settings: the relaxed loss of the local stage.
        ranges: ``{key: (low, high)}`` overrides of the search ranges.
        budget: if given, ``points`` is scaled so that the global stage spends about 60 % of
            this many trajectory-steps (the rest goes to refinement and selection).
        seed: the Sobol scrambling seed.
        progress: progress bars.
        on_stage: ``None`` or a callable ``on_stage(stage)`` called as each stage starts
            (``"global"``, ``"refine"``, ``"selection"``) and with ``"done"`` at the end (a
            progress display's hook).
        records: ``None`` or a callable ``records(name, compute)`` that returns
            ``compute()``, or the stored result of an earlier run's (a checkpoint:
            :meth:`jaxtma.checkpoint.Checkpoint.stage`). Each structure's global bank
            (``"global-<i>"``, and the reference's ``"global-reference"``), each structure's
            refinement (``"refine-<i>"``) and the selection (``"selection"``) is one such
            unit; their keys are fixed salts of ``key``, so a skipped unit changes nothing else.
        inflations: process-noise multipliers tried on every finalist in the selection
            (:data:`DEFAULT_INFLATIONS`; ``()``: only the finalists themselves).

    Returns:
        :class:`SearchResult`. ``grid_equivalent``: a plain grid over the same ranges that
        lands within the winner's distance of the best global cell on every axis (in search
        coordinates) needs ``prod_i range_i / distance_i`` cells, at ``global_runs`` runs each.
    """
    from jaxtma import params as P

    structures = list(structures)
    if not structures:
        raise ValueError("structures is empty: need at least one filter value")
    for s in structures:
        s.validate()
    constraints = constraints.validate()
    key = jax.random.PRNGKey(0) if key is None else key
    if reference is None:
        reference = (structures[0], structures[0].default_params())
    if budget is not None:
        if not (budget > 0 and math.isfinite(budget)):
            raise ValueError(f"budget = {budget!r}: allowed a positive number of trajectory-steps")
        points = max(8, int(0.6 * budget / (len(structures) * global_runs * num_samples)))
    check_int("points", points, 2)
    check_int("top", top, 1)
    inflations = tuple(inflations)
    for factor in inflations:  # before any stage runs, not at the selection
        _check_factor(factor, "inflations: factor")
    t_all = time.perf_counter()
    cost = {"global": 0.0, "refine": 0.0, "selection": 0.0}
    seconds = {}

    stage = on_stage or (lambda name: None)
    unit = records or (lambda name, compute: compute())
    # ---- global stage
    stage("global")
    t0 = time.perf_counter()
    gkey = jax.random.fold_in(key, GLOBAL_SALT)

    def global_points(s_i, filt):
        axes = search_axes(filt, ranges=ranges)
        pts = sobol_points(axes, points, seed + s_i)
        members = [{a.key: float(v) for a, v in zip(axes, row, strict=True)} for row in pts]
        return axes, pts, members, P.make_bank(filt, members)

    # Built once: the stage's compile-ahead and each structure's unit read the same banks.
    designs = [global_points(s_i, filt) for s_i, filt in enumerate(structures)]

    def global_reference():
        # Every program of the stage compiles at once, one per core (XLA compiles each on one
        # core); done in the stage's first unit, so that a resumed study compiles nothing.
        montecarlo.compile_ahead(
            [((gkey, family, reference[0].with_gate("hard"), reference[1], num_samples,
               global_runs), {"block_size": min(global_runs, selection_runs)})]
            + [((gkey, family, filt.with_gate("hard"), designs[s_i][3],
                 num_samples, global_runs), {}) for s_i, filt in enumerate(structures)]
        )  # fmt: skip
        ref_run = montecarlo.run(gkey, family, reference[0].with_gate("hard"), reference[1],
                                 num_samples, global_runs,
                                 block_size=min(global_runs, selection_runs),
                                 progress=False)  # fmt: skip
        return stats.member_metrics(ref_run, 0)

    ref_global = unit("global-reference", global_reference)

    def global_bank(s_i, filt):
        axes, pts, members, bank = designs[s_i]
        res = montecarlo.run(gkey, family, filt.with_gate("hard"), bank, num_samples,
                             global_runs, progress=progress)  # fmt: skip
        mets = stats.bank_metrics(res)
        obj = np.array([objective(m, ref_global, constraints) for m in mets])
        order = np.argsort(obj)[:top]
        cell = {"filter": filt, "axes": axes, "points": pts, "metrics": mets, "objective": obj}
        starts = [P.member(bank, int(i)) for i in order]
        return cell, starts, float(len(members) * global_runs * num_samples)

    landscape, starts_by_structure = [], []
    for s_i, filt in enumerate(structures):
        cell, starts, spent = unit(
            f"global-{s_i}", lambda s_i=s_i, filt=filt: global_bank(s_i, filt)
        )
        cost["global"] += spent
        landscape.append(cell)
        starts_by_structure.append(starts)
    seconds["global"] = time.perf_counter() - t0

    # ---- local stage
    stage("refine")
    t0 = time.perf_counter()
    refinements, finalists = [], []
    for s_i, (filt, starts) in enumerate(zip(structures, starts_by_structure, strict=True)):
        names = tuple(filt.search_names)
        results = unit(f"refine-{s_i}", lambda filt=filt, starts=starts, names=names: multistart(
            filt.differentiable, family, starts, names=names, num_samples=num_samples,
            runs=refine_runs, steps=steps, key=jax.random.fold_in(key, REFINE_SALT),
            settings=settings, progress=progress,
        ))  # fmt: skip
        refinements += results
        cost["refine"] += sum(r.trajectory_steps for r in results)
        finalists += [(filt, p, "global", 1.0) for p in starts]
        finalists += [(filt, r.params, "refined", 1.0) for r in results]
    seconds["refine"] = time.perf_counter() - t0
    finalists += [
        (filt, inflate_process_noise(filt, p, m), stage, float(m))
        for filt, p, stage, _ in list(finalists)
        for m in inflations
    ]

    # ---- selection on other runs
    stage("selection")
    t0 = time.perf_counter()
    skey = jax.random.fold_in(key, SELECTION_SALT)
    block = min(global_runs, selection_runs)  # the reference's global compilation serves

    def selection():
        groups: dict = {}
        for i, (filt, *_) in enumerate(finalists):
            groups.setdefault(filt, []).append(i)
        banks = {filt: P.stack([finalists[i][1] for i in idx]) for filt, idx in groups.items()}
        montecarlo.compile_ahead(
            [((skey, family, reference[0].with_gate("hard"), reference[1], num_samples,
               selection_runs), {"block_size": block})]
            + [((skey, family, filt.with_gate("hard"), bank, num_samples, selection_runs),
                {"block_size": block}) for filt, bank in banks.items()]
        )  # fmt: skip
        ref_sel = stats.member_metrics(
            montecarlo.run(skey, family, reference[0].with_gate("hard"), reference[1],
                           num_samples, selection_runs, block_size=block, progress=False), 0,
        )  # fmt: skip
        metrics: dict = {}
        spent = 0.0
        for filt, idx in groups.items():
            bank = banks[filt]
            res = montecarlo.run(skey, family, filt.with_gate("hard"), bank, num_samples,
                                 selection_runs, block_size=block, progress=progress)  # fmt: skip
            spent += float(len(idx) * selection_runs * num_samples)
            for f, i in enumerate(idx):
                metrics[i] = stats.member_metrics(res, f)
        return ref_sel, metrics, spent

    ref_sel, metrics, spent = unit("selection", selection)
    cost["selection"] += spent
    candidates = sorted(
        (
            Candidate(
                filt, p, stage, metrics[i], objective(metrics[i], ref_sel, constraints), factor
            )
            for i, (filt, p, stage, factor) in enumerate(finalists)
        ),
        key=lambda c: c.objective,
    )
    seconds["selection"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_all
    stage("done")
    best = candidates[0]

    # What a plain grid would need to land as close to the winner as the refinement did.
    lands = next(l for l in landscape if l["filter"] == best.filter)
    axes = lands["axes"]
    win = search_coordinates(
        axes, [P.to_user(best.filter.schema, best.params)[a.key] for a in axes]
    )
    grid = search_coordinates(axes, lands["points"])
    nearest = grid[int(np.argmin(lands["objective"]))]
    cells = 1.0
    for j, a in enumerate(axes):
        span = (math.log10(a.high) - math.log10(a.low)) if a.log else (a.high - a.low)
        dist = max(abs(float(win[j] - nearest[j])), span / 32.0)
        cells *= max(1.0, span / dist)
    grid_equivalent = float(cells * global_runs * num_samples)
    return SearchResult(best, candidates, ref_sel, landscape, refinements, cost, grid_equivalent,
                        seconds)  # fmt: skip

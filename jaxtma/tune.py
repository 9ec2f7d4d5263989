"""Gradient-based tuning of any filter's parameters with optax: losses, gradients, the loop.

Pipeline: unconstrained parameters ``theta`` -> the filter's params container -> a batch of
simulated trajectories from a scenario family, run through the *relaxed* filter
(``filter.with_gate("soft")`` or ``"straight_through"``; the IMM's mode probabilities are smooth
already) -> soft convergence delays -> a scalar loss -> its gradient (forward or reverse mode)
-> an optax ``GradientTransformation``. The filter is a value the functions receive
(:mod:`jaxtma.filters`); the study that evaluates tuned settings on held-out runs is
:mod:`jaxtma.tuning_study`.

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
  The loss differentiates whatever filter it is given; ``jaxtma tune`` passes
  ``Vmapped(UKF())`` (the reference kernel) for the UKF.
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

from jaxtma import metrics, montecarlo
from jaxtma import params as params_lib
from jaxtma import scenario as scenario_lib
from jaxtma.params import Field, Schema

__all__ = [
    "DEFAULT_TUNED",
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
    "measure_gradient_cost",
    "default_optimizer",
    "optimise",
]

#: Parameters tuned by default, per filter kind.
DEFAULT_TUNED = {
    "ukf": ("fudge", "threshold"),
    "ekf": ("fudge", "threshold"),
    "imm": ("sigma_w_high", "rate_up"),
}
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
    """The schema fields of the tuned ``names`` (user keys), validated."""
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
    """``(n,)`` unconstrained ``theta`` of the tuned ``names`` (see the module docstring)."""
    fields = check_names(schema, names)
    return jnp.stack([_forward(f, getattr(params, f.name), params) for f in fields])


def from_unconstrained(schema: Schema, theta, base, names):
    """``base`` with the tuned ``names`` replaced from ``theta`` ``(n,)``."""
    fields = check_names(schema, names)
    dtype = jnp.asarray(getattr(base, schema.fields[0].name)).dtype
    return base._replace(
        **{f.name: jnp.asarray(_inverse(f, theta[i], base), dtype) for i, f in enumerate(fields)}
    )


def violation_temperatures(scale, dtype=None):
    """``(3,)`` soft-violation temperatures ``metrics.BOUNDS / scale``."""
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
    """The loss of soft delays ``(B,)`` (``xp`` = ``jnp`` or ``numpy``)."""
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
        names: tuned user keys (default :data:`DEFAULT_TUNED` of the filter's kind).
        num_samples: run length.
        settings: :class:`LossSettings`.

    ``temperatures`` (3,) and ``gate_temperature`` are traced (annealing does not recompile).
    """
    names = tuple(names or DEFAULT_TUNED[filter.kind])
    check_names(filter.schema, names)
    settings = settings.validate()
    relaxed = filter.with_gate(settings.gate).validate()
    span = settings.horizon or num_samples
    has_tau = "gate_temperature" in base._fields

    def loss(theta, keys, temperatures, gate_temperature):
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


def value_and_grad(loss, mode: str = "forward"):
    """``(theta, *args) -> (value, grad)`` of a scalar loss by forward or reverse mode.

    Forward mode maps ``jax.jvp`` over the identity basis with ``vmap``: the primal is not
    batched (computed once), the ``n`` tangents ride along the scan and nothing is stored per
    step. Reverse mode is ``jax.value_and_grad`` (stores the scan's history).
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


def _time(fn, *args, repeats=3):
    jax.block_until_ready(fn(*args))  # compile
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def measure_gradient_cost(loss, theta, args, modes=MODES, repeats=3) -> dict:
    """Wall time (best of ``repeats``, after compiling) of the loss and of its gradient.

    Returns:
        ``{"forward_pass_s": t, "<mode>_s": t_mode, "<mode>_ratio": t_mode / t}``.
    """
    out = {"forward_pass_s": _time(jax.jit(loss), theta, *args, repeats=repeats)}
    for m in modes:
        t = _time(jax.jit(value_and_grad(loss, m)), theta, *args, repeats=repeats)
        out[f"{m}_s"] = t
        out[f"{m}_ratio"] = t / out["forward_pass_s"]
    return out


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
    """The default chain: ``clip_by_global_norm(clip)`` then Adam with a cosine decay of the
    learning rate to 10 % over ``steps``."""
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
        names: tuned user keys (default :data:`DEFAULT_TUNED` of the filter's kind).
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
    filter.validate()
    names = tuple(names or DEFAULT_TUNED[filter.kind])
    check_names(filter.schema, names)
    settings = settings.validate()
    for nm, v, lo in (("runs", runs, 1), ("steps", steps, 1), ("num_samples", num_samples, 10)):
        params_lib.check_int(nm, v, lo)
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r}: allowed {MODES}")
    base = filter.default_params() if base is None else base
    params_lib.check(filter.schema, base)
    key = jax.random.PRNGKey(0) if key is None else key
    dtype = jnp.asarray(getattr(base, filter.schema.fields[0].name)).dtype
    tx = default_optimizer(learning_rate, steps) if optimizer is None else optimizer

    loss = make_loss(filter, family, base, names=names, num_samples=num_samples, settings=settings)
    vg = value_and_grad(loss, mode)

    @jax.jit
    def step(theta, opt_state, keys, temperatures, gate_temperature):
        value, grad = vg(theta, keys, temperatures, gate_temperature)
        updates, opt_state = tx.update(grad, opt_state, theta)
        return optax.apply_updates(theta, updates), opt_state, value, grad

    theta = to_unconstrained(filter.schema, base, names).astype(dtype)
    opt_state = tx.init(theta)
    final_scale, final_tau = settings.temperature_scale, settings.gate_temperature
    start_scale, start_tau = settings.anneal_from or (final_scale, final_tau)

    from tqdm.auto import tqdm

    loss_jit = jax.jit(loss)
    step_times = []
    path, losses, norms = [np.asarray(theta)], [], []
    forward_s = None
    t0 = time.perf_counter()
    with tqdm(total=steps, desc=f"tune {filter.kind}", disable=not progress) as bar:
        for i in range(steps):
            frac = i / max(steps - 1, 1)
            scale = _geometric(start_scale, final_scale, frac)
            tau = _geometric(start_tau, final_tau, frac)
            start = i * runs if fresh_batches else 0
            keys = montecarlo.trajectory_keys(key, start, runs)
            temps, tau = violation_temperatures(scale, dtype), jnp.asarray(tau, dtype)
            ts = time.perf_counter()
            theta, opt_state, value, grad = step(theta, opt_state, keys, temps, tau)
            value = float(value)
            step_times.append(time.perf_counter() - ts)
            if grad_cost is None and i == min(1, steps - 1):
                # Cost of one gradient in forward passes, on this machine, after compiling.
                jax.block_until_ready(loss_jit(theta, keys, temps, tau))
                tf = time.perf_counter()
                jax.block_until_ready(loss_jit(theta, keys, temps, tau))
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
                    f"{f.key}={f.to_user(float(getattr(shown, f.name))):.4g}"
                    for f in check_names(filter.schema, names)
                )
            )
            bar.update(1)
    seconds = time.perf_counter() - t0
    if grad_cost is None:
        grad_cost = float(np.median(step_times[1:] if steps > 1 else step_times) / forward_s)
    theta_path = np.stack(path)
    avg = max(1, steps // 4) if average_last is None else max(1, int(average_last))
    params = from_unconstrained(
        filter.schema, jnp.asarray(theta_path[-avg:].mean(axis=0), dtype), base, names
    )
    fields = check_names(filter.schema, names)
    user = {f.key: [] for f in fields}
    for th in theta_path:
        p = from_unconstrained(filter.schema, jnp.asarray(th, dtype), base, names)
        for f in fields:
            user[f.key].append(f.to_user(float(getattr(p, f.name))))
    return TuneResult(
        filter=filter,
        params=params,
        names=names,
        theta_path=theta_path,
        path={n: np.asarray(v) for n, v in user.items()},
        loss=np.asarray(losses),
        grad_norm=np.asarray(norms),
        trajectory_steps=float(steps * runs * num_samples * grad_cost),
        grad_cost=float(grad_cost),
        seconds=seconds,
    )

"""Gradient-based tuning of the manoeuvre detector (fudge factor, threshold; optionally sigma_w
and alpha) with optax, and its evaluation with the hard filter and the hard metric.

Pipeline: unconstrained parameters ``theta`` -> :class:`jaxtma.params.FilterParams` -> a batch
of simulated trajectories from a scenario family, filtered with the *soft* (or
straight-through) gate -> soft convergence delays -> a scalar loss -> its gradient (forward or
reverse mode) -> optax. The tuned settings are then judged on held-out seeds with the hard gate
and the hard convergence metric, against the paper's defaults and a grid search run as a filter
bank.

Choices made where the spec is silent:

* **Parametrisation** (``theta``, one entry per tuned name, in this order):
  ``log(fudge - 1)`` (keeps ``f > 1``; ``f -> 1`` switches inflation off smoothly),
  ``log(threshold)``, ``log(sigma_w)``, and ``logit(alpha / sqrt(beta))`` (keeps
  ``0 < alpha < sqrt(beta)``, i.e. ``beta >= alpha^2``, so the centred innovation covariance of
  :mod:`jaxtma.ukf` stays positive definite).
* **Loss** (``LossSettings.kind``): ``"mean"`` the batch mean of the soft total convergence
  delay (soft convergence sample - k0); ``"quantile"`` a quantile of it (``jnp.quantile``,
  linear interpolation: differentiable almost everywhere); ``"post_maneuver"`` the mean over
  the manoeuvring trajectories only. ``censor_penalty`` adds ``penalty * mean(sigmoid((d -
  0.9 H) / 5))``, a soft count of delays near the counted span ``H`` (censored runs).
* **Surrogate bias.** The soft delay is biased upwards by the residual violation probability
  in the converged tail (spec). Measured on 128 runs each of the paper's scenarios (default
  settings, float64), soft mean vs hard mean delay and Spearman over runs:

  ============================  ======================  ======================
  temperatures, horizon         scenario 1              scenario 2
  ============================  ======================  ======================
  bound/10, none                187.5 vs 17.3, 0.10     122.6 vs 79.8, 0.37
  bound/10, 150                 27.0 vs 17.3, 0.56      91.6 vs 79.8, 0.77
  bound/30, 200 (300)           17.7 vs 17.3, 0.96      81.5 vs 79.8, 0.96
  bound/50, none                17.9 vs 17.3, 0.97      80.3 vs 79.8, 0.99
  bound/100, none               17.4 vs 17.3, 0.99      80.0 vs 79.8, 0.99
  ============================  ======================  ======================

  Defaults: ``temperature_scale = 50`` (temperatures = bounds / 50) and **no horizon**: the
  hard metric counts a late excursion up to the last sample, and a horizon hides it from the
  loss. Measured: with bound/30 and a horizon of 200 the optimiser drove the threshold to 16
  (below the chi-square 90 % quantile) and the tuned settings were 22 % *worse* on held-out
  data (false-alarm rate 0.37); with bound/50 and no horizon they were 8.5 % better.
* **Soft gate temperature** ``tau = 1`` (statistic units; the 15-dof statistic has standard
  deviation 5.5) by default. Optional annealing (geometric, from ``anneal_from`` to the final
  values over the run) of both the violation temperatures and ``tau``.
* **Gradients**: ``mode="forward"`` pushes the identity basis through ``jax.jvp`` under
  ``vmap`` (one primal pass, ``n`` tangents, nothing stored per step); ``mode="reverse"`` is
  ``jax.value_and_grad`` through the scan (stores the step history). Measured (reference
  kernel, 32 runs x 600 samples, float64, 2-core CPU, best of 5): forward pass 0.16 s;
  2 parameters forward mode 1.6x, reverse 3.1x; 4 parameters forward 3.1x, reverse 2.5x.
  Forward is the default (faster for the default two parameters, memory flat in run length).
  The tuning loop differentiates the reference kernel by default: compiling the derivative of
  the unrolled batch-last fast kernel took minutes on this machine (its run-time ratios were
  forward 3.8x, reverse 3.3x for 2 parameters, forward 7.0x for 4).
* **Key convention** of a trajectory as :mod:`jaxtma.montecarlo`: the scenario is
  ``family(fold_in(key, SCENARIO_SALT))``, the noise ``simulate(key, ...)``; so a training
  batch and :func:`jaxtma.montecarlo.run` over the same keys see the same trajectories.
* **Evaluation**: means of the total delay count a censored run at its censoring bound
  (``K + 1 - k0``, a lower bound; the fraction converged is reported beside it); percentiles
  are censored percentiles (``None`` when more than ``1 - q`` of the runs are censored);
  standard errors are ``std / sqrt(n)`` for means and bootstrap (200 resamples, fixed seed)
  for percentiles. All settings are evaluated on the *same* held-out keys, so differences
  are paired and quoted with their paired standard errors.
* **Compute** is counted in trajectory-steps (trajectories x samples) of filtering; a gradient
  evaluation counts at its measured cost in forward passes (``grad_cost``). The grid search
  costs ``cells x runs x samples``; the soft-loss grid (for the rank correlation) is a
  diagnostic and is not charged to either method.
"""

from __future__ import annotations

import math
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxtma import detect, metrics, montecarlo, summary
from jaxtma import scenario as scenario_lib
from jaxtma.params import FilterConfig, FilterParams, make_params

__all__ = [
    "TUNABLE",
    "DEFAULT_TUNED",
    "LossSettings",
    "DEFAULT_LOSS",
    "TuneResult",
    "GridResult",
    "family_by_name",
    "to_unconstrained",
    "from_unconstrained",
    "violation_temperatures",
    "simulate_summaries",
    "make_loss",
    "value_and_grad",
    "measure_gradient_cost",
    "optimise",
    "grid_axes",
    "grid_search",
    "evaluate",
    "compare",
    "spearman",
    "format_table",
    "Study",
    "study",
    "HELD_OUT_SALT",
]

TUNABLE = ("fudge", "threshold", "sigma_w", "alpha")
DEFAULT_TUNED = ("fudge", "threshold")
LOSS_KINDS = ("mean", "quantile", "post_maneuver")
MODES = ("forward", "reverse")
BACKENDS = ("auto", "reference", "fast")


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


#: ``fold_in`` constant deriving the held-out evaluation key from the training key.
HELD_OUT_SALT = 0x0E7A1

#: The default relaxed-loss settings.
DEFAULT_LOSS = LossSettings()


def _check_names(names) -> tuple:
    names = tuple(names)
    bad = [n for n in names if n not in TUNABLE]
    if bad or not names or len(set(names)) != len(names):
        raise ValueError(f"tuned names = {names!r}: allowed a non-empty subset of {TUNABLE}")
    return names


def to_unconstrained(params: FilterParams, names=DEFAULT_TUNED) -> jax.Array:
    """``(n,)`` unconstrained ``theta`` of the tuned ``names`` (see the module docstring)."""
    out = []
    for n in _check_names(names):
        if n == "fudge":
            out.append(jnp.log(jnp.maximum(params.fudge - 1.0, 1e-12)))
        elif n == "alpha":
            u = params.alpha / jnp.sqrt(params.beta)
            out.append(jnp.log(u) - jnp.log1p(-u))
        else:
            out.append(jnp.log(getattr(params, n)))
    return jnp.stack(out)


def from_unconstrained(theta, base: FilterParams, names=DEFAULT_TUNED) -> FilterParams:
    """:class:`FilterParams` with the tuned ``names`` replaced from ``theta`` ``(n,)``."""
    repl = {}
    for i, n in enumerate(_check_names(names)):
        if n == "fudge":
            repl[n] = 1.0 + jnp.exp(theta[i])
        elif n == "alpha":
            repl[n] = jnp.sqrt(base.beta) * jax.nn.sigmoid(theta[i])
        else:
            repl[n] = jnp.exp(theta[i])
    return base._replace(**{k: jnp.asarray(v, base.fudge.dtype) for k, v in repl.items()})


def violation_temperatures(scale, dtype=None):
    """``(3,)`` soft-violation temperatures ``metrics.BOUNDS / scale``."""
    return jnp.asarray(metrics.BOUNDS, dtype or jnp.result_type(float)) / scale


# --------------------------------------------------------------------------------------------
# Scenario family and the batched forward pass


def family_by_name(
    name: str = "mixed", maneuver_fraction: float = 0.5, num_samples: int = 600, dtype=None
):
    """Scenario family ``key -> Scenario`` by name: ``mixed`` (:func:`jaxtma.families.mixed`
    with ``maneuver_fraction``) or any name of :func:`jaxtma.families.get_family`.

    Raises:
        ValueError: unknown name or a fraction outside [0, 1].
    """
    from jaxtma import families  # noqa: PLC0415 - keeps the import graph flat

    if name == "mixed":
        return families.mixed(maneuver_fraction, num_samples, dtype)
    return families.get_family(name, num_samples, dtype)


def _fast_module():
    try:
        from jaxtma import fast  # noqa: PLC0415 - optional sibling module
    except ImportError:
        return None
    return fast if hasattr(fast, "run_summaries") else None


def simulate_summaries(
    keys,
    family,
    params: FilterParams,
    config: FilterConfig,
    num_samples: int,
    temperatures,
    horizon=None,
    backend: str = "auto",
):
    """Simulate and filter a batch; per-trajectory summaries and the manoeuvre mask.

    Args:
        keys: ``(B,)`` trajectory keys.
        family: ``key -> Scenario``.
        params, config: the filter (``config.gate`` decides hard/soft).
        num_samples: run length ``T`` (static).
        temperatures: ``(3,)`` soft-violation temperatures.
        horizon: soft-convergence horizon (static) or None.
        backend: ``"fast"`` (:func:`jaxtma.fast.run_summaries`), ``"reference"`` (vmap of
            :func:`jaxtma.montecarlo.run_one`) or ``"auto"`` (fast where present).

    Returns:
        ``(summary, maneuvering)``: :class:`jaxtma.summary.TrajectorySummary` with leading
        axis ``B`` and a ``(B,)`` bool mask.
    """
    k_sim = keys
    k_scen = jax.vmap(lambda k: jax.random.fold_in(k, montecarlo.SCENARIO_SALT))(keys)
    scens = jax.vmap(family)(k_scen)
    maneuvering = jax.vmap(scenario_lib.has_maneuver)(scens)
    fast = _fast_module() if backend in ("auto", "fast") else None
    if backend == "fast" and fast is None:
        raise ValueError("backend = 'fast' but jaxtma.fast.run_summaries is not available")
    if fast is not None:
        s = fast.run_summaries(k_sim, scens, params, config, num_samples, temperatures, horizon)
    else:
        s = jax.vmap(
            lambda k, sc: montecarlo.run_one(
                k, sc, params, config, num_samples, temperatures, horizon=horizon
            )
        )(k_sim, scens)
    return s, maneuvering


# --------------------------------------------------------------------------------------------
# Loss and gradients


def make_loss(
    family,
    base: FilterParams,
    *,
    names=DEFAULT_TUNED,
    config: FilterConfig | None = None,
    num_samples: int = 600,
    settings: LossSettings = DEFAULT_LOSS,
    backend: str = "auto",
):
    """The relaxed loss ``loss(theta, keys, temperatures, gate_temperature) -> scalar``.

    ``temperatures`` (3,) and ``gate_temperature`` are traced (annealing does not recompile);
    everything else is fixed here. The filter runs with ``settings.gate``.
    """
    names = _check_names(names)
    settings = settings.validate()
    config = (config or FilterConfig())._replace(gate=settings.gate).validate()
    span = settings.horizon or num_samples

    def loss(theta, keys, temperatures, gate_temperature):
        params = from_unconstrained(theta, base, names)._replace(
            gate_temperature=jnp.asarray(gate_temperature, base.fudge.dtype)
        )
        s, maneuvering = simulate_summaries(
            keys, family, params, config, num_samples, temperatures, settings.horizon, backend
        )
        delay = s.soft_convergence[:, 3] - s.k0.astype(theta.dtype)
        if settings.kind == "mean":
            value = jnp.mean(delay)
        elif settings.kind == "quantile":
            value = jnp.quantile(delay, settings.quantile)
        else:
            w = maneuvering.astype(delay.dtype)
            value = jnp.sum(w * delay) / jnp.maximum(jnp.sum(w), 1.0)
        if settings.censor_penalty:
            value = value + settings.censor_penalty * jnp.mean(
                jax.nn.sigmoid((delay - 0.9 * span) / 5.0)
            )
        return value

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
        params: tuned :class:`FilterParams` (use with the hard gate).
        names: tuned parameter names.
        theta_path: ``(S + 1, n)`` unconstrained parameters, start first.
        path: ``{name: (S + 1,)}`` the path in user units (threshold as is, alpha, ...).
        loss: ``(S,)`` loss at each step (on that step's batch, before the update).
        grad_norm: ``(S,)`` gradient norm at each step.
        trajectory_steps: compute spent, trajectory-steps with gradients at ``grad_cost``.
        grad_cost: cost of one gradient evaluation in forward passes (measured or given).
        seconds: wall time of the loop.
    """

    params: FilterParams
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


def optimise(
    base: FilterParams,
    family,
    *,
    names=DEFAULT_TUNED,
    config: FilterConfig | None = None,
    num_samples: int = 600,
    runs: int = 32,
    steps: int = 30,
    key=None,
    learning_rate: float = 0.15,
    schedule: str = "cosine",
    clip: float = 1.0,
    optimizer: str = "adam",
    fresh_batches: bool = True,
    settings: LossSettings = DEFAULT_LOSS,
    mode: str = "forward",
    average_last: int | None = None,
    grad_cost: float | None = None,
    backend: str = "reference",
    progress: bool = True,
) -> TuneResult:
    """Tune ``names`` of ``base`` by gradient descent on the relaxed loss.

    Args:
        base: starting parameters (also supplies the untuned values).
        family: scenario family ``key -> Scenario``.
        runs: trajectories per step (batch).
        steps: optimiser steps.
        key: PRNG key of the training batches (seed 0 if None).
        learning_rate: peak learning rate (unconstrained units).
        schedule: ``"cosine"`` (decay to 10 %), ``"constant"`` or ``"warmup_cosine"``.
        clip: ``clip_by_global_norm`` bound (<= 0 disables).
        optimizer: ``"adam"`` or ``"sgd"``.
        fresh_batches: new trajectories every step (True) or one fixed batch (common random
            numbers).
        settings: :class:`LossSettings`.
        mode: ``"forward"`` or ``"reverse"`` gradients.
        average_last: return the mean of the last this many iterates (default: a quarter).
        grad_cost: cost of a gradient in forward passes; measured on the first batch if None.
        backend: kernel differentiated (default "reference", see the module docstring).
        progress: print progress on stderr.

    Raises:
        ValueError: on bad settings, before anything is traced.
    """
    names = _check_names(names)
    settings = settings.validate()
    for nm, v, lo in (("runs", runs, 1), ("steps", steps, 1), ("num_samples", num_samples, 10)):
        if not (isinstance(v, int) and v >= lo):
            raise ValueError(f"{nm} = {v!r} is out of range: allowed integer >= {lo}")
    if schedule not in ("cosine", "constant", "warmup_cosine"):
        raise ValueError(f"schedule = {schedule!r}: allowed cosine, constant, warmup_cosine")
    if optimizer not in ("adam", "sgd"):
        raise ValueError(f"optimizer = {optimizer!r}: allowed adam, sgd")
    if not (learning_rate > 0 and math.isfinite(learning_rate)):
        raise ValueError(f"learning_rate = {learning_rate!r}: allowed (0, inf)")
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r}: allowed {MODES}")
    key = jax.random.PRNGKey(0) if key is None else key
    dtype = base.fudge.dtype

    if schedule == "cosine":
        lr = optax.cosine_decay_schedule(learning_rate, steps, alpha=0.1)
    elif schedule == "warmup_cosine":
        lr = optax.warmup_cosine_decay_schedule(
            0.0, learning_rate, max(1, steps // 10), steps, end_value=0.1 * learning_rate
        )
    else:
        lr = optax.constant_schedule(learning_rate)
    opt = optax.adam(lr) if optimizer == "adam" else optax.sgd(lr)
    tx = optax.chain(optax.clip_by_global_norm(clip), opt) if clip > 0 else opt

    loss = make_loss(
        family,
        base,
        names=names,
        config=config,
        num_samples=num_samples,
        settings=settings,
        backend=backend,
    )
    vg = value_and_grad(loss, mode)

    @jax.jit
    def step(theta, opt_state, keys, temperatures, gate_temperature):
        value, grad = vg(theta, keys, temperatures, gate_temperature)
        updates, opt_state = tx.update(grad, opt_state, theta)
        return optax.apply_updates(theta, updates), opt_state, value, grad

    theta = to_unconstrained(base, names).astype(dtype)
    opt_state = tx.init(theta)
    final_scale, final_tau = settings.temperature_scale, settings.gate_temperature
    start_scale, start_tau = settings.anneal_from or (final_scale, final_tau)

    loss_jit = jax.jit(loss)
    step_times = []
    path, losses, norms = [np.asarray(theta)], [], []
    t0 = time.perf_counter()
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
        if progress:
            shown = from_unconstrained(theta, base, names)
            desc = " ".join(f"{n}={float(getattr(shown, n)):.4g}" for n in names)
            print(
                f"tune step {i + 1}/{steps} loss {value:8.3f} |g| {norms[-1]:.3g} {desc}",
                file=sys.stderr,
                flush=True,
            )
    seconds = time.perf_counter() - t0
    if grad_cost is None:
        grad_cost = float(np.median(step_times[1:] if steps > 1 else step_times) / forward_s)
    theta_path = np.stack(path)
    avg = max(1, steps // 4) if average_last is None else max(1, int(average_last))
    theta_final = jnp.asarray(theta_path[-avg:].mean(axis=0), dtype)
    params = from_unconstrained(theta_final, base, names)
    user = {n: [] for n in names}
    for th in theta_path:
        p = from_unconstrained(jnp.asarray(th, dtype), base, names)
        for n in names:
            user[n].append(float(getattr(p, n)))
    return TuneResult(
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


# --------------------------------------------------------------------------------------------
# Grid search (a filter bank) and evaluation with the hard metric


class GridResult(NamedTuple):
    """Grid over fudge x threshold.

    Attributes:
        fudge: ``(F,)``; threshold: ``(C,)``.
        hard: ``(F, C)`` mean hard total delay (censored at the bound) with the hard gate.
        soft: ``(F, C)`` relaxed loss with the soft gate (NaN where not computed).
        best: ``(fudge, threshold)`` of the cell with the smallest ``hard``.
        spearman: rank correlation of ``soft`` and ``hard`` over the cells (NaN if no soft).
        trajectory_steps: compute of the hard grid (cells x runs x samples).
    """

    fudge: np.ndarray
    threshold: np.ndarray
    hard: np.ndarray
    soft: np.ndarray
    best: tuple
    spearman: float
    trajectory_steps: float


def grid_axes(size: int = 16, detector: str = "full", window: int = 5):
    """Default grid: fudge 1-1000 (log), threshold from 0.9x the chi2 90 % quantile to 1.1x
    the 99.99 % quantile of the detector in use (log); returns ``(fudge, threshold)``."""
    if not (isinstance(size, int) and size >= 2):
        raise ValueError(f"grid size = {size!r}: allowed integer >= 2")
    lo = 0.9 * detect.default_threshold(detector, 0.90, window)
    hi = 1.1 * detect.default_threshold(detector, 0.9999, window)
    return np.geomspace(1.0, 1000.0, size), np.geomspace(lo, hi, size)


def _run_bank(
    base_key,
    family,
    bank,
    config,
    num_samples,
    num_runs,
    *,
    temperatures=None,
    horizon=None,
    backend="auto",
    progress=True,
):
    return montecarlo.run(
        base_key,
        family,
        bank,
        config,
        num_samples,
        num_runs,
        backend=None if backend == "auto" else backend,
        temperatures=(
            summary.DEFAULT_TEMPERATURES
            if temperatures is None
            else tuple(float(t) for t in temperatures)
        ),
        horizon=horizon,
        progress=progress,
    )


def _relaxed_loss_np(delay, maneuvering, settings: LossSettings, span):
    # numpy twin of make_loss's reduction, for the soft grid computed by the bank engine.
    if settings.kind == "mean":
        value = float(np.mean(delay))
    elif settings.kind == "quantile":
        value = float(np.quantile(delay, settings.quantile))
    else:
        value = float(np.mean(delay[maneuvering])) if maneuvering.any() else 0.0
    if settings.censor_penalty:
        value += settings.censor_penalty * float(
            np.mean(1.0 / (1.0 + np.exp(-(delay - 0.9 * span) / 5.0)))
        )
    return value


def grid_search(
    base_key,
    family,
    base: FilterParams,
    fudge,
    threshold,
    *,
    num_runs: int = 32,
    config: FilterConfig | None = None,
    num_samples: int = 600,
    settings: LossSettings | None = DEFAULT_LOSS,
    backend: str = "auto",
    progress: bool = True,
) -> GridResult:
    """Hard (and optionally relaxed) loss over every fudge x threshold cell, run as a filter
    bank over the same ``num_runs`` trajectories (:func:`jaxtma.montecarlo.run`).

    ``settings=None`` skips the relaxed grid (the soft-gate filter and the soft metric).
    """
    config = (config or FilterConfig()).validate()
    fudge, threshold = np.asarray(fudge, float), np.asarray(threshold, float)
    grid = {"fudge": list(fudge), "threshold": list(threshold)}
    bank = montecarlo.make_bank(
        grid, base=base, detector=config.detector, window=config.window, dtype=base.fudge.dtype
    )
    res = _run_bank(
        base_key,
        family,
        bank,
        config._replace(gate="hard"),
        num_samples,
        num_runs,
        backend=backend,
        progress=progress,
    )
    delay = (res.summary.convergence_sample[..., 3] - res.summary.k0).astype(float)
    hard = delay.mean(axis=1).reshape(fudge.size, threshold.size)
    soft = np.full_like(hard, np.nan)
    rho = float("nan")
    if settings is not None:
        settings = settings.validate()
        sbank = bank._replace(gate_temperature=jnp.full_like(bank.fudge, settings.gate_temperature))
        sres = _run_bank(
            base_key,
            family,
            sbank,
            config._replace(gate=settings.gate),
            num_samples,
            num_runs,
            temperatures=np.asarray(metrics.BOUNDS) / settings.temperature_scale,
            horizon=settings.horizon,
            backend=backend,
            progress=progress,
        )
        sdelay = sres.summary.soft_convergence[..., 3] - sres.summary.k0
        span = settings.horizon or num_samples
        soft = np.asarray(
            [_relaxed_loss_np(d, sres.maneuvering, settings, span) for d in sdelay]
        ).reshape(hard.shape)
        rho = spearman(soft.ravel(), hard.ravel())
    i, j = np.unravel_index(np.argmin(hard), hard.shape)
    return GridResult(
        fudge,
        threshold,
        hard,
        soft,
        (float(fudge[i]), float(threshold[j])),
        rho,
        float(hard.size * num_runs * num_samples),
    )


def spearman(a, b) -> float:
    """Spearman rank correlation (average ranks for ties)."""
    a, b = np.asarray(a, float), np.asarray(b, float)

    def rank(x):
        order = np.argsort(x, kind="mergesort")
        r = np.empty(len(x))
        r[order] = np.arange(len(x), dtype=float)
        xs = x[order]
        i = 0
        while i < len(x):
            j = i
            while j + 1 < len(x) and xs[j + 1] == xs[i]:
                j += 1
            r[order[i : j + 1]] = 0.5 * (i + j)
            i = j + 1
        return r

    ra, rb = rank(a), rank(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = math.sqrt(float(np.sum(ra**2) * np.sum(rb**2)))
    return float(np.sum(ra * rb) / den) if den > 0 else float("nan")


def _percentile(values, converged, q):
    return montecarlo.censored_percentile(values, converged, 100.0 * q)


def _bootstrap_se(values, converged, q, rng, n=200):
    out = []
    for _ in range(n):
        idx = rng.integers(0, len(values), len(values))
        r = _percentile(values[idx], converged[idx], q)
        if r is not None:
            out.append(r)
    return float(np.std(out)) if len(out) > 1 else None


def _stats(delay, converged, rng):
    n = len(delay)
    if n == 0:
        return {"n": 0}
    return {
        "n": int(n),
        "mean": float(delay.mean()),
        "mean_se": float(delay.std(ddof=1) / math.sqrt(n)) if n > 1 else None,
        "median": _percentile(delay, converged, 0.5),
        "median_se": _bootstrap_se(delay, converged, 0.5, rng),
        "p90": _percentile(delay, converged, 0.9),
        "p90_se": _bootstrap_se(delay, converged, 0.9, rng),
        "fraction_converged": float(converged.mean()),
    }


def evaluate(
    base_key,
    family,
    settings: dict,
    *,
    num_runs: int = 256,
    config: FilterConfig | None = None,
    num_samples: int = 600,
    backend: str = "auto",
    progress: bool = True,
) -> dict:
    """Hard filter, hard metric, the same held-out trajectories for every labelled setting
    (one filter bank through :func:`jaxtma.montecarlo.run`).

    Args:
        base_key: held-out key (trajectory ``i`` is ``fold_in(base_key, i)``).
        family: scenario family.
        settings: ``{label: FilterParams}`` (scalar leaves).
        num_runs: held-out trajectories.

    Returns:
        ``{label: {"all"|"straight"|"maneuvering": stats, "false_alarm_rate",
        "fraction_detected", "detection_delay_median", "delays", "converged",
        "maneuvering_mask", "params"}}``; stats hold n, mean, mean_se, median(_se), p90(_se),
        fraction_converged (delays in samples; censored runs at their bound in the mean).
    """
    config = (config or FilterConfig()).validate()
    labels = list(settings)
    bank = jax.tree_util.tree_map(
        lambda *v: jnp.stack([jnp.asarray(x) for x in v]), *[settings[k] for k in labels]
    )
    res = _run_bank(
        base_key,
        family,
        bank,
        config._replace(gate="hard"),
        num_samples,
        num_runs,
        backend=backend,
        progress=progress,
    )
    s, man = res.summary, np.asarray(res.maneuvering, bool)
    out = {}
    for f, label in enumerate(labels):
        delay = (s.convergence_sample[f, :, 3] - s.k0[f]).astype(float)
        conv = np.asarray(s.converged[f, :, 3], bool)
        rng = np.random.default_rng(0)
        det = np.asarray(s.detected[f], bool) & man
        fa_n = int(np.sum(s.false_alarm_samples[f]))
        out[label] = {
            "all": _stats(delay, conv, rng),
            "straight": _stats(delay[~man], conv[~man], rng),
            "maneuvering": _stats(delay[man], conv[man], rng),
            "false_alarm_rate": float(np.sum(s.false_alarms[f]) / fa_n) if fa_n else None,
            "fraction_detected": float(det.sum() / man.sum()) if man.any() else None,
            "detection_delay_median": (
                float(np.median(s.detection_delay[f][det])) if det.any() else None
            ),
            "delays": delay.tolist(),
            "converged": conv.tolist(),
            "maneuvering_mask": man.tolist(),
            "params": {n: float(getattr(settings[label], n)) for n in TUNABLE},
        }
    return out


def compare(evaluation: dict, label: str, reference: str) -> dict:
    """Paired differences ``label - reference`` of the total delay (same held-out keys).

    Returns:
        ``{"mean_diff", "mean_diff_se", "relative", "straight_p90_relative"}``.
    """
    a = np.asarray(evaluation[label]["delays"])
    b = np.asarray(evaluation[reference]["delays"])
    d = a - b
    ref_mean = float(b.mean())
    p90a = evaluation[label]["straight"].get("p90")
    p90b = evaluation[reference]["straight"].get("p90")
    return {
        "mean_diff": float(d.mean()),
        "mean_diff_se": float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else None,
        "relative": float(d.mean() / ref_mean) if ref_mean else None,
        "straight_p90_relative": (float(p90a / p90b - 1.0) if p90a is not None and p90b else None),
    }


def _fmt(v, se=None, width=7):
    if v is None:
        return "censored".rjust(width)
    s = f"{v:{width}.1f}"
    return s + (f" ±{se:4.1f}" if se is not None else "      ")


def _opt(v, width, prec):
    return f"{v:{width}.{prec}f}" if v is not None else "-".rjust(width)


def format_table(evaluation: dict, compute: dict | None = None) -> str:
    """Plain-text table of an :func:`evaluate` result (delays in samples)."""
    head = (
        f"{'setting':<10} {'fudge':>8} {'thresh':>7} {'mean delay':>13} {'median':>13} "
        f"{'p90':>13} {'conv':>5} {'str p90':>13} {'man mean':>13} {'FA rate':>8} "
        f"{'det':>5} {'det med':>7} {'compute':>10}"
    )
    lines = [head, "-" * len(head)]
    for label, r in evaluation.items():
        a, st, mn = r["all"], r["straight"], r["maneuvering"]
        comp = (compute or {}).get(label)
        dd = r["detection_delay_median"]
        lines.append(
            f"{label:<10} {r['params']['fudge']:8.3g} {r['params']['threshold']:7.2f} "
            f"{_fmt(a['mean'], a['mean_se'])} {_fmt(a['median'], a['median_se'])} "
            f"{_fmt(a['p90'], a['p90_se'])} {a['fraction_converged']:5.3f} "
            f"{_fmt(st.get('p90'), st.get('p90_se'))} {_fmt(mn.get('mean'), mn.get('mean_se'))} "
            f"{_opt(r['false_alarm_rate'], 8, 4)} {_opt(r['fraction_detected'], 5, 2)} "
            f"{(f'{dd:7.1f}' if dd is not None else '      -')} "
            f"{(f'{comp:10.3g}' if comp is not None else '         -')}"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# The whole study (what ``jaxtma tune`` and the notebook run)


class Study(NamedTuple):
    """Result of :func:`study`.

    Attributes:
        tuned: :class:`TuneResult` of the two-parameter tuning.
        tuned_extra: :class:`TuneResult` tuning also ``extra`` names, or None.
        grid: :class:`GridResult` (None if ``grid_size`` is 0).
        evaluation: :func:`evaluate` result with labels ``default``, ``tuned``, ``grid`` and
            ``tuned+`` (where run).
        comparisons: paired differences, ``{"tuned-default": ..., ...}``.
        compute: trajectory-steps spent by each method (``default``: 0).
        report: JSON-ready summary (no per-run lists).
    """

    tuned: TuneResult
    tuned_extra: TuneResult | None
    grid: GridResult | None
    evaluation: dict
    comparisons: dict
    compute: dict
    report: dict


def study(
    *,
    family,
    base: FilterParams | None = None,
    config: FilterConfig | None = None,
    num_samples: int = 600,
    runs: int = 32,
    steps: int = 30,
    grid_size: int = 8,
    grid_runs: int | None = None,
    eval_runs: int = 256,
    seed: int = 0,
    extra=(),
    mode: str = "forward",
    settings: LossSettings = DEFAULT_LOSS,
    learning_rate: float = 0.15,
    fresh_batches: bool = True,
    soft_grid: bool = True,
    backend: str = "auto",
    grad_backend: str = "reference",
    progress: bool = True,
) -> Study:
    """Tune, grid-search and evaluate on held-out seeds (hard filter, hard metric).

    Training batches and the grid use trajectories ``fold_in(PRNGKey(seed), i)``; the
    held-out evaluation uses ``fold_in(fold_in(PRNGKey(seed), HELD_OUT_SALT), i)``.
    ``grad_backend`` runs the gradients (default ``"reference"``: on a 2-core CPU, compiling
    the forward-mode derivative of the unrolled fast kernel took over 2 minutes, against
    seconds for the reference), ``backend`` the grid and the evaluation (fast where present).
    """
    config = (config or FilterConfig()).validate()
    base = base if base is not None else make_params(detector=config.detector, window=config.window)
    extra = tuple(n for n in extra if n not in DEFAULT_TUNED)
    _check_names(DEFAULT_TUNED + extra)
    if not (isinstance(eval_runs, int) and eval_runs >= 2):
        raise ValueError(f"eval_runs = {eval_runs!r} is out of range: allowed integer >= 2")
    key = jax.random.PRNGKey(seed)
    held_out = jax.random.fold_in(key, HELD_OUT_SALT)
    common = dict(
        config=config,
        num_samples=num_samples,
        runs=runs,
        steps=steps,
        key=key,
        learning_rate=learning_rate,
        fresh_batches=fresh_batches,
        settings=settings,
        mode=mode,
        backend=grad_backend,
        progress=progress,
    )
    tuned = optimise(base, family, names=DEFAULT_TUNED, **common)
    tuned_extra = optimise(base, family, names=DEFAULT_TUNED + extra, **common) if extra else None
    grid = None
    if grid_size:
        fudges, thresholds = grid_axes(grid_size, config.detector, config.window)
        grid = grid_search(
            key,
            family,
            base,
            fudges,
            thresholds,
            num_runs=grid_runs or runs,
            config=config,
            num_samples=num_samples,
            settings=settings if soft_grid else None,
            backend=backend,
            progress=progress,
        )
    labelled = {"default": base, "tuned": tuned.params}
    if grid is not None:
        labelled["grid"] = base._replace(
            fudge=jnp.asarray(grid.best[0], base.fudge.dtype),
            threshold=jnp.asarray(grid.best[1], base.fudge.dtype),
        )
    if tuned_extra is not None:
        labelled["tuned+"] = tuned_extra.params
    ev = evaluate(
        held_out,
        family,
        labelled,
        num_runs=eval_runs,
        config=config,
        num_samples=num_samples,
        backend=backend,
        progress=progress,
    )
    comparisons = {
        f"{a}-{b}": compare(ev, a, b)
        for a in labelled
        for b in labelled
        if a != b and (b == "default" or (a != "default" and b == "grid"))
    }
    compute = {"default": 0.0, "tuned": tuned.trajectory_steps}
    if grid is not None:
        compute["grid"] = grid.trajectory_steps
    if tuned_extra is not None:
        compute["tuned+"] = tuned_extra.trajectory_steps

    def lean(e):
        return {k: v for k, v in e.items() if k not in ("delays", "converged", "maneuvering_mask")}

    report = {
        "settings": {
            "num_samples": num_samples,
            "runs": runs,
            "steps": steps,
            "grid_size": grid_size,
            "grid_runs": grid_runs or runs,
            "eval_runs": eval_runs,
            "seed": seed,
            "mode": mode,
            "learning_rate": learning_rate,
            "fresh_batches": fresh_batches,
            "loss": settings._asdict(),
        },
        "evaluation": {k: lean(v) for k, v in ev.items()},
        "comparisons": comparisons,
        "compute_trajectory_steps": compute,
        "tuning": {
            label: {
                "names": list(r.names),
                "loss": r.loss.tolist(),
                "path": {n: v.tolist() for n, v in r.path.items()},
                "grad_cost_forward_passes": r.grad_cost,
                "seconds": r.seconds,
            }
            for label, r in (("tuned", tuned), ("tuned+", tuned_extra))
            if r is not None
        },
    }
    if grid is not None:
        report["grid"] = {
            "fudge": grid.fudge.tolist(),
            "threshold": grid.threshold.tolist(),
            "hard_mean_delay": grid.hard.tolist(),
            "soft_loss": (grid.soft.tolist() if soft_grid else None),
            "best": list(grid.best),
            "spearman_soft_vs_hard": grid.spearman if soft_grid else None,
        }
    return Study(tuned, tuned_extra, grid, ev, comparisons, compute, report)

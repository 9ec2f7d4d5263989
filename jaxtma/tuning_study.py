"""The tuning study: grids as filter banks, held-out evaluation with the hard metric, tables.

Kept apart from the tuning library (:mod:`jaxtma.tune`). Everything here judges settings with
the **hard** filter (``filter.with_gate("hard")``) and the **hard** convergence metric on
trajectories the tuning never saw.

* **Evaluation**: means of the total delay count a censored run at its censoring bound
  (``K + 1 - k0``, a lower bound; the fraction converged is reported beside it); percentiles
  are censored percentiles (``None`` when more than ``1 - q`` of the runs are censored);
  standard errors are ``std / sqrt(n)`` for means and bootstrap (200 resamples, fixed seed)
  for percentiles. All settings are evaluated on the *same* held-out keys, so differences
  are paired and quoted with their paired standard errors.
* **Held-out keys**: training batches and grids use trajectories ``fold_in(PRNGKey(seed), i)``;
  the held-out evaluation uses ``fold_in(fold_in(PRNGKey(seed), HELD_OUT_SALT), i)``.
* **Compute** of a grid: ``cells x runs x samples`` trajectory-steps; the soft-loss grid (for
  the rank correlation) is a diagnostic and is not charged.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats

from jaxtma import metrics, montecarlo, stats, tune
from jaxtma import params as params_lib

__all__ = [
    "HELD_OUT_SALT",
    "GridResult",
    "grid_axes",
    "grid_search",
    "evaluate",
    "compare",
    "spearman",
    "format_table",
    "Study",
    "study",
]

#: ``fold_in`` constant deriving the held-out evaluation key from the training key.
HELD_OUT_SALT = 0x0E7A1


def spearman(a, b) -> float:
    """Spearman rank correlation (average ranks for ties; ``scipy.stats.spearmanr``)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.all(a == a[0]) or np.all(b == b[0]):
        return float("nan")
    return float(scipy.stats.spearmanr(a, b).statistic)


class GridResult(NamedTuple):
    """A grid over two of the filter's parameters.

    Attributes:
        names: the two user keys ``(row, column)``.
        axes: ``(values_row (R,), values_column (C,))`` in user units.
        hard: ``(R, C)`` mean hard total delay (censored at the bound) with the hard gate.
        soft: ``(R, C)`` relaxed loss with the relaxed filter (NaN where not computed).
        best: ``{key: value}`` of the cell with the smallest ``hard``.
        spearman: rank correlation of ``soft`` and ``hard`` over the cells (NaN if no soft).
        trajectory_steps: compute of the hard grid (cells x runs x samples).
    """

    names: tuple
    axes: tuple
    hard: np.ndarray
    soft: np.ndarray
    best: dict
    spearman: float
    trajectory_steps: float


def grid_axes(filter, size: int = 16, names=None) -> dict:
    """A two-parameter grid over the schema's search ranges, log-spaced on log-scale fields.

    Args:
        filter: the filter value.
        size: cells per axis.
        names: two user keys (default: the filter's :data:`jaxtma.tune.DEFAULT_TUNED`).

    Returns:
        ``{key: (size,) values}`` in user units.
    """
    params_lib.check_int("grid size", size, 2)
    names = tuple(names or tune.DEFAULT_TUNED[filter.kind])
    out = {}
    for f in tune.check_names(filter.schema, names):
        lo, hi = f.search if f.search is not None else (f.low, f.high)
        out[f.key] = np.geomspace(lo, hi, size) if f.scale == "log" else np.linspace(lo, hi, size)
    return out


def grid_search(
    filter,
    base_key,
    family,
    base,
    grid: dict,
    *,
    num_runs: int = 32,
    num_samples: int = 600,
    settings: tune.LossSettings | None = tune.DEFAULT_LOSS,
    progress: bool = True,
) -> GridResult:
    """Hard (and optionally relaxed) loss over every cell of a two-parameter grid, run as a
    filter bank over the same ``num_runs`` trajectories (:func:`jaxtma.montecarlo.run`).

    Args:
        filter: the filter value (run with its hard gate; the relaxed grid with
            ``settings.gate``).
        grid: ``{key_row: values, key_column: values}`` in user units.
        settings: the relaxed loss for the soft grid; ``None`` skips it.
    """
    if len(grid) != 2:
        raise ValueError(f"grid must have two keys, got {list(grid)}")
    names = tuple(grid)
    axes = tuple(np.asarray(grid[n], float) for n in names)
    bank = params_lib.make_bank(filter, {n: list(a) for n, a in zip(names, axes, strict=True)},
                                base=base)  # fmt: skip
    hard_filter = filter.with_gate("hard")
    res = montecarlo.run(
        base_key, family, hard_filter, bank, num_samples, num_runs, progress=progress
    )
    delay = (res.summary.convergence_sample[..., 3] - res.summary.k0).astype(float)
    hard = delay.mean(axis=1).reshape(axes[0].size, axes[1].size)
    soft = np.full_like(hard, np.nan)
    rho = float("nan")
    if settings is not None:
        settings = settings.validate()
        sbank = bank
        if "gate_temperature" in bank._fields:
            sbank = bank._replace(
                gate_temperature=jnp.full_like(bank.gate_temperature, settings.gate_temperature)
            )
        sres = montecarlo.run(
            base_key,
            family,
            filter.with_gate(settings.gate),
            sbank,
            num_samples,
            num_runs,
            temperatures=tuple(np.asarray(metrics.BOUNDS) / settings.temperature_scale),
            horizon=settings.horizon,
            progress=progress,
        )
        sdelay = sres.summary.soft_convergence[..., 3] - sres.summary.k0
        span = settings.horizon or num_samples
        soft = np.asarray(
            [tune.reduce_delays(d, sres.maneuvering, settings, span, xp=np) for d in sdelay]
        ).reshape(hard.shape)
        rho = spearman(soft.ravel(), hard.ravel())
    i, j = np.unravel_index(np.argmin(hard), hard.shape)
    return GridResult(
        names=names,
        axes=axes,
        hard=hard,
        soft=soft,
        best={names[0]: float(axes[0][i]), names[1]: float(axes[1][j])},
        spearman=rho,
        trajectory_steps=float(hard.size * num_runs * num_samples),
    )


def _bootstrap_se(values, converged, q, rng, n=200):
    out = []
    for _ in range(n):
        idx = rng.integers(0, len(values), len(values))
        r = stats.censored_percentile(values[idx], converged[idx], 100.0 * q)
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
        "median": stats.censored_percentile(delay, converged, 50.0),
        "median_se": _bootstrap_se(delay, converged, 0.5, rng),
        "p90": stats.censored_percentile(delay, converged, 90.0),
        "p90_se": _bootstrap_se(delay, converged, 0.9, rng),
        "fraction_converged": float(converged.mean()),
    }


def evaluate(
    base_key,
    family,
    settings: dict,
    *,
    num_runs: int = 256,
    num_samples: int = 600,
    progress: bool = True,
) -> dict:
    """Hard filter, hard metric, the same held-out trajectories for every labelled setting.

    Settings that share a filter run as one filter bank through :func:`jaxtma.montecarlo.run`.

    Args:
        base_key: held-out key (trajectory ``i`` is ``fold_in(base_key, i)``).
        family: scenario family.
        settings: ``{label: (filter, params)}`` (scalar leaves).
        num_runs: held-out trajectories.

    Returns:
        ``{label: {"all"|"straight"|"maneuvering": stats, "false_alarm_rate",
        "fraction_detected", "detection_delay_median", "delays", "converged",
        "maneuvering_mask", "filter", "params"}}``; stats hold n, mean, mean_se, median(_se),
        p90(_se), fraction_converged (delays in samples; censored runs at their bound in the
        mean).
    """
    groups: dict = {}
    for label, (filt, p) in settings.items():
        groups.setdefault(filt.with_gate("hard"), []).append((label, p))
    results = {}
    for filt, members in groups.items():
        bank = params_lib.stack([p for _, p in members])
        res = montecarlo.run(base_key, family, filt, bank, num_samples, num_runs,
                             progress=progress)  # fmt: skip
        for f, (label, p) in enumerate(members):
            results[label] = (filt, p, res, f)
    out = {}
    for label in settings:
        filt, p, res, f = results[label]
        s, man = res.summary, np.asarray(res.maneuvering, bool)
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
            "nonfinite": int(np.sum(s.nonfinite[f])),
            "delays": delay.tolist(),
            "converged": conv.tolist(),
            "maneuvering_mask": man.tolist(),
            "filter": filt,
            "params": params_lib.to_user(filt.schema, p),
        }
    return out


def compare(evaluation: dict, label: str, reference: str) -> dict:
    """Paired differences ``label - reference`` of the total delay (same held-out keys).

    Returns:
        ``{"mean_diff", "mean_diff_se", "relative", "relative_se", "straight_p90_relative"}``.
    """
    a = np.asarray(evaluation[label]["delays"])
    b = np.asarray(evaluation[reference]["delays"])
    d = a - b
    ref_mean = float(b.mean())
    p90a = evaluation[label]["straight"].get("p90")
    p90b = evaluation[reference]["straight"].get("p90")
    se = float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else None
    return {
        "mean_diff": float(d.mean()),
        "mean_diff_se": se,
        "relative": float(d.mean() / ref_mean) if ref_mean else None,
        "relative_se": (se / ref_mean) if (se is not None and ref_mean) else None,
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
        f"{'setting':<12} {'filter':>6} {'mean delay':>13} {'median':>13} "
        f"{'p90':>13} {'conv':>5} {'str p90':>13} {'man mean':>13} {'FA rate':>8} "
        f"{'det':>5} {'det med':>7} {'compute':>10}"
    )
    lines = [head, "-" * len(head)]
    for label, r in evaluation.items():
        a, st, mn = r["all"], r["straight"], r["maneuvering"]
        comp = (compute or {}).get(label)
        dd = r["detection_delay_median"]
        lines.append(
            f"{label:<12} {r['filter'].kind:>6} "
            f"{_fmt(a['mean'], a['mean_se'])} {_fmt(a['median'], a['median_se'])} "
            f"{_fmt(a['p90'], a['p90_se'])} {a['fraction_converged']:5.3f} "
            f"{_fmt(st.get('p90'), st.get('p90_se'))} {_fmt(mn.get('mean'), mn.get('mean_se'))} "
            f"{_opt(r['false_alarm_rate'], 8, 4)} {_opt(r['fraction_detected'], 5, 2)} "
            f"{(f'{dd:7.1f}' if dd is not None else '      -')} "
            f"{(f'{comp:10.3g}' if comp is not None else '         -')}"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# The whole gradient study (what the notebook runs)


class Study(NamedTuple):
    """Result of :func:`study`.

    Attributes:
        tuned: :class:`jaxtma.tune.TuneResult` of the default tuned names.
        tuned_extra: :class:`jaxtma.tune.TuneResult` tuning also ``extra`` names, or None.
        grid: :class:`GridResult` (None if ``grid_size`` is 0).
        evaluation: :func:`evaluate` result with labels ``default``, ``tuned``, ``grid`` and
            ``tuned+`` (where run).
        comparisons: paired differences, ``{"tuned-default": ..., ...}``.
        compute: trajectory-steps spent by each method (``default``: 0).
        report: JSON-ready summary (no per-run lists).
    """

    tuned: tune.TuneResult
    tuned_extra: tune.TuneResult | None
    grid: GridResult | None
    evaluation: dict
    comparisons: dict
    compute: dict
    report: dict


def study(
    filter,
    *,
    family,
    base=None,
    grad_filter=None,
    num_samples: int = 600,
    runs: int = 32,
    steps: int = 30,
    grid_size: int = 8,
    grid_runs: int | None = None,
    eval_runs: int = 256,
    seed: int = 0,
    extra=(),
    mode: str = "forward",
    settings: tune.LossSettings = tune.DEFAULT_LOSS,
    learning_rate: float = 0.15,
    fresh_batches: bool = True,
    soft_grid: bool = True,
    progress: bool = True,
) -> Study:
    """Tune, grid-search and evaluate on held-out seeds (hard filter, hard metric).

    Args:
        filter: the filter whose settings are evaluated (and grid-searched).
        family: scenario family.
        base: starting params (default the filter's).
        grad_filter: the filter differentiated by the tuning loop (default ``filter``;
            ``Vmapped(UKF())`` differentiates the readable reference instead of the fast kernel).
        grid_size: cells per axis of the grid over the default tuned names (0 = none).
        extra: names tuned in a second run beside the defaults.
    """
    filter.validate()
    grad_filter = filter if grad_filter is None else grad_filter
    base = filter.default_params() if base is None else base
    default_names = tune.DEFAULT_TUNED[filter.kind]
    extra = tuple(n for n in extra if n not in default_names)
    tune.check_names(filter.schema, default_names + extra)
    params_lib.check_int("eval_runs", eval_runs, 2)
    key = jax.random.PRNGKey(seed)
    held_out = jax.random.fold_in(key, HELD_OUT_SALT)
    common = dict(
        num_samples=num_samples,
        runs=runs,
        steps=steps,
        key=key,
        learning_rate=learning_rate,
        fresh_batches=fresh_batches,
        settings=settings,
        mode=mode,
        progress=progress,
    )
    tuned = tune.optimise(grad_filter, family, base, names=default_names, **common)
    tuned_extra = (
        tune.optimise(grad_filter, family, base, names=default_names + extra, **common)
        if extra
        else None
    )
    grid = None
    if grid_size:
        grid = grid_search(
            filter,
            key,
            family,
            base,
            grid_axes(filter, grid_size),
            num_runs=grid_runs or runs,
            num_samples=num_samples,
            settings=settings if soft_grid else None,
            progress=progress,
        )
    labelled: dict[str, Any] = {"default": (filter, base), "tuned": (filter, tuned.params)}
    if grid is not None:
        labelled["grid"] = (filter, filter.make_params(**{**params_lib.to_user(filter.schema, base),
                                                          **grid.best}))  # fmt: skip
    if tuned_extra is not None:
        labelled["tuned+"] = (filter, tuned_extra.params)
    ev = evaluate(held_out, family, labelled, num_runs=eval_runs, num_samples=num_samples,
                  progress=progress)  # fmt: skip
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
        drop = ("delays", "converged", "maneuvering_mask", "filter")
        return {k: v for k, v in e.items() if k not in drop} | {"filter": e["filter"].kind}

    report = {
        "settings": {
            "filter": filter.kind,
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
            "names": list(grid.names),
            "axes": [a.tolist() for a in grid.axes],
            "hard_mean_delay": grid.hard.tolist(),
            "soft_loss": (grid.soft.tolist() if soft_grid else None),
            "best": grid.best,
            "spearman_soft_vs_hard": grid.spearman if soft_grid else None,
        }
    return Study(tuned, tuned_extra, grid, ev, comparisons, compute, report)

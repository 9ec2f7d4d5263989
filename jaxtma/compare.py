"""The comparison experiment behind ``jaxtma compare``: filters against each other and the PCRLB.

Cases: scenario 1, scenario 2, a scenario family and the matched truth (scenario 1's geometry
with the target's random acceleration ``sigma_accel`` equal to the filters' ``sigma_w``: the
filters' own model, where consistency and the bound are targets). The rows are labelled
``(filter, params)`` pairs (filter values of :mod:`jaxtma.filters`); a row whose filter has
``gate_source="truth"`` (the clairvoyant gate) gets its gates from each run's true manoeuvre,
and with it every row reports the fraction of the default-to-clairvoyant gap it closes.

Every filter sees the same trajectories (trajectory ``i`` has key ``fold_in(seed_key, i)``;
family scenarios use the engine's ``fold_in(key_i, SCENARIO_SALT)``), so the comparisons are
paired. Per-sample histories (for RMSE, NEES and NIS) come from each filter's batched
``histories``; each filter is compiled once, ahead of time, and the timed call is the compiled
one, so throughput (trajectory-steps per second of simulate + filter + metrics) excludes
compilation.

Reported per case and filter: total convergence (absolute sample for the fixed scenarios,
delay after ``k0`` for the family; median, p10, p90 with censored runs as +inf - a percentile
that falls on a censored run is "n.c."), fraction converged, position/velocity RMSE at chosen
samples and their ratio to ``sqrt`` of the bound (same Q as the filters, not inflated),
ANEES averaged over samples from :data:`SETTLE_SAMPLE` on and the fraction of samples from
sample 3 outside its per-sample 95 % band, and throughput. The matched check takes samples
after convergence as those from ``max(SETTLE_SAMPLE, p90 of the filter's convergence sample on
scenario 1)`` (the matched truth's own acceptance-based convergence is broken by late, isolated
violations of the random-walk truth).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma import consistency, crlb, montecarlo, scenario, stats, summary
from jaxtma.filters import drivers

__all__ = ["CASES", "SETTLE_SAMPLE", "DEFAULT_AT", "run", "format_case"]

SETTLE_SAMPLE = 50
DEFAULT_AT = (50, 100, 300, 350, 600)
CASES = ("scenario1", "scenario2", "family", "matched")
RATIO_TARGET = 1.2
OUTSIDE_TARGET = 0.10


def _log(progress, msg):
    if progress:
        import sys

        print(msg, file=sys.stderr, flush=True)


def _case_scenarios(case, keys, family, sigma_w, dtype):
    n = keys.shape[0]

    def tile(s):
        return jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (n,) + jnp.shape(v)), s)

    if case == "scenario1":
        return tile(scenario.scenario1(dtype=dtype)), "scenario 1"
    if case == "scenario2":
        return tile(scenario.scenario2(dtype=dtype)), "scenario 2"
    if case == "matched":
        return tile(scenario.scenario1(dtype=dtype, sigma_accel_mps2=sigma_w)), (
            f"matched truth (scenario 1, sigma_accel = {sigma_w:g} m/s^2)"
        )
    scens = jax.jit(jax.vmap(family))(montecarlo.scenario_keys(keys))
    # The same leaf dtypes as the presets, so one compiled filter serves every case.
    ref = scenario.scenario1(dtype=dtype)
    scens = jax.tree_util.tree_map(lambda v, r: jnp.asarray(v, jnp.asarray(r).dtype), scens, ref)
    return scens, "family"


def _batch_fn(filt, num_samples):
    def fn(keys, scens, params):
        truth, meas = montecarlo.simulate_batch(keys, scens, num_samples)
        if filt.gate_source == "truth":
            gates = jax.vmap(lambda s: drivers.truth_gates(filt, s, num_samples, meas.z.dtype))(
                scens
            )
            est, info = filt.histories(params, meas, gates)
        else:
            est, info = filt.histories(params, meas)

        def metrics_one(truth, est, info, scen):
            summ = summary.summarise(truth, est, info, scen)
            e = est.x - truth.state
            return dict(
                converged=summ.converged[3],
                sample=summ.convergence_sample[3],
                k0=summ.k0,
                nonfinite=summ.nonfinite,
                nees=consistency.nees_history(truth.state, est, info.initialised),
                nis=consistency.nis_history(info),
                initialised=info.initialised,
                fused=info.fused,
                sq_pos=jnp.where(info.initialised, jnp.sum(e[:, 3:] ** 2, -1), 0.0),
                sq_vel=jnp.where(info.initialised, jnp.sum(e[:, :3] ** 2, -1), 0.0),
                gate=info.gate,
            )

        return jax.vmap(metrics_one)(truth, est, info, scens)

    return jax.jit(fn)


def _truth_fn(num_samples):
    def fn(keys, scens):
        truth, meas = montecarlo.simulate_batch(keys, scens, num_samples)
        return truth.state, meas.time

    return jax.jit(fn)


def _pct(values, converged, q):
    v = stats.censored_percentile(values, converged, q)
    return None if v is None else float(v)


def _metrics(out, bound, at, elapsed, num_runs, num_samples, use_delay):
    conv = np.asarray(out["converged"])
    sample = np.asarray(out["sample"]).astype(float)
    k0 = np.asarray(out["k0"]).astype(float)
    values = sample - k0 if use_delay else sample
    init = np.asarray(out["initialised"])
    count = np.maximum(init.sum(axis=0), 1)
    pos = np.sqrt(np.asarray(out["sq_pos"]).sum(axis=0) / count)
    vel = np.sqrt(np.asarray(out["sq_vel"]).sum(axis=0) / count)
    bpos, bvel = np.asarray(bound.position), np.asarray(bound.velocity)
    cons = consistency.summarise(out["nees"], init, out["nis"], out["fused"], first_sample=3)
    settle = np.arange(1, num_samples + 1) >= min(SETTLE_SAMPLE, num_samples)
    return dict(
        convergence_measure="delay" if use_delay else "sample",
        convergence_median=_pct(values, conv, 50),
        convergence_mean=float(np.mean(values)),
        convergence_p10=_pct(values, conv, 10),
        convergence_p90=_pct(values, conv, 90),
        fraction_converged=float(conv.mean()),
        rmse_at={
            str(k): dict(
                position_m=float(pos[k - 1]),
                velocity_mps=float(vel[k - 1]),
                position_ratio=float(pos[k - 1] / bpos[k - 1]),
                velocity_ratio=float(vel[k - 1] / bvel[k - 1]),
            )
            for k in at
        },
        anees_mean=float(np.mean(cons.anees[settle])),
        anees_band_mean=[float(b) for b in consistency.chi2_band(num_runs * int(settle.sum()), 6)]
        if settle.any()
        else None,
        anees_fraction_outside=cons.nees_outside,
        anis_mean=float(np.mean(cons.anis[settle])),
        anis_fraction_outside=cons.nis_outside,
        nonfinite=int(np.sum(out["nonfinite"])),
        seconds=elapsed,
        throughput_steps_per_s=num_runs * num_samples / elapsed,
        _pos=pos,
        _vel=vel,
        _cons=cons,
        _values=values,
        _conv=conv,
        _gate=np.asarray(out["gate"]).mean(axis=0),
    )


def _matched_check(res, bound, num_samples, settled_from):
    """Post-convergence RMSE/sqrt(bound) and ANEES of one filter on the matched truth.

    ``settled_from``: first sample counted as "after convergence". The acceptance-based
    convergence sample is no use here: the random-walk truth makes late, isolated violations
    of the 3 deg / 1 m/s bounds, so it is taken from the deterministic scenario 1 instead.
    """
    start = min(settled_from, num_samples)
    sl = slice(start - 1, None)
    pr = res["_pos"][sl] / np.asarray(bound.position)[sl]
    vr = res["_vel"][sl] / np.asarray(bound.velocity)[sl]
    cons = res["_cons"]
    outside = consistency.fraction_outside(cons.anees, cons.nees_band, cons.nees_count, start)
    return dict(
        from_sample=start,
        position_ratio_mean=float(pr.mean()),
        position_ratio_max=float(pr.max()),
        velocity_ratio_mean=float(vr.mean()),
        velocity_ratio_max=float(vr.max()),
        position_fraction_above_target=float(np.mean(pr > RATIO_TARGET)),
        velocity_fraction_above_target=float(np.mean(vr > RATIO_TARGET)),
        anees_mean=float(cons.anees[sl].mean()),
        anees_band=[float(v) for v in cons.nees_band[start - 1]],
        anees_fraction_outside=outside,
        ratio_target=RATIO_TARGET,
        outside_target=OUTSIDE_TARGET,
        passed=bool(
            pr.mean() <= RATIO_TARGET and vr.mean() <= RATIO_TARGET and outside <= OUTSIDE_TARGET
        ),
    )


def _scenario2_verdict(results, onset):
    """Which filter converges first after the manoeuvre, and by how much (paired)."""
    rows = {}
    for name, r in results.items():
        d = r["_values"] - (onset if r["convergence_measure"] == "sample" else 0)
        rows[name] = (d, r["_conv"], _pct(d, r["_conv"], 50))
    ranked = sorted(rows, key=lambda n: (rows[n][2] is None, rows[n][2] or 0.0))
    best = ranked[0]
    d0, c0, m0 = rows[best]
    out = dict(first=best, median_delay=m0, others={})
    parts = []
    for name in ranked[1:]:
        d, c, m = rows[name]
        both = c0 & c
        diff = d[both] - d0[both]
        paired = float(np.median(diff)) if both.any() else None
        earlier = float(np.mean(diff > 0)) if both.any() else None
        out["others"][name] = dict(
            median_delay=m, paired_median_difference=paired, fraction_best_earlier=earlier
        )
        ms = "n.c." if m is None else f"{m:.0f}"
        ps = "n/a" if paired is None else f"{paired:+.0f}"
        es = "n/a" if earlier is None else f"{100 * earlier:.0f} %"
        parts.append(f"{name} {ms} (paired median {ps}, {best} earlier in {es} of runs)")
    m0s = "n.c." if m0 is None else f"{m0:.0f}"
    ties = [n for n in ranked[1:] if rows[n][2] == m0]
    if ties:
        out["tied_with"] = ties
        lead = (
            f"Scenario 2: {best} ties with {', '.join(ties)} on the median convergence "
            "after the manoeuvre"
        )
    else:
        lead = f"Scenario 2: {best} converges first after the manoeuvre"
    out["text"] = (
        f"{lead}, median total "
        f"convergence delay {m0s} samples after the onset (sample {onset}); others: "
        + "; ".join(parts)
        + "."
    )
    return out


def _fmt(v, spec=".0f"):
    return "n.c." if v is None else format(v, spec)


def _table(label, results, at):
    lines = [label]
    head = f"  {'filter':<12} {'conv med [p10,p90]':>20} {'conv%':>6}"
    for k in at:
        head += f" {'pos@' + str(k):>13} {'vel@' + str(k):>13}"
    head += f" {'ANEES':>7} {'out%':>5} {'steps/s':>9}"
    gaps = "gap_closed" in next(iter(results.values()))
    if gaps:
        head += f" {'gap':>5}"
    lines.append(head)
    for name, r in results.items():
        conv = (
            f"{_fmt(r['convergence_median'])} [{_fmt(r['convergence_p10'])},"
            f"{_fmt(r['convergence_p90'])}]"
        )
        row = f"  {name:<12} {conv:>20} {100 * r['fraction_converged']:>5.0f}%"
        for k in at:
            a = r["rmse_at"][str(k)]
            row += (
                f" {a['position_m']:>6.1f}({a['position_ratio']:>4.2f})"
                f" {a['velocity_mps']:>6.2f}({a['velocity_ratio']:>4.2f})"
            )
        row += (
            f" {r['anees_mean']:>7.2f} {100 * r['anees_fraction_outside']:>4.0f}%"
            f" {r['throughput_steps_per_s']:>9.0f}"
        )
        if gaps:
            g = r["gap_closed"]
            row += f" {100 * g:>4.0f}%" if g is not None else "     -"
        lines.append(row)
    return "\n".join(lines)


def run(
    rows: dict,
    *,
    cases=CASES,
    family=None,
    family_name: str = "family",
    runs: int = 200,
    num_samples: int = 600,
    seed: int = 0,
    at=DEFAULT_AT,
    out_dir=None,
    reference: str = "ukf-full",
    bound_row: str = "clairvoyant",
    progress: bool = True,
) -> tuple[str, dict]:
    """Run the comparison.

    Args:
        rows: ``{label: (filter, params)}`` (float64 params); every row sees the same runs.
        cases: subset of :data:`CASES`.
        family: the scenario family of the ``"family"`` case (needed if it is in ``cases``).
        family_name: its name, for the labels.
        runs, num_samples, seed: Monte Carlo size and seed.
        at: samples at which RMSE is tabled.
        out_dir: folder for figures (None: no figures).
        reference, bound_row: labels of the paper-default row and of the clairvoyant row; when
            both are present every row gets ``gap_closed``, the fraction of the gap in mean
            convergence (sample or delay, censored runs at their bound) that it closes
            (:func:`jaxtma.stats.gap_closed`: ``None``, printed ``-``, where the bound is less
            than 5 % better than the default, as on scenario 1).

    Returns:
        ``(text, report)``: the printed tables and verdicts, and the JSON-ready report.
    """
    dtype = jnp.float64
    N, T = runs, num_samples
    at = [k for k in sorted(set(int(a) for a in at)) if 3 <= k <= T]
    names = list(rows)
    first = rows[names[0]][1]
    sigma_w = float(first.sigma_w)
    base_scen = scenario.scenario1(dtype=dtype)
    keys = montecarlo.trajectory_keys(jax.random.PRNGKey(seed), 0, N)
    out_dir = Path(out_dir) if out_dir else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)

    truth_fn = _truth_fn(T)
    bound_fn = jax.jit(crlb.posterior_crlb)
    compiled = {}
    report: dict = dict(
        settings=dict(
            runs=N,
            samples=T,
            family=family_name,
            seed=seed,
            rmse_at=at,
            settle_sample=SETTLE_SAMPLE,
            filters={n: rows[n][0].kind for n in names},
            dtype="float64",
            devices=[str(d) for d in jax.devices()],
        ),
        cases={},
    )
    tables = []
    all_results = {}
    t_start = time.perf_counter()
    for case in cases:
        scens, label = _case_scenarios(case, keys, family, sigma_w, dtype)
        if case == "family":
            label = f"family {family_name}"
        states, times = truth_fn(keys, scens)
        bound = bound_fn(
            states, times[0], sigma_w, base_scen.sigma_range, base_scen.sigma_bearing,
            base_scen.sigma_elevation,
        )  # fmt: skip
        bound = jax.tree_util.tree_map(np.asarray, bound)
        results = {}
        for name in names:
            filt, params = rows[name]
            if name not in compiled:
                _log(progress, f"compiling {name} ...")
                t0 = time.perf_counter()
                compiled[name] = _batch_fn(filt, T).lower(keys, scens, params).compile()
                _log(progress, f"  {time.perf_counter() - t0:.1f} s")
            t0 = time.perf_counter()
            out = jax.block_until_ready(compiled[name](keys, scens, params))
            elapsed = time.perf_counter() - t0
            out = jax.tree_util.tree_map(np.asarray, out)
            results[name] = _metrics(out, bound, at, elapsed, N, T, use_delay=(case == "family"))
            _log(
                progress,
                f"{case:>9} {name:<12} {elapsed:6.2f} s  median convergence "
                f"{_fmt(results[name]['convergence_median'])}",
            )
        if reference in results and bound_row in results:
            d0 = results[reference]["convergence_mean"]
            b0 = results[bound_row]["convergence_mean"]
            for r in results.values():
                r["gap_closed"] = stats.gap_closed(d0, b0, r["convergence_mean"])
        all_results[case] = (results, bound, label)
        tables.append(
            _table(
                f"{label} ({N} runs x {T} samples; RMSE m, m/s "
                f"(ratio to sqrt(PCRLB)); convergence "
                f"{'delay after k0' if case == 'family' else 'sample'})",
                results,
                at,
            )
        )
        report["cases"][case] = dict(
            label=label,
            bound=dict(
                position_m=bound.position, velocity_mps=bound.velocity, defined=bound.defined
            ),
            filters={
                n: {k: v for k, v in r.items() if not k.startswith("_")} for n, r in results.items()
            },
        )
        if out_dir is not None:
            from jaxtma import plots

            plots.rmse_bound_figure(
                {n: (r["_pos"], r["_vel"]) for n, r in results.items()},
                bound,
                f"{label}: RMSE vs sqrt(PCRLB)",
                out_dir / f"rmse_bound_{case}.png",
            )
            if case == "matched":
                for n, r in results.items():
                    plots.consistency_figure(
                        r["_cons"], f"{label}: {n}", out_dir / f"consistency_{case}_{n}.png"
                    )
            if case == "scenario2":
                plots.gate_figure(
                    {n: r["_gate"] for n, r in results.items()},
                    "scenario 2: mean gate (UKF/EKF) and high-noise mode probability (IMM)",
                    out_dir / "gate_scenario2.png",
                )

    text = ["\n\n".join(tables)]
    if "matched" in all_results:
        results, bound, label = all_results["matched"]
        checks = {}
        for n, r in results.items():
            settled = SETTLE_SAMPLE
            if "scenario1" in all_results and n in all_results["scenario1"][0]:
                p90 = all_results["scenario1"][0][n]["convergence_p90"]
                settled = max(SETTLE_SAMPLE, T if p90 is None else int(math.ceil(p90)))
            checks[n] = _matched_check(r, bound, T, settled)
        report["matched_check"] = checks
        text.append(
            f"\nMatched-truth check ({label}; targets: RMSE <= {RATIO_TARGET} x sqrt(PCRLB) "
            f"after convergence, ANEES outside its 95 % band in <= {100 * OUTSIDE_TARGET:.0f} % "
            "of samples):"
        )
        for n, c in checks.items():
            text.append(
                f"  {n:<12} from sample {c['from_sample']}: position RMSE/sqrt(bound) mean "
                f"{c['position_ratio_mean']:.3f} (max {c['position_ratio_max']:.3f}), velocity "
                f"{c['velocity_ratio_mean']:.3f} (max {c['velocity_ratio_max']:.3f}); ANEES "
                f"{c['anees_mean']:.2f}, band [{c['anees_band'][0]:.2f}, "
                f"{c['anees_band'][1]:.2f}], outside {100 * c['anees_fraction_outside']:.1f} %"
                f" -> {'PASS' if c['passed'] else 'FAIL'}"
            )
    if "scenario2" in all_results and len(names) > 1:
        onset = int(scenario.scenario2().maneuver_onset)
        verdict = _scenario2_verdict(all_results["scenario2"][0], onset)
        report["scenario2_verdict"] = verdict
        text.append("\n" + verdict["text"])
    report["seconds_total"] = time.perf_counter() - t_start
    return "\n".join(text), report


format_case = _table

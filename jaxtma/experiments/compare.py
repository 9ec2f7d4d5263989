"""The comparison experiment behind ``jaxtma compare``: filters against each other and the PCRLB.

Cases: scenario 1, scenario 2, a scenario family and the matched truth (scenario 1's geometry
with the target's random acceleration ``sigma_accel`` equal to the filters' ``sigma_w``: the
filters' own model, where consistency and the bound are targets). The rows are labelled
``(filter, params)`` pairs (filter values of :mod:`jaxtma.filters`); a row whose filter has
``gate_source="truth"`` (the clairvoyant gate) gets its gates from each run's true manoeuvre,
and with it every row reports the fraction of the default-to-clairvoyant gap it closes.

The rows by name (:data:`ROW_NAMES`, built by :func:`make_rows`): ``ukf-full`` (sliding-window
detector on the full innovation, the paper's default and the reference of the gap),
``ukf-bearing`` (bearing-only detector, its own 99 % threshold), ``ekf`` (same detector as
``ukf-full``), ``imm`` (two constant-velocity models at their defaults; its ``gate`` is the
high-noise mode probability), ``clairvoyant`` (the UKF with Q inflated exactly over each run's
true turn: the bound for detectors that drive Q inflation), ``turn-bound`` (the UKF told the
true turn rate and the manoeuvre, :class:`jaxtma.filters.known_turn.KnownTurnUKF`: the bound
for filters with a turn model), ``tuned`` (any given setting), and on request the turn models
at their defaults, ``ct-ukf`` (:class:`jaxtma.filters.CTUKF`) and ``mixed-imm``
(:class:`jaxtma.filters.MixedIMM`, CV and CT modes).

:func:`run` returns a :class:`Comparison` of values (a :class:`Case` per case, a
:class:`ComparisonRow` per filter and case, the :class:`MatchedCheck` and the scenario-2
:class:`Verdict`); ``jaxtma compare`` formats it as text and JSON and
:func:`jaxtma.plots.comparison_figures` draws it.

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
ANEES averaged over samples from :data:`SETTLE_SAMPLE` on and "% outside", the fraction of the
samples from :data:`SETTLE_SAMPLE` on whose ANEES lies outside its per-sample 95 % chi-square
band (:data:`jaxtma.consistency.BAND_START`: one definition, the same number in the tables,
the JSON, the figures and the matched check), and throughput. The matched check takes the
RMSE ratios after convergence, from ``max(SETTLE_SAMPLE, p90 of the filter's convergence
sample on scenario 1)`` (the matched truth's own acceptance-based convergence is broken by
late, isolated violations of the random-walk truth); its ANEES and "% outside" are the row's.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma import consistency, crlb, montecarlo, scenario, stats, summary
from jaxtma.filters import CTUKF, EKF, IMM, UKF, MixedIMM, drivers
from jaxtma.filters.known_turn import KnownTurnUKF

__all__ = [
    "CASES",
    "SETTLE_SAMPLE",
    "DEFAULT_AT",
    "HEADLINE_SAMPLE",
    "ROW_NAMES",
    "DEFAULT_ROWS",
    "REFERENCE_ROW",
    "BOUND_ROW",
    "CLAIRVOYANT",
    "CLAIRVOYANT_MARGIN",
    "TURN_BOUND",
    "TURN_BOUND_MARGIN",
    "RATIO_TARGET",
    "OUTSIDE_TARGET",
    "make_rows",
    "RmseAt",
    "ComparisonRow",
    "Case",
    "MatchedCheck",
    "PairedDelay",
    "Verdict",
    "Comparison",
    "run",
]

#: First sample of the ANEES/ANIS averages and of "% outside" (one constant, in
#: :mod:`jaxtma.consistency`).
SETTLE_SAMPLE = consistency.BAND_START
DEFAULT_AT = (50, 100, 300, 350, 600)
#: The RMSE sample of the narrow table (just after scenario 2's turn); where it is not tabled,
#: the last tabled sample.
HEADLINE_SAMPLE = 350
CASES = ("scenario1", "scenario2", "family", "matched")
RATIO_TARGET = 1.2
OUTSIDE_TARGET = 0.10

#: Every row name :func:`make_rows` knows, and those run by default (``tuned`` needs settings).
ROW_NAMES = ("ukf-full", "ukf-bearing", "ekf", "imm", "ct-ukf", "mixed-imm", "clairvoyant",
             "turn-bound", "tuned")  # fmt: skip
DEFAULT_ROWS = ("ukf-full", "ukf-bearing", "ekf", "imm", "clairvoyant", "turn-bound")
#: The rows between which every row's ``gap_closed`` is measured (default and bound).
REFERENCE_ROW, BOUND_ROW = "ukf-full", "clairvoyant"
#: The clairvoyant gate's settings: the best of its schedule family on the tuning study's
#: held-out mixed runs (``jaxtma tune --study full``: f = 1000, margin 2, sigma_w 0.015).
CLAIRVOYANT: dict = dict(fudge=1000.0, sigma_w=0.015)
CLAIRVOYANT_MARGIN = 2
#: The turn bound's settings: the best of :func:`jaxtma.experiments.tuning_study.turn_bound`'s
#: grid on the tuning study's 1000 held-out mixed runs (seed 0: sigma_w 0.01, mean delay 9.34;
#: f = 1 and 10, margins 0 and 2 tie, as the told turn rate leaves nothing to inflate for).
TURN_BOUND: dict = dict(fudge=1.0, sigma_w=0.01)
TURN_BOUND_MARGIN = 0


def make_rows(names, tuned=None, dtype=jnp.float64) -> dict:
    """``{name: (filter, params)}`` of the named rows, in the given order.

    Args:
        names: row names of :data:`ROW_NAMES`.
        tuned: ``(filter, params)`` of the ``tuned`` row (needed if it is named).
        dtype: dtype of the default and clairvoyant params.

    Raises:
        ValueError: an unknown name, or ``tuned`` named without its settings.
    """
    makers: dict[str, Callable[[], Any]] = {
        "ukf-full": UKF,
        "ukf-bearing": lambda: UKF(detector="bearing"),
        "ekf": EKF,
        "imm": IMM,
        "ct-ukf": CTUKF,
        "mixed-imm": MixedIMM,
    }
    rows: dict[str, Any] = {}
    for name in names:
        if name == "clairvoyant":
            filt = UKF(gate_source="truth", truth_margin=CLAIRVOYANT_MARGIN)
            rows[name] = (filt, filt.make_params(dtype=dtype, **CLAIRVOYANT))
        elif name == "turn-bound":
            kt = KnownTurnUKF(gate_source="truth", truth_margin=TURN_BOUND_MARGIN)
            rows[name] = (kt, kt.make_params(dtype=dtype, **TURN_BOUND))
        elif name == "tuned":
            if tuned is None:
                raise ValueError("row tuned needs its settings: give (filter, params)")
            rows[name] = tuned
        elif name in makers:
            filt = makers[name]()
            rows[name] = (filt, filt.default_params(dtype))
        else:
            raise ValueError(f"unknown row {name!r}; allowed {', '.join(ROW_NAMES)}")
    return rows


class RmseAt(NamedTuple):
    """RMSE of one row at one sample and its ratio to ``sqrt`` of the bound there."""

    sample: int
    position_m: float
    velocity_mps: float
    position_ratio: float
    velocity_ratio: float


class ComparisonRow(NamedTuple):
    """One filter on one case.

    Attributes:
        name, kind: the row's label and its filter's kind.
        metrics: :class:`jaxtma.stats.MemberMetrics` of its runs (convergence, counts).
        measure: ``"sample"`` (fixed scenarios: absolute convergence sample) or ``"delay"``
            (the family: delay after ``k0``); the ``convergence_*`` properties read it.
        rmse_at: :class:`RmseAt` per tabled sample.
        anees_mean, anis_mean: averaged over samples from ``consistency.first_sample``
            (:data:`SETTLE_SAMPLE`, or the last sample of a shorter run) on.
        anees_band_mean: 95 % band of ``anees_mean`` (``None`` if no sample is counted).
        anees_fraction_outside, anis_fraction_outside: "% outside": of the samples from
            ``consistency.first_sample`` on, the fraction outside their per-sample 95 % band
            (``consistency.nees_outside``, ``consistency.nis_outside``).
        seconds, throughput_steps_per_s: the compiled call's wall time and its
            trajectory-steps per second.
        gap_closed: fraction of the default-to-bound gap in mean convergence it closes
            (:func:`jaxtma.stats.gap_closed`; ``None`` where undefined or not measured).
        position_rmse, velocity_rmse, mean_gate: ``(T,)`` per-sample RMSE (m, m/s) and mean gate
            (the IMM's: high-noise mode probability).
        consistency: :class:`jaxtma.consistency.Consistency` per sample.
        values, converged: ``(N,)`` per-run total convergence (``measure``) and its flag.
    """

    name: str
    kind: str
    metrics: stats.MemberMetrics
    measure: str
    rmse_at: tuple
    anees_mean: float
    anees_band_mean: tuple | None
    anees_fraction_outside: float
    anis_mean: float
    anis_fraction_outside: float
    seconds: float
    throughput_steps_per_s: float
    gap_closed: float | None
    position_rmse: np.ndarray
    velocity_rmse: np.ndarray
    mean_gate: np.ndarray
    consistency: consistency.Consistency
    values: np.ndarray
    converged: np.ndarray

    @property
    def convergence(self) -> dict:
        """``{median, mean, p10, p90}`` of the total convergence in ``measure``."""
        t = self.metrics.total
        if self.measure == "delay":
            return dict(median=t.delay_median, mean=t.delay_mean, p10=t.delay_p10, p90=t.delay_p90)
        return dict(median=t.sample_median, mean=t.sample_mean, p10=t.sample_p10, p90=t.sample_p90)


class Case(NamedTuple):
    """One case of the comparison.

    Attributes:
        case: its name in :data:`CASES`; label: as printed.
        bound: :class:`jaxtma.crlb.Bound` (numpy arrays).
        rows: ``{name: ComparisonRow}`` in the order run.
        gaps: whether every row's ``gap_closed`` was measured (both the reference and the
            bound rows ran).
    """

    case: str
    label: str
    bound: crlb.Bound
    rows: dict
    gaps: bool


class MatchedCheck(NamedTuple):
    """Post-convergence RMSE/sqrt(bound) and ANEES of one row on the matched truth.

    The RMSE ratios are counted from ``from_sample`` (after convergence) and judged against
    :data:`RATIO_TARGET`; the ANEES, its per-sample band at ``anees_from_sample`` and "% outside"
    are the row's (from ``anees_from_sample``, :data:`SETTLE_SAMPLE`), judged against
    :data:`OUTSIDE_TARGET`; ``passed`` says whether the row meets both.
    """

    from_sample: int
    anees_from_sample: int
    position_ratio_mean: float
    position_ratio_max: float
    velocity_ratio_mean: float
    velocity_ratio_max: float
    position_fraction_above_target: float
    velocity_fraction_above_target: float
    anees_mean: float
    anees_band: tuple
    anees_fraction_outside: float
    ratio_target: float
    outside_target: float
    passed: bool


class PairedDelay(NamedTuple):
    """A row against the verdict's first, paired over the same runs.

    Attributes:
        median_delay: the row's median delay after the onset (``None``: censored).
        paired_median_difference: median of row - first over the runs where both converged.
        fraction_best_earlier: share of those runs where the first converged earlier.

    The paired figures are ``None`` where no run converged in both.
    """

    median_delay: float | None
    paired_median_difference: float | None
    fraction_best_earlier: float | None


class Verdict(NamedTuple):
    """Which row converges first after scenario 2's manoeuvre, and by how much (paired).

    Attributes:
        first: the row with the lowest median total-convergence delay after the onset.
        median_delay: its median (``None``: censored).
        others: ``{name: PairedDelay}`` of the other rows, best first.
        tied_with: rows with the same median as ``first``.
        onset: the manoeuvre onset (sample).
    """

    first: str
    median_delay: float | None
    others: dict
    tied_with: tuple
    onset: int


class Comparison(NamedTuple):
    """Result of :func:`run`.

    Attributes:
        runs, samples, family, seed, at, settle_sample: the settings (``at``: tabled samples).
        filters: ``{row name: filter kind}``.
        dtype, devices: the dtype's name and the devices that ran.
        cases: ``{case: Case}`` in the order run.
        matched_check: ``{row name: MatchedCheck}`` (``None`` without the matched case).
        scenario2_verdict: :class:`Verdict` (``None`` without scenario 2 or with one row).
        seconds_total: wall time of :func:`run`.
    """

    runs: int
    samples: int
    family: str
    seed: int
    at: tuple
    settle_sample: int
    filters: dict
    dtype: str
    devices: tuple
    cases: dict
    matched_check: dict | None
    scenario2_verdict: Verdict | None
    seconds_total: float


def _log(progress, msg):
    if progress:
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
        truth, meas = montecarlo.simulate_vmapped(keys, scens, num_samples)
        if filt.uses_truth:
            gates = jax.vmap(lambda s: drivers.truth_gates(filt, s, num_samples, meas.z.dtype))(
                scens
            )
            est, info = filt.histories(params, meas, gates)
        else:
            est, info = filt.histories(params, meas)

        def metrics_one(truth, est, info, scen):
            e = est.x - truth.state
            return dict(
                summary=summary.summarise(truth, est, info, scen),
                maneuvering=scenario.has_maneuver(scen),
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
        truth, meas = montecarlo.simulate_vmapped(keys, scens, num_samples)
        return truth.state, meas.time

    return jax.jit(fn)


def _row(name, kind, out, bound, at, elapsed, num_runs, num_samples, use_delay):
    m = stats.summary_metrics(out["summary"], out["maneuvering"])
    s = out["summary"]
    sample = np.asarray(s.convergence_sample[:, 3]).astype(float)
    values = sample - np.asarray(s.k0).astype(float) if use_delay else sample
    init = np.asarray(out["initialised"])
    count = np.maximum(init.sum(axis=0), 1)
    pos = np.sqrt(np.asarray(out["sq_pos"]).sum(axis=0) / count)
    vel = np.sqrt(np.asarray(out["sq_vel"]).sum(axis=0) / count)
    bpos, bvel = np.asarray(bound.position), np.asarray(bound.velocity)
    start = min(SETTLE_SAMPLE, num_samples)
    cons = consistency.summarise(out["nees"], init, out["nis"], out["fused"], first_sample=start)
    settle = np.arange(1, num_samples + 1) >= start
    band = consistency.chi2_band(num_runs * int(settle.sum()), 6) if settle.any() else None
    return ComparisonRow(
        name=name,
        kind=kind,
        metrics=m,
        measure="delay" if use_delay else "sample",
        rmse_at=tuple(
            RmseAt(
                sample=k,
                position_m=float(pos[k - 1]),
                velocity_mps=float(vel[k - 1]),
                position_ratio=float(pos[k - 1] / bpos[k - 1]),
                velocity_ratio=float(vel[k - 1] / bvel[k - 1]),
            )
            for k in at
        ),
        anees_mean=float(np.mean(cons.anees[settle])),
        anees_band_mean=None if band is None else tuple(float(b) for b in band),
        anees_fraction_outside=cons.nees_outside,
        anis_mean=float(np.mean(cons.anis[settle])),
        anis_fraction_outside=cons.nis_outside,
        seconds=elapsed,
        throughput_steps_per_s=num_runs * num_samples / elapsed,
        gap_closed=None,
        position_rmse=pos,
        velocity_rmse=vel,
        mean_gate=np.asarray(out["gate"]).mean(axis=0),
        consistency=cons,
        values=values,
        converged=np.asarray(s.converged[:, 3]),
    )


def _matched_check(row: ComparisonRow, bound, num_samples, settled_from) -> MatchedCheck:
    """Post-convergence RMSE/sqrt(bound) and ANEES of one row on the matched truth.

    ``settled_from``: first sample of the RMSE ratios, "after convergence". The acceptance-based
    convergence sample is no use here: the random-walk truth makes late, isolated violations
    of the 3 deg / 1 m/s bounds, so it is taken from the deterministic scenario 1 instead. The
    ANEES figures are the row's own, from ``row.consistency.first_sample``.
    """
    start = min(settled_from, num_samples)
    sl = slice(start - 1, None)
    pr = row.position_rmse[sl] / np.asarray(bound.position)[sl]
    vr = row.velocity_rmse[sl] / np.asarray(bound.velocity)[sl]
    cons = row.consistency
    outside = row.anees_fraction_outside
    return MatchedCheck(
        from_sample=start,
        anees_from_sample=cons.first_sample,
        position_ratio_mean=float(pr.mean()),
        position_ratio_max=float(pr.max()),
        velocity_ratio_mean=float(vr.mean()),
        velocity_ratio_max=float(vr.max()),
        position_fraction_above_target=float(np.mean(pr > RATIO_TARGET)),
        velocity_fraction_above_target=float(np.mean(vr > RATIO_TARGET)),
        anees_mean=row.anees_mean,
        anees_band=tuple(float(v) for v in cons.nees_band[cons.first_sample - 1]),
        anees_fraction_outside=outside,
        ratio_target=RATIO_TARGET,
        outside_target=OUTSIDE_TARGET,
        passed=bool(
            pr.mean() <= RATIO_TARGET and vr.mean() <= RATIO_TARGET and outside <= OUTSIDE_TARGET
        ),
    )


def _verdict(delays: dict, onset: int) -> Verdict:
    """Which row converges first after the manoeuvre, and by how much (paired).

    Args:
        delays: ``{name: (delay (N,), converged (N,))}``, total-convergence delays after the
            onset of the same runs.
        onset: the manoeuvre onset (sample), for the record.
    """
    rows = {name: (d, c, stats.censored_percentile(d, c, 50)) for name, (d, c) in delays.items()}
    ranked = sorted(rows, key=lambda n: (rows[n][2] is None, rows[n][2] or 0.0))
    best = ranked[0]
    d0, c0, m0 = rows[best]
    others = {}
    for name in ranked[1:]:
        d, c, m = rows[name]
        both = c0 & c
        diff = d[both] - d0[both]
        others[name] = PairedDelay(
            median_delay=m,
            paired_median_difference=float(np.median(diff)) if both.any() else None,
            fraction_best_earlier=float(np.mean(diff > 0)) if both.any() else None,
        )
    ties = tuple(n for n in ranked[1:] if rows[n][2] == m0)
    return Verdict(first=best, median_delay=m0, others=others, tied_with=ties, onset=onset)


def _fmt(v):
    return "n.c." if v is None else f"{v:.0f}"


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
    reference: str = REFERENCE_ROW,
    bound_row: str = BOUND_ROW,
    progress: bool = True,
) -> Comparison:
    """Run the comparison.

    Args:
        rows: ``{label: (filter, params)}`` (float64 params; :func:`make_rows`); every row sees
            the same runs.
        cases: subset of :data:`CASES`.
        family: the scenario family of the ``"family"`` case (needed if it is in ``cases``).
        family_name: its name, for the labels.
        runs: Monte Carlo runs per case (the same trajectories for every row).
        num_samples: run length ``T``.
        seed: the trajectory keys derive from ``PRNGKey(seed)``.
        at: samples at which RMSE is tabled (those outside ``[3, num_samples]`` are dropped).
        reference: label of the paper-default row. When it and ``bound_row`` are both
            present every row gets ``gap_closed``, the fraction of the gap in mean
            convergence (sample or delay, censored runs at their bound) that it closes
            (:func:`jaxtma.stats.gap_closed`: ``None``, printed ``-``, where the bound is less
            than 5 % better than the default, as on scenario 1).
        bound_row: label of the clairvoyant row (the other end of ``gap_closed``'s gap).
        progress: compile and timing lines on stderr.

    Returns:
        :class:`Comparison`.
    """
    dtype = jnp.float64
    N, T = runs, num_samples
    at = tuple(k for k in sorted(set(int(a) for a in at)) if 3 <= k <= T)
    names = list(rows)
    first = rows[names[0]][1]
    sigma_w = float(first.sigma_w)
    base_scen = scenario.scenario1(dtype=dtype)
    keys = montecarlo.trajectory_keys(jax.random.PRNGKey(seed), 0, N)

    truth_fn = _truth_fn(T)
    bound_fn = jax.jit(crlb.posterior_crlb)
    compiled = {}
    done: dict = {}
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
            results[name] = _row(
                name, filt.kind, out, bound, at, elapsed, N, T, use_delay=(case == "family")
            )
            _log(
                progress,
                f"{case:>9} {name:<12} {elapsed:6.2f} s  median convergence "
                f"{_fmt(results[name].convergence['median'])}",
            )
        gaps = reference in results and bound_row in results
        if gaps:
            d0 = results[reference].convergence["mean"]
            b0 = results[bound_row].convergence["mean"]
            results = {
                n: r._replace(gap_closed=stats.gap_closed(d0, b0, r.convergence["mean"]))
                for n, r in results.items()
            }
        done[case] = Case(case=case, label=label, bound=bound, rows=results, gaps=gaps)

    checks = None
    if "matched" in done:
        matched = done["matched"]
        checks = {}
        for n, r in matched.rows.items():
            settled = SETTLE_SAMPLE
            if "scenario1" in done and n in done["scenario1"].rows:
                p90 = done["scenario1"].rows[n].convergence["p90"]
                settled = max(SETTLE_SAMPLE, T if p90 is None else int(math.ceil(p90)))
            checks[n] = _matched_check(r, matched.bound, T, settled)
    verdict = None
    if "scenario2" in done and len(names) > 1:
        onset = int(scenario.scenario2().maneuver_onset)
        verdict = _verdict(
            {
                n: (r.values - (onset if r.measure == "sample" else 0), r.converged)
                for n, r in done["scenario2"].rows.items()
            },
            onset,
        )
    return Comparison(
        runs=N,
        samples=T,
        family=family_name,
        seed=seed,
        at=at,
        settle_sample=SETTLE_SAMPLE,
        filters={n: rows[n][0].kind for n in names},
        dtype="float64",
        devices=tuple(str(d) for d in jax.devices()),
        cases=done,
        matched_check=checks,
        scenario2_verdict=verdict,
        seconds_total=time.perf_counter() - t_start,
    )

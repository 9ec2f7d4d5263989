"""The tuning study: the clairvoyant bound, the search over every filter, held-out tables.

Kept apart from the tuning library (:mod:`jaxtma.tune`). Everything here judges settings with
the **hard** filter (``filter.with_gate("hard")``) and the **hard** convergence metric on
trajectories the tuning never saw.

* **Keys.** The search uses ``PRNGKey(seed)`` (its stages fold in their own salts: global
  bank, refinement batches, selection set); the held-out evaluation uses
  ``fold_in(PRNGKey(seed), HELD_OUT_SALT)``, trajectories nothing else sees. The clairvoyant
  bound is chosen *on* the evaluation runs (it is a bound, not a setting one could use).
* **Evaluation**: means of the total delay count a censored run at its censoring bound
  (``K + 1 - k0``, a lower bound; the fraction converged is reported beside it); percentiles
  are censored percentiles (``None`` when more than ``1 - q`` of the runs are censored);
  standard errors are ``std / sqrt(n)`` for means and bootstrap (200 resamples, fixed seed)
  for percentiles. All settings are evaluated on the *same* held-out keys, so differences
  are paired and quoted with their paired standard errors.
* **Gap closed**: ``(mean(default) - mean(setting)) / (mean(default) - mean(clairvoyant))`` on
  the same runs.
* **Compute**: trajectory-steps of filtering spent to find a setting (gradients at their
  measured cost in forward passes; the clairvoyant's own grid on the evaluation runs).
* **Checkpoints** (``search_study(..., checkpoint=DIR)``, :func:`open_checkpoint`): every
  finished unit of the study is a stage record in ``DIR`` (:mod:`jaxtma.checkpoint`: atomic,
  checksummed, under a manifest of everything that determines the study): per searched kind
  the reference's and each structure's global bank, each structure's refinement and the
  selection, then the clairvoyant bound, the held-out evaluation and each generalisation
  family. A resumed study reads the finished units instead of running them; every unit draws
  from its own fixed ``fold_in`` salt of the study's key, so skipping one changes no other
  unit's keys, and the winner, the tables and the report are those of an uninterrupted run
  (apart from the timing fields, and the measured gradient cost, ``compute``, a unit keeps
  from the run that computed it).
"""

from __future__ import annotations

import json
import math
import time
from typing import Any, NamedTuple

import jax
import numpy as np

from jaxtma import families, montecarlo, stats, tune
from jaxtma import params as params_lib
from jaxtma.checkpoint import Checkpoint
from jaxtma.filters import CTUKF, EKF, IMM, UKF, MixedIMM
from jaxtma.filters.known_turn import KnownTurnUKF

__all__ = [
    "HELD_OUT_SALT",
    "PROFILES",
    "structures",
    "clairvoyant_bound",
    "turn_bound",
    "evaluate",
    "compare",
    "gap_closed",
    "TABLE_WIDTH",
    "format_table",
    "legend_lines",
    "duplicate_labels",
    "default_generalisation_families",
    "format_generalisation",
    "KIND_COST",
    "Stage",
    "study_plan",
    "budget_size",
    "StageProgress",
    "preset_record",
    "SearchStudy",
    "study_manifest",
    "open_checkpoint",
    "search_study",
    "generalisation",
    "preset_dict",
]

#: ``fold_in`` constant deriving the held-out evaluation key from the study's key.
HELD_OUT_SALT = 0x0E7A1
_KIND_SALT = {"ukf": 1, "ekf": 2, "imm": 3, "ct_ukf": 4, "mixed_imm": 5}
#: The filter kinds with a turn model: a study that searches one adds the turn bound.
TURN_KINDS = ("ct_ukf", "mixed_imm")
#: Every kind :func:`structures` enumerates.
KINDS = ("ukf", "imm", "ekf", *TURN_KINDS)


def structures(kind: str, profile: str = "full") -> list:
    """The static structures the search enumerates for one filter kind.

    ``full``: for the UKF and the EKF, the paper's window statistic (full and bearing-only NIS,
    ``min_on`` 0 and 2) and the EWMA statistic (``min_on`` 0 and 2); the EKF (no batch-last
    kernel: ten times slower) the window with ``min_on`` 2 and the EWMA; the IMM one structure.
    ``quick`` keeps the two structures that won the full study for the UKF (window with
    ``min_on`` 2, EWMA) and the EWMA for the EKF (each structure costs its own compilations).
    The turn models (vmapped references, about 5x the UKF kernel's cost): the CT-UKF with the
    EWMA detector (``full`` adds the window with ``min_on`` 2), the mixed IMM with its CV and CT
    modes (``full`` adds the three-mode form with a high-noise CV).

    Args:
        kind: one of :data:`KINDS` (``"ukf"``, ``"ekf"``, ``"imm"``, ``"ct_ukf"``,
            ``"mixed_imm"``).
        profile: ``"full"``; any other profile gets the quick structures.

    Returns:
        The filter values (static structures) to search, in order.

    Raises:
        KeyError: for another ``kind``.
    """
    if kind == "imm":
        return [IMM()]
    if kind == "ct_ukf":
        ewma = [CTUKF(statistic="ewma")]
        return [CTUKF(min_on=2), *ewma] if profile == "full" else ewma
    if kind == "mixed_imm":
        return [MixedIMM(), MixedIMM(modes=3)] if profile == "full" else [MixedIMM()]
    cls = {"ukf": UKF, "ekf": EKF}[kind]
    if profile != "full":
        quick = [cls(min_on=2), cls(statistic="ewma")]
        return quick if kind == "ukf" else quick[1:]
    if kind == "ekf":  # the slow vmapped reference: the UKF's best two structures only
        return [cls(min_on=2), cls(statistic="ewma")]
    out = [cls(detector=d, min_on=m) for d in ("full", "bearing") for m in (0, 2)]
    out += [cls(statistic="ewma", min_on=m) for m in (0, 2)]
    return out


def clairvoyant_bound(
    key,
    family,
    *,
    num_runs: int = 1000,
    num_samples: int = 600,
    fudges=(10.0, 100.0, 1e3, 1e4, 1e6),
    margins=(0, 1, 2, 3, 5),
    sigma_ws=(0.01, 0.015, 0.02, 0.03, 0.04),
    progress: bool = True,
):
    """The clairvoyant gate's best ``(f, m, sigma_w)`` on the evaluation runs themselves.

    The gate is on exactly for the predictions into samples onset + 1 .. turn end + m
    (``UKF(gate_source="truth", truth_margin=m)``), with Q multiplied by ``f`` there and
    ``sigma_w`` everywhere: the limit of this schedule family for detectors that drive Q
    inflation (a filter with a turn model can beat it; :func:`turn_bound` bounds those).

    Args:
        key: PRNG key of the runs (trajectory ``i`` is ``fold_in(key, i)``).
        family: scenario family.
        num_runs: trajectories per setting.
        num_samples: run length ``T``.
        fudges: Q multipliers ``f`` searched.
        margins: gate margins ``m`` searched, in samples (one compiled filter each).
        sigma_ws: process noise ``sigma_w`` values searched (user units, as in the schema).
        progress: progress bars (tqdm) on stderr.

    Returns:
        ``((filter, params), table, trajectory_steps)``: the best setting, ``[(m, fudge,
        sigma_w, mean delay)]`` for every cell, and the compute spent.
    """
    return _gate_grid(
        lambda m: UKF(gate_source="truth", truth_margin=m), key, family, num_runs=num_runs,
        num_samples=num_samples, fudges=fudges, margins=margins, sigma_ws=sigma_ws,
        progress=progress,
    )  # fmt: skip


def turn_bound(
    key,
    family,
    *,
    num_runs: int = 1000,
    num_samples: int = 600,
    fudges=(1.0, 10.0, 100.0),
    margins=(0, 2),
    sigma_ws=(0.01, 0.015, 0.02),
    progress: bool = True,
):
    """The clairvoyant *turn* bound: the best ``(f, m, sigma_w)`` of the known-turn UKF.

    :class:`jaxtma.filters.known_turn.KnownTurnUKF` with ``gate_source = "truth"``: it
    predicts with the true turn rate of every interval (0 outside the turn) and inflates Q by
    ``f`` over the true manoeuvre plus ``m`` samples (the speed and pitch changes a turn rate
    does not carry), chosen on the evaluation runs themselves. What a turn-model filter that
    estimates the turn rate (:class:`jaxtma.filters.CTUKF`, :class:`jaxtma.filters.MixedIMM`)
    can at best approach. The grid is smaller than :func:`clairvoyant_bound`'s: the filter is
    the vmapped reference (about 5x the batch-last kernel's cost), and with the turn known the
    inflation matters far less (``f = 1``, no inflation, is in it).

    Args:
        key: PRNG key of the runs (trajectory ``i`` is ``fold_in(key, i)``).
        family: scenario family.
        num_runs: trajectories per setting.
        num_samples: run length ``T``.
        fudges: Q multipliers ``f`` searched.
        margins: gate margins ``m`` searched, in samples (one compiled filter each).
        sigma_ws: process noise ``sigma_w`` values searched (m/s^2).
        progress: progress bars (tqdm) on stderr.

    Returns:
        ``((filter, params), table, trajectory_steps)`` as :func:`clairvoyant_bound`.
    """
    return _gate_grid(
        lambda m: KnownTurnUKF(gate_source="truth", truth_margin=m), key, family,
        num_runs=num_runs, num_samples=num_samples, fudges=fudges, margins=margins,
        sigma_ws=sigma_ws, progress=progress,
    )  # fmt: skip


def _gate_grid(make_filter, key, family, *, num_runs, num_samples, fudges, margins, sigma_ws,
               progress):  # fmt: skip
    table, best = [], None
    grid = {"fudge": list(fudges), "sigma_w": list(sigma_ws)}
    filters = [make_filter(int(m)) for m in margins]
    banks = [params_lib.make_bank(f, grid) for f in filters]
    montecarlo.compile_ahead(
        [((key, family, f, bank, num_samples, num_runs), {})
         for f, bank in zip(filters, banks, strict=True)]
    )  # fmt: skip
    for m, filt, bank in zip(margins, filters, banks, strict=True):
        res = montecarlo.run(key, family, filt, bank, num_samples, num_runs, progress=progress)
        for f in range(params_lib.bank_size(bank)):
            mean = stats.member_metrics(res, f).delays.mean
            assert mean is not None  # num_runs >= 1
            user = params_lib.to_user(filt.schema, bank, f)
            table.append((int(m), user["fudge"], user["sigma_w"], mean))
            if best is None or mean < best[0]:
                best = (mean, filt, params_lib.member(bank, f))
    assert best is not None
    steps = float(len(table) * num_runs * num_samples)
    return (best[1], best[2]), table, steps


def _bootstrap_se(values, converged, q, rng, n=200):
    out = []
    for _ in range(n):
        idx = rng.integers(0, len(values), len(values))
        r = stats.censored_percentile(values[idx], converged[idx], 100.0 * q)
        if r is not None:
            out.append(r)
    return float(np.std(out)) if len(out) > 1 else None


def _stats(d: stats.Delays, delay, converged, rng):
    """The table's figures of a :class:`jaxtma.stats.Delays`, with bootstrap standard errors.

    The standard errors of its median and p90 are bootstrapped from the runs' ``delay`` and
    ``converged``.
    """
    if d.n == 0:
        return {"n": 0}
    return {
        "n": d.n,
        "mean": d.mean,
        "mean_se": d.mean_se,
        "median": d.median,
        "median_se": _bootstrap_se(delay, converged, 0.5, rng),
        "p90": d.p90,
        "p90_se": _bootstrap_se(delay, converged, 0.9, rng),
        "fraction_converged": d.fraction_converged,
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
        num_samples: run length ``T``.
        progress: progress bars (tqdm) on stderr.

    Returns:
        ``{label: {"all"|"straight"|"maneuvering": stats, "false_alarm_rate",
        "fraction_detected", "detection_delay_median", "nonfinite", "metrics", "delays",
        "converged", "maneuvering_mask", "filter", "params"}}``; stats hold n, mean, mean_se,
        median(_se), p90(_se), fraction_converged (delays in samples; censored runs at their
        bound in the mean), from ``metrics``, the setting's
        :class:`jaxtma.stats.MemberMetrics` (``None`` where a count is empty).
    """
    groups: dict = {}
    for label, (filt, p) in settings.items():
        groups.setdefault(filt.with_gate("hard"), []).append((label, p))
    results = {}
    banks = {filt: params_lib.stack([p for _, p in members]) for filt, members in groups.items()}
    # Every group's program at once, one per core: compiling is most of a cold evaluation.
    montecarlo.compile_ahead(
        [((base_key, family, f, b, num_samples, num_runs), {}) for f, b in banks.items()]
    )
    for filt, members in groups.items():
        bank = banks[filt]
        res = montecarlo.run(base_key, family, filt, bank, num_samples, num_runs,
                             progress=progress)  # fmt: skip
        for f, (label, p) in enumerate(members):
            results[label] = (filt, p, res, f)
    out = {}
    for label in settings:
        filt, p, res, f = results[label]
        m = stats.member_metrics(res, f)
        s, man = res.summary, np.asarray(res.maneuvering, bool)
        delay = (s.convergence_sample[f, :, 3] - s.k0[f]).astype(float)
        conv = np.asarray(s.converged[f, :, 3], bool)
        rng = np.random.default_rng(0)
        out[label] = {
            "all": _stats(m.delays, delay, conv, rng),
            "straight": _stats(m.straight, delay[~man], conv[~man], rng),
            "maneuvering": _stats(m.maneuvering, delay[man], conv[man], rng),
            "false_alarm_rate": m.false_alarm_rate,
            "fraction_detected": m.fraction_detected,
            "detection_delay_median": m.detection_delay_median,
            "nonfinite": m.nonfinite,
            "metrics": m,
            "delays": delay.tolist(),
            "converged": conv.tolist(),
            "maneuvering_mask": man.tolist(),
            "filter": filt,
            "params": params_lib.to_user(filt.schema, p),
        }
    return out


def compare(evaluation: dict, label: str, reference: str) -> dict:
    """Paired differences ``label - reference`` of the total delay (same held-out keys).

    Args:
        evaluation: :func:`evaluate`'s result holding both labels.
        label: the setting compared.
        reference: the setting it is compared against (e.g. ``"default"``).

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


def gap_closed(
    evaluation: dict,
    label: str,
    default: str = "default",
    bound: str = "clairvoyant",
    min_gap: float = stats.MIN_GAP,
):
    """Fraction of the default-to-clairvoyant gap in mean delay that ``label`` closes.

    :func:`jaxtma.stats.gap_closed` of the labels' mean delays: ``None`` where the bound is
    less than ``min_gap`` better than the default, relative.

    Args:
        evaluation: :func:`evaluate`'s result holding the three labels.
        label: the setting whose share is wanted.
        default: label of the default setting.
        bound: label of the clairvoyant bound.
        min_gap: smallest relative improvement of the bound over the default that counts as
            a gap.

    Returns:
        The fraction (0 at the default, 1 at the bound, negative when worse than the
        default), or ``None`` (no gap, or a mean that is ``None`` or not finite).
    """
    d = evaluation[default]["all"]["mean"]
    b = evaluation[bound]["all"]["mean"]
    x = evaluation[label]["all"]["mean"]
    return stats.gap_closed(d, b, x, min_gap)


#: Width of the study's tables (columns).
TABLE_WIDTH = 100


def _short_kind(filter) -> str:
    kind = getattr(filter, "filter", filter).kind  # a Vmapped wrapper names its filter's
    return {"known_turn_ukf": "ukf+turn"}.get(kind, kind)[:9]


def _pct(v, width, prec=1):
    return f"{100 * v:{width}.{prec}f}" if v is not None else "-".rjust(width)


def _fit(text: str, short: str, width: int = 12) -> str:
    """``text``, or ``short`` when ``text`` is wider than its column (a large standard error)."""
    return text if len(text) <= width else short


def format_table(
    evaluation: dict,
    compute: dict | None = None,
    default="default",
    *,
    aliases: dict | None = None,
    legend: bool = True,
) -> str:
    """Plain-text tables of an :func:`evaluate` result: delays, consistency, a legend.

    The legend has a line per column; each table fits :data:`TABLE_WIDTH` columns.

    Args:
        evaluation: :func:`evaluate`'s result.
        compute: trajectory-steps per label (the search that found the row's setting).
        default: the label the ``vs default`` and ``gap`` columns compare with.
        aliases: ``{label: primary}`` of labels that are the same setting as ``primary``: shown
            once, on the primary's row, and named in the legend.
        legend: append the legend.
    """
    aliases = dict(aliases or {})
    has_bound = "clairvoyant" in evaluation
    rows = [k for k in evaluation if k not in aliases]
    head = (
        f"{'setting':<13} {'filter':>9} {'mean delay':>12} {'vs default':>12} {'man mean':>8} "
        f"{'str p90':>7} {'FA %':>5} {'det med':>7} {'conv':>5} {'compute':>7}"
        + (f" {'gap':>5}" if has_bound else "")
    )
    lines = [head, "-" * len(head)]
    for label in rows:
        r = evaluation[label]
        a, st, mn = r["all"], r["straight"], r["maneuvering"]
        comp = (compute or {}).get(label)
        dd = r["detection_delay_median"]
        c = compare(evaluation, label, default) if label != default else None
        rel = (
            _fit(f"{100 * c['relative']:+5.1f}±{100 * c['relative_se']:4.1f}%",
                 f"{100 * c['relative']:+.0f}±{100 * c['relative_se']:.0f}%")
            if c and c["relative"] is not None and c["relative_se"] is not None
            else "-".rjust(12)
        )  # fmt: skip
        mean = (
            _fit(f"{a['mean']:6.1f} ±{a['mean_se']:4.1f}", f"{a['mean']:.0f} ±{a['mean_se']:.0f}")
            if a.get("mean_se") is not None
            else _opt(a.get("mean"), 12, 1)
        )
        gap = gap_closed(evaluation, label, default) if has_bound else None
        lines.append(
            f"{label[:13]:<13} {_short_kind(r['filter']):>9} {mean:>12} {rel:>12} "
            f"{_opt(mn.get('mean'), 8, 1)} {_opt(st.get('p90'), 7, 1)} "
            f"{_pct(r['false_alarm_rate'], 5, 2)} {_opt(dd, 7, 1)} "
            f"{a['fraction_converged']:5.3f} "
            f"{(f'{comp:7.2g}' if comp else '      -')}"
            + ((f" {100 * gap:4.0f}%" if gap is not None else "     -") if has_bound else "")
        )
    chead = (
        f"{'setting':<13} {'ANEES str':>9} {'ANEES man':>9} {'out %':>6} {'out % str':>9} "
        f"{'out % man':>9} {'peak p99':>9}"
    )
    lines += ["", chead, "-" * len(chead)]
    for label in rows:
        m = evaluation[label]["metrics"]
        lines.append(
            f"{label[:13]:<13} {_opt(m.anees_straight, 9, 2)} {_opt(m.anees_maneuvering, 9, 2)} "
            f"{_pct(m.nees_outlier_fraction, 6, 2)} {_pct(m.nees_outlier_fraction_straight, 9, 2)}"
            f" {_pct(m.nees_outlier_fraction_maneuvering, 9, 2)} {_opt(m.nees_peak_p99, 9, 1)}"
        )
    if legend:
        lines += ["", *legend_lines(evaluation, aliases, has_bound)]
    return "\n".join(lines)


def legend_lines(evaluation: dict, aliases: dict, has_bound: bool) -> list[str]:
    """The legend of :func:`format_table`: one line per column, one per merged row.

    Args:
        evaluation: :func:`evaluate`'s result (its first entry gives the held-out run count).
        aliases: ``{label: primary}`` of the rows merged into ``primary``.
        has_bound: the table has the ``gap`` column (a clairvoyant row).

    Returns:
        The legend's lines, without newlines.
    """
    n = next(iter(evaluation.values()))["all"]["n"]
    out = [
        f"Legend (held-out runs: {n}; delays in samples after k0, the manoeuvre onset or 3):",
        "  setting     the row (tuned rows: the search's winner of that filter kind)",
    ]
    if "ukf window" in evaluation:
        out.append("              'ukf window': the best UKF with the paper's window statistic")
    out += [
        "  filter      filter kind: ukf, ekf, imm, ct_ukf, mixed_imm; the turn bound's is ukf+turn",
        "  mean delay  mean total-convergence delay ± its standard error (censored runs count",
        "              at their bound: a lower bound)",
        "  vs default  paired relative difference of the mean delay against 'default' ± se",
        "  man mean    mean delay of the manoeuvring runs",
        "  str p90     90th percentile of the delay of the straight runs (censoring-aware)",
        "  FA %        false alarms: gate-on share of the straight-motion samples, in %",
        "  det med     median samples from the manoeuvre onset to the first gate-on",
        "  conv        fraction of runs converged by their last sample",
        "  compute     trajectory-steps spent by the search that found the setting",
    ]
    if has_bound:
        out.append("  gap         share of the default-to-clairvoyant gap in mean delay it closes")
    out += [
        "  ANEES str/man  NEES of the 6-state estimate averaged over the straight / manoeuvring",
        "              runs' samples from 10 (6 for a consistent filter; above: overconfident)",
        "  out %       samples with NEES above the chi2(6) 99.5 % point (0.5 % if consistent):",
        "              all runs pooled, straight runs, manoeuvring runs",
        "  peak p99    99th percentile over manoeuvring runs of the largest NEES from the onset",
    ]
    merged: dict = {}
    for alias, primary in aliases.items():
        merged.setdefault(primary, []).append(alias)
    for primary, names in merged.items():
        quoted = ", ".join(f"'{a}'" for a in names)
        out.append(f"  row '{primary}' is also {quoted} (the same setting, shown once)")
    return out


#: Sizes of the study: ``quick`` (the default ``jaxtma tune``, a few minutes on 2 cores) and
#: ``full`` (the README's figures and the shipped presets).
PROFILES = {
    "quick": dict(points=32, global_runs=48, top=1, steps=10, refine_runs=16,
                  selection_runs=192, eval_runs=400, bound_runs=400, margins=(0, 2)),
    "full": dict(points=160, global_runs=96, top=2, steps=20, refine_runs=32,
                 selection_runs=576, eval_runs=1000, bound_runs=1000, margins=(0, 1, 2, 3, 5)),
    "test": dict(points=4, global_runs=3, top=1, steps=1, refine_runs=2,
                 selection_runs=3, eval_runs=4, bound_runs=4, margins=(0,)),
}  # fmt: skip


# --------------------------------------------------------------------------------------------
# The study's cost model, budget sizing and progress display

#: Estimated cost per trajectory-step of each filter kind's hard runs, relative to the UKF's
#: batch-last kernel (the EKF and the IMM run the vmapped reference kernels).
KIND_COST = {"ukf": 1.0, "ekf": 6.0, "imm": 3.0, "ct_ukf": 6.0, "mixed_imm": 10.0}
#: Estimated cost of the turn bound's runs (the known-turn UKF, vmapped), as :data:`KIND_COST`.
TURN_BOUND_COST = 5.0
#: Settings of the turn bound's grid (:func:`turn_bound`: 3 fudges x 3 sigma_w per margin).
TURN_BOUND_CELLS = 9
#: Estimated cost of a gradient step per trajectory-step, in hard UKF trajectory-steps
#: (forward mode through the vmapped reference, several tangents).
GRAD_COST = 12.0
#: Estimated seconds per (UKF-equivalent) trajectory-step. With :data:`COMPILE_SECONDS`,
#: calibrated so that the plan of ``jaxtma tune --family two_leg --eval-runs 1000 --generalise
#: zigzag`` (quick) matches its 606 CPU-seconds on the development machine (2 shared cores).
SECONDS_PER_STEP = 3.2e-6
#: Estimated seconds of one compilation (per compiled structure and stage; a gradient's
#: compilation counts three).
COMPILE_SECONDS = 13.0


class Stage(NamedTuple):
    """One stage of a study's plan.

    Attributes:
        name: the stage's name (``"global ukf"``, ``"held-out evaluation"``...).
        steps: estimated trajectory-steps (UKF-equivalent).
        compiles: estimated compilations.
    """

    name: str
    steps: float
    compiles: float

    @property
    def seconds(self) -> float:
        """Estimated wall seconds (:data:`SECONDS_PER_STEP`, :data:`COMPILE_SECONDS`)."""
        return self.steps * SECONDS_PER_STEP + self.compiles * COMPILE_SECONDS


def study_plan(kinds, size: dict, num_samples: int, profile: str = "quick",
               generalise: int = 0) -> list[Stage]:  # fmt: skip
    """The stages of :func:`search_study` with their estimated cost.

    This is the model of the progress display and of :func:`budget_size`: estimates, not
    measurements.

    Args:
        kinds: filter kinds searched.
        size: the study's sizes (a :data:`PROFILES` entry).
        num_samples: run length.
        profile: the structures' profile (:func:`structures`).
        generalise: families the winner is evaluated on afterwards.
    """
    T = float(num_samples)
    variants = 1 + len(tune.DEFAULT_INFLATIONS)  # each finalist and its inflated variants
    out = []
    for kind in kinds:
        n, w = len(structures(kind, profile)), KIND_COST[kind]
        out += [
            Stage(f"global {kind}", ((n * size["points"]) * w + 1) * size["global_runs"] * T,
                  n + 1),
            Stage(f"refine {kind}",
                  n * size["top"] * size["steps"] * size["refine_runs"] * T * GRAD_COST * w,
                  3 * n),
            Stage(f"selection {kind}", (2 * n * size["top"] * w * variants + 1)
                  * size["selection_runs"] * T, n + 1),
        ]  # fmt: skip
    out.append(Stage("clairvoyant bound", len(size["margins"]) * 25 * size["bound_runs"] * T,
                     len(size["margins"])))  # fmt: skip
    turn = [k for k in kinds if k in TURN_KINDS]
    if turn:
        out.append(Stage("turn bound", 2 * TURN_BOUND_CELLS * TURN_BOUND_COST
                         * size["bound_runs"] * T, 2))  # fmt: skip
    defaults = [k for k in kinds if k in ("imm", *TURN_KINDS)]
    labels = 2 + sum(KIND_COST[k] for k in kinds) + sum(KIND_COST[k] for k in defaults)
    labels += TURN_BOUND_COST if turn else 0.0
    out.append(Stage("held-out evaluation", labels * size["eval_runs"] * T,
                     2 + len(kinds) + len(defaults) + bool(turn)))  # fmt: skip
    if generalise:
        steps = generalise * (1 + max(KIND_COST[k] for k in kinds)) * size["eval_runs"] * T
        out.append(Stage("generalisation", steps, 2 * generalise))
    return out


def _scaled(size: dict, factor: float) -> dict:
    root = math.sqrt(factor)
    out = dict(size)
    out.update(
        points=max(8, round(size["points"] * factor)),
        global_runs=max(8, round(size["global_runs"] * root)),
        steps=max(3, round(size["steps"] * root)),
        refine_runs=max(4, round(size["refine_runs"] * root)),
        selection_runs=max(32, round(size["selection_runs"] * factor)),
        eval_runs=max(64, round(size["eval_runs"] * factor)),
        bound_runs=max(64, round(size["bound_runs"] * factor)),
    )
    return out


def budget_size(budget: tuple[str, float], kinds, num_samples: int, profile: str = "quick",
                generalise: int = 0) -> dict:  # fmt: skip
    """The sizes of ``profile`` scaled to a budget (:func:`jaxtma.tune.parse_budget`).

    The global bank, the selection, evaluation and bound runs scale with a factor ``s``; the
    global runs per setting, the refinement steps and its batch with ``sqrt(s)`` (each with a
    floor); ``s`` is found by bisection so that the plan (:func:`study_plan`) costs the budget:
    its trajectory-steps, or its estimated wall minutes.

    Args:
        budget: ``("steps", trajectory-steps)`` or ``("minutes", estimated wall minutes)``.
        kinds: filter kinds searched.
        num_samples: run length ``T``.
        profile: a :data:`PROFILES` key, the sizes scaled.
        generalise: families the winner is evaluated on afterwards (counted in the cost).

    Returns:
        The scaled sizes (the keys of a :data:`PROFILES` entry).

    Raises:
        ValueError: a budget below what the smallest study (every size at its floor) costs,
            naming that cost.
    """
    kind, value = budget
    base = PROFILES[profile]

    def cost(factor):
        plan = study_plan(kinds, _scaled(base, factor), num_samples, profile, generalise)
        return sum(st.steps for st in plan) if kind == "steps" else (
            sum(st.seconds for st in plan) / 60.0)  # fmt: skip

    low, high = 1e-3, 1e3
    if cost(low) > value:
        unit = "trajectory-steps" if kind == "steps" else "minutes (estimated)"
        raise ValueError(
            f"budget = {value:g} {unit} is below the smallest study, {cost(low):.3g} {unit}"
        )
    for _ in range(60):
        mid = math.sqrt(low * high)
        low, high = (mid, high) if cost(mid) <= value else (low, mid)
    return _scaled(base, low)


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


class StageProgress:
    """The study's progress display on stderr.

    A line as each stage starts (``[2/8] refine imm``) with its estimate and the study's
    estimated time left, heartbeat lines with the elapsed time while it compiles and runs (its
    own tqdm bar moves once compiled), and a line when it ends. The time left scales the plan's
    estimates by the measured ratio of the elapsed time to the estimates of the stages done.

    Args:
        plan: the :class:`Stage` values of :func:`study_plan`, in order.
        enabled: print anything at all (``False``: a silent display).
        stream: where the lines go (default ``sys.stderr``).
        beat: seconds between heartbeat lines (``<= 0``: none).
    """

    def __init__(self, plan: list[Stage], enabled: bool = True, stream=None, beat: float = 20.0):
        import sys

        self.plan = list(plan)
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.beat = beat
        self.index = -1
        self.done_estimate = 0.0
        self.done_seconds = 0.0
        self._t0 = 0.0
        self._stop: Any = None  # the heartbeat's threading.Event while a stage runs

    def _say(self, text: str) -> None:
        if self.enabled:
            print(text, file=self.stream, flush=True)

    def left(self, include_current: bool = True) -> float:
        """Estimated seconds left in the stages not finished.

        The plan's estimates are scaled by the measured ratio of elapsed to estimated time
        over the stages done.

        Args:
            include_current: count the running stage as not finished.

        Returns:
            The estimate, in seconds.
        """
        first = max(self.index, 0) + (0 if include_current else 1)
        rest = sum(st.seconds for st in self.plan[first:])
        ratio = self.done_seconds / self.done_estimate if self.done_estimate > 0 else 1.0
        return rest * ratio

    def start(self, name: str) -> None:
        """End the running stage and start ``name`` (the next stage of the plan).

        Args:
            name: the stage's name as printed (``"refine imm"``).
        """
        import threading

        self.finish()
        self.index += 1
        n = len(self.plan)
        est = self.plan[self.index].seconds if self.index < n else 0.0
        self._say(f"[{self.index + 1}/{n}] {name}: compiling... (est. {_duration(est)}; "
                  f"study ~{_duration(self.left())} left)")  # fmt: skip
        self._t0 = time.perf_counter()
        if self.enabled and self.beat > 0:
            stop = threading.Event()
            label = f"[{self.index + 1}/{n}] {name}"

            def heartbeat():
                while not stop.wait(self.beat):
                    self._say(f"{label}: {time.perf_counter() - self._t0:.0f} s (compiling "
                              "until its bar moves)")  # fmt: skip

            threading.Thread(target=heartbeat, daemon=True).start()
            self._stop = stop

    def finish(self) -> None:
        """End the running stage (if any) and record its time."""
        if self._stop is not None:
            self._stop.set()
            self._stop = None
        if 0 <= self.index < len(self.plan) and self._t0:
            took = time.perf_counter() - self._t0
            self.done_seconds += took
            self.done_estimate += self.plan[self.index].seconds
            self._say(
                f"[{self.index + 1}/{len(self.plan)}] done in {_duration(took)}; study "
                f"~{_duration(self.left(include_current=False))} left"
            )
            self._t0 = 0.0


class SearchStudy(NamedTuple):
    """Result of :func:`search_study`.

    Attributes:
        searches: ``{kind: tune.SearchResult}`` per filter kind searched.
        winners: ``{label: (filter, params)}`` of the tuned settings evaluated.
        evaluation: :func:`evaluate` on the held-out runs (baselines, bound, tuned, preset).
        compute: trajectory-steps per label.
        clairvoyant_table: the bound's cells.
        report: JSON-ready summary.
        aliases: ``{label: primary}`` of labels whose setting is the same as an earlier
            label's (evaluated once; ``evaluation[label]`` is the primary's entry).
    """

    searches: dict
    winners: dict
    evaluation: dict
    compute: dict
    clairvoyant_table: list
    report: dict
    aliases: dict = {}


def duplicate_labels(labelled: dict) -> dict:
    """The labels that repeat an earlier label's setting, each with its primary.

    Args:
        labelled: ``{label: (filter, params)}``.

    Returns:
        ``{label: primary}`` for each label whose filter and parameter values equal an earlier
        label's (the first such label is the primary).
    """
    seen: list = []
    out = {}
    for label, (filt, p) in labelled.items():
        leaves = tuple(float(v) for v in jax.tree_util.tree_leaves(p))
        for other, f2, l2 in seen:
            if f2 == filt and l2 == leaves:
                out[label] = other
                break
        else:
            seen.append((label, filt, leaves))
    return out


def _best_of(result, predicate):
    for c in result.candidates:
        if predicate(c):
            return c
    return None


def study_manifest(kinds, *, family, family_name: str, profile: str, size: dict, seed: int,
                   num_samples: int, constraints: tune.Constraints, **extra) -> dict:  # fmt: skip
    """What a study's results depend on, as JSON values (its checkpoint's manifest).

    Args:
        kinds: filter kinds searched.
        family: the scenario family (recorded by its ``repr``: a spec's every value).
        family_name: how the report names it.
        profile: a key of :data:`PROFILES`.
        size: the sizes (the profile's entries with their overrides).
        seed: the study's seed.
        num_samples: run length ``T``.
        constraints: :class:`jaxtma.tune.Constraints` of the searches.
        **extra: more JSON values the caller's results depend on (the CLI's generalisation
            families).
    """
    import jaxtma

    return {
        "engine": "tuning_study.search_study",
        "kinds": list(kinds),
        "family": repr(family),
        "family_name": family_name,
        "profile": profile,
        "size": {k: list(v) if isinstance(v, tuple) else v for k, v in size.items()},
        "seed": int(seed),
        "num_samples": int(num_samples),
        "constraints": dict(constraints._asdict()),
        # The dtype the study computes in: library code follows jax's default float.
        "dtype": jax.numpy.asarray(1.0).dtype.name,
        "version": jaxtma.__version__,
        "jax": jax.__version__,
        **extra,
    }


def open_checkpoint(folder, fields: dict, *, resume: bool = False,
                    flag: str = "checkpoint") -> Checkpoint:  # fmt: skip
    """The study checkpoint in ``folder`` for :func:`study_manifest`'s ``fields``.

    Args:
        folder: the checkpoint folder (created when missing).
        fields: the study's manifest (:func:`study_manifest`).
        resume: continue the checkpoint the folder holds.
        flag: how messages name the folder.

    Returns:
        The open :class:`jaxtma.checkpoint.Checkpoint`.

    Raises:
        jaxtma.checkpoint.ManifestMismatch: ``resume`` and the folder holds another study
            (the fields that differ named).
        ValueError: the folder holds a checkpoint and ``resume`` is false, or is a file.
        OSError: the folder cannot be created.
    """
    return Checkpoint(folder, "tune", fields, resume=resume, flag=flag)


def _units(ckpt: Checkpoint | None, prefix: str):
    """``records(name, compute)`` over ``ckpt``'s stage records named ``prefix-name``."""
    if ckpt is None:
        return lambda name, compute: compute()
    return lambda name, compute: ckpt.stage(f"{prefix}-{name}", compute)


def search_study(
    kinds=("ukf", "imm", "ekf"),
    *,
    family=None,
    profile: str = "quick",
    seed: int = 0,
    num_samples: int = 600,
    constraints: tune.Constraints = tune.DEFAULT_CONSTRAINTS,
    family_name: str = "mixed",
    progress: bool = True,
    display: StageProgress | None = None,
    checkpoint=None,
    resume: bool = False,
    **overrides,
) -> SearchStudy:
    """Search every filter kind, then evaluate the winners on held-out runs.

    Labels of the evaluation: ``default`` (the paper's detector, ``UKF()`` defaults),
    ``no inflation`` (``fudge = 1``; when the UKF is searched), ``imm default`` (when the IMM
    is), ``clairvoyant`` (the bound), one tuned row per searched kind and, for the UKF, the
    best window-statistic setting apart (``ukf window``) from the best overall (``ukf``);
    ``preset`` is the overall winner of the selection objective (what
    ``jaxtma/presets/tuned_mixed.json`` ships). Labels of the same setting
    (:func:`duplicate_labels`: ``preset`` always, ``ukf window`` when the best UKF is a window
    one) are evaluated once (``SearchStudy.aliases``). ``compute`` of a tuned row is the cost
    of the search that found it.

    Args:
        kinds: filter kinds to search (``"ukf"``, ``"ekf"``, ``"imm"``).
        family: scenario family (default ``families.mixed(0.5, num_samples)``).
        profile: a key of :data:`PROFILES`; ``overrides`` replace its entries.
        seed: the study's seed: the search keys and the held-out key derive from
            ``PRNGKey(seed)``, and it is each search's Sobol scrambling seed.
        num_samples: run length ``T``.
        constraints: :class:`jaxtma.tune.Constraints` of every search, relative to the
            paper's defaults.
        family_name: how the report names ``family``.
        progress: progress bars (tqdm) on stderr.
        display: a :class:`StageProgress` over :func:`study_plan` (the stage lines; the
            caller finishes it, so that later stages can follow).
        checkpoint: ``None``, a folder, or a :class:`jaxtma.checkpoint.Checkpoint` (from
            :func:`open_checkpoint`, for a caller whose manifest holds more): every finished
            unit is kept there (module docstring, "Checkpoints").
        resume: continue the checkpoint in the ``checkpoint`` folder: finished units are read,
            not run. Without it a folder that holds a checkpoint is refused.
        **overrides: entries of the profile's sizes to replace (``points``, ``eval_runs``...).

    Returns:
        :class:`SearchStudy`.

    Raises:
        ValueError: if ``profile`` is not a key of :data:`PROFILES`; for a checkpoint folder
            that holds another study (:class:`jaxtma.checkpoint.ManifestMismatch`, naming the
            fields that differ) or holds one and ``resume`` is false.
    """
    if profile not in PROFILES:
        raise ValueError(f"profile = {profile!r}: allowed {', '.join(PROFILES)}")
    size = {**PROFILES[profile], **overrides}
    family = families.mixed(0.5, num_samples) if family is None else family
    ckpt = checkpoint
    if checkpoint is not None and not isinstance(checkpoint, Checkpoint):
        fields = study_manifest(kinds, family=family, family_name=family_name, profile=profile,
                                size=size, seed=seed, num_samples=num_samples,
                                constraints=constraints)  # fmt: skip
        ckpt = open_checkpoint(checkpoint, fields, resume=resume)
    key = jax.random.PRNGKey(seed)
    held_out = jax.random.fold_in(key, HELD_OUT_SALT)
    t0 = time.perf_counter()
    reference = (UKF(), UKF().default_params())
    searches, winners, compute = {}, {}, {}
    shown = display or StageProgress([], enabled=False)

    def hook(kind):
        return lambda st: shown.finish() if st == "done" else shown.start(f"{st} {kind}")

    for kind in kinds:
        res = tune.search(
            structures(kind, profile), family, key=jax.random.fold_in(key, _KIND_SALT[kind]),
            num_samples=num_samples, points=size["points"], global_runs=size["global_runs"],
            top=size["top"], steps=size["steps"], refine_runs=size["refine_runs"],
            selection_runs=size["selection_runs"], reference=reference,
            constraints=constraints, seed=seed, progress=progress, on_stage=hook(kind),
            records=_units(ckpt, f"search-{kind}"),
        )  # fmt: skip
        searches[kind] = res
        winners[kind] = (res.best.filter, res.best.params)
        compute[kind] = sum(res.cost.values())
        if kind == "ukf":
            w = _best_of(res, lambda c: c.filter.statistic == "window")
            if w is not None:
                winners["ukf window"] = (w.filter, w.params)
                compute["ukf window"] = compute[kind]
    overall = min(searches.values(), key=lambda r: r.best.objective).best
    winners["preset"] = (overall.filter, overall.params)
    # The preset is one of the kinds' winners: the compute of the search that found it.
    compute["preset"] = next(compute[k] for k in kinds if searches[k].best is overall)
    shown.start("clairvoyant bound")
    units = _units(ckpt, "study")
    (bound_f, bound_p), bound_table, bound_steps = units("clairvoyant", lambda: clairvoyant_bound(
        held_out, family, num_runs=size["bound_runs"], num_samples=num_samples,
        margins=size["margins"], progress=progress,
    ))  # fmt: skip
    turn_table: list = []
    turn_steps = 0.0
    if any(k in TURN_KINDS for k in kinds):
        shown.start("turn bound")
        (turn_f, turn_p), turn_table, turn_steps = units("turn-bound", lambda: turn_bound(
            held_out, family, num_runs=size["bound_runs"], num_samples=num_samples,
            progress=progress,
        ))  # fmt: skip
    labelled: dict[str, Any] = {"default": reference}
    base_compute = {"default": 0.0}
    if "ukf" in kinds:
        labelled["no inflation"] = (UKF(), UKF().make_params(fudge=1.0))
        base_compute["no inflation"] = 0.0
    for kind, label, filt in (("imm", "imm default", IMM()), ("ct_ukf", "ct default", CTUKF()),
                              ("mixed_imm", "mixed default", MixedIMM())):  # fmt: skip
        if kind in kinds:
            labelled[label] = (filt, filt.default_params())
            base_compute[label] = 0.0
    labelled["clairvoyant"] = (bound_f, bound_p)
    if turn_table:
        labelled["turn bound"] = (turn_f, turn_p)
        base_compute["turn bound"] = turn_steps
    labelled.update(winners)
    compute = {**base_compute, "clairvoyant": bound_steps, **compute}
    aliases = duplicate_labels(labelled)
    unique = {k: v for k, v in labelled.items() if k not in aliases}
    shown.start("held-out evaluation")
    ev = units("evaluation", lambda: evaluate(
        held_out, family, unique, num_runs=size["eval_runs"], num_samples=num_samples,
        progress=progress,
    ))  # fmt: skip
    ev = {k: ev[aliases.get(k, k)] for k in labelled}
    seconds = time.perf_counter() - t0

    def lean(e):
        drop = ("delays", "converged", "maneuvering_mask", "filter", "metrics")
        out = {k: v for k, v in e.items() if k not in drop}
        out["filter"] = e["filter"].kind
        out["config"] = dict(getattr(e["filter"], "filter", e["filter"])._asdict())
        return out

    report = {
        "family": family_name,
        "kinds": list(kinds),
        "aliases": aliases,
        "compute_total": sum(sum(r.cost.values()) for r in searches.values()) + bound_steps
        + turn_steps,
        "profile": profile,
        "size": size,
        "seed": seed,
        "num_samples": num_samples,
        "constraints": constraints._asdict(),
        "seconds": seconds,
        "evaluation": {k: lean(v) for k, v in ev.items()},
        "comparisons": {k: compare(ev, k, "default") for k in ev if k != "default"},
        "gap_closed": {k: gap_closed(ev, k) for k in ev},
        "compute_trajectory_steps": compute,
        "clairvoyant": [dict(margin=m, fudge=f, sigma_w=s, mean_delay=d)
                        for m, f, s, d in bound_table],
        "turn_bound": [dict(margin=m, fudge=f, sigma_w=s, mean_delay=d)
                       for m, f, s, d in turn_table],  # fmt: skip
        "searches": {
            kind: {
                "best": {"filter": r.best.filter.kind,
                         "config": dict(r.best.filter._asdict()),
                         "stage": r.best.stage, "inflation": r.best.inflation,
                         "params": params_lib.to_user(r.best.filter.schema, r.best.params),
                         "selection": tune.constrained_figures(r.best.selection),
                         "objective": r.best.objective},
                "reference_selection": tune.constrained_figures(r.reference),
                "cost": r.cost,
                "grid_equivalent": r.grid_equivalent,
                "seconds": r.seconds,
                "candidates": [
                    {"config": dict(c.filter._asdict()), "stage": c.stage,
                     "inflation": c.inflation, "objective": c.objective,
                     "selection": tune.constrained_figures(c.selection)}
                    for c in r.candidates
                ],
            }
            for kind, r in searches.items()
        },
    }  # fmt: skip
    return SearchStudy(searches, winners, ev, compute, bound_table, report, aliases)


def default_generalisation_families(num_samples: int = 600) -> dict:
    """The families :func:`generalisation` uses by default, ``{name: family}``.

    ``paper`` (half manoeuvring), ``broad`` (robustness), ``scenario1``, ``scenario2`` and a
    ``mixed`` variant with onsets anywhere in 25 %..75 % of the run and the observer heading
    north.

    Args:
        num_samples: run length ``T`` of every family.
    """
    return {
        "paper": families.get_family("paper", num_samples),
        "broad": families.get_family("broad", num_samples),
        "scenario1": families.get_family("scenario1", num_samples),
        "scenario2": families.get_family("scenario2", num_samples),
        "mixed variant": families.Paper(0.5, num_samples, None, (0.25, 0.75), 0.0).validate(),
    }


def generalisation(presets: dict, *, families_: dict | None = None, num_runs: int = 1000,
                   num_samples: int = 600, seed: int = 0, progress: bool = True,
                   checkpoint: Checkpoint | None = None) -> dict:  # fmt: skip
    """Each preset against the paper's defaults on other engagement families.

    Args:
        presets: ``{label: (filter, params)}``.
        families_: ``{name: family}`` (default :func:`default_generalisation_families`); a
            family's own run length is used where it has one (``samples``), else
            ``num_samples``.
        num_runs: held-out runs per family (the study's held-out keys).
        num_samples: run length of a family that has none of its own.
        seed: the study's seed (the held-out key is ``fold_in(PRNGKey(seed), HELD_OUT_SALT)``,
            as in :func:`search_study`).
        progress: progress bars (tqdm) on stderr.
        checkpoint: a study's :class:`jaxtma.checkpoint.Checkpoint` (:func:`open_checkpoint`,
            its manifest naming the presets and families): each family's rows are a stage
            record (``generalisation-<i>``), read back when finished.

    Returns:
        ``{family: {label: {mean, mean_se, median, fraction_converged, nonfinite, relative,
        relative_se, straight_p90, false_alarm_rate, nees_outlier_fraction, anees_straight,
        nees_peak_p99}}}`` (delays in samples; ``median`` censoring-aware).
    """
    fams = default_generalisation_families(num_samples) if families_ is None else families_
    held_out = jax.random.fold_in(jax.random.PRNGKey(seed), HELD_OUT_SALT)
    labelled = {"default": (UKF(), UKF().default_params()), **presets}
    units = _units(checkpoint, "generalisation")
    out: dict = {}
    for i, (name, fam) in enumerate(fams.items()):
        T = int(getattr(fam, "samples", num_samples) or num_samples)
        out[name] = units(str(i), lambda fam=fam, T=T: _generalisation_rows(
            held_out, fam, labelled, num_runs, T, progress))  # fmt: skip
    return out


def _generalisation_rows(held_out, fam, labelled, num_runs, T, progress) -> dict:
    """:func:`generalisation`'s rows of one family."""
    ev = evaluate(held_out, fam, labelled, num_runs=num_runs, num_samples=T, progress=progress)
    rows = {}
    for label, r in ev.items():
        c = compare(ev, label, "default") if label != "default" else None
        m = r["metrics"]
        rows[label] = {
            "mean": r["all"]["mean"],
            "mean_se": r["all"]["mean_se"],
            "median": r["all"]["median"],
            "fraction_converged": r["all"]["fraction_converged"],
            "nonfinite": r["nonfinite"],
            "relative": c["relative"] if c else 0.0,
            "relative_se": c["relative_se"] if c else 0.0,
            "straight_p90": r["straight"].get("p90"),
            "false_alarm_rate": m.false_alarm_rate,
            "nees_outlier_fraction": m.nees_outlier_fraction,
            "anees_straight": m.anees_straight,
            "nees_peak_p99": m.nees_peak_p99,
        }
    return rows


def format_generalisation(gen: dict, runs: int) -> str:
    """The table of a :func:`generalisation` result (fits :data:`TABLE_WIDTH`), with a legend.

    Args:
        gen: :func:`generalisation`'s result.
        runs: held-out runs per family, for the title.

    Returns:
        The table's lines joined by newlines.
    """
    head = (
        f"{'family':<14} {'setting':<10} {'mean delay':>12} {'vs default':>12} {'str p90':>7} "
        f"{'FA %':>5} {'conv':>5} {'out %':>6} {'ANEES str':>9} {'peak p99':>8}"
    )
    lines = [f"Other families ({runs} held-out runs each):", head, "-" * len(head)]
    for fam, rows in gen.items():
        for label, r in rows.items():
            mean = f"{r['mean']:6.1f} ±{r['mean_se'] or 0.0:4.1f}"
            rel = (f"{100 * r['relative']:+5.1f}±{100 * (r['relative_se'] or 0.0):4.1f}%"
                   if label != "default" else "-".rjust(12))  # fmt: skip
            lines.append(
                f"{fam[:14]:<14} {label[:10]:<10} {mean:>12} {rel:>12} "
                f"{_opt(r['straight_p90'], 7, 1)} {_pct(r['false_alarm_rate'], 5, 2)} "
                f"{r['fraction_converged']:5.3f} {_pct(r['nees_outlier_fraction'], 6, 2)} "
                f"{_opt(r['anees_straight'], 9, 2)} {_opt(r['nees_peak_p99'], 8, 1)}"
            )
    lines.append("  (columns as in the table above; 'vs default': paired, same held-out keys)")
    return "\n".join(lines)


def preset_record(family, family_name: str, *, seed: int, profile: str, size: dict,
                  kinds, held_out: dict) -> dict:  # fmt: skip
    """What a preset records about how it was tuned (JSON-ready; ``jaxtma.io`` ignores it).

    Args:
        family: the family tuned on (a :class:`jaxtma.families.Spec` is recorded as its
            document and its TOML text, a :class:`jaxtma.families.Mixture` as its components'
            and their shares; a Python family by name only).
        family_name: the name or path given.
        seed: the study's seed.
        profile: the study's profile (a key of :data:`PROFILES`).
        size: the study's sizes (the profile's entries with their overrides).
        kinds: the filter kinds searched.
        held_out: the winner's held-out figures.

    Returns:
        ``{"family", "family_spec", "family_toml" (for a spec), "seed", "jaxtma_version",
        "study", "size", "kinds", "held_out"}``.
    """
    from jaxtma import __version__
    from jaxtma.families import spec as spec_lib

    record: dict[str, Any] = {"family": family_name}
    if isinstance(family, families.Spec):
        record["family_spec"] = spec_lib.to_dict(family._replace(dtype=None))
        record["family_toml"] = families.to_toml(family._replace(dtype=None))
    elif isinstance(family, families.Mixture):
        record["family_components"] = [
            {"spec": spec_lib.to_dict(c._replace(dtype=None)),
             "toml": families.to_toml(c._replace(dtype=None))}
            if isinstance(c, families.Spec) else {"family": repr(c)}
            for c in family.components
        ]  # fmt: skip
        record["family_weights"] = list(family.probabilities)
    record.update(
        seed=int(seed), jaxtma_version=__version__, study=profile, size=dict(size),
        kinds=list(kinds), held_out=held_out,
    )  # fmt: skip
    return record


def preset_dict(filter, params, *, about: str, evaluation: dict | None = None,
                tuned_on: dict | None = None) -> dict:  # fmt: skip
    """The params JSON of a shipped preset, with how it was made.

    Args:
        filter: the preset's filter value.
        params: its params.
        about: a sentence saying what the preset is.
        evaluation: the held-out figures to record, or ``None``.
        tuned_on: how it was tuned (:func:`preset_record`), or ``None``.

    Returns:
        The JSON-ready dict (:func:`jaxtma.io.params_to_dict` plus ``about``, ``evaluation``,
        ``tuned_on``).
    """
    from jaxtma import io

    data = io.params_to_dict(filter, params)
    data["about"] = about
    if evaluation is not None:
        data["evaluation"] = io.to_jsonable(evaluation)
    if tuned_on is not None:
        data["tuned_on"] = io.to_jsonable(tuned_on)
    json.dumps(data, allow_nan=False)
    return data

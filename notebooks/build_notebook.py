"""Generate ``notebooks/tune_noise.ipynb`` (run: ``python notebooks/build_notebook.py``).

The notebook's size is set at run time by ``JAXTMA_NB_SIZE`` = ``small`` (seconds; the tests),
``medium`` (the committed outputs; several minutes on a 2-core CPU) or ``full``.
"""

from pathlib import Path

import nbformat as nbf

CELLS = [
    (
        "md",
        """# Tuning the manoeuvre detector: the global landscape and the refinement

The paper fixes the fudge factor at 10 and leaves the chi-square threshold unsaid. A gradient
started at the paper's values stops in a flat basin near its start; the best settings lie
decades away (fudge near 10^6: in effect a reset of the velocity covariance on detection).
`jaxtma.tune.search` therefore runs a **global stage** first (a scrambled Sobol design over the
full ranges, on log axes, run as one filter bank and scored with the **hard** metric), then a
**multi-start gradient refinement** (optax, forward mode, on the soft loss) from the best
cells, then a **selection** on separate runs. Everything is finally judged on **held-out**
runs, beside the paper's defaults and the **clairvoyant** gate (on exactly over the true turn),
the limit of detectors that drive Q inflation.

Size: environment variable `JAXTMA_NB_SIZE` = `small` (used by the tests), `medium`, `full`.""",
    ),
    (
        "code",
        """import os

# Before JAX starts its CPU backend: XLA:CPU's concurrency-optimised scheduler can hang large
# batched programs on a 2-core machine (jaxtma.runtime.avoid_cpu_scheduler_deadlock).
from jaxtma.runtime import avoid_cpu_scheduler_deadlock

avoid_cpu_scheduler_deadlock()
import jax
jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt
import numpy as np

from jaxtma import families, metrics, scenario, tune
from jaxtma.experiments import tuning_study
from jaxtma.filters import IMM, UKF, drivers

SIZE = os.environ.get("JAXTMA_NB_SIZE", "medium")
SIZES = {
    "small": dict(T=80, points=6, global_runs=4, top=1, steps=2, refine_runs=2,
                  selection_runs=4, eval_runs=6),
    "medium": dict(T=600, points=64, global_runs=48, top=2, steps=12, refine_runs=16,
                   selection_runs=192, eval_runs=400),
    "full": dict(T=600, points=160, global_runs=96, top=2, steps=20, refine_runs=32,
                 selection_runs=576, eval_runs=1000),
}
cfg = SIZES[SIZE]
T = cfg.pop("T")
eval_runs = cfg.pop("eval_runs")
family = families.mixed(0.5, T)
print("size:", SIZE, cfg)""",
    ),
    (
        "md",
        """## The search

Two UKF structures (the paper's window statistic with a minimum on-time of 2, and the EWMA
statistic of signed normalised innovations) and the IMM, each over its full ranges.""",
    ),
    (
        "code",
        """structures = [UKF(min_on=2), UKF(statistic="ewma"), IMM()]
res = tune.search(structures, family, num_samples=T, progress=False, **cfg)
for c in res.candidates[:6]:
    print(f"{c.filter.kind} {getattr(c.filter, 'statistic', '-'):6s} {c.stage:8s} "
          f"selection mean delay {c.selection.delays.mean:6.1f}  objective {c.objective:7.1f}")
print("cost (trajectory-steps):", {k: f"{v:.3g}" for k, v in res.cost.items()},
      f"; a plain grid at the winner's resolution: {res.grid_equivalent:.3g}")""",
    ),
    ("md", "## The global landscape over the full ranges, with the refinement paths"),
    (
        "code",
        """fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True)
for ax, lands in zip(axes, res.landscape[:2]):
    names = [a.key for a in lands["axes"]]
    i, j = names.index("fudge"), names.index("threshold")
    mean = np.array([m.delays.mean for m in lands["metrics"]])
    feasible = lands["objective"] <= mean + 1e-9  # no constraint penalty
    sc = ax.scatter(lands["points"][feasible, i], lands["points"][feasible, j],
                    c=mean[feasible], cmap="viridis_r", s=28,
                    norm=plt.matplotlib.colors.LogNorm())
    ax.scatter(lands["points"][~feasible, i], lands["points"][~feasible, j], marker="x",
               c="0.6", s=18, label="violates a constraint")
    fig.colorbar(sc, ax=ax, label="hard mean delay (samples)")
    first = True
    for r in res.refinements:
        if getattr(r.filter, "filter", r.filter) == lands["filter"]:
            ax.plot(r.path["fudge"], r.path["threshold"], "r.-", lw=1, ms=3,
                    label="gradient refinement" if first else None)
            ax.plot(r.path["fudge"][-1], r.path["threshold"][-1], "r*", ms=12,
                    label="refined setting (end of path)" if first else None)
            first = False
    ax.plot(10.0, lands["filter"].default_params().threshold, "wo", mec="k", label="paper")
    ax.set_xscale("log"); ax.set_yscale("log")
    ax.set_xlabel("fudge f"); ax.set_ylabel("threshold c")
    ax.set_title(f"{lands['filter'].statistic} statistic, min_on {lands['filter'].min_on}")
    ax.legend(loc="upper left", fontsize=8)""",
    ),
    (
        "code",
        """lands = res.landscape[2]
names = [a.key for a in lands["axes"]]
i, j = names.index("rate_up"), names.index("sigma_w_high")
fig, ax = plt.subplots(figsize=(6, 4.5), constrained_layout=True)
mean = np.array([m.delays.mean for m in lands["metrics"]])
feasible = lands["objective"] <= mean + 1e-9
sc = ax.scatter(lands["points"][feasible, i], lands["points"][feasible, j], c=mean[feasible],
                cmap="viridis_r", s=28, norm=plt.matplotlib.colors.LogNorm())
ax.scatter(lands["points"][~feasible, i], lands["points"][~feasible, j], marker="x", c="0.6",
           s=18, label="violates a constraint")
fig.colorbar(sc, ax=ax, label="hard mean delay (samples)")
first = True
for r in res.refinements:
    if r.filter == lands["filter"]:
        ax.plot(r.path["rate_up"], r.path["sigma_w_high"], "r.-", lw=1, ms=3,
                label="gradient refinement" if first else None)
        ax.plot(r.path["rate_up"][-1], r.path["sigma_w_high"][-1], "r*", ms=12,
                label="refined setting (end of path)" if first else None)
        first = False
ax.legend(fontsize=8)
ax.set_xscale("log"); ax.set_yscale("log")
ax.set_xlabel("rate quiet -> high (1/s)"); ax.set_ylabel("sigma_w of the high-noise model")
ax.set_title("IMM")""",
    ),
    ("md", "## Held-out evaluation against the paper's defaults and the clairvoyant bound"),
    (
        "code",
        """held_out = jax.random.fold_in(jax.random.PRNGKey(0), tuning_study.HELD_OUT_SALT)
bound, cells, _ = tuning_study.clairvoyant_bound(held_out, family, num_runs=eval_runs,
                                                  num_samples=T, margins=(0, 2), progress=False)
labelled = {"default": (UKF(), UKF().default_params()), "clairvoyant": bound,
            "search winner": (res.best.filter, res.best.params)}
ev = tuning_study.evaluate(held_out, family, labelled, num_runs=eval_runs, num_samples=T,
                           progress=False)
print(tuning_study.format_table(ev))""",
    ),
    ("md", "## Held-out convergence delays (hard metric)"),
    (
        "code",
        """fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), constrained_layout=True)
man = np.asarray(ev["default"]["maneuvering_mask"])
for ax, mask, title in ((axes[0], ~man, "straight targets"), (axes[1], man, "manoeuvring")):
    bins = np.linspace(0, T, 61)
    for n_label, label in enumerate(ev):  # distinct styles: coinciding histograms stay visible
        d = np.asarray(ev[label]["delays"])[mask]
        ax.hist(d, bins=bins, histtype="step", label=label, ls=("-", "--", ":")[n_label % 3],
                lw=2.0 - 0.5 * n_label)
    ax.set_yscale("log"); ax.set_xlabel("total convergence delay (samples)"); ax.set_title(title)
    ax.set_ylabel("runs"); ax.legend(fontsize=8)""",
    ),
    ("md", "## Scenario 2: errors against sample, paper defaults and the search winner"),
    (
        "code",
        """onset = 300 if T >= 600 else T // 2
scen = scenario.scenario2(maneuver_onset=onset)
key = jax.random.PRNGKey(7)
fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True, constrained_layout=True)
names = ("course (deg)", "speed (m/s)", "elevation (deg)")
bounds = (3.0, 1.0, 1.0)
for label in ("default", "search winner"):
    filt, params = labelled[label]
    out, (truth, meas, est, info) = drivers.simulate_and_summarise(
        filt.with_gate("hard"), key, scen, params, T, return_history=True)
    err = metrics.errors(truth.state, est.x)
    series = (np.degrees(err.course), np.asarray(err.speed), np.degrees(err.elevation))
    k = np.arange(1, T + 1)
    for ax, e in zip(axes, series):
        ax.plot(k[2:], e[2:], lw=0.8, label=f"{label} (total conv. sample "
                f"{int(out.convergence_sample[3])})")
for ax, n, b in zip(axes, names, bounds):
    ax.axhline(b, color="k", ls=":", label=f"acceptance bound ({b:g})")
    ax.axvline(onset, color="grey", ls="--", label=f"manoeuvre onset (sample {onset})")
    ax.set_ylabel(n); ax.set_yscale("log")
    ax.yaxis.set_major_formatter(plt.matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.legend(fontsize=7, loc="upper right")
axes[-1].set_xlabel("sample")""",
    ),
    (
        "md",
        """## Reading the results

The global design spans the full ranges, so the basin around f = 10^6 that a gradient from the
paper's values never reaches is found by the bank itself; the refinement then polishes the best
cells on the soft loss. The selection runs and the held-out runs are distinct: the table above
is measured on trajectories neither stage saw. The README's tuning section has the figures of
the full study (`jaxtma tune --study full`).""",
    ),
]


def main():
    nb = nbf.v4.new_notebook()
    nb.cells = [
        nbf.v4.new_markdown_cell(s) if kind == "md" else nbf.v4.new_code_cell(s)
        for kind, s in CELLS
    ]
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    path = Path(__file__).with_name("tune_noise.ipynb")
    nbf.write(nb, path)
    print(path)


if __name__ == "__main__":
    main()

"""Generate ``notebooks/tune_noise.ipynb`` (run: ``python notebooks/build_notebook.py``).

The notebook's size is set at run time by ``JAXTMA_NB_SIZE`` = ``small`` (seconds; the tests),
``medium`` or ``full`` (the committed outputs; several minutes on a 2-core CPU).
"""

from pathlib import Path

import nbformat as nbf

CELLS = [
    (
        "md",
        """# Tuning the manoeuvre detector by gradient descent

The paper fixes the fudge factor at 10 and leaves the chi-square threshold unsaid. Here
`jaxtma.tune` learns both (and, optionally, the process noise `sigma_w` and the UKF's `alpha`)
by gradient descent on a relaxed loss, the mean **soft convergence delay** of a batch of
trajectories from a family mixing straight and manoeuvring targets, filtered with the **soft
gate**. Everything is then judged on **held-out** trajectories with the **hard** filter and the
**hard** metric, against the paper's defaults and against the best cell of a grid search run as
a filter bank.

Size: environment variable `JAXTMA_NB_SIZE` = `small` (used by the tests), `medium`, `full`.""",
    ),
    (
        "code",
        """import os
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from jaxtma import families, metrics, scenario, tune, tuning_study
from jaxtma.filters import UKF, Vmapped, base
from jaxtma.params import make_params

SIZE = os.environ.get("JAXTMA_NB_SIZE", "full")
SIZES = {
    "small": dict(num_samples=60, runs=2, steps=2, grid_size=2, grid_runs=2, eval_runs=4,
                  extra=()),
    "medium": dict(num_samples=600, runs=16, steps=20, grid_size=8, grid_runs=16,
                   eval_runs=256, extra=("sigma_w", "alpha")),
    "full": dict(num_samples=600, runs=32, steps=40, grid_size=16, grid_runs=32,
                 eval_runs=1000, extra=("sigma_w", "alpha")),
}
cfg = SIZES[SIZE]
T = cfg["num_samples"]
family = families.mixed(0.5, T)
settings = tune.LossSettings(temperature_scale=50.0, horizon=None)
print("size:", SIZE, cfg)""",
    ),
    (
        "md",
        """## Tune, grid-search, evaluate

`tune.study` runs the optax loop (Adam, gradient clipping, cosine learning-rate decay, fresh
batches each step, forward-mode gradients), the grid (hard filter on the training seeds, and
the soft loss on the same cells for the rank correlation) and the held-out evaluation.""",
    ),
    (
        "code",
        """res = tuning_study.study(UKF(), grad_filter=Vmapped(UKF()), family=family,
                         settings=settings, progress=False, **cfg)
print(tuning_study.format_table(res.evaluation, res.compute))
for name, c in res.comparisons.items():
    print(f"{name:<15} {c['mean_diff']:+7.2f} ± {c['mean_diff_se']:.2f} samples "
          f"({100 * c['relative']:+.1f} %)")
print("Spearman(soft, hard) over the grid:", round(res.grid.spearman, 3))
print("gradient cost (forward passes):", round(res.tuned.grad_cost, 2))""",
    ),
    ("md", "## Landscape: hard metric and soft loss over the grid, with the optimiser's path"),
    (
        "code",
        """g = res.grid
fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
for ax, data, title in ((axes[0], g.hard, "hard mean total delay (hard gate)"),
                        (axes[1], g.soft, "soft loss (soft gate, soft delay)")):
    m = ax.pcolormesh(g.axes[1], g.axes[0], data, shading="nearest", cmap="viridis",
                      norm=plt.matplotlib.colors.LogNorm())
    fig.colorbar(m, ax=ax, label="samples")
    ax.set_yscale("log")
    ax.plot(res.tuned.path["threshold"], res.tuned.path["fudge"], "w.-", lw=1, ms=3,
            label="optimiser path")
    ax.plot(res.tuned.path["threshold"][0], res.tuned.path["fudge"][0], "wo", label="start")
    ax.plot(g.best["threshold"], g.best["fudge"], "r*", ms=12, label="grid best")
    ax.set_xlabel("threshold c"); ax.set_ylabel("fudge f"); ax.set_title(title)
axes[0].legend(loc="lower right", fontsize=8)""",
    ),
    ("md", "## Loss curve"),
    (
        "code",
        """fig, ax = plt.subplots(figsize=(7, 3.5))
ax.plot(res.tuned.loss, label="fudge, threshold")
if res.tuned_extra is not None:
    ax.plot(res.tuned_extra.loss, label="+ sigma_w, alpha")
ax.set_xlabel("step"); ax.set_ylabel("soft mean delay (training batch)"); ax.legend()""",
    ),
    ("md", "## Held-out convergence delays before and after tuning (hard metric)"),
    (
        "code",
        """ev = res.evaluation
fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), constrained_layout=True)
man = np.asarray(ev["default"]["maneuvering_mask"])
for ax, mask, title in ((axes[0], ~man, "straight targets"), (axes[1], man, "manoeuvring")):
    bins = np.linspace(0, T, 61)
    for label in ev:
        d = np.asarray(ev[label]["delays"])[mask]
        ax.hist(d, bins=bins, histtype="step", label=label)
    ax.set_yscale("log"); ax.set_xlabel("total convergence delay (samples)"); ax.set_title(title)
axes[0].legend()""",
    ),
    ("md", "## Scenario 2: errors against sample with default and tuned settings"),
    (
        "code",
        """onset = 300 if T >= 600 else T // 2
scen = scenario.scenario2(maneuver_onset=onset)
key = jax.random.PRNGKey(7)
fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True, constrained_layout=True)
names = ("course (deg)", "speed (m/s)", "elevation (deg)")
bounds = (3.0, 1.0, 1.0)
for label, params in (("default", make_params()), ("tuned", res.tuned.params)):
    out, (truth, meas, est, info) = base.simulate_and_summarise(UKF(), key, scen, params, T,
                                                                return_history=True)
    err = metrics.errors(truth.state, est.x)
    series = (np.degrees(err.course), np.asarray(err.speed), np.degrees(err.elevation))
    k = np.arange(1, T + 1)
    for ax, e in zip(axes, series):
        ax.plot(k[2:], e[2:], lw=0.8, label=f"{label} (total conv. sample "
                f"{int(out.convergence_sample[3])})")
for ax, n, b in zip(axes, names, bounds):
    ax.axhline(b, color="k", ls=":"); ax.axvline(onset, color="grey", ls="--")
    ax.set_ylabel(n); ax.set_yscale("log")
axes[0].legend(fontsize=8); axes[-1].set_xlabel("sample")""",
    ),
    (
        "md",
        """## Reading the results

The tuned settings are judged only on held-out trajectories with the hard gate and the hard
metric; all settings see the same trajectories, so differences are paired (standard errors in
the comparison lines above). The compute column counts trajectory-steps of filtering, a
gradient at its measured cost in forward passes. See the README's tuning section for the
figures of the full run and what they say.""",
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

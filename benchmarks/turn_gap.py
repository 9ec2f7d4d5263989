"""Where the tuned mixed IMM's delay sits: schedules told the onset, the end, or both (issue 16).

The `tuned-mixed` preset (the mixed IMM) is 3.9 samples of mean delay short of the clairvoyant
inflation bound on the `mixed` family, all of it in the manoeuvring runs. This script asks
which knowledge the bound's advantage comes from, on the manoeuvring runs among the tuning
study's held-out `mixed` runs (seed 0: the study's held-out key, ``HELD_OUT_SALT``), with the
hard metric (mean delay after the onset, in samples). Each row is told something the filter
is not, and its settings are the best of a small grid chosen on these very runs, as the
study's bounds are:

* ``tuned-mixed``: the shipped preset, told nothing.
* ``IMM re-run from the onset``: the same IMM restarted at the true onset from its own state,
  with the CT mode's probability set to 0.9 and its turn rate to 0 with a std of 3 deg/s:
  detection made perfect.
* ``inflation, told onset + end``: the UKF with Q x f over the true manoeuvre plus m samples:
  the clairvoyant inflation bound's schedule (``tuning_study.clairvoyant_bound``).
* ``inflation, told the onset``: the previous row's f and sigma_w from the true onset, but
  ending a samples after the IMM's own detection (its first gate after the onset; the best a
  of 0, 3, 6): the end not known.
* ``CT-UKF, told onset + end``: a CT-UKF started at the true onset from the IMM's estimate, the
  turn rate 0 with a std of 3 deg/s, reset to 0 (std 1e-6 rad/s) m samples after the true end.

Run: ``python benchmarks/turn_gap.py [--runs 1000]`` (about 90 s on 2 cores). It uses the
filters' private step functions to restart them mid-run; nothing in the library depends on it.
"""

from __future__ import annotations

import argparse
import itertools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from jaxtma import detect, families, io, metrics, montecarlo  # noqa: E402
from jaxtma import scenario as scenario_lib  # noqa: E402
from jaxtma.experiments import tuning_study  # noqa: E402
from jaxtma.filters import CTUKF, UKF, ct_ukf  # noqa: E402
from jaxtma.filters import mixed_imm as mixed  # noqa: E402

T = 600
F64 = jnp.float64


def delays(scen, truth, x):
    """Hard total delay after the onset, per run."""
    err = jax.vmap(metrics.errors)(truth.state, x)
    conv = jax.vmap(metrics.convergence)(err, scen.maneuver_onset)
    return np.asarray(conv.sample[..., 3] - scen.maneuver_onset, float)


def imm_with_states(filt, params, meas):
    """The mixed IMM over one run, with its carry after every sample."""

    def step(state, inputs):
        new, out = mixed._mixed_step(params, filt, state, inputs)
        return new, (new, out[0], out[1].gate)

    xs = (meas.time.astype(F64), meas.z, meas.observer_position)
    _, (states, est, gate) = jax.lax.scan(step, mixed._initial_state(params, filt, F64), xs)
    return states, est, gate


def restarted_scan(step, initial, injected, start, meas, extra=None):
    """Scan ``step`` over a run, replacing the carry by ``injected`` before index ``start``."""

    def body(state, inputs):
        t, rest = inputs[0], inputs[1:]
        state = jax.tree_util.tree_map(lambda a, b: jnp.where(t == start, a, b), injected, state)
        return step(t, state, rest)

    xs = (jnp.arange(T), meas.time.astype(F64), meas.z, meas.observer_position)
    return jax.lax.scan(body, initial, xs)[1]


def imm_rerun(filt, params, meas, states, start, mu_ct, omega_std):
    """The mixed IMM restarted before index ``start`` from its own carry, the CT mode favoured."""
    at = jax.tree_util.tree_map(lambda a: a[start - 1], states)
    x_ct = at.x[1].at[6].set(0.0)
    P_ct = at.P[1].at[6, :].set(0.0).at[:, 6].set(0.0).at[6, 6].set(omega_std**2)
    mu = jnp.zeros_like(at.mu).at[0].set(1.0 - mu_ct).at[1].set(mu_ct)
    injected = at._replace(x=(at.x[0], x_ct, *at.x[2:]), P=(at.P[0], P_ct, *at.P[2:]), mu=mu)

    def step(t, state, inputs):
        new, out = mixed._mixed_step(params, filt, state, inputs)
        return new, out[0].x

    initial = mixed._initial_state(params, filt, F64)
    return restarted_scan(step, initial, injected, start, meas)


def ct_told(cfg, params, meas, states, est, start, stop, omega_std):
    """A CT-UKF from the IMM's estimate before index ``start``; its turn rate reset at ``stop``."""
    x7, P7 = ct_ukf.augment(est.x[start - 1], est.P[start - 1], 0.0, omega_std**2)
    track = jax.tree_util.tree_map(lambda a: a[start - 1], states.track)
    injected = ct_ukf.CTState(x7, P7, detect.initial_detector(cfg, F64), track)

    def step(t, state, inputs):
        reset_x = state.x.at[6].set(0.0)
        reset_P = state.P.at[6, :].set(0.0).at[:, 6].set(0.0).at[6, 6].set(1e-12)
        state = state._replace(
            x=jnp.where(t == stop, reset_x, state.x), P=jnp.where(t == stop, reset_P, state.P)
        )
        gate = jnp.zeros((), F64)  # no inflation: the model carries the turn
        new, out = ct_ukf.ct_step(cfg, params, state, (*inputs, gate))
        return new, out[0].x

    return restarted_scan(step, ct_ukf.initial_ct_state(cfg, F64), injected, start, meas)


def main(argv=None):
    """Print the table (module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000, help="held-out runs (about half turn)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    family = families.get_family("mixed", T, F64)
    key = jax.random.fold_in(jax.random.PRNGKey(0), tuning_study.HELD_OUT_SALT)
    keys = montecarlo.trajectory_keys(key, 0, args.runs)
    scen, truth, meas = jax.jit(lambda k: montecarlo.draw(k, family, T))(keys)
    turning = np.asarray(jax.vmap(scenario_lib.has_maneuver)(scen))
    pick = lambda tree: jax.tree_util.tree_map(lambda a: a[turning], tree)  # noqa: E731
    scen, truth, meas = pick(scen), pick(truth), pick(meas)
    onset, end = jax.vmap(scenario_lib.maneuver_window)(scen)
    print(f"{int(turning.sum())} manoeuvring runs of {args.runs} (held-out, seed 0)", flush=True)

    filt, params = io.load_preset("tuned-mixed", dtype=F64)
    states, est, gate = jax.jit(jax.vmap(lambda m: imm_with_states(filt, params, m)))(meas)
    k = np.arange(1, T + 1)
    on_after = (np.asarray(gate) > 0.5) & (k[None, :] >= np.asarray(onset)[:, None])
    detected = np.where(on_after.any(1), on_after.argmax(1) + 1, T)
    rows = [("tuned-mixed (mixed IMM)", delays(scen, truth, est.x), "")]

    f = jax.jit(jax.vmap(imm_rerun, in_axes=(None, None, 0, 0, 0, None, None)), static_argnums=0)
    x = f(filt, params, meas, states, onset - 1, 0.9, math.radians(3.0))
    rows.append(("IMM re-run from the onset", delays(scen, truth, x), "told the onset"))

    ukf = UKF(gate_source="truth")

    def gated(p, m, first, last):  # Q x f for the predictions into samples first+1 .. last
        g = ((k >= first) & (k < last)).astype(F64)
        return ukf.run(p, m, gates=g)[0].x

    g = jax.jit(jax.vmap(gated, in_axes=(None, 0, 0, 0)))
    best_told = None
    for fudge, sw, m in itertools.product((1e3, 1e4), (0.01, 0.015, 0.02), (0, 2, 5)):
        p = ukf.make_params(dtype=F64, fudge=fudge, sigma_w=sw)
        d = delays(scen, truth, g(p, meas, onset, end + m))
        if best_told is None or d.mean() < best_told[0].mean():
            best_told = (d, f"f {fudge:g}, sigma_w {sw}, m {m}", p)
    rows.append(("inflation, told onset + end", best_told[0], best_told[1]))
    best = None
    for a in (0, 3, 6):
        d = delays(scen, truth, g(best_told[2], meas, onset, jnp.asarray(detected) + a))
        if best is None or d.mean() < best[0].mean():
            best = (d, f"as above, to detection + {a}")
    rows.append(("inflation, told the onset", *best))

    cfg = CTUKF()
    h = jax.jit(jax.vmap(ct_told, in_axes=(None, None, 0, 0, 0, 0, 0, None)), static_argnums=0)
    best = None
    for sw, so, m in itertools.product((0.005, 0.01), (0.001, 0.003), (0, 1, 2, 3)):
        p = cfg.make_params(dtype=F64, sigma_w=sw, sigma_omega_deg_s2=so, fudge=1.0)
        x = h(cfg, p, meas, states, est, onset - 1, end - 1 + m, math.radians(3.0))
        d = delays(scen, truth, x)
        if best is None or d.mean() < best[0].mean():
            best = (d, f"sigma_w {sw}, sigma_omega {so} deg/s^2, m {m}")
    rows.append(("CT-UKF, told onset + end", *best))

    print(f"\n{'row':30s} {'mean delay':>12s} {'median':>7s}  setting")
    for name, d, note in rows:
        se = d.std(ddof=1) / math.sqrt(len(d))
        print(f"{name:30s} {d.mean():6.1f} ± {se:3.1f} {np.median(d):7.1f}  {note}")
    print(
        f"\nIMM detection: median {np.median(detected - np.asarray(onset)):.0f} samples after "
        f"the onset; turn length: median {np.median(np.asarray(end - onset)):.0f} samples"
    )
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()

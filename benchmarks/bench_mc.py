"""Monte Carlo throughput benchmark of jaxtma's fast UKF kernel (see benchmarks/README.md).

Measures, in one run on this machine:

* the fast kernel (``UKF().summaries``, :mod:`jaxtma.filters.fast_ukf`: simulate + filter +
  online summary) in trajectory-steps per second for N in {1e3, 1e4, 1e5} at T = 600,
  float64 and float32, run in blocks of ``--block`` trajectories; compile time (first call)
  separate from the steady state (the best of the following calls);
* the straightforward formulation, ``jax.jit(jax.vmap(simulate_and_summarise))``
  (``Vmapped(UKF())``: the reference UKF + summary), at ``--baseline-n`` trajectories,
  normalised per trajectory-step;
* filterpy's ``UnscentedKalmanFilter`` in a per-trajectory Python loop on a few trajectories
  (MerweScaledSigmaPoints with the same alpha, beta, kappa; bearing-wrapping residual; fixed Q:
  filterpy has no manoeuvre detector, so it runs the UKF alone);
* the cost of one gradient step of a mean soft-convergence loss (forward-mode over 2 and 4
  parameters, reverse mode) against the forward pass alone;
* sharding over 2 host devices with ``montecarlo.run`` in a subprocess
  (``XLA_FLAGS=--xla_force_host_platform_device_count=2``), against 1 device;
* ``--million``: 1,000,000 x 600 in float64 through ``montecarlo.run``, wall time, peak memory,
  non-finite count.

Peak memory is the process's peak resident set size, ``VmHWM`` from ``/proc/self/status``
(equal to ``ru_maxrss``): XLA's buffers are not visible to ``tracemalloc``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

from jaxtma.runtime import avoid_cpu_scheduler_deadlock

# Before jax starts its CPU backend: large batched programs hung here without it.
avoid_cpu_scheduler_deadlock()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxtma import montecarlo, scenario  # noqa: E402
from jaxtma.filters import UKF, base, ukf  # noqa: E402
from jaxtma.params import FilterConfig, make_params  # noqa: E402

T = 600


def peak_rss_mib() -> float:
    """Peak resident set size of this process (VmHWM), MiB."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def _batch_scenarios(sc, n):
    return jax.tree_util.tree_map(lambda leaf: jnp.broadcast_to(leaf, (n,) + leaf.shape), sc)


def bench_fast(n, dtype, block, repeats, config):
    """Fast kernel over n trajectories of scenario 2 in blocks; returns a result row."""
    block = min(block, n)
    nblocks = -(-n // block)
    sc = _batch_scenarios(scenario.scenario2(dtype=dtype), block)
    params = make_params(dtype=dtype)
    base = jax.random.PRNGKey(0)
    filt = UKF(*config)
    fn = jax.jit(lambda k, s, p: filt.summaries(k, s, p, T))
    t0 = time.perf_counter()
    c0 = time.process_time()
    compiled = fn.lower(montecarlo.trajectory_keys(base, 0, block), sc, params).compile()
    compile_s = time.perf_counter() - t0
    compile_cpu = time.process_time() - c0

    def one_pass():
        nonfinite = 0
        outs = []
        for b in range(nblocks):
            out = compiled(montecarlo.trajectory_keys(base, b * block, block), sc, params)
            outs.append(out.nonfinite)
        for o in outs:
            nonfinite += int(np.sum(np.asarray(o)))
        return nonfinite

    one_pass()  # first call (warm-up) after compilation
    times, cpus = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        c = time.process_time()
        nonfinite = one_pass()
        times.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    best = min(times)
    steps = nblocks * block * T
    return dict(
        kind="fast",
        dtype=np.dtype(dtype).name,
        n=nblocks * block,
        block=block,
        compile_s=compile_s,
        compile_cpu_s=compile_cpu,
        run_s=best,
        run_cpu_s=cpus[int(np.argmin(times))],
        tsteps_per_s=steps / best,
        nonfinite=nonfinite,
        peak_rss_mib=peak_rss_mib(),
        load=load(),
    )


def bench_reference(n, dtype, repeats, config):
    """The straightforward formulation: jit(vmap(run_one)) over n trajectories."""
    sc = _batch_scenarios(scenario.scenario2(dtype=dtype), n)
    params = make_params(dtype=dtype)
    keys = montecarlo.trajectory_keys(jax.random.PRNGKey(0), 0, n)
    filt = UKF(*config)
    fn = jax.jit(
        jax.vmap(
            lambda k, s, p: base.simulate_and_summarise(filt, k, s, p, T), in_axes=(0, 0, None)
        )
    )
    t0 = time.perf_counter()
    compiled = fn.lower(keys, sc, params).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(keys, sc, params))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(keys, sc, params))
        times.append(time.perf_counter() - t)
    best = min(times)
    return dict(
        kind="reference (jit(vmap(run_one)))",
        dtype=np.dtype(dtype).name,
        n=n,
        block=n,
        compile_s=compile_s,
        run_s=best,
        tsteps_per_s=n * T / best,
        peak_rss_mib=peak_rss_mib(),
        load=load(),
    )


def bench_filterpy(n):
    """filterpy's UKF in a Python loop over n trajectories of scenario 2 (UKF only)."""
    try:
        from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
    except ImportError:
        return None
    from jaxtma import models

    p = make_params()
    sw = float(p.sigma_w)
    R = np.diag(
        [float(p.sigma_range) ** 2, float(p.sigma_bearing) ** 2, float(p.sigma_elevation) ** 2]
    )
    keys = montecarlo.trajectory_keys(jax.random.PRNGKey(0), 0, n)
    sims = [scenario.simulate(k, scenario.scenario2(), T) for k in keys]

    def wrap(a):
        return (a + np.pi) % (2 * np.pi) - np.pi

    def hx(x):
        r = x[3:]
        h = np.hypot(r[0], r[1])
        return np.array([np.sqrt(h * h + r[2] ** 2), np.arctan2(r[0], r[1]), np.arctan2(h, r[2])])

    def residual_z(a, b):
        d = a - b
        d[1] = wrap(d[1])
        return d

    def fx(x, dt, disp=None):
        out = x.copy()
        out[3:] = x[3:] + dt * x[:3] - (0.0 if disp is None else disp)
        return out

    Q = np.asarray(models.process_noise(1.0, sw))
    steps = 0
    t = time.perf_counter()
    for _, meas in sims:
        z = np.asarray(meas.z)
        obs = np.asarray(meas.observer_position)
        points = MerweScaledSigmaPoints(
            6, alpha=float(p.alpha), beta=float(p.beta), kappa=float(p.kappa)
        )
        f = UnscentedKalmanFilter(
            dim_x=6, dim_z=3, dt=1.0, hx=hx, fx=fx, points=points, residual_z=residual_z
        )
        x0, P0 = ukf.initial_state(
            jnp.asarray(z[0]), jnp.asarray(z[1]), jnp.asarray(obs[0]), jnp.asarray(obs[1]), 1.0, p
        )
        f.x, f.P, f.Q, f.R = np.array(x0), np.array(P0), Q, R
        for k in range(2, T):
            f.predict(disp=obs[k] - obs[k - 1])
            f.update(z[k])
            steps += 1
    dt = time.perf_counter() - t
    return dict(
        kind="filterpy UKF (Python loop, no detector)",
        dtype="float64",
        n=n,
        block=1,
        run_s=dt,
        tsteps_per_s=steps / dt,
        load=load(),
    )


def bench_gradient(n, repeats):
    """Forward pass vs jvp (2, 4 params) vs grad of a mean soft-convergence delay loss."""
    config = FilterConfig(gate="soft")
    sc = _batch_scenarios(scenario.scenario2(), n)
    keys = montecarlo.trajectory_keys(jax.random.PRNGKey(0), 0, n)
    base = make_params()
    names = ("fudge", "threshold", "sigma_w", "gate_temperature")

    def loss(theta):
        params = base._replace(**{k: theta[i] for i, k in enumerate(names)})
        s = UKF(*config).summaries(keys, sc, params, T)
        return jnp.mean(s.soft_convergence[:, 3] - s.k0)

    theta = jnp.array([10.0, 30.578, 0.04, 1.0])

    def jvp_k(k):
        def f(th):
            basis = jnp.eye(4)[:k]
            return jax.vmap(lambda v: jax.jvp(loss, (th,), (v,))[1])(basis)

        return f

    fns = {
        "forward": loss,
        "jvp 2 params": jvp_k(2),
        "jvp 4 params": jvp_k(4),
        "grad (reverse)": jax.grad(loss),
    }
    rows = []
    for name, f in fns.items():
        jf = jax.jit(f)
        t0 = time.perf_counter()
        c = jf.lower(theta).compile()
        comp = time.perf_counter() - t0
        jax.block_until_ready(c(theta))
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            out = jax.block_until_ready(c(theta))
            times.append(time.perf_counter() - t)
        rows.append(
            dict(
                kind=f"gradient: {name}",
                dtype="float64",
                n=n,
                compile_s=comp,
                run_s=min(times),
                finite=bool(np.all(np.isfinite(np.asarray(out)))),
                peak_rss_mib=peak_rss_mib(),
                load=load(),
            )
        )
    fwd = rows[0]["run_s"]
    for r in rows:
        r["cost_in_forward_passes"] = r["run_s"] / fwd
    return rows


def shard_child(n, devices, block):
    """Runs in a subprocess: montecarlo.run over `devices` host devices (fast backend)."""
    from jaxtma import families

    devs = jax.devices()[:devices]
    bank = make_params()
    kw = dict(block_size=block, progress=False, devices=devs, dtype="float64")
    key = jax.random.PRNGKey(0)
    t = time.perf_counter()
    montecarlo.run(key, families.scenario2, UKF(), bank, T, n, **kw)
    first = time.perf_counter() - t
    t = time.perf_counter()
    res = montecarlo.run(key, families.scenario2, UKF(), bank, T, n, **kw)
    wall = time.perf_counter() - t
    print(
        json.dumps(
            dict(
                kind=f"montecarlo.run, {devices} device(s)",
                dtype="float64",
                n=n,
                block=block,
                compile_s=first - wall,
                run_s=wall,
                tsteps_per_s=n * T / wall,
                devices=len(devs),
                nonfinite=int(np.sum(res.summary.nonfinite)),
                peak_rss_mib=peak_rss_mib(),
                load=load(),
            )
        )
    )


def bench_shard(n, block):
    rows = []
    for d in (1, 2):
        env = dict(os.environ)
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
        ).strip()
        env["PYTHONPATH"] = os.pathsep.join(
            [os.path.dirname(os.path.dirname(os.path.abspath(__file__)))]
            + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])
        )
        cmd = [
            sys.executable,
            os.path.abspath(__file__),
            "--_shard-child",
            str(n),
            str(d),
            str(block if d == 1 else block // 2),
        ]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if out.returncode != 0:
            log(out.stderr[-2000:])
            rows.append(dict(kind=f"montecarlo.run, {d} device(s)", error=out.stderr[-300:]))
            continue
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    return rows


def bench_million(block):
    from jaxtma import families

    n = 1_000_000
    t = time.perf_counter()
    res = montecarlo.run(
        jax.random.PRNGKey(0),
        families.paper,
        UKF(),
        make_params(),
        T,
        n,
        block_size=block,
        progress=True,
        dtype="float64",
    )
    wall = time.perf_counter() - t
    s = res.summary
    nonfinite = int(np.sum(s.nonfinite))
    bad = sum(int(np.sum(~np.isfinite(np.asarray(v, dtype=np.float64)))) for v in s)
    return dict(
        kind="million (montecarlo.run, paper family)",
        dtype="float64",
        n=n,
        block=res.block_size,
        devices=res.num_devices,
        run_s=wall,
        compile_s=res.compile_time_s,
        tsteps_per_s=n * T / wall,
        nonfinite=nonfinite,
        nonfinite_summary_values=bad,
        peak_rss_mib=peak_rss_mib(),
        load=load(),
    )


def fmt_row(r):
    def g(key, f="{:.2f}"):
        v = r.get(key)
        return "" if v is None else f.format(v)

    return (
        f"{r['kind'][:44]:44s} {r.get('dtype', ''):8s} {r.get('n', ''):>8} "
        f"{g('compile_s'):>8} {g('run_s', '{:.3f}'):>9} "
        f"{g('tsteps_per_s', '{:,.0f}'):>12} {g('peak_rss_mib', '{:.0f}'):>8}"
    )


def print_table(rows):
    print(
        f"{'what':44s} {'dtype':8s} {'N':>8} {'compile':>8} {'run s':>9} "
        f"{'tsteps/s':>12} {'peakMiB':>8}"
    )
    for r in rows:
        if "error" in r:
            print(f"{r['kind']:44s} ERROR {r['error'][:60]}")
        else:
            print(fmt_row(r))


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for dtype in ("float64", "float32"):
        pts = sorted(
            (r["n"], r["tsteps_per_s"])
            for r in rows
            if r.get("kind") == "fast" and r.get("dtype") == dtype
        )
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=f"fast kernel, {dtype}")
    for r in rows:
        if r.get("kind", "").startswith(("reference", "filterpy", "montecarlo.run")) and (
            "tsteps_per_s" in r
        ):
            ax.plot([r["n"]], [r["tsteps_per_s"]], "s", label=f"{r['kind']} {r['dtype']}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("trajectories N (T = 600)")
    ax.set_ylabel("trajectory-steps / s")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, under 2 minutes")
    ap.add_argument("--million", action="store_true", help="1e6 x 600 float64 via montecarlo.run")
    ap.add_argument("--json", help="write the results as JSON")
    ap.add_argument("--png", help="write throughput against N as a PNG")
    ap.add_argument("--block", type=int, default=2000, help="trajectories per compiled block")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument(
        "--skip", default="", help="comma list of: fast,reference,filterpy,gradient,shard"
    )
    ap.add_argument("--sizes", default=None, help="comma list of N for the fast kernel")
    ap.add_argument("--baseline-n", type=int, default=None, help="N of the reference baseline")
    ap.add_argument("--gradient-n", type=int, default=None, help="N of the gradient step")
    ap.add_argument("--_shard-child", nargs=3, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._shard_child:
        shard_child(*args._shard_child)
        return 0

    skip = set(filter(None, args.skip.split(",")))
    quick = args.quick
    repeats = args.repeats or (1 if quick else 3)
    config = FilterConfig()
    rows = []
    log(f"jax {jax.__version__}, {jax.devices()[0].platform}, load {load()}")
    if args.million:
        log("million: 1,000,000 x 600, float64, montecarlo.run (fast backend)")
        rows.append(bench_million(args.block))
    else:
        sizes = (1000,) if quick else (1000, 10_000, 100_000)
        if args.sizes:
            sizes = tuple(int(v) for v in args.sizes.split(","))
        if "fast" not in skip:
            for dtype in (jnp.float64, jnp.float32):
                for n in sizes:
                    log(f"fast {np.dtype(dtype).name} N={n}")
                    rows.append(bench_fast(n, dtype, args.block, repeats, config))
        if "reference" not in skip:
            n = args.baseline_n or (500 if quick else 10_000)
            log(f"reference N={n}")
            rows.append(bench_reference(n, jnp.float64, repeats, config))
        if "filterpy" not in skip:
            log("filterpy")
            r = bench_filterpy(3 if quick else 10)
            if r is not None:
                rows.append(r)
        if "gradient" not in skip and not quick:
            log("gradient")
            rows.extend(bench_gradient(args.gradient_n or 500, repeats))
        if "shard" not in skip and not quick:
            log("sharding (subprocess)")
            rows.extend(bench_shard(2000 if quick else 10_000, args.block))

    print(f"\njaxtma fast-kernel benchmark, T = {T}, load average {load()}, {os.cpu_count()} CPUs")
    print_table(rows)
    ref = next((r for r in rows if r.get("kind", "").startswith("reference")), None)
    fpy = next((r for r in rows if r.get("kind", "").startswith("filterpy")), None)
    ratios = {}
    for r in rows:
        if r.get("kind") == "fast" and r["dtype"] == "float64":
            if ref:
                ratios[f"fast f64 N={r['n']} / reference"] = r["tsteps_per_s"] / ref["tsteps_per_s"]
            if fpy:
                ratios[f"fast f64 N={r['n']} / filterpy"] = r["tsteps_per_s"] / fpy["tsteps_per_s"]
    grads = [r for r in rows if r.get("kind", "").startswith("gradient")]
    if ratios or grads:
        print()
    for k, v in ratios.items():
        print(f"{k:40s} {v:10.1f}x")
    for r in grads:
        print(
            f"{r['kind']:40s} {r['cost_in_forward_passes']:10.2f} forward passes "
            f"(finite: {r['finite']})"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                dict(rows=rows, ratios=ratios, T=T, jax=jax.__version__, cpus=os.cpu_count()),
                f,
                indent=1,
            )
    if args.png:
        plot(rows, args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())

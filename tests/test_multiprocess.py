"""montecarlo.run's multi-process checkpoint path, really run: 2 processes joined by
jax.distributed on the CPU backend (gloo collectives over TCP, jax's default on CPU).

Each process writes its own ``process-<i>`` checkpoint folder. One process is killed
(SIGKILL) mid-run, the other is stopped too (its collectives have lost their peer), both are
started again with ``resume=True``, and the result every process ends with equals a
single-process run of the same arguments bit for bit, with blocks read from the checkpoint
and none counted twice. Slow: two rounds of two JAX processes compile the block function.
"""

import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import families, summary
from jaxtma import montecarlo as mc
from jaxtma.filters import UKF
from jaxtma.params import make_bank

T = 40
BLOCK = 2  # per device: a step covers 4 trajectories over the 2 processes' devices
N = 48  # 12 blocks: room to kill a process between two of them
SEED = 5
GRID = {"fudge": [1.0, 10.0]}

_SCRIPT = textwrap.dedent(
    f"""
    import sys, time
    from jaxtma.runtime import avoid_cpu_scheduler_deadlock
    avoid_cpu_scheduler_deadlock()
    import jax
    port, pid, folder, out, resume = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4], \\
        sys.argv[5] == "resume"
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{{port}}", num_processes=2,
                               process_id=pid, initialization_timeout=300)
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jaxtma import families, montecarlo as mc
    from jaxtma.filters import UKF
    from jaxtma.params import make_bank
    assert jax.process_count() == 2 and jax.device_count() == 2, jax.devices()
    fam = families.Paper(0.5, {T}, jnp.float64)
    if not resume:
        # Slow the first round down between blocks, so that the kill lands mid-run.
        real = mc._fetch
        def slow(x):
            time.sleep(0.3)
            return real(x)
        mc._fetch = slow
    res = mc.run(jax.random.PRNGKey({SEED}), fam, UKF(), make_bank(UKF(), {GRID!r}),
                 num_samples={T}, num_runs={N}, block_size={BLOCK}, progress=False,
                 devices=jax.devices(), checkpoint=folder, resume=resume)
    np.savez(out, maneuvering=res.maneuvering, resumed=res.resumed_blocks,
             num_blocks=res.num_blocks,
             **{{f: np.asarray(getattr(res.summary, f)) for f in res.summary._fields}})
    print("finished", res.resumed_blocks, res.num_blocks, flush=True)
    jax.distributed.shutdown()
    """
)


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _env():
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    env["XLA_FLAGS"] = " ".join(
        f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _start(folder, outs, mode):
    port = str(_free_port())
    return [
        subprocess.Popen(
            [sys.executable, "-c", _SCRIPT, port, str(p), str(folder), str(outs[p]), mode],
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for p in (0, 1)
    ]


def _blocks(folder, p):
    return sorted((folder / f"process-{p}").glob("block-*.blk"))


@pytest.mark.slow
def test_two_processes_killed_and_resumed_equal_one_process_bitwise(tmp_path):
    folder = tmp_path / "ck"
    outs = [tmp_path / f"p{p}.npz" for p in (0, 1)]
    procs = _start(folder, outs, "fresh")
    try:
        deadline = time.monotonic() + 600
        while len(_blocks(folder, 1)) < 3:  # killed with at least 3 blocks kept
            assert all(p.poll() is None for p in procs), [p.communicate()[0] for p in procs]
            assert time.monotonic() < deadline, "no blocks written in 600 s"
            time.sleep(0.05)
        procs[1].send_signal(signal.SIGKILL)
        procs[1].wait(60)
        try:  # its peer gone, the survivor fails in (or hangs on) its next collective
            procs[0].wait(30)
        except subprocess.TimeoutExpired:
            procs[0].kill()
            procs[0].wait(60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert not outs[0].exists() and not outs[1].exists(), "the first round was not interrupted"
    kept = [len(_blocks(folder, p)) for p in (0, 1)]
    assert min(kept) >= 3 and max(kept) < N // (2 * BLOCK), kept

    procs = _start(folder, outs, "resume")
    try:
        logs = [p.communicate(timeout=900)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-3000:]

    base = mc.run(jax.random.PRNGKey(SEED), families.Paper(0.5, T, jnp.float64), UKF(),
                  make_bank(UKF(), GRID), num_samples=T, num_runs=N, block_size=BLOCK,
                  progress=False, devices=jax.local_devices()[:1])  # fmt: skip
    for out in outs:
        got = np.load(out)
        # Both processes skip the blocks that both of them hold (the killed one may hold one
        # fewer than the survivor); the rest is computed again, none twice.
        assert int(got["resumed"]) == min(kept), (int(got["resumed"]), kept)
        assert int(got["num_blocks"]) == N // (2 * BLOCK)
        for name in summary.TrajectorySummary._fields:
            np.testing.assert_array_equal(
                got[name], np.asarray(getattr(base.summary, name)), err_msg=name
            )
        np.testing.assert_array_equal(got["maneuvering"], base.maneuvering)
    # After the resume every process's folder holds every block, each exactly once.
    for p in (0, 1):
        assert len(_blocks(folder, p)) == N // (2 * BLOCK)

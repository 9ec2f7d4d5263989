"""Tests of ``jaxtma mc`` (jaxtma.cli.mc): the printed table and JSON against the library engine,
padding, and bad input refused before anything is traced or written."""

import json

import jax
import jax.numpy as jnp
import pytest

from jaxtma import cli, families, stats
from jaxtma import montecarlo as mc
from jaxtma.filters import UKF
from jaxtma.params import make_bank

T = 40
BLOCK = 4
SEED = 3


def test_cli_mc_tiny_run_writes_json(tmp_path, capsys):
    path = tmp_path / "mc.json"
    rc = cli.main(
        [
            "mc",
            "--family",
            "paper",
            "--runs",
            "5",
            "--samples",
            str(T),
            "--bank",
            "fudge=1,10",
            "--block-size",
            str(BLOCK),
            "--seed",
            str(SEED),
            "--json",
            str(path),
            "--no-progress",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "fudge=1" in out and "fudge=10" in out
    assert "padding 37.5 %" in out  # 5 runs in 2 blocks of 4
    data = json.loads(path.read_text())
    assert data["runs"] == 5 and len(data["results"]) == 2
    assert data["padding_fraction"] == pytest.approx(3 / 8)
    assert data["results"][1]["params"]["fudge"] == 10.0
    # The library engine on the same inputs (an independent call, the same compiled kernel).
    filt = UKF()
    result = mc.run(
        jax.random.PRNGKey(SEED),
        families.Paper(0.5, T, jnp.float64),
        filt,
        make_bank(filt, {"fudge": [1.0, 10.0]}),
        num_samples=T,
        num_runs=5,
        block_size=BLOCK,
        progress=False,
        devices=jax.local_devices()[:1],
    )
    expected = stats.summarise_bank(result)
    assert data["results"][0]["total"] == expected[0]["total"]
    # Bad input: a clear error before anything is traced.
    assert cli.main(["mc", "--runs", "0"]) == 2
    assert cli.main(["mc", "--bank", "fudge=0.5", "--runs", "2"]) == 2
    err = capsys.readouterr().err
    assert "--runs" in err and "fudge" in err


def test_cli_mc_refuses_bad_seeds_banks_and_json_paths(tmp_path, capsys):
    for seed in ("-1", str(2**32)):
        with pytest.raises(SystemExit) as exc:
            cli.main(["mc", "--seed", seed])
        assert exc.value.code == 2
        assert "--seed" in capsys.readouterr().err
    assert cli.main(["mc", "--json", str(tmp_path / "no_dir" / "m.json")]) == 2
    assert "does not exist" in capsys.readouterr().err  # no longer created silently
    big = tmp_path / "bank.json"
    big.write_text('[{"fudge": ' + "9" * 401 + "}]")
    assert cli.main(["mc", "--bank-file", str(big), "--runs", "2"]) == 2
    assert "fudge = 999" in capsys.readouterr().err  # no OverflowError traceback
    big.write_text('[{"fudge": ' + "9" * 5000 + "}]")
    assert cli.main(["mc", "--bank-file", str(big), "--runs", "2"]) == 2
    err = capsys.readouterr().err
    assert "cannot read the bank" in err and len(err) < 400
    assert cli.main(["mc", "--bank", "fudge=1,2;" + "x" * 10_000, "--runs", "2"]) == 2
    assert len(capsys.readouterr().err) < 300
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bank.json"]


# --------------------------------------------------------------------------------------------
# Issue 18: checkpoints, signals, the memory check (subprocesses of `python -m jaxtma mc`)

import os  # noqa: E402
import random  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from jaxtma import checkpoint as ck_lib  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
KILL_RUNS, KILL_BLOCK = 3000, 50  # 60 blocks of 50 x 200 samples: a few seconds of work
KILL_ARGS = ["mc", "--family", "paper", "--runs", str(KILL_RUNS), "--samples", "200",
             "--block-size", str(KILL_BLOCK), "--seed", "5", "--bank", "fudge=1,10"]  # fmt: skip
TIMING = ("wall_time_s", "compile_time_s")


@pytest.fixture(scope="module")
def kill_env(tmp_path_factory):
    """Environment of the subprocesses: this tree, one CPU device, a shared persistent
    compilation cache (the first run compiles, the others load the same executable)."""
    env = dict(os.environ)
    env.update(
        PYTHONPATH=str(REPO),
        JAX_COMPILATION_CACHE_DIR=str(tmp_path_factory.mktemp("jax_cache")),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    )
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"  # not the CLI's every core
    return env


def _start(env, *extra, stderr=subprocess.PIPE):
    cmd = [sys.executable, "-m", "jaxtma", *KILL_ARGS, *extra]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=stderr, text=True)


def _json(path):
    data = json.loads(Path(path).read_text())
    return {k: v for k, v in data.items() if k not in TIMING}  # timings alone may differ


@pytest.fixture(scope="module")
def reference(kill_env, tmp_path_factory):
    """The uninterrupted run's JSON (timing fields dropped)."""
    path = tmp_path_factory.mktemp("ref") / "ref.json"
    proc = _start(kill_env, "--no-progress", "--json", str(path))
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    return _json(path)


def _blocks(folder):
    return len(list(Path(folder).glob("*.blk")))


def _interrupt(proc, folder, blocks, sig, extra_delay=0.0, timeout=300):
    """Send ``sig`` once ``folder`` holds ``blocks`` block files (the run is in its loop)."""
    t0 = time.monotonic()
    while _blocks(folder) < blocks:
        assert proc.poll() is None, "the run ended before it could be interrupted"
        assert time.monotonic() - t0 < timeout
        time.sleep(0.002)
    time.sleep(extra_delay)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err


def _check_blocks_cover_every_run_once(folder):
    manifest = json.loads((Path(folder) / "manifest.json").read_text())["fields"]
    c = ck_lib.Checkpoint(folder, manifest.pop("kind"), {k: v for k, v in manifest.items()
                                                        if k != "format"}, resume=True)  # fmt: skip
    starts, counts = [], []
    for name in c.names():
        data = c.load(name)
        assert data is not None, name
        starts.append(int(data["start"]))
        counts.append(int(data["count"]))
    assert starts == [KILL_BLOCK * i for i in range(len(starts))]  # contiguous, none twice
    assert sum(counts) == KILL_RUNS  # none lost


@pytest.mark.slow
def test_sigterm_stops_cleanly_and_resume_is_bitwise(kill_env, reference, tmp_path):
    folder, out_json = tmp_path / "ck", tmp_path / "mc.json"
    proc = _start(kill_env, "--no-progress", "--checkpoint", str(folder), "--json", str(out_json))
    rc, out, err = _interrupt(proc, folder, 2, signal.SIGTERM)
    assert rc == 143, err
    assert "Traceback" not in err and "stopped by SIGTERM" in err and "--resume" in err
    assert not out_json.exists()  # nothing partial
    kept = _blocks(folder)
    assert 2 <= kept < KILL_RUNS // KILL_BLOCK
    proc = _start(kill_env, "--no-progress", "--checkpoint", str(folder), "--resume",
                  "--json", str(out_json))  # fmt: skip
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert f"{kept} block(s) resumed" in out
    assert _json(out_json) == reference  # bit for bit: every float printed with repr
    _check_blocks_cover_every_run_once(folder)


@pytest.mark.slow
def test_sigkill_at_random_points_then_sigint_resumes_bitwise(kill_env, reference, tmp_path):
    rng = random.Random(18)
    folder, out_json = tmp_path / "ck", tmp_path / "mc.json"
    flags = ["--no-progress", "--checkpoint", str(folder), "--json", str(out_json)]
    table = []
    for point in range(6):
        done = _blocks(folder)
        target = done + rng.randint(1, 6)
        delay = rng.uniform(0.0, 0.08)  # between blocks or in the middle of one
        proc = _start(kill_env, *flags, *(["--resume"] if point else []))
        rc, out, err = _interrupt(proc, folder, target, signal.SIGKILL, delay)
        assert rc == -signal.SIGKILL
        table.append((target, delay, _blocks(folder)))
    proc = _start(kill_env, *flags, "--resume")
    rc, out, err = _interrupt(proc, folder, _blocks(folder) + 2, signal.SIGINT)
    assert rc == 130 and "Traceback" not in err and "stopped by SIGINT" in err, err
    proc = _start(kill_env, *flags, "--resume")
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert _json(out_json) == reference, table
    _check_blocks_cover_every_run_once(folder)
    assert not list(folder.glob(".*.tmp"))


@pytest.mark.slow
def test_ctrl_c_without_checkpoint_writes_nothing_and_says_so(kill_env, tmp_path):
    out_json, log = tmp_path / "mc.json", tmp_path / "stderr.txt"
    with open(log, "w") as fh:
        proc = _start(kill_env, "--json", str(out_json), stderr=fh)
        t0 = time.monotonic()
        while "traj" not in log.read_text():  # the progress bar: the blocks are running
            assert proc.poll() is None and time.monotonic() - t0 < 300
            time.sleep(0.01)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=120)
    err = log.read_text()
    assert proc.returncode == 130 and "Traceback" not in err
    assert "nothing was written" in err and "--checkpoint" in err
    assert list(tmp_path.iterdir()) == [log]


def test_impossible_sizes_are_refused_at_once_with_the_estimate(tmp_path, capsys):
    t0 = time.perf_counter()
    for argv, flag in (
        (["--family", "scenario1", "--runs", "2", "--samples", "1000000000"], "--samples"),
        (["--runs", str(2**32 - 1)], "--runs"),
        (["--runs", str(10**13)], "--runs"),
    ):
        assert cli.main(["mc", *argv, "--json", str(tmp_path / "m.json"),
                         "--checkpoint", str(tmp_path / "ck")]) == 2  # fmt: skip
        err = capsys.readouterr().err
        assert err.startswith(f"jaxtma mc: error: {flag}") and "needs about" in err, err
        assert "GiB" in err or "TiB" in err
    assert time.perf_counter() - t0 < 2.0
    assert list(tmp_path.iterdir()) == []  # nothing written, no folder created
    assert "at most 100000" in " ".join(_help(capsys).split())


def _help(capsys):
    with pytest.raises(SystemExit):
        cli.main(["mc", "--help"])
    return capsys.readouterr().out


def test_checkpoint_and_resume_flags_are_checked_first(tmp_path, capsys):
    f = tmp_path / "f.txt"
    f.write_text("x")
    assert cli.main(["mc", "--runs", "2", "--checkpoint", str(f)]) == 2
    assert "--checkpoint" in capsys.readouterr().err
    assert cli.main(["mc", "--runs", "2", "--resume"]) == 2
    assert "--resume needs --checkpoint" in capsys.readouterr().err
    assert cli.main(["mc", "--runs", "2", "--json", str(f / "x.json")]) == 2
    err = capsys.readouterr().err
    assert f"--json {f / 'x.json'}: folder {f} is a file" in err and "Errno" not in err


# In-process versions for the default run: the tiny run's compiled shape (T = 40, blocks of 4,
# 2 members) is shared with the test at the top, so nothing is compiled again.
SMALL = ["mc", "--family", "paper", "--runs", "1200", "--samples", str(T), "--bank", "fudge=1,10",
         "--block-size", str(BLOCK), "--seed", str(SEED), "--no-progress"]  # fmt: skip


def _signal_when(folder, blocks, sig):
    """A thread that sends ``sig`` to this process once ``folder`` holds ``blocks`` blocks."""
    import threading

    def fire():
        t0 = time.monotonic()
        while _blocks(folder) < blocks and time.monotonic() - t0 < 120:
            time.sleep(0.001)
        os.kill(os.getpid(), sig)

    thread = threading.Thread(target=fire, daemon=True)
    thread.start()
    return thread


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_in_process_stops_then_resume_is_bitwise(tmp_path, capsys, sig, code):
    ref, out_json, folder = tmp_path / "ref.json", tmp_path / "mc.json", tmp_path / "ck"
    assert cli.main([*SMALL, "--json", str(ref)]) == 0
    capsys.readouterr()
    thread = _signal_when(folder, 3, sig)
    rc = cli.main([*SMALL, "--json", str(out_json), "--checkpoint", str(folder)])
    thread.join()
    err = capsys.readouterr().err
    assert rc == code, err
    assert f"stopped by {signal.Signals(sig).name}" in err and "--resume" in err
    assert not out_json.exists()
    assert signal.getsignal(sig) is not None  # the handlers were put back
    kept = _blocks(folder)
    assert 3 <= kept < 300
    assert cli.main([*SMALL, "--json", str(out_json), "--checkpoint", str(folder), "--resume"]) == 0
    assert f"{kept} block(s) resumed" in capsys.readouterr().out
    assert _json(out_json) == _json(ref)
    names = sorted(p.name for p in folder.glob("*.blk"))
    assert names == [f"block-{i:010d}.blk" for i in range(0, 1200, BLOCK)]  # each block once


def test_ctrl_c_in_process_without_checkpoint_writes_nothing(tmp_path, capsys):
    import threading

    out_json = tmp_path / "mc.json"
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    rc = cli.main([*SMALL[:4], "200000", *SMALL[5:], "--json", str(out_json)])
    timer.join()
    err = capsys.readouterr().err
    assert rc == 130 and "nothing was written" in err and "--checkpoint DIR" in err
    assert list(tmp_path.iterdir()) == []


# The UKF: its batch-last kernel is bitwise across block shapes and device counts (the vmapped
# filters agree to about 1e-13 there, see jaxtma.montecarlo), so --devices 1 must match too.
CACHE_ARGS = ["mc", "--family", "scenario1", "--runs", "6", "--samples", "320", "--seed", "3"]


def _cli(env, tmp_path, name, *extra):
    """Run ``jaxtma mc`` in a subprocess: (stdout without its timing line, JSON, stderr)."""
    path = tmp_path / f"{name}.json"
    cmd = [sys.executable, "-m", "jaxtma", *CACHE_ARGS, "--json", str(path), *extra]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    # The timing line and the JSON's path differ between runs; nothing else may.
    out = [ln for ln in proc.stdout.splitlines() if not ln.startswith(("wall ", "wrote "))]
    return out, json.loads(path.read_text()), proc.stderr


@pytest.mark.slow  # over 30 s on 2 cores: the default run stays under 10 min
def test_cache_cold_warm_and_off_and_devices_give_bitwise_equal_output(tmp_path):
    """The compilation cache and the device count change no result (issue 17, items 1-3).

    A cold-cache run, a warm-cache run and an uncached run on one device (--no-cache
    --devices 1) give the same stdout and JSON bit for bit (every float in the JSON is printed
    with repr), timings and the device layout aside. The header names the filter, the settings,
    the family, the dtype and the devices (by default one per usable core); the forced
    heartbeat says "compiling" on stderr only.
    """
    from jaxtma import runtime

    cache = tmp_path / "xla"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAXTMA_", "JAX_COMP"))}
    env.update(PYTHONPATH=str(REPO), JAXTMA_CACHE_DIR=str(cache), JAXTMA_PROGRESS="0")
    env["XLA_FLAGS"] = " ".join(
        f for f in env.get("XLA_FLAGS", "").split() if runtime.DEVICE_COUNT_FLAG not in f
    )
    cores = runtime.usable_cores()
    cold_out, cold, cold_err = _cli(env, tmp_path, "cold")
    entries = sorted(cache.iterdir())
    assert entries, "the cold run cached nothing"
    warm_out, warm, warm_err = _cli({**env, "JAXTMA_PROGRESS": "1"}, tmp_path, "warm")
    assert sorted(cache.iterdir()) == entries  # the warm run found every program
    off_out, off, off_err = _cli(env, tmp_path, "off", "--no-cache", "--devices", "1")
    assert sorted(cache.iterdir()) == entries
    layout = ("wall_time_s", "compile_time_s", "num_devices", "block_size", "num_blocks",
              "padding_fraction")  # fmt: skip
    strip = [{k: v for k, v in d.items() if k not in layout} for d in (cold, warm, off)]
    assert strip[0] == strip[1] == strip[2]
    assert cold_out == warm_out == off_out
    assert cold["num_devices"] == warm["num_devices"] == cores and off["num_devices"] == 1
    header = cold_err.splitlines()[0]
    assert header.startswith("jaxtma mc ") and "filter UKF(" in header
    assert "settings defaults" in header and "family scenario1" in header
    assert "dtype float64" in header and f"devices cpu x{cores}" in header
    assert "devices cpu x1" in off_err.splitlines()[0]
    assert "jaxtma mc ukf: compiling ..." in warm_err and "compiling" not in cold_err


def test_devices_flag_and_cache_setting_are_validated_before_running(capsys, monkeypatch):
    for value in ("0", "1025", "two", "-1"):
        with pytest.raises(SystemExit) as exc:
            cli.main(["mc", "--devices", value])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "--devices" in err and "allowed [1, 1024]" in err, err
    monkeypatch.setenv("JAXTMA_NO_CACHE", "maybe")
    assert cli.main(["mc", "--runs", "1", "--samples", "320"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxtma mc: error: JAXTMA_NO_CACHE='maybe'") and "Traceback" not in err
    # In this process JAX already runs on one device: another count is refused, named.
    monkeypatch.setenv("JAXTMA_NO_CACHE", "1")
    assert cli.main(["mc", "--devices", "3", "--runs", "1"]) == 2
    assert "--devices 3: JAX already runs with 1 device(s)" in capsys.readouterr().err

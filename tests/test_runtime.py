"""Tests of jaxtma.runtime: the XLA:CPU scheduler flag is set once, for the CPU backend only,
and never overrides the user's own setting."""

import os

from jaxtma import runtime

FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def test_flag_set_for_the_cpu_and_kept_if_the_user_chose(monkeypatch):
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    runtime.avoid_cpu_scheduler_deadlock()
    runtime.avoid_cpu_scheduler_deadlock()  # idempotent: added once
    flags = os.environ["XLA_FLAGS"].split()
    assert flags.count(f"{FLAG}=false") == 1 and "--xla_force_host_platform_device_count=2" in flags
    monkeypatch.setenv("XLA_FLAGS", f"{FLAG}=true")
    runtime.avoid_cpu_scheduler_deadlock()
    assert os.environ["XLA_FLAGS"] == f"{FLAG}=true"
    monkeypatch.setenv("JAX_PLATFORMS", "cuda,cpu")
    monkeypatch.setenv("XLA_FLAGS", "")
    runtime.avoid_cpu_scheduler_deadlock()
    assert os.environ["XLA_FLAGS"] == f"{FLAG}=false"


def test_no_flag_on_an_accelerator_only_run(monkeypatch):
    monkeypatch.setenv("JAX_PLATFORMS", "cuda")
    monkeypatch.setenv("XLA_FLAGS", "")
    runtime.avoid_cpu_scheduler_deadlock()
    assert os.environ["XLA_FLAGS"] == ""


# ----- use_all_cores: the host device count (issue 17, item 1) -----

import pytest  # noqa: E402
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

COUNT = runtime.DEVICE_COUNT_FLAG


@pytest.fixture
def fresh(monkeypatch):
    """As before JAX starts (the test process's backend runs already), 3 usable cores of 8."""
    monkeypatch.setattr(runtime, "backends_initialised", lambda: False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 3, 5}, raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    # The pool variables unset, and restored afterwards: setenv first makes monkeypatch record
    # them even when absent, so a value the code under test sets is undone too.
    for name in runtime.POOL_SIZE_VARIABLES:
        monkeypatch.setenv(name, "0")
        monkeypatch.delenv(name)
    monkeypatch.setattr(runtime, "_POOL_SET", None)
    return monkeypatch


def test_use_all_cores_counts_the_affinity_not_the_machine(fresh):
    fresh.setenv("XLA_FLAGS", f"{FLAG}=false")
    assert runtime.usable_cores() == 3
    assert runtime.use_all_cores() == 3
    assert os.environ["XLA_FLAGS"].split() == [f"{FLAG}=false", f"{COUNT}=3"]
    assert "PJRT_NPROC" not in os.environ  # XLA's pool: the UKF's kernel is fastest in it
    assert runtime.use_all_cores(linalg=True) == 3  # idempotent: its count is now the user's
    assert os.environ["XLA_FLAGS"].count(COUNT) == 1
    assert os.environ["PJRT_NPROC"] == "9"  # room for LAPACK: a thread per core, 2 per device


def test_use_all_cores_keeps_the_users_count_and_n_replaces_it(fresh):
    fresh.setenv("XLA_FLAGS", f"{COUNT}=5 --xla_cpu_max_isa=AVX")
    assert runtime.use_all_cores(linalg=True) == 5
    assert runtime.cpu_pool_size() == 13  # the user's count gets its pool too: 3 + 2 x 5
    assert os.environ["XLA_FLAGS"] == f"{COUNT}=5 --xla_cpu_max_isa=AVX"
    assert runtime.use_all_cores(2) == 2
    assert os.environ["XLA_FLAGS"].split() == ["--xla_cpu_max_isa=AVX", f"{COUNT}=2"]
    assert runtime.device_count_flag() == 2
    fresh.setenv("XLA_FLAGS", f"{COUNT}=zero")
    with pytest.raises(ValueError, match="device count must be an integer in"):
        runtime.use_all_cores()


@pytest.mark.parametrize("n", [0, -1, 1025, 2.0, True, "2"])
def test_use_all_cores_refuses_counts_out_of_range(fresh, n):
    with pytest.raises(ValueError, match=r"allowed integers \[1, 1024\]"):
        runtime.use_all_cores(n)


def test_use_all_cores_after_jax_started_is_a_clear_error(monkeypatch):
    # conftest started the backend: the flag could no longer take effect.
    monkeypatch.setenv("XLA_FLAGS", "")
    with pytest.raises(RuntimeError, match="before JAX initialises its backends"):
        runtime.use_all_cores()
    assert os.environ["XLA_FLAGS"] == ""  # nothing half-done


# ----- XLA:CPU's thread pool: room for the LAPACK kernels of every device -----


def test_pool_size_is_read_as_xla_reads_it(fresh):
    assert runtime.cpu_pool_size() == 3  # no variable: the usable cores
    fresh.setenv("NPROC", "5")
    assert runtime.cpu_pool_size() == 5
    fresh.setenv("PJRT_NPROC", "7")  # the first variable wins
    assert runtime.cpu_pool_size() == 7
    for junk in ("seven", "1_0", "-4", "0", str(2**31)):  # not taken: the next one is
        fresh.setenv("PJRT_NPROC", junk)
        assert runtime.cpu_pool_size() == 5, junk
    assert runtime.cpu_pool_size({"PJRT_NPROC": "2"}) == 2


def test_linalg_needs_a_spare_thread_beyond_every_execution_in_flight(fresh):
    # The hang: each execution holds a pool thread while its LAPACK kernel waits, and a device
    # may have 2 in flight (montecarlo.run dispatches a block before it collects the last).
    assert runtime.linalg_safe_devices(1, {"PJRT_NPROC": "1"})
    assert not runtime.linalg_safe_devices(2, {"PJRT_NPROC": "2"})
    assert not runtime.linalg_safe_devices(2, {"PJRT_NPROC": "4"})
    assert runtime.linalg_safe_devices(2, {"PJRT_NPROC": "5"})
    assert not runtime.linalg_safe_devices(3, {})  # 3 usable cores, 3 devices
    assert runtime.linalg_safe_devices(2, {"PJRT_NPROC": str(runtime.pool_size_for(2))})


def test_size_cpu_pool_leaves_the_users_setting_and_one_device_alone(fresh):
    assert runtime.size_cpu_pool(1) == 3 and "PJRT_NPROC" not in os.environ
    fresh.setenv("NPROC", "2")
    assert runtime.size_cpu_pool(4) == 2 and "PJRT_NPROC" not in os.environ
    assert not runtime.linalg_safe_devices(4)  # so the vmapped filters keep one device
    fresh.delenv("NPROC")
    assert runtime.size_cpu_pool(4) == 11 and os.environ["PJRT_NPROC"] == "11"
    assert runtime.linalg_safe_devices(4)
    assert runtime.size_cpu_pool(8) == 19  # its own value is raised for more devices...
    assert runtime.size_cpu_pool(2) == 19  # ...and kept for fewer
    fresh.setenv("PJRT_NPROC", "4")  # the user's own value, even where it is too small
    assert runtime.size_cpu_pool(8) == 4 and not runtime.linalg_safe_devices(8)
    env = {"XLA_FLAGS": ""}  # a subprocess's environment
    assert runtime.size_cpu_pool(2, env) == 7 and env["PJRT_NPROC"] == "7"


def test_size_cpu_pool_after_jax_started_is_a_clear_error(monkeypatch):
    monkeypatch.setenv("PJRT_NPROC", "0")
    monkeypatch.delenv("PJRT_NPROC")
    with pytest.raises(RuntimeError, match="already sized its thread pool"):
        runtime.size_cpu_pool(2)
    assert "PJRT_NPROC" not in os.environ
    assert runtime.size_cpu_pool(2, {}) > 4  # another process's environment: any time


def test_cli_sizes_the_pool_for_a_device_count_from_xla_flags(fresh):
    from argparse import Namespace

    from jaxtma.cli import options

    fresh.setenv("XLA_FLAGS", f"{COUNT}=2")
    ukf = Namespace(devices=None, no_cache=True, command="mc", filter="ukf")
    assert options.setup_runtime(ukf) is None and "PJRT_NPROC" not in os.environ
    imm = Namespace(devices=None, no_cache=True, command="mc", filter="imm")
    assert options.setup_runtime(imm) is None
    assert os.environ["XLA_FLAGS"] == f"{COUNT}=2" and os.environ["PJRT_NPROC"] == "7"


def test_cli_asks_for_the_pool_only_where_lapack_filters_run(tmp_path):
    from argparse import Namespace

    from jaxtma.cli import options

    def ns(command, **kw):
        return Namespace(command=command, **kw)

    ekf = tmp_path / "ekf.json"
    ekf.write_text('{"filter": "ekf", "params": {}}')
    assert options.runs_linalg(ns("tune", filter="auto"))  # the UKF and the IMM
    assert not options.runs_linalg(ns("tune", filter="ukf"))
    assert options.runs_linalg(ns("compare", filter="ukf"))  # its EKF, IMM and turn rows
    assert not options.runs_linalg(ns("mc", filter="ukf", preset=None, params=None))
    assert options.runs_linalg(ns("mc", filter="ukf", preset=None, params=None, reference=True))
    assert options.runs_linalg(ns("paper", filter="mixed_imm", preset=None, params=None))
    assert options.runs_linalg(ns("mc", filter="ukf", preset="tuned-mixed", params=None))
    assert not options.runs_linalg(ns("mc", filter="ukf", preset="tuned-mixed-ukf", params=None))
    assert options.runs_linalg(ns("mc", filter="ukf", preset=None, params=str(ekf)))
    # An unreadable file counts as the UKF (the command itself reports it).
    assert not options.runs_linalg(ns("mc", filter="ukf", preset="nope", params=None))
    assert not options.runs_linalg(ns("mc", filter="ukf", preset=None, params=str(tmp_path)))
    assert not options.runs_linalg(ns("track", filter="imm"))  # one trajectory at a time
    assert options.runs_linalg(ns("tune", filter="all"))
    assert options.runs_linalg(ns("tune", filter="ekf"))
    # A filter class declares it (Driven.host_linalg); a registered kind is asked too.
    toy = tmp_path / "toy.json"
    toy.write_text('{"filter": "toy_linalg", "params": {}}')
    assert not options.runs_linalg(ns("mc", filter=None, preset=None, params=str(toy)))

    from jaxtma.filters import FILTER_CLASSES, UKF, register

    class ToyLinalg(UKF):
        __slots__ = ()
        kind = "toy_linalg"
        host_linalg = True

    class Undeclared:  # a Driven written without ReferenceFilter: no host_linalg at all
        kind = "toy_undeclared"
        schema = UKF.schema
        config_options = UKF.config_options

    assert UKF.host_linalg is False
    register(ToyLinalg)
    register(Undeclared)
    try:
        assert options.runs_linalg(ns("mc", filter=None, preset=None, params=str(toy)))
        assert options.runs_linalg(ns("tune", filter="toy_linalg"))
        assert options.runs_linalg(ns("tune", filter="toy_undeclared"))  # the safe answer
    finally:
        FILTER_CLASSES.remove(ToyLinalg)
        FILTER_CLASSES.remove(Undeclared)


# ----- the CLI's compilation cache folder (issue 17, item 3) -----


def test_cache_folder_default_move_and_off(tmp_path):
    home = os.path.expanduser("~")
    assert runtime.compilation_cache_dir({}) == runtime.Path(home, ".cache", "jaxtma", "xla")
    xdg = {"XDG_CACHE_HOME": str(tmp_path)}
    assert runtime.compilation_cache_dir(xdg) == tmp_path / "jaxtma" / "xla"
    moved = {**xdg, "JAXTMA_CACHE_DIR": str(tmp_path / "c")}
    assert runtime.compilation_cache_dir(moved) == tmp_path / "c"
    for off in ("1", "true", "YES", " on "):
        assert runtime.compilation_cache_dir({**moved, "JAXTMA_NO_CACHE": off}) is None
    for on in ("", "0", "false", "No"):
        assert runtime.compilation_cache_dir({**moved, "JAXTMA_NO_CACHE": on}) == tmp_path / "c"


@given(st.text(max_size=8))
def test_cache_switch_is_yes_no_or_an_error_naming_it(text):
    env = {"JAXTMA_NO_CACHE": text, "JAXTMA_CACHE_DIR": "/nowhere"}
    word = text.strip().lower()
    if word in ("1", "true", "yes", "on"):
        assert runtime.compilation_cache_dir(env) is None
    elif word in ("", "0", "false", "no", "off"):
        assert runtime.compilation_cache_dir(env) == runtime.Path("/nowhere")
    else:
        with pytest.raises(ValueError, match="JAXTMA_NO_CACHE="):
            runtime.compilation_cache_dir(env)


def test_library_import_never_enables_the_cache():
    import subprocess
    import sys

    code = (
        "import jaxtma, jaxtma.montecarlo, jaxtma.experiments.paper, jax; "
        "print(repr(jax.config.jax_compilation_cache_dir))"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAXTMA_", "JAX_COMP"))}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "None"

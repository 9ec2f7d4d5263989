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
    return monkeypatch


def test_use_all_cores_counts_the_affinity_not_the_machine(fresh):
    fresh.setenv("XLA_FLAGS", f"{FLAG}=false")
    assert runtime.usable_cores() == 3
    assert runtime.use_all_cores() == 3
    assert os.environ["XLA_FLAGS"].split() == [f"{FLAG}=false", f"{COUNT}=3"]
    assert runtime.use_all_cores() == 3  # idempotent: the count it set is now the user's
    assert os.environ["XLA_FLAGS"].count(COUNT) == 1


def test_use_all_cores_keeps_the_users_count_and_n_replaces_it(fresh):
    fresh.setenv("XLA_FLAGS", f"{COUNT}=5 --xla_cpu_max_isa=AVX")
    assert runtime.use_all_cores() == 5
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

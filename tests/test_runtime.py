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

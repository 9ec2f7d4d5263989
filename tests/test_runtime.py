"""jaxtma.runtime: the XLA:CPU scheduler flag is added once and never overrides the user's."""

from jaxtma import runtime

FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def test_flag_added_once(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    runtime.avoid_cpu_scheduler_deadlock()
    runtime.avoid_cpu_scheduler_deadlock()
    import os

    flags = os.environ["XLA_FLAGS"]
    assert flags.count(FLAG) == 1 and f"{FLAG}=false" in flags
    assert "--xla_force_host_platform_device_count=2" in flags


def test_user_setting_is_kept(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", f"{FLAG}=true")
    runtime.avoid_cpu_scheduler_deadlock()
    import os

    assert os.environ["XLA_FLAGS"] == f"{FLAG}=true"

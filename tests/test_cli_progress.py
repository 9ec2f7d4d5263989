"""Tests of jaxtma.cli.progress: the compile heartbeat's lines, its pause while a tqdm bar is
live, its switch (JAXTMA_PROGRESS, else whether stderr is a terminal)."""

import io
import time

import pytest
from tqdm import tqdm

from jaxtma.cli import progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_wanted_follows_the_switch_then_the_terminal(monkeypatch):
    monkeypatch.delenv("JAXTMA_PROGRESS", raising=False)
    assert progress.wanted(_Tty()) and not progress.wanted(io.StringIO())
    monkeypatch.setenv("JAXTMA_PROGRESS", "1")
    assert progress.wanted(io.StringIO())
    monkeypatch.setenv("JAXTMA_PROGRESS", "0")
    assert not progress.wanted(_Tty())


def test_heartbeat_beats_while_compiling_and_pauses_while_a_bar_runs():
    stream = io.StringIO()
    with progress.Heartbeat("job", enabled=True, stream=stream, beat=0.3):
        time.sleep(1.1)
        compiled = stream.getvalue().splitlines()
        bar = tqdm(total=3, file=io.StringIO())  # the run's bar: the compile is over
        time.sleep(0.5)  # the thread sees the bar within its 0.2 s poll
        during = len(stream.getvalue().splitlines())
        time.sleep(0.8)
        assert len(stream.getvalue().splitlines()) == during
        bar.close()
        time.sleep(0.9)  # the next program compiles: the count starts again
    lines = stream.getvalue().splitlines()
    assert compiled[0] == "job: compiling ..." and len(compiled) >= 3
    assert all(ln.startswith("job: compiling ... ") and ln.endswith(" s") for ln in lines[1:])
    after = lines[during:]
    assert after and int(after[0].split()[-2]) <= 1  # counted from the bar's end, not the start
    time.sleep(0.5)
    assert stream.getvalue().splitlines() == lines  # stopped with the block


@pytest.mark.parametrize("enabled", [False])
def test_disabled_heartbeat_says_nothing(enabled):
    stream = io.StringIO()
    with progress.Heartbeat("job", enabled=enabled, stream=stream, beat=0.1):
        time.sleep(0.3)
    assert stream.getvalue() == ""

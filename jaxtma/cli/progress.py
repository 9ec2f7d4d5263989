"""The commands' compile heartbeat: ``LABEL: compiling ... N s`` on stderr while XLA compiles.

A run's tqdm bar shows its rate and time left, but only once the compiled program runs; before
that (seconds to minutes of tracing and compiling, or of loading from the persistent cache) a
bar would sit at 0 %. :class:`Heartbeat` fills that gap: a line at once, then one every
``beat`` seconds while no tqdm bar is live, from a daemon thread. It writes to stderr only, so
stdout stays bitwise as it was. It is on when stderr is a terminal, or when asked with
``JAXTMA_PROGRESS=1`` (``0`` turns it off everywhere); see :func:`wanted`.
"""

from __future__ import annotations

import os
import sys
import threading
import time

__all__ = ["wanted", "Heartbeat"]

_ON = ("1", "true", "yes", "on", "always")
_OFF = ("0", "false", "no", "off", "never")


def wanted(stream=None) -> bool:
    """Whether to show the heartbeat: ``JAXTMA_PROGRESS`` if set, else ``stream.isatty()``.

    Args:
        stream: the stream the lines would go to (default ``sys.stderr``).
    """
    setting = os.environ.get("JAXTMA_PROGRESS", "").strip().lower()
    if setting in _ON:
        return True
    if setting in _OFF:
        return False
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _bar_live() -> bool:
    """Whether a tqdm bar is showing (a disabled bar is never registered)."""
    from tqdm import tqdm

    instances = list(getattr(tqdm, "_instances", None) or ())
    return any(not getattr(b, "disable", False) for b in instances)


class Heartbeat:
    """A context manager: ``LABEL: compiling ... N s`` lines while no tqdm bar is live.

    The count restarts each time a bar ends (the next program compiles), and the thread stops
    when the block exits. Lines, not carriage returns, so that they never garble the bars.

    Args:
        label: what compiles (e.g. ``"jaxtma mc ukf"``).
        enabled: show anything at all (default :func:`wanted`).
        stream: where the lines go (default ``sys.stderr``).
        beat: seconds between lines (default 5 on a terminal, 15 otherwise).
        what: the word of the lines; a command whose stages run without a bar and name
            themselves (``jaxtma compare``) says ``"working"``, not ``"compiling"``.
    """

    def __init__(
        self, label: str, enabled: bool | None = None, stream=None, beat=None, what="compiling"
    ):
        self.label = label
        self.what = what
        self.stream = sys.stderr if stream is None else stream
        self.enabled = wanted(self.stream) if enabled is None else enabled
        if beat is None:
            beat = 5.0 if wanted(self.stream) and _isatty(self.stream) else 15.0
        self.beat = float(beat)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _say(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def _run(self) -> None:
        since = time.perf_counter()
        last_said = since
        was_live = False
        while not self._stop.wait(0.2):
            live = _bar_live()
            now = time.perf_counter()
            if live:
                was_live = True
                continue
            if was_live:  # a bar ended: whatever comes next compiles afresh
                was_live, since, last_said = False, now, now
                continue
            if now - last_said >= self.beat:
                last_said = now
                self._say(f"{self.label}: {self.what} ... {now - since:.0f} s")

    def __enter__(self) -> Heartbeat:
        if self.enabled:
            self._say(f"{self.label}: {self.what} ...")
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False

"""A clean stop of a long command on SIGINT (Ctrl-C) or SIGTERM (what SLURM sends before a kill).

:func:`run_stoppable` runs a command's body with handlers that turn the first of either signal
into :class:`Stopped` (a ``BaseException``, so no ``except Exception`` swallows it) in the main
thread; later signals are ignored while it unwinds. Whatever was being written is abandoned
(every file goes through an atomic rename, so nothing partial is left), the finished units of
a checkpoint stay, one line says how to resume (or that ``--checkpoint`` would have kept the
work), and the exit code is ``128 + signum``: 130 for SIGINT, 143 for SIGTERM, no traceback.
Shared by ``jaxtma mc`` and ``jaxtma tune``.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

__all__ = ["Stopped", "run_stoppable"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stopped(BaseException):
    """Raised in the main thread by SIGINT/SIGTERM (a BaseException: nothing catches it)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _on_signal(signum, frame):
    for s in _SIGNALS:  # the first signal wins; the rest are ignored while the stack unwinds
        signal.signal(s, signal.SIG_IGN)
    raise Stopped(signum)


def run_stoppable(command: str, body, checkpoint: str | None, unit: str) -> int:
    """``body()``'s exit code, or ``128 + signum`` after a clean stop by SIGINT/SIGTERM.

    Args:
        command: the command's name in messages (``"mc"``).
        body: the command's work, a callable returning its exit code.
        checkpoint: the ``--checkpoint`` folder, or ``None``.
        unit: what the checkpoint keeps, for the message (``"block"``, ``"stage"``).

    Returns:
        The exit code. The signal handlers that were installed before are put back.
    """
    try:
        previous = {s: signal.signal(s, _on_signal) for s in _SIGNALS}
    except ValueError:  # not the main thread: no handlers, the default behaviour
        previous = {}
    try:
        return body()
    except Stopped as stop:
        name = signal.Signals(stop.signum).name
        if checkpoint is not None:
            kept = len(list(Path(checkpoint).glob("*.blk")))
            print(
                f"jaxtma {command}: stopped by {name}; {kept} finished {unit}(s) are kept in "
                f"{checkpoint}; continue with the same command and --resume",
                file=sys.stderr,
            )
        else:
            print(
                f"jaxtma {command}: stopped by {name}; nothing was written (with --checkpoint "
                f"DIR the finished {unit}s would have been kept for --resume)",
                file=sys.stderr,
            )
        return 128 + stop.signum
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)

"""SIGINT and SIGTERM as an orderly stop: the first one raises `SignalInterrupt` where the program is, later ones wait.

`stop_on_signals()` is a context manager for the command line: inside it the
first SIGINT or SIGTERM raises `SignalInterrupt` (a KeyboardInterrupt that
knows its signal, so `simulate` and the sweep engine keep what they have);
any further signal while the partial results are being written is noted on
stderr and otherwise ignored, so the writing finishes. `exit_status` is the
shell's convention, 128 + the signal number (130 for SIGINT, 143 for SIGTERM).
A signal that arrives while a finalizer (`__del__`) runs is delivered again
10 ms later, since an exception raised there would be lost.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading

__all__ = ["SignalInterrupt", "stop_on_signals", "exit_status"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class SignalInterrupt(KeyboardInterrupt):
    """Raised by the first SIGINT/SIGTERM inside `stop_on_signals`; `signal_name` ("SIGINT", "SIGTERM")."""

    def __init__(self, signal_name: str):
        super().__init__(signal_name)
        self.signal_name = signal_name


def exit_status(signal_name: str | None) -> int:
    """128 + the signal's number (130 for SIGINT, 143 for SIGTERM); 130 for an unknown name."""
    try:
        return 128 + int(signal.Signals[signal_name])
    except (KeyError, TypeError):
        return 128 + int(signal.SIGINT)


def _in_finalizer(frame) -> bool:
    """Whether `frame` runs inside an object's `__del__` (where an exception cannot propagate)."""
    while frame is not None:
        if frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False


@contextlib.contextmanager
def stop_on_signals():
    """Install the handlers for the block (main thread only; elsewhere a no-op) and restore the previous ones."""
    state = {"received": None}

    def handler(signum, frame):
        name = signal.Signals(signum).name
        if state["received"] is None:
            if _in_finalizer(frame):
                # Raised inside a __del__ (a ctypes twin freeing its workspace when the garbage collector
                # runs), the exception would be printed and lost ("Exception ignored in ..."), and the run
                # would go on: deliver the signal again in 10 ms, once the finalizer has returned.
                timer = threading.Timer(0.01, os.kill, (os.getpid(), signum))
                timer.daemon = True
                timer.start()
                return
            state["received"] = name
            raise SignalInterrupt(name)
        print(f"{name} received again: still writing what was computed, please wait", file=sys.stderr, flush=True)

    try:
        previous = {s: signal.signal(s, handler) for s in _SIGNALS}
    except ValueError:  # not the main thread: signals are not ours to handle
        yield state
        return
    try:
        yield state
    finally:
        for s, h in previous.items():
            signal.signal(s, h)

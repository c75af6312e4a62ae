"""Ctrl-C that is never lost, and that saves.

Python raises KeyboardInterrupt wherever the main thread happens to be. When that is inside a
garbage-collection callback (XLA runs one, and a compile triggers collections), the
interpreter prints "Exception ignored in ..." and carries on, and the run would go on to the
end. `install` records every SIGINT as well as raising it, so that the training loop, which
calls `raise_if_interrupted` at every step, stops at the next step whatever swallowed the
first exception.

While the loop trains, `deferred()` makes the first SIGINT only a request: the loop finishes
its step, saves a checkpoint and raises `Interrupted` with the step it saved. A second SIGINT
raises at once, as before.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

__all__ = ["install", "raise_if_interrupted", "pending", "clear", "deferred", "Interrupted"]

_pending = False


class Interrupted(KeyboardInterrupt):
    """A Ctrl-C that stopped a run: `saved_step` is the step of the checkpoint it left (None:
    none), `removed` a workdir it made and removed because it held nothing to resume from."""

    def __init__(self, saved_step: int | None = None, workdir=None, removed: bool = False):
        super().__init__(saved_step)
        self.saved_step, self.workdir, self.removed = saved_step, workdir, removed


def _on_sigint(signum, frame):
    global _pending
    _pending = True
    raise KeyboardInterrupt


def _on_sigint_deferred(signum, frame):
    global _pending
    if _pending:
        raise KeyboardInterrupt
    _pending = True
    print("\nCtrl-C: stopping after this step to save a checkpoint (Ctrl-C again stops at once, unsaved)",
          file=sys.stderr, flush=True)


def install() -> None:
    """Routes SIGINT through the recording handler (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _on_sigint)


def pending() -> bool:
    """Whether a SIGINT arrived since `install` (even one that was swallowed)."""
    return _pending


def clear() -> None:
    """Forgets an answered SIGINT (the run it stopped has saved and raised `Interrupted`)."""
    global _pending
    _pending = False


def raise_if_interrupted() -> None:
    """Raises KeyboardInterrupt if a SIGINT arrived since `install` (even one that was swallowed)."""
    if _pending:
        raise KeyboardInterrupt


@contextlib.contextmanager
def deferred(enabled: bool = True):
    """Within: the first SIGINT is recorded and answered at the caller's next `pending()` check;
    a second one raises. A no-op off the main thread or when not `enabled`."""
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, _on_sigint_deferred)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)

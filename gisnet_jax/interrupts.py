"""Ctrl-C that is never lost.

Python raises KeyboardInterrupt wherever the main thread happens to be. When that is inside a
garbage-collection callback (XLA runs one, and a compile triggers collections), the
interpreter prints "Exception ignored in ..." and carries on, and the run would go on to the
end. `install` records every SIGINT as well as raising it, so that the training loop, which
calls `raise_if_interrupted` at every step, stops at the next step whatever swallowed the
first exception.
"""

from __future__ import annotations

import signal
import threading

__all__ = ["install", "raise_if_interrupted"]

_pending = False


def _on_sigint(signum, frame):
    global _pending
    _pending = True
    raise KeyboardInterrupt


def install() -> None:
    """Routes SIGINT through the recording handler (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _on_sigint)


def raise_if_interrupted() -> None:
    """Raises KeyboardInterrupt if a SIGINT arrived since `install` (even one that was swallowed)."""
    if _pending:
        raise KeyboardInterrupt

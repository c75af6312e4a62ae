"""Shared plumbing of the run scripts: one-line errors, no tracebacks."""

from __future__ import annotations

import os
import shlex
import sys

from gisnet_jax import interrupts
from gisnet_jax.errors import GisnetError

__all__ = ["run_cli"]


def run_cli(main, argv=None) -> int:
    """Runs `main(argv)`; library errors print one line and exit 2, Ctrl-C exits 130 with
    the command that resumes."""
    interrupts.install()
    try:
        main(argv)
    except GisnetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        args = sys.argv[1:] if argv is None else list(argv)
        cmd = " ".join(shlex.quote(x) for x in ["python", "-m", _module_name(), *args])
        print(f"interrupted; run the same command to resume from the last checkpoint: {cmd}", file=sys.stderr)
        # Leave at once: a normal interpreter shutdown while XLA is still compiling on its own
        # threads crashed (exit 139). Checkpoint writes were already waited for by the loop.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    return 0


def _module_name() -> str:
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    return spec.name if spec is not None else sys.argv[0]

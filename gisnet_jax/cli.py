"""Shared plumbing of the run scripts: one-line errors, no tracebacks."""

from __future__ import annotations

import sys

from gisnet_jax.data.errors import GisnetError

__all__ = ["run_cli"]


def run_cli(main, argv=None) -> int:
    """Runs `main(argv)`; library errors print one line and exit 2, Ctrl-C exits 130."""
    try:
        main(argv)
    except GisnetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0

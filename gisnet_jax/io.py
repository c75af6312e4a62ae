"""Small file helpers: atomic writes, JSON and JSON-lines."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["write_atomic", "write_atomic_text", "write_json", "append_jsonl"]


def write_atomic(path: Path, write) -> Path:
    """Calls `write(tmp)` on a temporary file beside `path`, then renames it into place, so
    that `path` is either complete or absent (nothing half-written that a later run trusts)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_atomic_text(path: Path, text: str) -> Path:
    """Writes `text` to a temporary file beside `path`, then renames it into place."""
    return write_atomic(path, lambda tmp: tmp.write_text(text))


def write_json(path: Path, obj) -> None:
    """Atomic JSON, numpy arrays and scalars included."""
    write_atomic_text(Path(path), json.dumps(obj, indent=2, default=_jsonable))


def append_jsonl(path: Path, rec: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))

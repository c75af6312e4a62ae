"""Errors of the data pipeline and small file helpers shared by its modules."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["GisnetError", "NGSIMFormatError", "DataAnomalyError", "write_atomic_text"]


class GisnetError(ValueError):
    """Base of the errors that run scripts report as one line, without a traceback."""


class NGSIMFormatError(GisnetError):
    """Structural problem with an input file: names the file, line or column, and what was expected."""

    def __init__(self, path, problem: str, *, line: int | None = None, column: str | None = None,
                 expected: str | None = None):
        self.path, self.problem, self.line, self.column, self.expected = str(path), problem, line, column, expected
        where = str(path)
        if line is not None:
            where += f", line {line}"
        if column is not None:
            where += f", column {column}"
        msg = f"{where}: {problem}"
        if expected:
            msg += f" (expected {expected})"
        super().__init__(msg)


class DataAnomalyError(NGSIMFormatError):
    """An anomaly inside otherwise valid data (duplicates, conflicts, gaps), raised under --strict."""


def write_atomic_text(path: Path, text: str) -> Path:
    """Writes `text` to a temporary file beside `path`, then renames it into place."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path

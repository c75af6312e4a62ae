"""Errors of the data pipeline: which file, line or column, and what was expected."""

from __future__ import annotations

from gisnet_jax.errors import GisnetError

__all__ = ["GisnetError", "NGSIMFormatError", "DataAnomalyError"]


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

"""The errors that run scripts report as one line, without a traceback."""

from __future__ import annotations

__all__ = ["GisnetError", "ConfigMismatchError", "TrainingDivergedError", "EmptySplitError"]


class GisnetError(ValueError):
    """Base of the errors that run scripts report as one line, without a traceback."""


class ConfigMismatchError(GisnetError):
    """The workdir holds a run with other options."""


class TrainingDivergedError(GisnetError):
    """The loss became NaN or Inf."""


class EmptySplitError(GisnetError):
    """The prepared data leave a split empty, or with fewer samples than one batch."""

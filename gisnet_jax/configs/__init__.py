"""Named presets: one file each, an `OVERRIDES` dict of dotted config fields over the
dataclass defaults of `gisnet_jax.config` (which are the `default` preset), and a docstring
with its command, its data, its time and its expected result.

    python -m experiments.train_ngsim --preset paper                  # the paper's GISNet
    python -m experiments.train_ngsim --preset paper --model cs_lstm  # CS-LSTM as its authors trained it
"""

from __future__ import annotations

import importlib

from gisnet_jax.errors import GisnetError

__all__ = ["PRESETS", "preset_overrides", "preset_doc"]

PRESETS = ("default", "paper", "smoke")


def _module(name: str):
    if name not in PRESETS:
        raise GisnetError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    return importlib.import_module(f"gisnet_jax.configs.{name}")


def preset_overrides(name: str) -> dict:
    """The preset's dotted field values over the dataclass defaults."""
    return dict(_module(name).OVERRIDES)


def preset_doc(name: str) -> str:
    """The first line of the preset's docstring."""
    return (_module(name).__doc__ or "").strip().splitlines()[0]

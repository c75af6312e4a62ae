"""Predictions of a trained run for every sample of a split, written to a file.

    predict_to_file("runs/gisnet-...", data_dir="~/ngsim", split="test", out="predictions.csv")

One row per sample and future step (0.2 s to 5 s): the dataset, the vehicle and the frame at
t, the step's time, the predicted position in the data's road frame (feet, NGSIM's Local_X
across and Local_Y along the road) and relative to the target at t, the truth where the
track has it, and for a Gaussian head sigma and rho (and each maneuver mode's probability).
The predictions come from the run's `Predictor`, with its input checks, in batches.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from gisnet_jax.data.batching import iterate_batches
from gisnet_jax.data.protocol import SPLITS
from gisnet_jax.errors import GisnetError
from gisnet_jax.io import write_atomic

__all__ = ["predict_to_file", "prediction_frame"]

DT_S = 0.2


def prediction_frame(predictor, prep, indices: np.ndarray, batch_size: int = 1024,
                     progress: bool = False) -> pd.DataFrame:
    """The rows of `predict_to_file` for the samples `indices` of `prep` (in their order)."""
    gaussian = predictor.model_config.head == "gaussian"
    from gisnet_jax.training import batch_spec

    spec = batch_spec(prep, batch_size)
    parts = []
    for batch in iterate_batches(prep, indices, spec, shuffle=False, progress=progress, desc="predict"):
        k, n = int(batch.sample_mask.sum()), int(batch.nbr_mask.sum())
        out = predictor.predict(batch.hist[:k], batch.nbr_hist[:n], batch.nbr_cell[:n], batch.nbr_scene[:n],
                                return_distribution=gaussian)
        dist = out if gaussian else {"mean": out}
        parts.append({"sample_index": np.asarray(batch.sample_index[:k]), "fut": np.asarray(batch.fut[:k]),
                      "fut_mask": np.asarray(batch.fut_mask[:k]),
                      **{key: np.asarray(v) for key, v in dist.items()}})
    cat = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    s = cat["sample_index"]
    row = np.asarray(prep.s_row)[s].astype(np.int64)
    steps = cat["mean"].shape[1]
    rep = lambda a: np.repeat(np.asarray(a), steps)
    mean, fut, mask = cat["mean"], cat["fut"], cat["fut_mask"]
    x0, y0 = np.asarray(prep.x)[row].astype(np.float64), np.asarray(prep.y)[row].astype(np.float64)
    frame = {
        "dataset": rep(np.asarray(prep.row_ds)[row]), "vehicle_id": rep(np.asarray(prep.row_vid)[row]),
        "frame": rep(np.asarray(prep.row_frame)[row]), "split": rep(np.asarray(SPLITS)[prep.s_split[s]]),
        "t_s": np.tile(np.round(DT_S * np.arange(1, steps + 1), 1), len(s)),
        "x_ft": (x0[:, None] + mean[..., 0]).ravel(), "y_ft": (y0[:, None] + mean[..., 1]).ravel(),
        "dx_ft": mean[..., 0].ravel(), "dy_ft": mean[..., 1].ravel(),
        "true_dx_ft": np.where(mask, fut[..., 0], np.nan).ravel(),
        "true_dy_ft": np.where(mask, fut[..., 1], np.nan).ravel(),
    }
    if gaussian:
        frame.update(sigma_x_ft=cat["sigma"][..., 0].ravel(), sigma_y_ft=cat["sigma"][..., 1].ravel(),
                     rho=cat["rho"].ravel())
        if "mode_prob" in cat:
            for m in range(cat["mode_prob"].shape[1]):
                frame[f"p_mode{m}"] = rep(cat["mode_prob"][:, m])
    return pd.DataFrame(frame)


def predict_to_file(workdir: str | Path, data_dir: str | None = None, split: str = "test",
                    out: str | Path | None = None, batch_size: int = 1024, log=print,
                    progress: bool = True) -> tuple[pd.DataFrame, Path]:
    """Writes the predictions of `workdir`'s best checkpoint for a split (train, val, test or
    all) of its own data or of `data_dir` to `out` (CSV; default
    <workdir>/predictions-<data>-<split>.csv), written to a temporary name and renamed when
    complete. Returns the frame and the path."""
    from gisnet_jax.inference import load_predictor
    from gisnet_jax.training.workdir import load_run_config, output_path, split_of_run

    workdir = Path(workdir)
    predictor = load_predictor(workdir)
    _, prep, data_desc, idx = split_of_run(load_run_config(workdir), data_dir, split, log)
    out = Path(out) if out is not None else output_path(workdir, "predictions", data_dir, split, ".csv")
    if out.suffix.lower() != ".csv":
        raise GisnetError(f"--out {out}: expected a .csv file")
    log(f"predicting {len(idx):,} samples of the {split} split of {data_desc}")
    frame = prediction_frame(predictor, prep, idx, batch_size, progress)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, lambda tmp: frame.to_csv(tmp, index=False, float_format="%.4f"))
    return frame, out

"""Figures: trajectory plots like the paper's Fig. 4, learning curves, RMSE against horizon.

matplotlib is an optional extra (``pip install -e '.[plot]'``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gisnet_jax.data.errors import GisnetError

__all__ = ["plot_workdir", "choose_scenes"]

FT = 1.0


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise GisnetError("plotting needs matplotlib: pip install -e '.[plot]' (or pip install matplotlib)") from None
    return plt


def choose_scenes(prep, sample_index: np.ndarray, pred: np.ndarray, fut: np.ndarray) -> dict:
    """Picks fast, slow, congested and lane-change scenes among the predicted test samples."""
    rows = prep.s_row[sample_index].astype(np.int64)
    speed = (prep.y[rows] - prep.y[rows - 10]) / 1.0  # ft/s over the last second
    counts = prep.nbr_counts()[sample_index]
    lat = prep.s_lat[sample_index]
    out = {}
    fast = np.flatnonzero(speed > np.quantile(speed, 0.9))
    slow = np.flatnonzero((speed > 5) & (speed < np.quantile(speed, 0.3)))
    cong = np.flatnonzero((speed < 10) & (counts >= np.quantile(counts, 0.75)))
    lc = np.flatnonzero(lat > 1)
    for name, cand in (("fast", fast), ("slow", slow), ("congested", cong), ("lane change", lc)):
        if len(cand):
            cand = cand[np.argsort(-counts[cand], kind="stable")]
            out[name] = int(cand[0])
    return out


def _trajectory_figure(plt, prep, chosen, d, path):
    fig, axes = plt.subplots(len(chosen), 1, figsize=(10, 2.3 * len(chosen)), squeeze=False)
    from gisnet_jax.data.batching import HIST_OFFSETS

    for ax, (name, k) in zip(axes[:, 0], chosen.items()):
        s = int(d["sample_index"][k])
        r = int(prep.s_row[s])
        rx, ry = prep.x[r], prep.y[r]
        for nr in prep.nbr_row[prep.nbr_ptr[s]:prep.nbr_ptr[s + 1]]:
            hr = nr + HIST_OFFSETS
            ax.plot(prep.y[hr] - ry, prep.x[hr] - rx, "k--", lw=0.8, alpha=0.6)
            ax.plot(prep.y[nr] - ry, prep.x[nr] - rx, "s", color="0.4", ms=6)
        hr = r + HIST_OFFSETS
        ax.plot(prep.y[hr] - ry, prep.x[hr] - rx, "k--", lw=1.5, label="history")
        m = d["mask"][k]
        ax.plot(d["fut"][k][m, 1], d["fut"][k][m, 0], "r-", lw=1.5, label="ground truth")
        ax.plot(d["pred"][k][:, 1], d["pred"][k][:, 0], "b-", lw=1.5, label="prediction")
        ax.plot(0, 0, "ks", ms=8)
        ax.set_title(f"{name} traffic (sample {s})", fontsize=9)
        ax.set_ylim(24, -24)  # lane 1 (left) on top
        ax.set_ylabel("lateral (ft)")
    axes[-1, 0].set_xlabel("longitudinal (ft), target at 0")
    axes[0, 0].legend(loc="upper left", fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _curves(plt, recs, path):
    fig, ax = plt.subplots(figsize=(6, 4))
    st = [r["step"] for r in recs if "train_rmse_m" in r]
    ax.plot(st, [r["train_rmse_m"] for r in recs if "train_rmse_m" in r], label="train RMSE (all steps)")
    vs = [r for r in recs if "val_mean_rmse_m" in r]
    ax.plot([r["step"] for r in vs], [r["val_mean_rmse_m"] for r in vs], "o-", label="validation mean RMSE 1-5 s")
    ax.set_xlabel("step")
    ax.set_ylabel("RMSE (m)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _horizons(plt, rows: dict, path):
    from gisnet_jax.evaluate import PUBLISHED

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, vals in rows.items():
        ax.plot([1, 2, 3, 4, 5], vals, "o-", label=name)
    for name in ("CS-LSTM", "GISNet"):
        ax.plot([1, 2, 3, 4, 5], PUBLISHED[name], ":", color="0.5", lw=1)
        ax.annotate(f"{name} (published)", (5, PUBLISHED[name][-1]), fontsize=7, color="0.4")
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("RMSE (m)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_workdir(workdir: str | Path, log=print) -> list[Path]:
    """Writes PNG figures into workdir/plots for a training run or an ablation sweep."""
    plt = _plt()
    workdir = Path(workdir)
    out = workdir / "plots"
    written = []
    if (workdir / "ablation.json").exists():
        res = json.loads((workdir / "ablation.json").read_text())
        out.mkdir(exist_ok=True)
        _horizons(plt, {v: s["mean_rmse_m"] for v, s in res["variants"].items()}, out / "rmse_vs_horizon.png")
        written.append(out / "rmse_vs_horizon.png")
        runs = sorted(p for p in workdir.iterdir() if (p / "results.json").exists())
    else:
        runs = [workdir]
    if not runs or not (runs[0] / "results.json").exists():
        raise GisnetError(f"{workdir}: no results.json or ablation.json; train first")
    for run in runs:
        target = out if run == workdir else out / run.name
        target.mkdir(parents=True, exist_ok=True)
        res = json.loads((run / "results.json").read_text())
        if run == workdir:
            _horizons(plt, {res["variant"]: res["rmse_m"]}, target / "rmse_vs_horizon.png")
            written.append(target / "rmse_vs_horizon.png")
        mpath = run / "metrics.jsonl"
        if mpath.exists() and mpath.stat().st_size:
            _curves(plt, [json.loads(x) for x in mpath.read_text().splitlines()], target / "learning_curves.png")
            written.append(target / "learning_curves.png")
        ppath = run / "predictions_test.npz"
        if ppath.exists():
            from gisnet_jax.train import load_data, load_run_config

            prep, _, _ = load_data(load_run_config(run)[0], log=lambda *a: None)
            d = np.load(ppath)
            chosen = choose_scenes(prep, d["sample_index"], d["pred"], d["fut"])
            if chosen:
                _trajectory_figure(plt, prep, chosen, d, target / "trajectories.png")
                written.append(target / "trajectories.png")
    for p in written:
        log(f"wrote {p}")
    return written

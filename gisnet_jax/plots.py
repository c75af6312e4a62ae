"""Figures: trajectory plots like the paper's Fig. 4, learning curves, RMSE against horizon.

matplotlib is an optional extra (``pip install -e '.[plot]'``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gisnet_jax.errors import GisnetError

__all__ = ["plot_workdir", "choose_scenes"]



def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise GisnetError("plotting needs matplotlib: pip install -e '.[plot]' (or pip install matplotlib)") from None
    return plt


def choose_scenes(prep, sample_index: np.ndarray, pred: np.ndarray, fut: np.ndarray) -> dict:
    """Picks fast, slow, congested and lane-change scenes among the predicted test samples.

    The lane change is a real one: the target's lane id changes within the 5 s predicted,
    and its truth moves at least 8 ft sideways by the last valid step.
    """
    rows = prep.s_row[sample_index].astype(np.int64)
    speed = (prep.y[rows] - prep.y[rows - 10]) / 1.0  # ft/s over the last second
    counts = prep.nbr_counts()[sample_index]
    n_fut = np.maximum(prep.s_nfut[sample_index].astype(np.int64), 1)
    last = np.clip(rows + 2 * n_fut, 0, len(prep.row_lane) - 1)
    same_vehicle = prep.row_vid[last] == prep.row_vid[rows]
    lane_change = same_vehicle & (prep.row_lane[last] != prep.row_lane[rows]) & \
        (np.abs(fut[np.arange(len(fut)), n_fut - 1, 0]) > 8.0)
    out = {}
    fast = np.flatnonzero(speed > np.quantile(speed, 0.9))
    slow = np.flatnonzero((speed > 5) & (speed < np.quantile(speed, 0.3)))
    cong = np.flatnonzero((speed < 10) & (counts >= np.quantile(counts, 0.75)))
    lc = np.flatnonzero(lane_change)
    for name, cand in (("fast", fast), ("slow", slow), ("congested", cong), ("lane change", lc)):
        if len(cand):
            cand = cand[np.argsort(-counts[cand], kind="stable")]
            out[name] = int(cand[0])
    return out


LANE_FT = 12.0


def _trajectory_figure(plt, prep, chosen, d, path, cv_pred=None):
    """One panel a scene, zoomed on the target (longitudinal extent of its history, truth and
    prediction, at least 60 ft), the lateral axis the same ±20 ft in every panel; lane lines
    every 12 ft of Local_X; neighbours in range drawn with their histories."""
    from matplotlib.lines import Line2D

    from gisnet_jax.data.batching import HIST_OFFSETS

    fig, axes = plt.subplots(len(chosen), 1, figsize=(8, 2.4 * len(chosen) + 0.8), squeeze=False,
                             constrained_layout=True)
    for ax, (name, k) in zip(axes[:, 0], chosen.items()):
        s = int(d["sample_index"][k])
        r = int(prep.s_row[s])
        rx, ry = prep.x[r], prep.y[r]
        m = d["mask"][k]
        hr = r + HIST_OFFSETS
        ys = np.r_[prep.y[hr] - ry, d["fut"][k][m, 1], d["pred"][k][:, 1]]
        lo, hi = ys.min(), ys.max()
        pad = max(0.1 * (hi - lo), (60.0 - (hi - lo)) / 2, 5.0)
        lo, hi = lo - pad, hi + pad
        for b in np.arange(np.floor((rx - 20) / LANE_FT), np.ceil((rx + 20) / LANE_FT) + 1) * LANE_FT:
            ax.axhline(b - rx, color="0.75", lw=0.8, ls="-", zorder=0)
        for nr in prep.nbr_row[prep.nbr_ptr[s]:prep.nbr_ptr[s + 1]]:
            nh = nr + HIST_OFFSETS
            ax.plot(prep.y[nh] - ry, prep.x[nh] - rx, "--", color="0.45", lw=0.9)
            ax.plot(prep.y[nr] - ry, prep.x[nr] - rx, "s", color="0.45", ms=6)
        ax.plot(prep.y[hr] - ry, prep.x[hr] - rx, "k--", lw=1.6)
        ax.plot(d["fut"][k][m, 1], d["fut"][k][m, 0], "r-", lw=1.8)
        if cv_pred is not None:
            ax.plot(cv_pred[k][:, 1], cv_pred[k][:, 0], ":", color="tab:green", lw=1.6)
        ax.plot(d["pred"][k][:, 1], d["pred"][k][:, 0], "b-", lw=1.8)
        sec = np.arange(4, 25, 5)  # the points at 1, 2, 3, 4, 5 s
        ms = sec[m[sec]]
        ax.plot(d["fut"][k][ms, 1], d["fut"][k][ms, 0], "o", color="r", ms=3.5)
        ax.plot(d["pred"][k][ms, 1], d["pred"][k][ms, 0], "o", color="b", ms=3.5)
        ax.plot(0, 0, "ks", ms=8)
        if hi - lo > 150.0 and len(ms):  # a wide panel: an inset around the last second shown
            j = ms[-1]
            cx, cy = d["fut"][k][j, 1], d["fut"][k][j, 0]
            half = max(12.0, 1.5 * abs(d["pred"][k][j, 1] - cx))
            ins = ax.inset_axes([0.02, 0.06, 0.26, 0.5])
            ins.plot(d["fut"][k][m, 1], d["fut"][k][m, 0], "r-", d["pred"][k][:, 1], d["pred"][k][:, 0], "b-", lw=1.5)
            ins.plot(d["fut"][k][ms, 1], d["fut"][k][ms, 0], "ro", d["pred"][k][ms, 1], d["pred"][k][ms, 0], "bo",
                     ms=3.5)
            if cv_pred is not None:
                ins.plot(cv_pred[k][:, 1], cv_pred[k][:, 0], ":", color="tab:green", lw=1.5)
            ins.set_xlim(cx - half, cx + half)
            ins.set_ylim(cy + 4, cy - 4)
            ins.set_title(f"at {(j + 1) * 0.2:.0f} s, ±{half:.0f} ft", fontsize=7, pad=2)
            ins.tick_params(labelsize=6)
            ins.locator_params(nbins=4)
        err = np.linalg.norm(d["pred"][k][m][-1] - d["fut"][k][m][-1]) * 0.3048
        speed = (prep.y[r] - prep.y[r - 10]) * 0.3048
        ax.set_title(f"{name}: {speed:.1f} m/s, {prep.nbr_ptr[s + 1] - prep.nbr_ptr[s]} neighbours; error at "
                     f"{m.sum() * 0.2:.1f} s: {err:.2f} m (sample {s})", fontsize=9)
        ax.set_xlim(lo, hi)
        ax.set_ylim(20, -20)  # left lanes (lower lane ids) on top
        ax.set_ylabel("lateral (ft)")
        ax.grid(axis="x", color="0.92")
    axes[-1, 0].set_xlabel("along the road (ft), target at t = 0; each panel zoomed on the target")
    handles = [Line2D([], [], color="k", ls="--", lw=1.6, label="history (3 s)"),
               Line2D([], [], color="r", lw=1.8, marker="o", ms=3.5, label="ground truth (5 s), dots each second"),
               Line2D([], [], color="b", lw=1.8, marker="o", ms=3.5, label="prediction, dots each second"),
               Line2D([], [], color="k", marker="s", ls="", label="target at t"),
               Line2D([], [], color="0.45", marker="s", ls="--", lw=0.9, label="neighbours at t, history"),
               Line2D([], [], color="0.75", lw=0.8, label="lane lines (12 ft)")]
    if cv_pred is not None:
        handles.insert(3, Line2D([], [], color="tab:green", ls=":", lw=1.6, label="constant velocity"))
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _distributions(run: Path, prep, d: dict, chosen: dict) -> dict:
    """The predicted distributions of the chosen scenes, from the run's best checkpoint."""
    from gisnet_jax.data.batching import BatchSpec, make_batch
    from gisnet_jax.inference import load_predictor

    predictor = load_predictor(run)
    idx = np.asarray([int(d["sample_index"][k]) for k in chosen.values()])
    b = make_batch(prep, idx, BatchSpec(len(idx), max(int(prep.nbr_counts()[idx].sum()), 1)))
    m = b.nbr_mask
    return predictor.predict(b.hist, b.nbr_hist[m], b.nbr_cell[m], b.nbr_scene[m], check=False,
                             return_distribution=True)


def _ellipse(ax, mean, sigma, rho, k: float, **kw):
    """The k-sigma ellipse of one step, drawn on (along the road, lateral) axes."""
    from matplotlib.patches import Ellipse

    sx, sy = sigma
    cov = np.array([[sy * sy, rho * sx * sy], [rho * sx * sy, sx * sx]])  # (along, lateral)
    w, v = np.linalg.eigh(cov)
    angle = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
    ax.add_patch(Ellipse((mean[1], mean[0]), 2 * k * np.sqrt(w[1]), 2 * k * np.sqrt(w[0]), angle=angle, **kw))


def _uncertainty_figure(plt, prep, chosen, d, dist, path):
    """One panel a scene: history, truth, the predicted mean with its 1- and 2-sigma ellipses
    at 1-5 s; with maneuvers, every mode's mean path, its width by its probability."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from gisnet_jax.data.batching import HIST_OFFSETS
    from gisnet_jax.evaluate import LAT_CLASSES, LON_CLASSES
    from gisnet_jax.models.gisnet import maneuver_classes

    sec = np.arange(4, 25, 5)
    fig, axes = plt.subplots(len(chosen), 1, figsize=(8, 2.4 * len(chosen) + 0.9), squeeze=False,
                             constrained_layout=True)
    for j, (ax, (name, k)) in enumerate(zip(axes[:, 0], chosen.items())):
        s = int(d["sample_index"][k])
        r = int(prep.s_row[s])
        rx, ry = prep.x[r], prep.y[r]
        m = d["mask"][k]
        hr = r + HIST_OFFSETS
        mean, sigma, rho = dist["mean"][j], dist["sigma"][j], dist["rho"][j]
        ys = np.r_[prep.y[hr] - ry, d["fut"][k][m, 1], mean[:, 1] - 2 * sigma[:, 1], mean[:, 1] + 2 * sigma[:, 1]]
        lo, hi = ys.min(), ys.max()
        pad = max(0.05 * (hi - lo), (60.0 - (hi - lo)) / 2, 5.0)
        for b in np.arange(np.floor((rx - 20) / LANE_FT), np.ceil((rx + 20) / LANE_FT) + 1) * LANE_FT:
            ax.axhline(b - rx, color="0.75", lw=0.8, zorder=0)
        for t in sec:
            _ellipse(ax, mean[t], sigma[t], rho[t], 2.0, fc="tab:blue", alpha=0.12, ec="none")
            _ellipse(ax, mean[t], sigma[t], rho[t], 1.0, fc="tab:blue", alpha=0.25, ec="tab:blue", lw=0.6)
        title = ""
        if "mode_prob" in dist:
            p = dist["mode_prob"][j]
            for mode in np.argsort(p):
                path_m = dist["mode_mean"][j, mode]
                ax.plot(path_m[:, 1], path_m[:, 0], "-", color="tab:purple", lw=0.5 + 4.0 * p[mode],
                        alpha=0.35 + 0.65 * p[mode], zorder=2)
            best = int(np.argmax(p))
            lat, lon = maneuver_classes(best)
            title = f"; most likely: {LAT_CLASSES[lat]}, {LON_CLASSES[lon]} ({p[best]:.0%})"
        ax.plot(prep.y[hr] - ry, prep.x[hr] - rx, "k--", lw=1.6)
        ax.plot(d["fut"][k][m, 1], d["fut"][k][m, 0], "r-", lw=1.8, zorder=3)
        ms = sec[m[sec]]
        ax.plot(d["fut"][k][ms, 1], d["fut"][k][ms, 0], "o", color="r", ms=3.5, zorder=3)
        ax.plot(mean[:, 1], mean[:, 0], "b-", lw=1.5, zorder=3)
        ax.plot(0, 0, "ks", ms=8)
        ax.set_title(f"{name} (sample {s}){title}", fontsize=9)
        ax.set_xlim(lo - pad, hi + pad)
        ax.set_ylim(20, -20)
        ax.set_ylabel("lateral (ft)")
        ax.grid(axis="x", color="0.92")
    axes[-1, 0].set_xlabel("along the road (ft), target at t = 0")
    handles = [Line2D([], [], color="k", ls="--", lw=1.6, label="history (3 s)"),
               Line2D([], [], color="r", lw=1.8, marker="o", ms=3.5, label="ground truth, dots each second"),
               Line2D([], [], color="b", lw=1.5, label="predicted mean" + (" (most likely mode)" if "mode_prob" in dist
                                                                           else "")),
               Patch(fc="tab:blue", alpha=0.4, label="1 sigma at 1-5 s"), Patch(fc="tab:blue", alpha=0.15,
                                                                                label="2 sigma")]
    if "mode_prob" in dist:
        handles.append(Line2D([], [], color="tab:purple", lw=2.5, label="the six maneuver modes, width by probability"))
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _curves(plt, recs, path, best: int | None = None) -> int | None:
    """Left: the training loss as an RMSE over all 25 future steps, train mode (dropout on),
    a mean over 25-step windows. Right: validation RMSE at each horizon, eval mode, with the
    `best` step marked (results.json's best_step: the checkpoint the test split scored, picked
    from unrounded values and by the run's own criterion). Not the same quantity, so not on one
    axis. Returns the step marked."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    tr = [r for r in recs if "train_rmse_m" in r]
    a1.plot([r["step"] for r in tr], [r["train_rmse_m"] for r in tr], color="tab:blue")
    a1.set_title("training batches: RMSE over 0.2–5 s\n(train mode, dropout on)", fontsize=9)
    a1.set_xlabel("step")
    a1.set_ylabel("RMSE (m)")
    vs = [r for r in recs if "val_rmse_m" in r]
    if vs:
        steps = [r["step"] for r in vs]
        vals = np.array([r["val_rmse_m"] for r in vs])
        for j, c in zip(range(vals.shape[1]), ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")):
            a2.plot(steps, vals[:, j], "o-", ms=3, color=c, label=f"{j + 1} s")
        if best is not None:
            a2.axvline(best, color="0.4", ls="--", lw=1)
            a2.annotate(f"best checkpoint\n(step {best})", (best, 0.55 * vals.max()), textcoords="offset points",
                        xytext=(-4, 0), ha="right", va="center", fontsize=8, color="0.3",
                        bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.85))
        a2.legend(title="horizon", fontsize=8, title_fontsize=8, loc="upper right")
    lo = min([r["train_rmse_m"] for r in tr], default=0)
    a1.set_ylim(0, None if not tr else min(max(r["train_rmse_m"] for r in tr), 6 * lo + 1e-9))
    a2.set_ylim(0, None)
    switch = next((r["step"] for r in tr if r.get("phase") == "nll"), None)
    if switch is not None:  # a Gaussian head: MSE pre-training, then the NLL
        for a in (a1, a2):
            a.axvline(switch, color="tab:red", ls=":", lw=1.2)
            a.annotate("MSE → NLL", (switch, 1.0), xycoords=("data", "axes fraction"), textcoords="offset points",
                       xytext=(3, -10), fontsize=8, color="tab:red")
    a2.set_title("validation: RMSE at 1–5 s (eval mode, evaluated parameters)", fontsize=9)
    a2.set_xlabel("step")
    a2.set_ylabel("RMSE (m)")
    for a in (a1, a2):
        a.grid(color="0.92")
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return best if vs else None


def _horizons(plt, rows: dict, path, subtitle: str):
    """RMSE against horizon: every model run (solid, cv dashed), the paper's published rows
    (dotted grey, labelled as published real-NGSIM numbers)."""
    from gisnet_jax.evaluate import PUBLISHED

    fig, ax = plt.subplots(figsize=(7.5, 4.8), constrained_layout=True)
    h = [1, 2, 3, 4, 5]
    for name, vals in rows.items():
        ax.plot(h, vals, "--" if name.startswith("cv") else "o-", ms=4, label=name)
    for name in ("CV", "CS-LSTM", "GISNet"):
        ax.plot(h, PUBLISHED[name], ":", color="0.55", lw=1.2)
        ax.annotate(name, (5, PUBLISHED[name][-1]), textcoords="offset points", xytext=(4, 0), va="center",
                    fontsize=7, color="0.4")
    ax.plot([], [], ":", color="0.55", label="published, paper's Table I (real NGSIM)")
    ax.set_xlim(0.8, 5.6)
    ax.set_ylim(0, None)
    ax.set_xticks(h)
    ax.set_xlabel("prediction horizon (s)")
    ax.set_ylabel("RMSE (m)")
    ax.set_title(subtitle, fontsize=9)
    ax.grid(color="0.92")
    ax.legend(fontsize=8, loc="upper left")
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _subtitle(res: dict, budget: dict | None = None) -> str:
    b = budget or {"max_steps": res.get("train_steps")}
    steps = f", {b['max_steps']:,} steps" if b.get("max_steps") else ""
    return f"this project: {res['data']}{steps}, test split (n = {res['n_test']:,})"


def _cv_on(prep, d):
    """CV's predictions and per-horizon RMSE on the samples of a predictions file."""
    from gisnet_jax.data.batching import BatchSpec, nbr_budget
    from gisnet_jax.evaluate import evaluate_split, make_eval_step
    from gisnet_jax.models import create_model

    spec = BatchSpec(512, nbr_budget(prep.nbr_counts(), 512))
    res = evaluate_split(make_eval_step(create_model("cv")), {}, prep, d["sample_index"], spec, collect=True)
    return res["pred"], res["rmse_m"]


def plot_workdir(workdir: str | Path, log=print) -> list[Path]:
    """Writes PNG figures into workdir/plots for a training run or an ablation sweep."""
    plt = _plt()
    workdir = Path(workdir)
    out = workdir / "plots"
    written = []
    if (workdir / "ablation.json").exists():
        res = json.loads((workdir / "ablation.json").read_text())
        out.mkdir(exist_ok=True)
        first = json.loads(next(p for p in sorted(workdir.glob("*/results.json"))).read_text())
        _horizons(plt, {f"{v} (mean of {len(s['rmse_m_per_seed'])} seeds)": s["mean_rmse_m"]
                        for v, s in res["variants"].items()}, out / "rmse_vs_horizon.png",
                  _subtitle({**first, "data": res["data"]}, res.get("budget")))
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
        ppath = run / "predictions_test.npz"
        prep = d = cv_pred = None
        if ppath.exists():
            from gisnet_jax.training import load_data, load_run_config

            prep, _, _ = load_data(load_run_config(run), log=lambda *a: None)
            d = np.load(ppath)
            cv_pred, cv_rmse = _cv_on(prep, d) if res["model"] != "cv" else (None, None)
        if run == workdir:
            rows = {res["variant"]: res["rmse_m"]}
            if cv_pred is not None:
                rows["cv (same samples)"] = cv_rmse
            _horizons(plt, rows, target / "rmse_vs_horizon.png", _subtitle(res))
            written.append(target / "rmse_vs_horizon.png")
        mpath = run / "metrics.jsonl"
        if mpath.exists() and mpath.stat().st_size:
            best = _curves(plt, [json.loads(x) for x in mpath.read_text().splitlines()], target / "learning_curves.png",
                           res.get("best_step"))
            written.append(target / "learning_curves.png")
            if best is not None:
                log(f"{target / 'learning_curves.png'}: best checkpoint at step {best} (results.json)")
        if d is not None:
            chosen = choose_scenes(prep, d["sample_index"], d["pred"], d["fut"])
            if chosen:
                _trajectory_figure(plt, prep, chosen, d, target / "trajectories.png", cv_pred)
                written.append(target / "trajectories.png")
                if res.get("nll") is not None:  # a Gaussian head: ellipses (and modes)
                    _uncertainty_figure(plt, prep, chosen, d, _distributions(run, prep, d, chosen),
                                        target / "uncertainty.png")
                    written.append(target / "uncertainty.png")
    for p in written:
        log(f"wrote {p}")
    return written

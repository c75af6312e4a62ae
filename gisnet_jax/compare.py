"""Is one model better than another on these test vehicles? A paired bootstrap over vehicles.

Two runs scored on the same test split give one RMSE each per horizon; their difference
depends on which vehicles the split happens to hold. Samples of one vehicle are cut from one
track, a frame apart, so they are not independent: the unit to resample is the vehicle.
`compare_sweeps` takes the two models' runs of each seed from ablation sweeps (the
predictions_test.npz that every run writes), sums the squared errors per test vehicle, and
redraws the vehicles with replacement:

    diff_h = 100 * (RMSE_a,h - RMSE_b,h) / RMSE_b,h,  RMSE_x,h the mean over seeds of each
             seed's RMSE at horizon h (as `experiments.ablation` reports it)

with one draw of vehicles shared by both models and every seed (the pairing), and reports the
difference with its 2.5 and 97.5 percentiles over the draws. The interval is the spread that a
different draw of test vehicles would give; it does not hold the spread between seeds (shown
seed by seed beside it) or between machines (docs/recipe.md, section 18).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gisnet_jax.errors import GisnetError
from gisnet_jax.evaluate import FT_TO_M, HORIZON_STEPS

__all__ = ["vehicle_of_samples", "vehicle_sums", "paired_bootstrap", "compare_sweeps", "compare_table_md", "plot_comparison"]


def vehicle_of_samples(prep, sample_index: np.ndarray) -> tuple[np.ndarray, int]:
    """(the vehicle number [S] of each sample, the number of vehicles V): a vehicle is a
    (recording, vehicle id) pair of `prep`, numbered in key order."""
    rows = np.asarray(prep.s_row)[np.asarray(sample_index)]
    keys = np.asarray(prep.row_ds).astype(np.int64)[rows] * (1 << 32) + np.asarray(prep.row_vid).astype(np.int64)[rows]
    vehicles, inv = np.unique(keys, return_inverse=True)
    return inv, len(vehicles)


def vehicle_sums(vehicle: np.ndarray, n_vehicles: int, predictions) -> tuple[np.ndarray, np.ndarray]:
    """(summed squared errors in m^2 [V, 5], valid-sample counts [V, 5]) per vehicle at the
    1-5 s horizons of one run's test predictions (a predictions_test.npz mapping), with
    `vehicle` and `n_vehicles` from `vehicle_of_samples` of its sample_index."""
    h = list(HORIZON_STEPS)
    mask = np.asarray(predictions["mask"])[:, h].astype(np.float64)
    err = (np.asarray(predictions["pred"], np.float64)[..., :2] - np.asarray(predictions["fut"], np.float64))
    sq = (err ** 2).sum(-1)[:, h] * mask * FT_TO_M ** 2
    per_vehicle = lambda x: np.stack([np.bincount(vehicle, x[:, j], n_vehicles) for j in range(len(h))], 1)
    return per_vehicle(sq), per_vehicle(mask)


def paired_bootstrap(sse_a: np.ndarray, sse_b: np.ndarray, counts: np.ndarray, draws: int = 2000,
                     seed: int = 0) -> dict:
    """The relative difference of two models' RMSE per horizon, in %, with its 95% interval
    over `draws` redraws of the vehicles. sse_a, sse_b: [seeds, V, H] summed squared errors per
    vehicle; counts: [V, H] valid samples per vehicle (the same for both: the same samples)."""
    sse_a, sse_b, counts = (np.asarray(x, np.float64) for x in (sse_a, sse_b, counts))
    if sse_a.shape != sse_b.shape or sse_a.shape[1:] != counts.shape:
        raise ValueError(f"shapes differ: {sse_a.shape}, {sse_b.shape}, counts {counts.shape}")

    def diff(w):  # w [V]: how often each vehicle is drawn
        n = (counts * w[:, None]).sum(0)
        ra = np.sqrt((sse_a * w[None, :, None]).sum(1) / n).mean(0)
        rb = np.sqrt((sse_b * w[None, :, None]).sum(1) / n).mean(0)
        return 100.0 * (ra - rb) / rb

    v = counts.shape[0]
    rng = np.random.default_rng(seed)
    boots = np.array([diff(np.bincount(rng.integers(0, v, v), minlength=v).astype(np.float64)) for _ in range(draws)])
    lo, hi = np.percentile(boots, [2.5, 97.5], axis=0)
    point = diff(np.ones(v))
    per_seed = 100.0 * (np.sqrt(sse_a.sum(1) / counts.sum(0)) / np.sqrt(sse_b.sum(1) / counts.sum(0)) - 1.0)
    return {"diff_pct": point.tolist(), "ci95_pct": [lo.tolist(), hi.tolist()], "per_seed_diff_pct": per_seed.tolist(),
            "vehicles": int(v), "draws": int(draws)}


def compare_sweeps(sweep_a: str | Path, model_a: str, sweep_b: str | Path, model_b: str, seeds=None,
                   draws: int = 2000) -> dict:
    """`model_a`'s runs in `sweep_a` against `model_b`'s in `sweep_b` (variant names of
    `experiments.ablation`), paired by seed: every seed with a finished run of both, or `seeds`."""
    from gisnet_jax.training.data import load_data
    from gisnet_jax.training.workdir import load_run_config

    sweep_a, sweep_b = Path(sweep_a), Path(sweep_b)
    if seeds is None:
        found = lambda sweep, m: {int(p.parent.name.rsplit("-seed", 1)[1]) for p in
                                  sweep.glob(f"{m}-seed*/predictions_test.npz")}
        seeds = sorted(found(sweep_a, model_a) & found(sweep_b, model_b))
        if not seeds:
            raise GisnetError(f"no seed has finished runs of both {sweep_a}/{model_a}-seed<k> and "
                              f"{sweep_b}/{model_b}-seed<k> (each needs its predictions_test.npz)")
    runs = [(sweep_a / f"{model_a}-seed{s}", sweep_b / f"{model_b}-seed{s}") for s in seeds]
    for run in (r for pair in runs for r in pair):
        if not (run / "predictions_test.npz").exists():
            raise GisnetError(f"{run}: no predictions_test.npz; expected a finished training run")
    config = load_run_config(runs[0][0])
    prep, _, data_desc = load_data(config, log=lambda *a: None)
    ref_index, sums, counts = None, {"a": [], "b": []}, None
    for pair in runs:
        for side, run in zip("ab", pair):
            with np.load(run / "predictions_test.npz") as z:
                pred = {k: z[k] for k in ("pred", "fut", "mask", "sample_index")}
            if ref_index is None:  # every run holds the same samples, so one grouping serves all
                ref_index = pred["sample_index"]
                vehicle, n_vehicles = vehicle_of_samples(prep, ref_index)
            elif not np.array_equal(pred["sample_index"], ref_index):
                raise GisnetError(f"{run}: its test samples are not those of {runs[0][0]}; the two must be scored "
                                  f"on the same data and split ({data_desc})")
            sse, counts = vehicle_sums(vehicle, n_vehicles, pred)
            sums[side].append(sse)
    res = paired_bootstrap(np.array(sums["a"]), np.array(sums["b"]), counts, draws=draws)
    rmse = lambda side: np.sqrt(np.array(sums[side]).sum(1) / counts.sum(0)).mean(0).round(4).tolist()
    res.update(a=f"{sweep_a}/{model_a}", b=f"{sweep_b}/{model_b}", seeds=list(seeds), data=data_desc,
               rmse_m_a=rmse("a"), rmse_m_b=rmse("b"), samples=int(len(ref_index)))
    return res


def compare_table_md(res: dict) -> str:
    """The comparison as a markdown table, one row per horizon."""
    lo, hi = res["ci95_pct"]
    lines = [f"`{res['a']}` against `{res['b']}`: seeds {res['seeds']}, {res['data']}, test split "
             f"({res['samples']:,} samples of {res['vehicles']:,} vehicles, {res['draws']:,} redraws of the vehicles)",
             "", "| horizon | a (m) | b (m) | a vs b | 95% interval over vehicles | resolved | a vs b per seed |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for j in range(len(res["diff_pct"])):
        resolved = "a better" if hi[j] < 0 else "b better" if lo[j] > 0 else "no"
        seeds = " ".join(f"{s[j]:+.2f}%" for s in res["per_seed_diff_pct"])
        lines.append(f"| {j + 1} s | {res['rmse_m_a'][j]:.4f} | {res['rmse_m_b'][j]:.4f} | {res['diff_pct'][j]:+.2f}% "
                     f"| [{lo[j]:+.2f}%, {hi[j]:+.2f}%] | {resolved} | {seeds} |")
    return "\n".join(lines) + "\n"


def plot_comparison(res: dict, out: str | Path) -> Path:
    """A PNG of the comparison: per horizon the difference (dot), its 95% interval over test
    vehicles (bar) and each seed's difference (crosses); below zero the first model is better."""
    from gisnet_jax.plots import _plt

    plt = _plt()
    h = np.arange(1, len(res["diff_pct"]) + 1)
    lo, hi = (np.asarray(x) for x in res["ci95_pct"])
    d = np.asarray(res["diff_pct"])
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.errorbar(h, d, yerr=[d - lo, hi - d], fmt="o", color="tab:blue", capsize=4,
                label="seed mean, 95% interval over test vehicles")
    for k, seed_diff in enumerate(res["per_seed_diff_pct"]):
        ax.plot(h + 0.12, seed_diff, "x", color="tab:orange", label="each seed" if k == 0 else None)
    ax.set_xticks(h, [f"{x} s" for x in h])
    ax.set_ylabel("RMSE difference (%)")
    ax.set_title(f"{res['a']} vs {res['b']}\n({res['vehicles']} test vehicles; < 0: the first is better)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out

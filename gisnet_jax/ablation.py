"""Ablation sweeps: the baselines and GISNet's ablations under one data set, budget and seeds."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from gisnet_jax.config import Config, resolve
from gisnet_jax.errors import GisnetError
from gisnet_jax.evaluate import PUBLISHED
from gisnet_jax.io import write_atomic_text, write_json
from gisnet_jax.training import train_and_evaluate

__all__ = ["VARIANTS", "DEFAULT_VARIANTS", "variant_config", "run_ablation", "merge_ablation", "ablation_markdown"]

# name -> (model, preset (None: the sweep's), dotted config fields on top)
VARIANTS = {
    "cv": ("cv", None, {}),
    "v_lstm": ("v_lstm", None, {}),
    "s_lstm": ("s_lstm", None, {}),
    "cs_lstm": ("cs_lstm", None, {}),
    "nls_lstm": ("nls_lstm", None, {}),
    "gisnet": ("gisnet", None, {}),
    "gisnet-no_traj": ("gisnet", None, {"model.use_traj": False}),
    "gisnet-no_social": ("gisnet", None, {"model.social": "none"}),
    "gisnet-no_info": ("gisnet", None, {"model.use_info": False}),
    "gisnet-gcn1": ("gisnet", None, {"model.gcn_layers": 1}),
    "gisnet-gcn3": ("gisnet", None, {"model.gcn_layers": 3}),
    "gisnet-full_graph": ("gisnet", None, {"model.graph": "full"}),
    "gisnet-self_graph": ("gisnet", None, {"model.graph": "self"}),  # x_info's layers without the sharing
    # the paper's graph: the grid's vehicles alone, with the paper's propagation; and each
    # half of the default's change to it (docs/recipe.md)
    "gisnet-paper_graph": ("gisnet", None, {"data.graph_ahead_ft": 0.0, "model.gcn_norm": "symmetric"}),
    "gisnet-grid_graph": ("gisnet", None, {"data.graph_ahead_ft": 0.0}),
    "gisnet-symmetric_graph": ("gisnet", None, {"model.gcn_norm": "symmetric"}),
    "gisnet-autoregressive": ("gisnet", None, {"model.decoder": "autoregressive"}),
    "gisnet-branch_norm": ("gisnet", None, {"model.branch_norm": True}),
    # probabilistic output: a bivariate normal per step (MSE, then NLL)
    "gisnet-gaussian": ("gisnet", None, {"model.head": "gaussian"}),
    "cs_lstm-gaussian": ("cs_lstm", None, {"model.head": "gaussian"}),
    "v_lstm-gaussian": ("v_lstm", None, {"model.head": "gaussian"}),
    # CS-LSTM(M): six maneuver-conditioned modes and the maneuver head
    "gisnet-maneuvers": ("gisnet", None, {"model.head": "gaussian", "model.maneuvers": True}),
    "cs_lstm-maneuvers": ("cs_lstm", None, {"model.head": "gaussian", "model.maneuvers": True}),
    # the paper's preset (gisnet_jax/configs/paper.py), whatever the sweep's
    "gisnet-paper": ("gisnet", "paper", {}),
    "cs_lstm-paper": ("cs_lstm", "paper", {}),
    "v_lstm-paper": ("v_lstm", "paper", {}),
    # MATF (Table I's MATS row): every vehicle of the scene predicted; deterministic and GAN
    "mats": ("mats", None, {}),
    "mats-gan": ("mats-gan", None, {}),
    # Table I's GAIL-GRU row: a GRU policy in the replay simulator, cloned, and cloned then GAIL
    "bc_gru": ("bc_gru", None, {}),
    "gail_gru": ("gail_gru", None, {}),
}
DEFAULT_VARIANTS = ("cv", "v_lstm", "s_lstm", "cs_lstm", "nls_lstm", "gisnet", "gisnet-no_social", "gisnet-no_info",
                    "gisnet-full_graph")


def variant_config(variant: str, seed: int, preset: str = "default", given: dict | None = None) -> Config:
    """The Config of one run of a sweep: the variant's preset (else the sweep's), its model, the
    sweep's flags `given` (dotted fields), the variant's own fields on top, and the seed."""
    model, own_preset, switches = VARIANTS[variant]
    return resolve(own_preset or preset, model, {**(given or {}), **switches, "train.seed": seed})


def run_ablation(workdir: str | Path, variants=DEFAULT_VARIANTS, seeds=(0,), preset: str = "default",
                 given: dict | None = None, init_from: str | None = None, log=print, progress: bool = True,
                 shard: tuple[int, int] | None = None, command: str | None = None,
                 devices: int | str | None = None) -> dict | None:
    """Trains every variant for every seed (each in workdir/<variant>-seed<k>, resumable), then
    writes ablation.json and ablation.md.

    `given`: the sweep's dotted config fields, for every run. With `init_from`, another sweep's
    folder, each run but cv's starts from the parameters of that sweep's run of the same
    variant and seed (fine-tuning).

    `shard` = (i, n): train only every n-th (variant, seed) pair from the i-th, for job
    arrays; nothing is summarised (`merge_ablation` does that once every part is done).
    `command`: the command line, recorded in ablation.json. `devices`: as `train_and_evaluate`'s."""
    pairs = _pairs(variants, seeds)
    if shard is not None:
        i, n = shard
        if not (n >= 1 and 0 <= i < n):
            raise GisnetError(f"--shard {i}/{n}: expected I/N with 0 <= I < N")
        pairs = pairs[i::n]
    workdir = Path(workdir)
    # every configuration first, so that one that does not resolve stops the sweep before it trains
    runs = []
    for v, seed in pairs:
        wd = workdir / f"{v}-seed{seed}"
        cfg = variant_config(v, seed, preset, given)
        if init_from is not None and cfg.model.trainable:  # a sweep's --init-from is a sweep: each run's namesake
            cfg = cfg.replace(init_from=str(Path(init_from) / wd.name))
        runs.append((v, seed, wd, cfg))
    workdir.mkdir(parents=True, exist_ok=True)
    for v, seed, wd, cfg in runs:
        log(f"{v} seed {seed}: {wd}")
        # a finished run is reused, an interrupted one resumed, a shorter one extended
        train_and_evaluate(cfg, wd, log=log, progress=progress, devices=devices)
    if shard is not None:
        log(f"part {shard[0]}/{shard[1]} done ({len(pairs)} runs); when every part is done: the same command with "
            "--merge instead of --shard")
        return None
    return merge_ablation(workdir, variants, seeds, preset, given, init_from, command)


def merge_ablation(workdir: str | Path, variants=DEFAULT_VARIANTS, seeds=(0,), preset: str = "default",
                   given: dict | None = None, init_from: str | None = None, command: str | None = None) -> dict:
    """ablation.json and ablation.md from the finished runs of every (variant, seed) pair."""
    workdir = Path(workdir)
    runs, missing = {}, []
    for v, seed in _pairs(variants, seeds):
        path = workdir / f"{v}-seed{seed}" / "results.json"
        if not path.exists():
            missing.append(path.parent.name)
            continue
        runs.setdefault(v, []).append(json.loads(path.read_text()))
    if missing:
        raise GisnetError(f"{workdir}: no finished run for {', '.join(missing)}; run the parts that train them first")
    summary = _summarise(runs)
    first = next(iter(runs.values()))[0]
    train = variant_config(next(iter(runs)), seeds[0], preset, given).train
    from gisnet_jax.training.workdir import git_commit

    out = {"variants": summary, "seeds": list(seeds), "data": first["data"], "preset": preset,
           "command": command,
           "date": time.strftime("%Y-%m-%d"), "git_commit": git_commit(),
           "budget": {"max_steps": train.max_steps, "epochs": train.epochs, "batch_size": train.batch_size},
           "options": {**first["options"], **({"init_from": init_from} if init_from is not None else {})}}
    write_json(workdir / "ablation.json", out)
    write_atomic_text(workdir / "ablation.md", ablation_markdown(out))
    return out


def _pairs(variants, seeds) -> list[tuple[str, int]]:
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise GisnetError(f"unknown variants {unknown}; valid: {', '.join(VARIANTS)}")
    return [(v, s) for v in variants for s in seeds]


def _improvement(ours, ref):
    return [round(100.0 * (r - o) / r, 2) if r > 0 else None for o, r in zip(ours, ref)]


def _summarise(runs: dict) -> dict:
    out = {}
    for v, rs in runs.items():
        arr = np.array([r["rmse_m"] for r in rs])
        out[v] = {"rmse_m_per_seed": arr.round(4).tolist(), "mean_rmse_m": arr.mean(0).round(4).tolist(),
                  "std_rmse_m": arr.std(0).round(4).tolist(), "n_test": rs[0]["n_test"]}
        # NLL: models with a Gaussian head; the neighbours' RMSE: mats; one sample's: mats-gan
        for key in ("nll", "coverage_2sigma", "minade_m", "minfde_m", "nbr_rmse_m", "rmse_one_sample_m"):
            if all(key in r for r in rs):
                a = np.array([r[key] for r in rs])
                out[v][f"mean_{key}"], out[v][f"std_{key}"] = a.mean(0).round(4).tolist(), a.std(0).round(4).tolist()
        if all("n_nbr" in r for r in rs):
            out[v]["n_nbr"] = rs[0]["n_nbr"]
        if all("rmse_m_components" in r for r in rs):
            out[v]["components"] = {part: {"mean_rmse_m": np.array([r["rmse_m_components"][part] for r in rs])
                                           .mean(0).round(4).tolist()} for part in rs[0]["rmse_m_components"]}
        if all("rmse_m_by_context" in r for r in rs):
            out[v]["context"] = {}
            # the groups every run has (runs scored before a group was added lack it)
            for group in (g for g in rs[0]["rmse_m_by_context"] if all(g in r["rmse_m_by_context"] for r in rs)):
                a = np.array([r["rmse_m_by_context"][group]["rmse_m"] for r in rs])
                out[v]["context"][group] = {"n": rs[0]["rmse_m_by_context"][group]["n"],
                                            "mean_rmse_m": a.mean(0).round(4).tolist(),
                                            "std_rmse_m": a.std(0).round(4).tolist()}
        if all("maneuver_accuracy" in r for r in rs):
            for k in ("lateral", "longitudinal"):
                a = np.array([r["maneuver_accuracy"][k] for r in rs])
                out[v][f"mean_{k}_accuracy"] = round(float(a.mean()), 4)
    for ref in ("cs_lstm", "cv"):
        if ref in out:
            for v in out:
                out[v][f"improvement_vs_{ref}_pct"] = _improvement(out[v]["mean_rmse_m"], out[ref]["mean_rmse_m"])
    return out


def ablation_markdown(res: dict) -> str:
    lines = [f"# Ablation: RMSE (m), mean ± std over seeds {res['seeds']}", "",
             f"Data: {res['data']}; budget: {res['budget']}; options: {res['options']}.", "",
             "| variant | 1 s | 2 s | 3 s | 4 s | 5 s | vs CS-LSTM (%) | vs CV (%) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for v, s in res["variants"].items():
        cells = [f"{m:.2f} ± {d:.2f}" for m, d in zip(s["mean_rmse_m"], s["std_rmse_m"])]
        imp = lambda k: " / ".join("-" if x is None else f"{x:+.1f}" for x in s.get(k, [])) or "n/a"
        lines.append(f"| {v} | " + " | ".join(cells) + f" | {imp('improvement_vs_cs_lstm_pct')} | "
                     f"{imp('improvement_vs_cv_pct')} |")
    prob = {v: x for v, x in res["variants"].items() if "mean_nll" in x}
    if prob:
        lines += ["", "Gaussian heads: NLL of the truth (positions in m, mean ± std over seeds) and the share of "
                  "truths inside the 2-sigma ellipse (nominal 86%):", "",
                  "| variant | NLL 1 s | 2 s | 3 s | 4 s | 5 s | in 2 sigma, 1-5 s |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for v, x in prob.items():
            lines.append(f"| {v} | " + " | ".join(f"{m:.2f} ± {d:.2f}" for m, d in zip(x["mean_nll"], x["std_nll"]))
                         + " | " + " ".join(f"{c:.0%}" for c in x["mean_coverage_2sigma"]) + " |")
    comp = {v: x["components"] for v, x in res["variants"].items() if "components" in x}
    if comp:
        lines += ["", "The error's parts across the road (x) and along it (y), RMSE (m), mean over seeds, at 1-5 s:", "",
                  "| variant | across | along |", "| --- | --- | --- |"]
        for v, c in comp.items():
            lines.append(f"| {v} | " + " | ".join(" ".join(f"{x:.2f}" for x in c[part]["mean_rmse_m"])
                                                 for part in ("across", "along")) + " |")
    ctx = {v: x["context"] for v, x in res["variants"].items() if "context" in x}
    if ctx:
        first = next(iter(ctx.values()))  # every variant scores the same test samples
        groups = [g for g in first if all(g in c for c in ctx.values())]
        lines += ["", "By scene context (the neighbours in the sample's grid; a leader: ahead in the target's own "
                  "lane; the target's speed over the last second of its history): RMSE (m) at 1 s / 5 s, mean over "
                  "seeds:", "",
                  "| variant | " + " | ".join(f"{g} ({first[g]['n']:,})" for g in groups) + " |",
                  "| --- |" + " --- |" * len(groups)]
        for v, c in ctx.items():
            lines.append(f"| {v} | " + " | ".join(f"{c[g]['mean_rmse_m'][0]:.2f} / {c[g]['mean_rmse_m'][-1]:.2f}"
                                                 for g in groups) + " |")
    man = {v: x for v, x in res["variants"].items() if "mean_lateral_accuracy" in x}
    if man:
        lines += ["", "Maneuver modes: accuracy of the maneuver head (mean over seeds), and the smallest average "
                  "and final displacement error over the six modes (m):", "",
                  "| variant | lateral | longitudinal | minADE | minFDE |", "| --- | --- | --- | --- | --- |"]
        for v, x in man.items():
            lines.append(f"| {v} | {x['mean_lateral_accuracy']:.1%} | {x['mean_longitudinal_accuracy']:.1%} | "
                         f"{x['mean_minade_m']:.2f} | {x['mean_minfde_m']:.2f} |")
    lines += ["", "Improvement = (reference - variant) / reference per horizon, as the paper reports it "
              "(positive: lower RMSE than the reference).", "",
              "Published (paper's Table I, real NGSIM, not comparable with other data):", "",
              "| model | 1 s | 2 s | 3 s | 4 s | 5 s |", "| --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {m} | " + " | ".join(f"{x:.2f}" for x in vals) + " |" for m, vals in PUBLISHED.items()]
    return "\n".join(lines) + "\n"


def ablation_summary(res: dict, width: int = 100) -> str:
    """The terminal's table of a sweep (at most `width` columns): mean ± std RMSE at 1-5 s per
    variant; ablation.md keeps every table."""
    lines = [f"{'RMSE (m), ' + str(len(res['seeds'])) + ' seed(s)':<24}" + "".join(f"{h:>14}" for h in
                                                                                ("1 s", "2 s", "3 s", "4 s", "5 s"))]
    for name, v in res["variants"].items():
        lines.append(f"{name:<24.24}" + "".join(f"{m:>8.3f}±{sd:<5.3f}" for m, sd in zip(v["mean_rmse_m"],
                                                                                       v["std_rmse_m"])))
    return "\n".join(line[:width] for line in lines)

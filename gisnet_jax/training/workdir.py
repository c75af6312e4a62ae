"""A run's folder: the config check on resume, provenance, the budget's extension, the curve
file, results records, and rescoring a finished run on other data."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jax

from gisnet_jax.data.batching import iterate_batches
from gisnet_jax.errors import ConfigMismatchError, GisnetError
from gisnet_jax.evaluate import HORIZONS_S, evaluate_split, make_eval_step
from gisnet_jax.io import write_atomic_text, write_json
from gisnet_jax.models.factory import ABLATION_FIELDS, config_from_dict, create_model, is_trainable
from gisnet_jax.training.checkpoints import CheckpointStore
from gisnet_jax.training.config import (FLAG_GROUPS, LEGACY_GAUSSIAN_LR, TrainConfig, build_model,
                                       train_config_from_dict)
from gisnet_jax.training.data import batch_spec, load_data
from gisnet_jax.training.step import eval_variables, init_state, make_optimizer

__all__ = ["check_workdir_config", "write_run_config", "record_extension", "truncate_metrics", "result_record",
           "variant_name", "load_run_config", "restore_variables", "evaluate_workdir"]


def versions() -> dict:
    import importlib.metadata as md

    out = {"python": sys.version.split()[0]}
    for p in ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy", "pandas", "jraph", "gisnet-jax"):
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            pass
    return out


def git_commit() -> str | None:
    try:
        here = Path(__file__).resolve().parent
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        return r.stdout.strip() or None if r.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def _extends(old: dict, new: dict, diff: list) -> bool:
    """True when `new` only gives the run a larger budget (--max-steps or --epochs)."""
    if not diff or not set(diff) <= {"max_steps", "epochs"}:
        return False
    if old["max_steps"] is not None and new["max_steps"] is not None:
        return new["max_steps"] > old["max_steps"] and old["epochs"] == new["epochs"]
    if old["max_steps"] is None and new["max_steps"] is None:
        return old["epochs"] is not None and new["epochs"] is not None and new["epochs"] > old["epochs"]
    return False


def _saved_peak_lr(saved: dict, old_cfg: TrainConfig) -> float:
    """The rate that a saved run trained at: recorded since the Gaussian head's default rose;
    before that, a Gaussian head without a rate of its own ran at LEGACY_GAUSSIAN_LR."""
    if "peak_lr" in saved:
        return saved["peak_lr"]
    return LEGACY_GAUSSIAN_LR if old_cfg.lr is None and old_cfg.head == "gaussian" else old_cfg.peak_lr()


def check_workdir_config(workdir: Path, config: TrainConfig) -> str:
    """"new", "resume" or "extend" (the same run with a larger --max-steps or --epochs); raises
    ConfigMismatchError when the workdir's run had other options."""
    path = workdir / "config.json"
    if not path.exists():
        return "new"
    saved = json.loads(path.read_text())
    old_cfg = train_config_from_dict(saved.get("config", {}))
    old, new = old_cfg.to_dict(), config.to_dict()
    diff = [k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    # what counts is the rate: one given there that is the default now (or back) is the same run
    rates = _saved_peak_lr(saved, old_cfg), config.peak_lr()
    diff = sorted([k for k in diff if k != "lr"] + (["lr"] if rates[0] != rates[1] else []))
    if old_cfg.graph_ahead() == config.graph_ahead():  # the reach the model gets, not how it was asked for
        diff = [k for k in diff if k != "graph_ahead_ft"]
    # a switch left at the model's default there and given now with the value that default had
    # is the same run (the way to resume it once the default has changed), and so is a switch
    # given there that the model's default now is: what counts is the model they resolve to
    was = config_from_dict(saved["model_config"]) if "model_config" in saved else None
    old_m, new_m = (_as_json(was), _as_json(build_model(config)[0])) if was is not None else (None, None)
    same_model = was is not None and old_m == new_m
    diff = [k for k in diff if not (k in ABLATION_FIELDS and (same_model or (
        old.get(k) is None and was is not None and getattr(was, k) == new.get(k))))]
    extend = _extends(old, new, diff)
    if extend:
        diff = []
    if not diff and was is not None:  # the same switches may resolve to other model defaults
        changed = [k for k in sorted(old_m) if old_m[k] != new_m.get(k)]
        if changed:
            desc = "; ".join(f"{k}: {old_m[k]!r} there, {new_m.get(k)!r} now" for k in changed)
            raise ConfigMismatchError(f"{workdir} holds a run of another model definition ({desc}); use another "
                                      "--workdir, or pass those options explicitly to resume")
    if diff:
        shown = lambda k, i: f"{rates[i]:g}" if k == "lr" else repr((old, new)[i].get(k))
        desc = "; ".join(f"{_FLAGS.get(k, '--' + k.replace('_', '-'))}: {shown(k, 0)} there, {shown(k, 1)} now"
                         for k in diff)
        raise ConfigMismatchError(f"{workdir} holds a run with other options ({desc}); use another --workdir "
                                  "or the same options to resume (a larger --max-steps or --epochs extends it)")
    return "extend" if extend else "resume"


# the command-line flag of each TrainConfig field (--hist-noise for hist_noise_ft, ...)
_FLAGS = {field: flag for rows in FLAG_GROUPS.values() for flag, field, _ in rows}


def _as_json(mcfg) -> dict:
    """A model config as config.json holds it (tuples as lists), so that two compare alike."""
    return json.loads(json.dumps(dataclasses.asdict(mcfg)))


def write_run_config(workdir: Path, config: TrainConfig, mcfg, data_desc: str, spec) -> None:
    """config.json: the options, the resolved model, versions, commit, data and batch shape."""
    workdir.mkdir(parents=True, exist_ok=True)
    write_atomic_text(workdir / "config.json", json.dumps(
        {"config": config.to_dict(), "peak_lr": config.peak_lr(), "model_config": dataclasses.asdict(mcfg),
         "versions": versions(),
         "git_commit": git_commit(), "data": data_desc, "batch_spec": dataclasses.asdict(spec)}, indent=2))


def restore_variables(workdir: Path, model, config: TrainConfig, example_batch, which: str = "best"):
    """Model variables from the workdir's best (or latest) checkpoint, and its meta (with
    meta["checkpoint"] = {"kind", "step"})."""
    like = init_state(model, make_optimizer(config), example_batch, config.seed, config.ema)
    with CheckpointStore(workdir, config.keep_checkpoints) as store:
        state, meta = store.restore_for_eval(like, which)
    return eval_variables(state), meta


def initial_variables(init_from: str, mcfg, like: dict, example_batch) -> tuple[dict, str]:
    """(variables, what differs): the variables that --init-from names, those of the best
    checkpoint (else the latest) of that workdir, whose parameters and batch-norm statistics
    must have the shapes of `like`, this run's own; and the model options in which that run
    differs from this one ("" when none)."""
    src = Path(init_from).expanduser()
    src_config, src_mcfg = load_run_config(src)
    if not is_trainable(src_mcfg):  # this run's own model is checked by TrainConfig
        raise GisnetError(f"--init-from {init_from}: a run of {src_mcfg.name}, which has no parameters to start from")
    variables, _ = restore_variables(src, create_model(src_mcfg), src_config, example_batch)
    shapes = lambda tree: jax.tree_util.tree_map(lambda x: tuple(x.shape), tree)
    theirs = {k: shapes(variables[k]) for k in ("params", "batch_stats")}  # eval_variables: both keys
    ours = {k: shapes(like.get(k, {})) for k in ("params", "batch_stats")}
    a, b = _as_json(src_mcfg), _as_json(mcfg)
    changed = "; ".join(f"{k}: {a.get(k)!r} there, {b.get(k)!r} here" for k in sorted(b) if a.get(k) != b.get(k))
    if theirs != ours:
        raise GisnetError(f"--init-from {init_from}: its model's parameters do not fit this run's model "
                          f"({changed or 'another model definition'}); start from a run of the same model")
    return variables, changed


def record_extension(workdir: Path, config: TrainConfig) -> None:
    """config.json takes the new budget and lists the old one under "extended"; the shorter
    run's results.json is kept as results-<steps>-steps.json (it no longer describes the run)."""
    path = workdir / "config.json"
    saved = json.loads(path.read_text())
    old = saved["config"]
    results = workdir / "results.json"
    kept = None
    if results.exists():
        steps = json.loads(results.read_text()).get("train_steps")
        kept = workdir / f"results-{steps}-steps.json"
        results.replace(kept)
    saved.setdefault("extended", []).append(
        {"from": {"max_steps": old.get("max_steps"), "epochs": old.get("epochs")},
         "to": {"max_steps": config.max_steps, "epochs": config.epochs},
         "previous_results": kept.name if kept else None, "date": time.strftime("%Y-%m-%d %H:%M:%S")})
    saved["config"] = config.to_dict()
    write_atomic_text(path, json.dumps(saved, indent=2))


def truncate_metrics(path: Path, step: int) -> None:
    """Drops curve records past `step` (written before an interruption; they are redone)."""
    if path.exists():
        keep = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
        write_atomic_text(path, "".join(line + "\n" for line in keep))


def result_record(config: TrainConfig, data_config: TrainConfig, split: str, res: dict, data_desc: str) -> dict:
    """The results.json form of an evaluation: model, split, horizons, RMSE, data, options."""
    return {"model": config.model, "split": split, "horizons_s": list(HORIZONS_S),
            "rmse_m": [round(float(v), 4) for v in res["rmse_m"]],
            "rmse_m_per_step": [round(float(v), 4) for v in res["rmse_m_per_step"]],
            "n_test": res["n"], "data": data_desc,
            **{k: [round(float(v), 4) for v in res[k]]
               for k in ("nll", "coverage_1sigma", "coverage_2sigma", "rmse_weighted_m", "rmse_labelled_m") if k in res},
            # over the six maneuver modes with --maneuvers on, else of the one prediction
            "minade_m": round(float(res["minade_m"]), 4), "minfde_m": round(float(res["minfde_m"]), 4),
            **({"maneuver_accuracy": res["maneuver_accuracy"]} if "maneuver_accuracy" in res else {}),
            # the error across the road (x) and along it (y)
            **({"rmse_m_components": {k: [round(float(v), 4) for v in vals]
                                      for k, vals in res["rmse_m_components"].items()}}
               if "rmse_m_components" in res else {}),
            # by scene context: the neighbours in the sample's grid, a leader among them or not
            **({"rmse_m_by_context": {k: {"n": g["n"], "rmse_m": [round(float(v), 4) for v in g["rmse_m"]]}
                                      for k, g in res["rmse_m_by_context"].items()}}
               if "rmse_m_by_context" in res else {}),
            "options": {**data_config.protocol().to_dict(), **config.model_overrides(),
                        **({"init_from": config.init_from} if config.init_from is not None else {})},
            "variant": variant_name(config)}


def variant_name(config: TrainConfig) -> str:
    o = config.model_overrides()
    return config.model + "".join(f"+{k}={v}" for k, v in sorted(o.items()))


def load_run_config(workdir: Path) -> tuple[TrainConfig, Any]:
    """The training and model configs that a workdir's run was made with."""
    path = Path(workdir) / "config.json"
    if not path.exists():
        raise GisnetError(f"{workdir}: no config.json; expected the workdir of a training run")
    saved = json.loads(path.read_text())
    config = train_config_from_dict(saved["config"])
    mcfg = config_from_dict(saved["model_config"]) if "model_config" in saved else build_model(config)[0]
    return config, mcfg


def evaluate_workdir(workdir: str | Path, data_dir: str | None = None, split: str = "test",
                     out: str | Path | None = None, log=print, progress: bool = True) -> tuple[dict, Path]:
    """Scores the best checkpoint of `workdir` on a split of its own data or of `data_dir`.

    Writes a JSON of results.json's form to `out` (default eval-<data>-<split>.json in the
    workdir); never touches the training run's results.json.
    """
    workdir = Path(workdir)
    config, mcfg = load_run_config(workdir)
    if split not in ("train", "val", "test", "all"):
        raise GisnetError(f"unknown split {split!r}; valid: train, val, test, all")
    data_config = dataclasses.replace(config, data_dir=data_dir) if data_dir else config
    model = create_model(mcfg)
    prep, _, data_desc = load_data(data_config, log=log)
    spec = batch_spec(prep, config.eval_batch_size)
    idx = prep.split_indices(split)
    if len(idx) == 0:
        raise GisnetError(f"the {split} split of {data_desc} holds no samples")
    example = next(iterate_batches(prep, idx[:1], spec, shuffle=False))
    checkpoint = None
    if is_trainable(mcfg):
        variables, meta = restore_variables(workdir, model, config, example)
        checkpoint = meta["checkpoint"]
    else:
        variables = {}
    res = evaluate_split(make_eval_step(model), variables, prep, idx, spec, progress=progress, desc=split)
    result = result_record(config, data_config, split, res, data_desc)
    result.update(workdir=str(workdir), checkpoint=checkpoint)
    if out is None:
        tag = Path(data_dir).expanduser().name if data_dir else "own"
        out = workdir / f"eval-{tag}-{split}.json"
    out = Path(out)
    if out.resolve() == (workdir / "results.json").resolve():
        raise GisnetError(f"{out}: refusing to overwrite the training run's results.json; choose another --out")
    write_json(out, result)
    return result, out

"""A run's folder: the config check on resume (and the schema version), provenance, the
budget's extension, the curve file, results records, loading a trained run, and rescoring a
finished run on other data."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jax

import numpy as np

from gisnet_jax.config import BUDGET_FIELDS, SCHEMA_VERSION, SECTIONS, Config, flag_of
from gisnet_jax.data.batching import Batch
from gisnet_jax.data.protocol import N_CELLS, T_FUT, T_HIST
from gisnet_jax.data.reader import MAX_LANE
from gisnet_jax.errors import ConfigMismatchError, GisnetError
from gisnet_jax.evaluate import HORIZONS_S, evaluate_split, make_eval_step
from gisnet_jax.io import write_atomic_text, write_json
from gisnet_jax.models.factory import create_model
from gisnet_jax.training.checkpoints import CheckpointStore
from gisnet_jax.training.data import batch_spec, load_data
from gisnet_jax.training.step import eval_variables, init_state, make_optimizer

__all__ = ["check_workdir_config", "write_run_config", "record_extension", "truncate_metrics", "result_record",
           "variant_name", "load_run_config", "load_run", "restore_variables", "shape_batch", "evaluate_workdir"]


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


def _extends(old, new) -> bool:
    """True when the train section `new` gives the run of `old` a larger budget (--max-steps or --epochs)."""
    if old.max_steps is not None and new.max_steps is not None:
        return new.max_steps > old.max_steps and old.epochs == new.epochs
    if old.max_steps is None and new.max_steps is None:
        return old.epochs is not None and new.epochs is not None and new.epochs > old.epochs
    return False


def load_run_config(workdir: str | Path) -> Config:
    """The Config that a workdir's run was made with; a workdir of another SCHEMA_VERSION is
    refused with one line that says what to do."""
    path = Path(workdir) / "config.json"
    if not path.exists():
        raise GisnetError(f"{workdir}: no config.json; expected the workdir of a training run")
    saved = json.loads(path.read_text())
    version = saved.get("schema_version", 0)
    if version != SCHEMA_VERSION:
        commit = saved.get("git_commit") or "unknown"
        raise ConfigMismatchError(f"{workdir} was written by configuration version {version} (commit {commit}); this "
                                  f"is version {SCHEMA_VERSION}: train again in another --workdir, or check out "
                                  "that commit to resume or rescore it")
    try:
        return Config.from_dict(saved["config"])
    except (GisnetError, TypeError) as e:
        raise ConfigMismatchError(f"{workdir}/config.json: {e}") from None


def check_workdir_config(workdir: Path, config: Config) -> str:
    """"new", "resume" or "extend" (the same run with a larger --max-steps or --epochs); raises
    ConfigMismatchError when the workdir's run had other options or another schema version."""
    if not (Path(workdir) / "config.json").exists():
        return "new"
    old = load_run_config(workdir)
    there, now = old.flat(), config.flat()
    diff = [k for k in there if there[k] != now[k]]
    if not diff:
        return "resume"
    if set(diff) <= set(BUDGET_FIELDS) and _extends(old.train, config.train):
        return "extend"
    desc = "; ".join(f"{_flag(k)}: {there[k]!r} there, {now[k]!r} now" for k in diff)
    raise ConfigMismatchError(f"{workdir} holds a run with other options ({desc}); use another --workdir "
                              "or the same options to resume (a larger --max-steps or --epochs extends it)")


def _flag(key: str) -> str:
    section, name = key.split(".", 1)
    return flag_of(section, next(f for f in dataclasses.fields(SECTIONS[section]) if f.name == name))


def write_run_config(workdir: Path, config: Config, data_desc: str, spec) -> None:
    """config.json: the schema version, the configuration, versions, commit, data and batch shape."""
    workdir.mkdir(parents=True, exist_ok=True)
    write_atomic_text(workdir / "config.json", json.dumps(
        {"schema_version": SCHEMA_VERSION, "config": config.to_dict(), "versions": versions(),
         "git_commit": git_commit(), "data": data_desc, "batch_spec": dataclasses.asdict(spec)}, indent=2))


def shape_batch() -> Batch:
    """A batch of one scene with one neighbour in every cell: the shapes that initialise a
    model's variables (which do not depend on the batch's sizes) before a checkpoint fills them."""
    n = N_CELLS + 1
    return Batch(np.zeros((1, T_HIST, 2), np.float32), np.zeros((1, T_FUT, 2), np.float32),
                 np.zeros((1, T_FUT), bool), np.ones(1, bool), np.zeros((n, T_HIST, 2), np.float32),
                 np.zeros(n, np.int32), np.ones(n, np.int32), np.zeros(n, bool), np.zeros(1, np.int32),
                 np.zeros(1, np.int32), np.zeros((n, T_FUT, 2), np.float32), np.zeros((n, T_FUT), bool),
                 np.zeros((1, 3, 2), np.float32), np.ones((1, 2), np.float32), np.ones((n, 2), np.float32),
                 np.arange(MAX_LANE + 1, dtype=np.float32)[None] * 12.0)


def state_like(model, config: Config, example_batch=None):
    """The restore target of the run's checkpoints: the shapes and dtypes of a fresh TrainState
    of its model and optimiser, on the default device, traced and never computed (computing it
    compiled and ran the model's initialisation, about 5 s of every run loaded from an empty
    compilation cache)."""
    batch = shape_batch() if example_batch is None else example_batch
    shapes = jax.eval_shape(lambda: init_state(model, make_optimizer(config.train), batch, config.train.seed,
                                               config.train.ema))
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), shapes)


def restore_variables(workdir: Path, model, config: Config, example_batch=None, which: str = "best"):
    """Model variables from the workdir's best (or latest) checkpoint, and its meta (with
    meta["checkpoint"] = {"kind", "step"})."""
    like = state_like(model, config, example_batch)
    with CheckpointStore(workdir, config.train.keep_checkpoints) as store:
        state, meta = store.restore_for_eval(like, which)
    return eval_variables(state), meta


def load_run(workdir: str | Path, which: str = "best") -> tuple[Config, Any, dict, dict | None]:
    """(config, flax module, variables, checkpoint) of a trained run: its best checkpoint (or
    the latest); cv has no variables ({}) and no checkpoint (None). The one loader of a
    trained run: evaluation, the predictor, the probe and --init-from use it."""
    workdir = Path(workdir)
    config = load_run_config(workdir)
    model = create_model(config.model)
    if not config.model.trainable:
        return config, model, {}, None
    variables, meta = restore_variables(workdir, model, config, which=which)
    return config, model, variables, meta["checkpoint"]


def initial_variables(init_from: str, mcfg, like: dict) -> tuple[dict, str]:
    """(variables, what differs): the variables that --init-from names, those of the best
    checkpoint (else the latest) of that workdir, whose parameters and batch-norm statistics
    must have the shapes of `like`, this run's own; and the model options in which that run
    differs from this one ("" when none)."""
    src_config, _, variables, _ = load_run(Path(init_from).expanduser())
    if not src_config.model.trainable:  # this run's own model is checked by Config
        raise GisnetError(f"--init-from {init_from}: a run of {src_config.model.name}, which has no parameters to "
                          "start from")
    shapes = lambda tree: jax.tree_util.tree_map(lambda x: tuple(x.shape), tree)
    theirs = {k: shapes(variables[k]) for k in ("params", "batch_stats")}  # eval_variables: both keys
    ours = {k: shapes(like.get(k, {})) for k in ("params", "batch_stats")}
    a, b = dataclasses.asdict(src_config.model), dataclasses.asdict(mcfg)
    changed = "; ".join(f"{k}: {a.get(k)!r} there, {b.get(k)!r} here" for k in sorted(b) if a.get(k) != b.get(k))
    if theirs != ours:
        raise GisnetError(f"--init-from {init_from}: its model's parameters do not fit this run's model "
                          f"({changed or 'another model definition'}); start from a run of the same model")
    return variables, changed


def record_extension(workdir: Path, config: Config) -> None:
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
        {"from": {"max_steps": old["train"]["max_steps"], "epochs": old["train"]["epochs"]},
         "to": {"max_steps": config.train.max_steps, "epochs": config.train.epochs},
         "previous_results": kept.name if kept else None, "date": time.strftime("%Y-%m-%d %H:%M:%S")})
    saved["config"] = config.to_dict()
    write_atomic_text(path, json.dumps(saved, indent=2))


def truncate_metrics(path: Path, step: int) -> None:
    """Drops curve records past `step` (written before an interruption; they are redone)."""
    if path.exists():
        keep = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
        write_atomic_text(path, "".join(line + "\n" for line in keep))


def result_record(config: Config, data_config: Config, split: str, res: dict, data_desc: str) -> dict:
    """The results.json form of an evaluation: model, split, horizons, RMSE, data, options."""
    return {"model": config.model.name, "split": split, "horizons_s": list(HORIZONS_S),
            "rmse_m": [round(float(v), 4) for v in res["rmse_m"]],
            "rmse_m_per_step": [round(float(v), 4) for v in res["rmse_m_per_step"]],
            "n_test": res["n"], "data": data_desc,
            **{k: [round(float(v), 4) for v in res[k]]
               for k in ("nll", "coverage_1sigma", "coverage_2sigma", "rmse_weighted_m", "rmse_labelled_m",
                         "rmse_one_sample_m", "nbr_rmse_m") if k in res},
            # mats: the neighbours of the grid with a full future, whose predictions nbr_rmse_m scores
            **({"n_nbr": res["n_nbr"]} if "n_nbr" in res else {}),
            # over the six maneuver modes with --maneuvers on, mats-gan's ten samples, else of the one prediction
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
            "options": {"preset": config.preset, **data_config.protocol().to_dict(), **config.changes()},
            "variant": variant_name(config)}


def variant_name(config: Config) -> str:
    """<model>[@<preset>][+field=value...]: the model and what its flags changed from its preset."""
    preset = "" if config.preset == "default" else f"@{config.preset}"
    return config.model.name + preset + "".join(f"+{k}={v}" for k, v in sorted(config.changes().items()))


def split_of_run(config: Config, data_dir: str | None, split: str, log=print):
    """(data config, prepared data, their description, the split's sample indices) of a run's
    own data or of `data_dir`, for scoring or predicting one split (train, val, test or all);
    only that split must hold samples."""
    if split not in ("train", "val", "test", "all"):
        raise GisnetError(f"unknown split {split!r}; valid: train, val, test, all")
    data_config = config.replace(data_dir=data_dir) if data_dir else config
    prep, _, data_desc = load_data(data_config, log=log, min_split=0)  # the split used is checked below
    idx = prep.split_indices(split)
    if len(idx) == 0:
        raise GisnetError(f"the {split} split of {data_desc} holds no samples")
    return data_config, prep, data_desc, idx


def output_path(workdir: Path, kind: str, data_dir: str | None, split: str, suffix: str) -> Path:
    """<workdir>/<kind>-<data>-<split><suffix>; <data> is data_dir's name, or "own"."""
    tag = Path(data_dir).expanduser().name if data_dir else "own"
    return Path(workdir) / f"{kind}-{tag}-{split}{suffix}"


def evaluate_workdir(workdir: str | Path, data_dir: str | None = None, split: str = "test",
                     out: str | Path | None = None, log=print, progress: bool = True,
                     devices: int | str = 1) -> tuple[dict, Path]:
    """Scores the best checkpoint of `workdir` on a split of its own data or of `data_dir`,
    each batch split across `devices` of this process ("auto": all of them).

    Writes a JSON of results.json's form to `out` (default eval-<data>-<split>.json in the
    workdir); never touches the training run's results.json.
    """
    workdir = Path(workdir)
    config, model, variables, checkpoint = load_run(workdir)
    data_config, prep, data_desc, idx = split_of_run(config, data_dir, split, log)
    spec = batch_spec(prep, config.train.eval_batch_size)
    local = jax.local_devices()
    n = len(local) if devices == "auto" else devices
    if n > len(local):
        raise GisnetError(f"--devices {n}: this process sees {len(local)} devices")
    res = evaluate_split(make_eval_step(model), variables, prep, idx, spec, progress=progress, desc=split,
                         devices=tuple(local[:n]) if n > 1 else None)
    result = result_record(config, data_config, split, res, data_desc)
    result.update(workdir=str(workdir), checkpoint=checkpoint)
    out = Path(out) if out is not None else output_path(workdir, "eval", data_dir, split, ".json")
    if out.resolve() == (workdir / "results.json").resolve():
        raise GisnetError(f"{out}: refusing to overwrite the training run's results.json; choose another --out")
    write_json(out, result)
    return result, out

"""Training: one jitted train step, the loop, orbax checkpoints with resume, and Table I output.

`train_and_evaluate(config, workdir)` is the whole job of ``python -m experiments.train_ngsim``:
prepare the data (the synthetic default when no data is given), train with validation and
early stopping, keep the latest and best checkpoints, then score the best one on the test
split and write ``results.json``, ``rmse_table.md`` and the test predictions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from gisnet_jax.data.batching import BatchSpec, epoch_order, iterate_batches, make_batch, nbr_budget, plan_batches
from gisnet_jax.data.cache import prepare
from gisnet_jax.data.errors import GisnetError, write_atomic_text
from gisnet_jax.data.protocol import ProtocolOptions
from gisnet_jax.data.synthetic import make_synthetic
from gisnet_jax.evaluate import (FT_TO_M, HORIZONS_S, evaluate_split, make_eval_step, rmse_table_md, write_json)
from gisnet_jax.models.factory import (ABLATION_FIELDS, config_from_dict, create_model, is_trainable, legacy_fuse_norm,
                                      model_config)

__all__ = ["TrainConfig", "TrainState", "ConfigMismatchError", "TrainingDivergedError", "train_and_evaluate",
           "make_train_step", "load_data", "build_model", "init_state", "default_cache_root"]


class ConfigMismatchError(GisnetError):
    """The workdir holds a run with other options."""


class TrainingDivergedError(GisnetError):
    """The loss became NaN or Inf."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Every option of a training run; written to ``config.json`` in the workdir."""

    model: str = "gisnet"
    # ablation switches (None: the named model's own setting)
    use_traj: bool | None = None
    social: str | None = None
    use_info: bool | None = None
    gcn_layers: int | None = None
    gcn_width: int | None = None
    graph: str | None = None
    decoder: str | None = None
    dropout: float | None = None
    fuse_norm: str | None = None
    branch_norm: bool | None = None
    output: str | None = None
    enc_input: str | None = None
    # data
    data_dir: str | None = None  # None: the embedded synthetic default
    synthetic_minutes: float = 5.0
    synthetic_seed: int = 0
    neighbours_all_splits: bool = False
    merge_us101_lanes: bool = True
    # optimisation
    batch_size: int = 128
    lr: float = 1e-3
    # learning-rate schedule: "constant" (the paper's Adam at lr) or "cosine" (linear warm-up
    # over warmup_steps, then cosine decay to lr * lr_end_frac at the last step)
    schedule: str = "cosine"
    warmup_steps: int = 100
    lr_end_frac: float = 0.01
    weight_decay: float = 0.0  # > 0: AdamW's decoupled weight decay
    ema: float = 0.995  # decay of the parameter average that is evaluated and saved (0: the raw parameters)
    clip_norm: float = 10.0
    seed: int = 0
    max_steps: int | None = 1500
    epochs: float | None = None
    eval_every: int = 150
    eval_batches: int = 20  # validation batches (of eval_batch_size) per evaluation during training
    eval_batch_size: int = 512
    patience: int = 6  # evaluations without improvement before early stopping
    bn_batches: int = 8  # training batches (of eval_batch_size) for the batch-norm statistics at each evaluation
    keep_checkpoints: int = 3

    def model_overrides(self) -> dict:
        return {k: getattr(self, k) for k in ABLATION_FIELDS if getattr(self, k) is not None}

    def protocol(self) -> ProtocolOptions:
        return ProtocolOptions(neighbours_all_splits=self.neighbours_all_splits,
                               merge_us101_lanes=self.merge_us101_lanes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def run_name(self) -> str:
        """<model>-<8 hex digits of the options but the budget>: the default workdir name, the
        same for the same options, so that running the same command again resumes or reuses
        the run, and the same command with a larger --max-steps or --epochs extends it."""
        opts = {k: v for k, v in self.to_dict().items() if k not in ("max_steps", "epochs")}
        return f"{self.model}-{hashlib.sha1(json.dumps(opts, sort_keys=True).encode()).hexdigest()[:8]}"


@flax.struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    ema_params: Any  # average of `params` that is evaluated and saved; {} when the average is off
    batch_stats: Any
    opt_state: Any
    rng: jax.Array  # raw uint32[2] key; per-step keys are fold_in(rng, step)


def default_cache_root() -> Path:
    return Path(os.environ.get("GISNET_CACHE", Path.home() / ".cache" / "gisnet_jax"))


def load_data(config: TrainConfig, log=print):
    """Prepared data of the run: `config.data_dir`, or the synthetic default (generated once)."""
    if config.data_dir:
        src = Path(config.data_dir).expanduser()
        tag = hashlib.sha1(str(src.resolve()).encode()).hexdigest()[:8]  # same-named folders stay apart
        cache = default_cache_root() / "prepared" / f"{src.resolve().name or 'data'}-{tag}"
        data_desc = str(src)
    else:
        tag = f"synthetic-us101-{config.synthetic_minutes:g}min-seed{config.synthetic_seed}"
        src = default_cache_root() / tag / "raw"
        if not (src / "trajectories-0750am-0805am.txt").exists():
            log(f"generating the synthetic default ({config.synthetic_minutes:g} simulated minutes) into {src}")
            make_synthetic(src, minutes=config.synthetic_minutes, seed=config.synthetic_seed)
        cache = src.parent / "prepared"
        data_desc = f"synthetic US-101-like traffic ({config.synthetic_minutes:g} min, seed {config.synthetic_seed})"
    prep, manifest = prepare(src, cache, config.protocol(), batch_size=config.batch_size, log=log)
    return prep, manifest, data_desc


def build_model(config: TrainConfig):
    mcfg = model_config(config.model, **config.model_overrides())
    return mcfg, create_model(mcfg)


def batch_spec(prep, batch_size: int) -> BatchSpec:
    return BatchSpec(batch_size, nbr_budget(prep.nbr_counts(), batch_size))


def init_state(model, tx, example_batch, seed: int, ema: float = 0.0) -> TrainState:
    rng = jax.random.PRNGKey(seed)
    p_rng, d_rng = jax.random.split(rng)
    variables = jax.jit(lambda r, b: model.init(r, b, train=False))({"params": p_rng, "dropout": d_rng},
                                                                     example_batch)
    params = variables.get("params", {})
    ema_params = jax.tree.map(jnp.copy, params) if ema > 0 else {}
    return TrainState(step=jnp.array(0, jnp.int32), params=params, ema_params=ema_params,
                      batch_stats=variables.get("batch_stats", {}), opt_state=tx.init(params),
                      rng=jax.random.fold_in(rng, 1))


def eval_variables(state: TrainState) -> dict:
    """The variables that are evaluated, saved as best and used for inference."""
    return {"params": state.ema_params if jax.tree.leaves(state.ema_params) else state.params,
            "batch_stats": state.batch_stats}


def masked_mse(pred, batch):
    """Mean squared error (ft^2) over valid future steps of real scenes."""
    mask = batch.fut_mask & batch.sample_mask[:, None]
    err = jnp.sum((pred - batch.fut) ** 2, -1)
    return jnp.sum(jnp.where(mask, err, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def make_train_step(model, tx, ema: float = 0.0):
    """train_step(state, batch) -> (state, metrics); jitted, donating the state.

    With ema > 0 the state also keeps an exponential moving average of the parameters,
    with decay min(ema, (1 + step) / (10 + step)) so that early steps are not averaged in
    for long.
    """

    def train_step(state: TrainState, batch):
        rng = jax.random.fold_in(state.rng, state.step)

        def loss_fn(params):
            variables = {"params": params, "batch_stats": state.batch_stats}
            pred, updates = model.apply(variables, batch, train=True, rngs={"dropout": rng},
                                        mutable=["batch_stats"])
            return masked_mse(pred, batch), updates.get("batch_stats", state.batch_stats)

        (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        if ema > 0:
            t = state.step.astype(jnp.float32)
            d = jnp.minimum(ema, (1.0 + t) / (10.0 + t))
            ema_params = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, state.ema_params, params)
        else:
            ema_params = state.ema_params
        metrics = {"loss": loss, "rmse_m": jnp.sqrt(loss) * FT_TO_M, "grad_norm": optax.tree.norm(grads)}
        return state.replace(step=state.step + 1, params=params, ema_params=ema_params, batch_stats=batch_stats,
                             opt_state=opt_state), metrics

    return jax.jit(train_step, donate_argnums=0)


def make_bn_recompute(model):
    """Population batch-norm statistics for the current parameters ("precise BN").

    The running averages that training keeps lag behind parameters that move quickly, and
    eval mode then normalises with stale statistics. Before every evaluation and checkpoint
    the statistics are recomputed over fixed training batches with the parameters frozen:
    the mean of the batch means and the total variance.
    """

    @jax.jit
    def batch_moments(variables, batch):
        zeros = jax.tree.map(jnp.zeros_like, variables["batch_stats"])
        _, upd = model.apply({**variables, "batch_stats": zeros}, batch, train=True, mutable=["batch_stats"],
                             rngs={"dropout": jax.random.PRNGKey(0)})
        return upd["batch_stats"]

    def recompute(variables, batches, momentum: float = 0.9):
        if not batches or not jax.tree.leaves(variables.get("batch_stats", {})):
            return variables.get("batch_stats", {})
        # with zero running statistics, one train-mode pass leaves (1 - momentum) * batch moment
        moments = [jax.tree.map(lambda x: x / (1.0 - momentum), batch_moments(variables, b)) for b in batches]
        stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *moments)

        def population(node):
            if set(node) == {"mean", "var"}:
                m, v = node["mean"], node["var"]
                return {"mean": m.mean(0), "var": (v + m ** 2).mean(0) - m.mean(0) ** 2}
            return {k: population(x) for k, x in node.items()}

        return population(stacked)

    return recompute


SCHEDULES = ("constant", "cosine")


def learning_rate(config: TrainConfig, total_steps: int):
    """The learning rate as a function of the step (an optax schedule) or a constant."""
    if config.schedule == "constant":
        return config.lr
    if config.schedule == "cosine":
        warm = min(config.warmup_steps, max(total_steps - 1, 0))
        return optax.warmup_cosine_decay_schedule(0.0 if warm else config.lr, config.lr, warm,
                                                  max(total_steps, warm + 1), config.lr * config.lr_end_frac)
    raise GisnetError(f"unknown schedule {config.schedule!r}; valid: {', '.join(SCHEDULES)}")


def make_optimizer(config: TrainConfig, total_steps: int | None = None):
    """Global-norm clipping, then Adam (AdamW with weight_decay > 0) at the schedule's rate.

    `total_steps` is where the schedule ends (default: `config.max_steps`)."""
    lr = learning_rate(config, total_steps or config.max_steps or 1)
    opt = optax.adamw(lr, weight_decay=config.weight_decay) if config.weight_decay > 0 else optax.adam(lr)
    return optax.chain(optax.clip_by_global_norm(config.clip_norm), opt)


def _versions() -> dict:
    import importlib.metadata as md

    out = {"python": sys.version.split()[0]}
    for p in ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy", "pandas", "jraph", "gisnet-jax"):
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            pass
    return out


def _git_commit() -> str | None:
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


def check_workdir_config(workdir: Path, config: TrainConfig) -> str:
    """"new", "resume" or "extend" (the same run with a larger --max-steps or --epochs); raises
    ConfigMismatchError when the workdir's run had other options."""
    path = workdir / "config.json"
    if not path.exists():
        return "new"
    saved = json.loads(path.read_text())
    old, new = train_config_from_dict(saved.get("config", {})).to_dict(), config.to_dict()
    diff = [k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    extend = _extends(old, new, diff)
    if extend:
        diff = []
    if not diff and "model_config" in saved:  # the same switches may resolve to other model defaults
        as_json = lambda m: json.loads(json.dumps(dataclasses.asdict(m)))
        old_m, new_m = as_json(config_from_dict(saved["model_config"])), as_json(build_model(config)[0])
        changed = [k for k in sorted(old_m) if old_m[k] != new_m.get(k)]
        if changed:
            desc = "; ".join(f"{k}: {old_m[k]!r} there, {new_m.get(k)!r} now" for k in changed)
            raise ConfigMismatchError(f"{workdir} holds a run of another model definition ({desc}); use another "
                                      "--workdir, or pass those options explicitly to resume")
    if diff:
        desc = "; ".join(f"--{k.replace('_', '-')}: {old.get(k)!r} there, {new.get(k)!r} now" for k in diff)
        raise ConfigMismatchError(f"{workdir} holds a run with other options ({desc}); use another --workdir "
                                  "or the same options to resume (a larger --max-steps or --epochs extends it)")
    return "extend" if extend else "resume"


class _Checkpoints:
    """Latest few checkpoints plus the best by validation RMSE, each with its loop position."""

    def __init__(self, workdir: Path, keep: int):
        opts = lambda n: ocp.CheckpointManagerOptions(max_to_keep=n, create=True)
        self.latest = ocp.CheckpointManager((workdir / "checkpoints" / "latest").absolute(), options=opts(keep),
                                            item_names=("state", "meta"))
        self.best = ocp.CheckpointManager((workdir / "checkpoints" / "best").absolute(), options=opts(1),
                                          item_names=("state", "meta"))

    def save(self, mgr, step: int, state: TrainState, meta: dict):
        mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)))

    def restore(self, mgr, abstract_state, step: int | None = None):
        step = mgr.latest_step() if step is None else step
        if step is None:
            return None, None
        restore = lambda target: mgr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore()))
        try:
            r = restore(abstract_state)
        except ValueError as e:
            # checkpoints written before the parameter average existed hold no ema_params
            if "ema_params" not in str(e) or jax.tree.leaves(abstract_state.ema_params):
                raise
            target = {f.name: getattr(abstract_state, f.name) for f in dataclasses.fields(TrainState)
                      if f.name != "ema_params"}
            r = restore(target)
            r = {"state": TrainState(ema_params={}, **r["state"]), "meta": r["meta"]}
        return r["state"], r["meta"]

    def wait(self):
        self.latest.wait_until_finished()
        self.best.wait_until_finished()

    def close(self):
        self.latest.close()
        self.best.close()


def _total_steps(config: TrainConfig, n_batches_epoch: int) -> int:
    if config.max_steps is not None:
        return int(config.max_steps)
    return max(1, int(math.ceil((config.epochs or 1.0) * n_batches_epoch)))


def _record_extension(workdir: Path, config: TrainConfig) -> None:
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


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60} min {seconds % 60:02d} s" if seconds >= 60 else f"{seconds} s"


def _truncate_metrics(path: Path, step: int) -> None:
    """Drops curve records past `step` (written before an interruption; they are redone)."""
    if path.exists():
        keep = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
        write_atomic_text(path, "".join(line + "\n" for line in keep))


def _log_jsonl(path: Path, rec: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")


def train_and_evaluate(config: TrainConfig, workdir: str | Path, log=print, progress: bool = True,
                       on_step=None) -> dict:
    """Trains `config` in `workdir` (resuming when it holds the same run) and returns results.json's dict.

    `on_step(step, metrics)`, if given, is called after every training step.
    """
    t_start = time.perf_counter()
    workdir = Path(workdir)
    mode = check_workdir_config(workdir, config)
    resuming = mode != "new"
    if mode == "resume" and (workdir / "results.json").exists():
        log(f"{workdir} holds this run, finished: reusing its results.json (a larger --max-steps or --epochs "
            "trains it further; a new --workdir trains anew)")
        return json.loads((workdir / "results.json").read_text())
    log({"new": "workdir:", "resume": "resuming the run in", "extend": "extending the run in"}[mode] + f" {workdir}")
    mcfg, model = build_model(config)
    prep, manifest, data_desc = load_data(config, log=log)
    spec = batch_spec(prep, config.batch_size)
    eval_spec = batch_spec(prep, config.eval_batch_size)
    train_idx, val_idx, test_idx = (prep.split_indices(s) for s in ("train", "val", "test"))
    if len(train_idx) == 0 or len(test_idx) == 0:
        raise GisnetError(f"the data give {len(train_idx)} training and {len(test_idx)} test samples; need both")
    if not resuming:  # the workdir is made only once the data are known to be usable
        workdir.mkdir(parents=True, exist_ok=True)
        write_atomic_text(workdir / "config.json", json.dumps(
            {"config": config.to_dict(), "model_config": dataclasses.asdict(mcfg), "versions": _versions(),
             "git_commit": _git_commit(), "data": data_desc, "batch_spec": dataclasses.asdict(spec)}, indent=2))
    if mode == "extend":
        _record_extension(workdir, config)
    total = _total_steps(config, len(plan_batches(prep.nbr_counts(), epoch_order(train_idx, config.seed, 0, True),
                                                  spec)))
    tx = make_optimizer(config, total)
    example = next(iterate_batches(prep, train_idx[: config.batch_size], spec, shuffle=False))
    state = init_state(model, tx, example, config.seed, config.ema)
    eval_step = make_eval_step(model)
    ckpt = _Checkpoints(workdir, config.keep_checkpoints)
    metrics_path = workdir / "metrics.jsonl"
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.params))
    log(f"model {config.model} ({n_params:,} parameters); {len(train_idx):,} train / {len(val_idx):,} val / "
        f"{len(test_idx):,} test samples; batch {spec.batch_size}, neighbour budget {spec.nbr_budget}")
    # The validation subset scored during training: a fixed, seeded sample of the split.
    val_sub = np.sort(epoch_order(val_idx, config.seed, 1_000_003, True)[: config.eval_batches * config.eval_batch_size])
    best_step, trained_steps = None, 0
    if is_trainable(mcfg):
        meta = {"epoch": 0, "batch": 0, "best_val": None, "best_step": None, "bad_evals": 0, "stopped": False}
        if resuming:
            restored, m = ckpt.restore(ckpt.latest, jax.eval_shape(lambda: state))
            if restored is not None:
                state, meta = restored, m
                if mode == "extend":  # the early stop of the shorter run does not bind the longer one
                    meta.update(stopped=False, bad_evals=0)
                log(f"resuming from step {int(state.step)} (epoch {meta['epoch']}, batch {meta['batch']})")
                _truncate_metrics(metrics_path, int(state.step))
        state, meta = _train_loop(config, model, tx, total, state, meta, prep, train_idx, val_sub, spec, eval_spec,
                                  eval_step, ckpt, metrics_path, log, progress, on_step)
        best_step = meta["best_step"]
        trained_steps = int(state.step)
        if best_step is not None:
            state, _ = ckpt.restore(ckpt.best, jax.eval_shape(lambda: state))
    variables = eval_variables(state)
    ckpt.close()
    res = evaluate_split(eval_step, variables, prep, test_idx, eval_spec, collect=True, progress=progress,
                         desc="test")
    np.savez(workdir / "predictions_test.npz", pred=res["pred"], fut=res["fut"], mask=res["mask"],
             sample_index=res["sample_index"])
    results = result_record(config, config, "test", res, data_desc)
    options = results["options"]
    results.update(train_steps=trained_steps, best_step=best_step, seconds=round(time.perf_counter() - t_start, 1))
    write_json(workdir / "results.json", results)
    write_atomic_text(workdir / "rmse_table.md", rmse_table_md([results], data_desc, options))
    return results


def result_record(config: TrainConfig, data_config: TrainConfig, split: str, res: dict, data_desc: str) -> dict:
    """The results.json form of an evaluation: model, split, horizons, RMSE, data, options."""
    return {"model": config.model, "split": split, "horizons_s": list(HORIZONS_S),
            "rmse_m": [round(float(v), 4) for v in res["rmse_m"]],
            "rmse_m_per_step": [round(float(v), 4) for v in res["rmse_m_per_step"]],
            "n_test": res["n"], "data": data_desc,
            "options": {**data_config.protocol().to_dict(), **config.model_overrides()},
            "variant": variant_name(config)}


def variant_name(config: TrainConfig) -> str:
    o = config.model_overrides()
    return config.model + "".join(f"+{k}={v}" for k, v in sorted(o.items()))


def _train_loop(config, model, tx, total, state, meta, prep, train_idx, val_sub, spec, eval_spec, eval_step, ckpt,
                metrics_path, log, progress, on_step):
    train_step = make_train_step(model, tx, config.ema)
    recompute_bn = make_bn_recompute(model)
    bn_idx = np.sort(epoch_order(train_idx, config.seed, 1_000_005, True)[: config.bn_batches * config.eval_batch_size])
    bn_batches = list(iterate_batches(prep, bn_idx, eval_spec, shuffle=False)) if config.bn_batches else []
    counts = prep.nbr_counts()
    plans: dict[int, list] = {}

    def plan(epoch):
        if epoch not in plans:
            plans.clear()
            plans[epoch] = plan_batches(counts, epoch_order(train_idx, config.seed, epoch, True), spec)
        return plans[epoch]

    step = int(state.step)
    if meta.get("stopped") or step >= total:
        return state, meta
    bar = None
    if progress and sys.stderr.isatty():
        from tqdm.auto import tqdm

        # fits 80 columns: "gisnet  45%|███  | 675/1500 [01:10<01:25] ep 4, train 1.95 m, 9.6 st/s"
        bar = tqdm(total=total, initial=step, desc=config.model, dynamic_ncols=True,
                   bar_format="{desc} {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}]{postfix}")
    plain_every = max(25, (total // 20) // 25 * 25)  # without a bar: a plain line every ~5% of training
    t_last, s_last = time.perf_counter(), step
    loss_window = []
    try:
        while step < total:
            p = plan(meta["epoch"])
            if meta["batch"] >= len(p):
                meta["epoch"], meta["batch"] = meta["epoch"] + 1, 0
                continue
            batch = make_batch(prep, p[meta["batch"]], spec)
            state, m = train_step(state, batch)
            meta["batch"] += 1
            step += 1
            loss_window.append(m["loss"])
            if on_step is not None:
                on_step(step, m)
            if step % 25 == 0 or step == total or step % config.eval_every == 0:
                losses = np.asarray(jax.device_get(loss_window))
                loss_window = []
                if not np.all(np.isfinite(losses)):
                    raise TrainingDivergedError(
                        f"the loss became {losses[~np.isfinite(losses)][0]} at or before step {step}; the last good "
                        f"checkpoint in {ckpt.latest.directory} is intact. Try a lower --lr")
                now = time.perf_counter()
                sps = (step - s_last) / max(now - t_last, 1e-9)
                t_last, s_last = now, step
                rec = {"step": step, "epoch": meta["epoch"], "loss_ft2": float(losses.mean()),
                       "train_rmse_m": float(np.sqrt(losses.mean()) * FT_TO_M), "steps_per_s": round(sps, 2)}
                if bar is not None:
                    bar.update(step - bar.n)
                    bar.set_postfix_str(f"ep {meta['epoch']}, train {rec['train_rmse_m']:.2f} m, {sps:.1f} st/s")
                elif step % plain_every == 0 and step % config.eval_every != 0:
                    left = (total - step) / max(sps, 1e-9)
                    log(f"step {step}/{total}, epoch {meta['epoch']}: train RMSE {rec['train_rmse_m']:.2f} m, "
                        f"{sps:.1f} steps/s, about {_duration(left)} left")
                if step % config.eval_every == 0 or step == total:
                    state = state.replace(batch_stats=recompute_bn(eval_variables(state), bn_batches))
                    variables = eval_variables(state)
                    val = evaluate_split(eval_step, variables, prep, val_sub, eval_spec)
                    v = float(np.mean(val["rmse_m"]))
                    rec.update(val_rmse_m=[round(float(x), 4) for x in val["rmse_m"]], val_mean_rmse_m=round(v, 4))
                    improved = meta["best_val"] is None or v < meta["best_val"]
                    if improved:
                        meta.update(best_val=v, best_step=step, bad_evals=0)
                    else:
                        meta["bad_evals"] += 1
                    finite = all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(variables["params"]))
                    if not finite:
                        raise TrainingDivergedError(
                            f"the parameters became NaN or Inf at step {step}; the last good checkpoint in "
                            f"{ckpt.latest.directory} is intact. Try a lower --lr")
                    stop = meta["bad_evals"] >= config.patience
                    meta["stopped"] = stop
                    ckpt.save(ckpt.latest, step, state, dict(meta))
                    if improved:
                        ckpt.save(ckpt.best, step, state, dict(meta))
                    ckpt.wait()
                    line = (f"step {step}/{total}: train {rec['train_rmse_m']:.2f} m, val 1-5 s "
                            f"{' '.join(f'{x:.2f}' for x in val['rmse_m'])} m" + (" (best)" if improved else ""))
                    if bar is None:
                        log(f"{line}, {sps:.1f} steps/s, about {_duration((total - step) / max(sps, 1e-9))} left")
                    else:
                        bar.write(line)
                    if stop:
                        _log_jsonl(metrics_path, rec)
                        log(f"early stopping at step {step}: no validation improvement in {config.patience} evaluations")
                        break
                _log_jsonl(metrics_path, rec)
    finally:
        if bar is not None:
            bar.close()
        ckpt.wait()
    return state, meta


def restore_variables(workdir: Path, model, config: TrainConfig, example_batch, which: str = "best"):
    """Model variables from the workdir's best (or latest) checkpoint."""
    tx = make_optimizer(config)
    state = init_state(model, tx, example_batch, config.seed, config.ema)
    ckpt = _Checkpoints(workdir, config.keep_checkpoints)
    try:
        mgr = ckpt.best if which == "best" and ckpt.best.latest_step() is not None else ckpt.latest
        restored, meta = ckpt.restore(mgr, jax.eval_shape(lambda: state))
    finally:
        ckpt.close()
    if restored is None:
        raise GisnetError(f"{workdir}: no checkpoint saved yet")
    meta = {**meta, "checkpoint": {"kind": "best" if mgr is ckpt.best else "latest", "step": int(restored.step)}}
    return eval_variables(restored), meta


# Options added after the first workdirs were written, with the value that a run without
# them had (so that an old workdir still resumes and rescores as it was trained).
LEGACY_TRAIN_FIELDS = {"schedule": "constant", "warmup_steps": 0, "lr_end_frac": 0.01, "weight_decay": 0.0,
                       "ema": 0.0}


def train_config_from_dict(d: dict) -> TrainConfig:
    """The TrainConfig of a saved dict (config.json's config), old workdirs included."""
    d = {**LEGACY_TRAIN_FIELDS, **d}
    if "batch_norm" in d and "fuse_norm" not in d:
        d["fuse_norm"] = legacy_fuse_norm(d["batch_norm"])
    return TrainConfig(**{k: v for k, v in d.items() if k in TrainConfig.__dataclass_fields__})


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

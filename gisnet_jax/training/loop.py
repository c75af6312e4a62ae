"""The whole job of ``python -m experiments.train_ngsim``: `train_and_evaluate(config, workdir)`.

Prepare the data (the synthetic default when no data are given), train with validation and
early stopping, keep the latest and best checkpoints, then score the best one on the test
split and write ``results.json``, ``rmse_table.md`` and the test predictions.

The loop is flat: each periodic task is a small function of the fixed `Run` and the
changing state: `_summarise` (the loss window, steps/s), `_validate`, `_judge` (best and
early stopping), the checkpoint, and `_Progress` (a bar on a terminal, plain lines elsewhere).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from gisnet_jax.data.batching import BatchSpec, epoch_order, iterate_batches
from gisnet_jax.data.protocol import Prepared, check_splits
from gisnet_jax.errors import GisnetError, TrainingDivergedError
from gisnet_jax.evaluate import FT_TO_M, evaluate_split, make_eval_step, nll_ft_to_m, rmse_table_md
from gisnet_jax import interrupts
from gisnet_jax.interrupts import Interrupted, raise_if_interrupted
from gisnet_jax.io import append_jsonl, write_atomic_text, write_json
from gisnet_jax.memory import keep_freed_memory
from gisnet_jax.config import Config
from gisnet_jax.models.factory import create_model
from gisnet_jax.training.checkpoints import CheckpointStore, has_checkpoint, latest_saved_step
from gisnet_jax.training.imitation import bc_steps, optimizer_updates
from gisnet_jax.training.data import batch_spec, load_data
from gisnet_jax.training.sharding import (AXIS, GlobalBatches, device_parts, device_spec, fitting_devices, local_copy,
                                          make_mesh, plan_global_batches, replicate, sub_spec)
from gisnet_jax.training.step import (eval_variables, init_state, make_bn_recompute, make_optimizer,
                                      make_train_step, start_from, step_weights)
from gisnet_jax.training.workdir import (check_workdir_config, initial_variables, record_extension, result_record,
                                         truncate_metrics, write_run_config)

__all__ = ["Run", "train_and_evaluate", "train_loop"]

LOG_EVERY = 25  # steps between loss summaries in metrics.jsonl


@dataclasses.dataclass
class Run:
    """What stays fixed while a run trains."""

    config: Config
    model: Any
    tx: Any
    prep: Prepared
    spec: BatchSpec
    eval_spec: BatchSpec
    train_idx: np.ndarray
    val_idx: np.ndarray  # the fixed, seeded validation subset scored during training
    total: int  # the step training ends at
    store: CheckpointStore
    metrics_path: Path
    log: Callable
    mesh: Any = None  # a device mesh when the batch is split across devices
    primary: bool = True  # this process writes the run's files (process 0)


def eval_devices(mesh) -> tuple | None:
    """The devices that share each evaluation batch: the run's own in one process; None (one
    device) without a mesh or with several processes, each of which evaluates on one."""
    return tuple(mesh.devices.flat) if mesh is not None and jax.process_count() == 1 else None


def train_and_evaluate(config: Config, workdir: str | Path, log=print, progress: bool = True,
                       on_step=None, devices: int | str | None = None) -> dict:
    """Trains `config` in `workdir` (resuming when it holds the same run) and returns results.json's dict.

    `on_step(step, metrics)`, if given, is called after every training step. `devices`: split
    each batch across this many devices; "auto": as many as there are and the batch's
    sub-batches allow (one for mats-gan, bc_gru and gail_gru); default: every device of every
    process when several processes run, else one. The numbers do not depend on it (see
    `gisnet_jax.training.sharding`); validation and test scoring run on one device.

    A Ctrl-C (SIGINT) while it trains finishes the step, saves it and raises `Interrupted`
    with that step; one before the first checkpoint removes the workdir it made. Freed memory
    stays in the process from here on (`gisnet_jax.memory`).
    """
    keep_freed_memory()
    workdir = Path(workdir)
    existed = workdir.exists()
    try:
        return _train_and_evaluate(config, workdir, log, progress, on_step, devices)
    except KeyboardInterrupt:  # the loop's Interrupted (after its save) or one from anywhere else
        step = latest_saved_step(workdir)
        removed = step is None and not existed and workdir.exists() and jax.process_count() == 1
        if removed:
            shutil.rmtree(workdir, ignore_errors=True)
        raise Interrupted(step, workdir, removed) from None


def _train_and_evaluate(config: Config, workdir: Path, log, progress: bool, on_step, devices) -> dict:
    t_start = time.perf_counter()
    mode = check_workdir_config(workdir, config)
    if mode == "resume" and (workdir / "results.json").exists():
        log(f"{workdir} holds this run, finished: reusing its results.json (a larger --max-steps or --epochs "
            "trains it further; a new --workdir trains anew)")
        return json.loads((workdir / "results.json").read_text())
    log({"new": "workdir:", "resume": "workdir (this run's):", "extend": "extending the run in"}[mode] + f" {workdir}")
    mcfg, tc = config.model, config.train
    model = create_model(mcfg)
    prep, data_desc = _load_data_once(config, log)
    spec, eval_spec = sub_spec(prep, tc.batch_size, tc.batch_shards), batch_spec(prep, tc.eval_batch_size)
    mesh = _mesh(config, spec, devices)  # before anything is written
    primary = jax.process_index() == 0
    train_idx, val_idx, test_idx = (prep.split_indices(s) for s in ("train", "val", "test"))
    check_splits(prep, tc.batch_size, source=data_desc)  # also a cache prepared for a smaller batch
    total = total_steps(tc, len(plan_global_batches(prep.nbr_counts(), epoch_order(train_idx, tc.seed, 0, True),
                                                    spec, tc.batch_shards)))
    tx = make_optimizer(tc, optimizer_updates(mcfg.name, total) if mcfg.policy else total)
    example = next(iterate_batches(prep, train_idx[: tc.batch_size], spec, shuffle=False))
    state = init_state(model, tx, example, tc.seed, tc.ema)
    if tc.init_from is not None and (mode == "new" or not has_checkpoint(workdir)):
        variables, changed = initial_variables(tc.init_from, mcfg, eval_variables(state))
        state = start_from(state, variables, tx)
        log(f"starting from the parameters of {tc.init_from}" + (f" (a model with other options: {changed})"
                                                                     if changed else ""))
    # the workdir is made only once the data and the starting parameters are known to be usable
    if mode == "new" and primary:
        write_run_config(workdir, config, data_desc, spec)
    if mode == "extend" and primary:
        record_extension(workdir, config)
    _barrier("workdir")
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.params))
    shape = (f"batch {spec.batch_size}, neighbour budget {spec.nbr_budget}" if tc.batch_shards == 1 else
             f"batch {tc.batch_size} = {tc.batch_shards} x ({spec.batch_size} scenes, {spec.nbr_budget} "
             "neighbour slots)")
    log(f"model {mcfg.name} ({n_params:,} parameters); {len(train_idx):,} train / {len(val_idx):,} val / "
        f"{len(test_idx):,} test samples; {shape}" + (f"; on {mesh.size} devices" if mesh is not None else ""))
    val_sub = np.sort(epoch_order(val_idx, tc.seed, 1_000_003, True)[: tc.eval_batches * tc.eval_batch_size])
    with CheckpointStore(workdir, tc.keep_checkpoints) as store:
        run = Run(config, model, tx, prep, spec, eval_spec, train_idx, val_sub, total, store,
                  workdir / "metrics.jsonl", log, mesh, primary)
        meta = {"best_step": None}
        trained = 0
        if mcfg.trainable:
            state, meta = _resume(run, replicate(state, mesh), mode)
            state, meta = train_loop(run, state, meta, progress, on_step)
            trained = int(local_copy(state.step))  # before the best checkpoint replaces the state
            if meta["best_step"] is not None:
                state = store.restore_best(state, meta["best_step"])
    if not primary:  # process 0 scores the test split and writes the results
        _barrier("results")
        return {"process": jax.process_index(), "train_steps": trained}
    res = evaluate_split(make_eval_step(model), local_copy(eval_variables(state)), prep, test_idx, eval_spec,
                         collect=True, progress=progress, desc="test", devices=eval_devices(mesh))
    results = result_record(config, config, "test", res, data_desc)
    results.update(train_steps=trained, best_step=meta["best_step"],
                   seconds=round(time.perf_counter() - t_start, 1))
    raise_if_interrupted()  # nothing written after a Ctrl-C, even one that something swallowed
    _write_results(workdir, res, results, data_desc)
    _barrier("results")
    return results


def _write_results(workdir: Path, res: dict, results: dict, data_desc: str) -> None:
    np.savez(workdir / "predictions_test.npz", pred=res["pred"], fut=res["fut"], mask=res["mask"],
             sample_index=res["sample_index"])
    write_json(workdir / "results.json", results)
    write_atomic_text(workdir / "rmse_table.md", rmse_table_md([results], data_desc, results["options"]))


def _mesh(config: Config, sub: BatchSpec, devices: int | str | None):
    """The device mesh of the run (None: one device, no sharding). With several processes,
    every device of every process; else `devices` of this process's ("auto": as many as can
    share the batch's sub-batches, one for the models whose step is not sharded)."""
    tc = config.train
    unsharded = config.model.adversarial or config.model.policy
    if jax.process_count() > 1:
        n = jax.device_count()
    elif devices == "auto":
        n = 1 if unsharded else fitting_devices(jax.device_count(), tc.batch_shards, sub.batch_size)
    else:
        n = devices or 1
    if n == 1:
        return None
    if unsharded:
        raise GisnetError(f"{config.model.name} trains on one device (its discriminator's step is not sharded): "
                          "give --devices 1")
    if n > jax.device_count():
        raise GisnetError(f"--devices {n}: this process sees {jax.device_count()} devices")
    device_spec(sub, tc.batch_shards, n)  # checks that the shards can be shared out
    return make_mesh(n)


def _load_data_once(config: Config, log):
    """The run's prepared data; with several processes, process 0 prepares the cache while the
    others wait for it, then they read it."""
    first = jax.process_index() == 0
    if not first:
        _barrier("data prepared")
    prep, _, data_desc = load_data(config, log=log)
    if first:
        _barrier("data prepared")
    return prep, data_desc


def _barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def total_steps(config, n_batches_epoch: int) -> int:
    """The step a run ends at: `config.max_steps` (a TrainConfig), or its epochs' batches."""
    if config.max_steps is not None:
        return int(config.max_steps)
    return max(1, int(math.ceil((config.epochs or 1.0) * n_batches_epoch)))


def _resume(run: Run, state, mode: str):
    """(state, meta) to start from: the latest checkpoint, or the fresh state at step 0."""
    fresh = {"epoch": 0, "batch": 0, "best_val": None, "best_step": None, "bad_evals": 0, "stopped": False,
             "best_by": None}
    state, meta = run.store.restore_or_init(state)
    if meta is None:
        if mode != "new":
            run.log("no checkpoint of this run yet: starting at step 0")
        return state, fresh
    if mode == "extend":  # the early stop of the shorter run does not bind the longer one
        meta.update(stopped=False, bad_evals=0)
    step = int(local_copy(state.step))
    run.log(f"resuming from step {step} (epoch {meta['epoch']}, batch {meta['batch']})")
    if run.primary:
        truncate_metrics(run.metrics_path, step)
    return state, meta


def train_loop(run: Run, state, meta: dict, progress: bool = True, on_step=None):
    """Trains from `state` (at its step, at the loop position `meta`) to `run.total` steps or
    the early stop; returns the final (state, meta)."""
    step = int(local_copy(state.step))
    if meta.get("stopped") or step >= run.total:
        return state, meta
    cfg = run.config.train
    # the step the loss turns from MSE to NLL (Gaussian head), kept with the checkpoints
    nll_from = meta.setdefault("nll_from", run.config.nll_from(run.total))
    if run.config.model.name == "gail_gru":  # the best checkpoint is one that GAIL has trained
        meta.setdefault("best_from", bc_steps("gail_gru", run.total))
    if meta["best_by"] is None:
        meta["best_by"] = ("nll" if nll_from is not None and nll_from < run.total
                           else "rmse_geomean" if cfg.val_average == "geometric" else "rmse")
    weights = step_weights(cfg.step_weight_power)
    model = run.model if run.mesh is None else create_model(run.config.model, AXIS)  # batch norm sees the mesh
    train_step = make_train_step(model, run.tx, cfg.ema, nll_from, weights, cfg.maneuver_weight, cfg.nll_beta,
                                 mesh=run.mesh, total_steps=run.total)
    validator = _Validator(run)
    validator.warm_up(state)
    batches = _Batches(run)
    out = _Progress(run, step, progress)
    window = []
    saved = step if step > 0 else None  # the step the latest checkpoint holds
    # A process alone saves on Ctrl-C; of several, one would wait for the others' saves forever.
    alone = jax.process_count() == 1
    with interrupts.deferred(alone):
        try:
            while step < run.total:
                if interrupts.pending():  # also a Ctrl-C that something swallowed (gisnet_jax/interrupts.py)
                    if not alone:
                        raise KeyboardInterrupt
                    _save_and_stop(run, step, state, meta, saved)
                state, m = _one_step(train_step, state, batches, meta)
                step += 1
                window.append(m)
                if on_step is not None:
                    on_step(step, m)
                evaluate = step % cfg.eval_every == 0 or step == run.total
                if not (evaluate or step % LOG_EVERY == 0):
                    continue
                rec = _summarise(run, window, step, meta, out)
                window = []
                stop = False
                if evaluate:
                    state, val = validator(state, step)
                    improved, stop = _judge(meta, _criterion(meta, val), step, cfg.patience,
                                            _may_be_best(meta, step, run.total))
                    rec.update(_val_record(val))
                    run.store.save(step, state, meta, best=improved)
                    saved = step
                    out.evaluation(step, rec, improved)
                if run.primary:
                    append_jsonl(run.metrics_path, rec)
                if stop:
                    run.log(f"early stopping at step {step}: no validation improvement in {cfg.patience} evaluations")
                    break
        finally:
            out.close()
            run.store.wait()
    return state, meta


def _one_step(train_step, state, batches, meta):
    """One training step; the loop position in `meta` moves only with the state."""
    position = (meta["epoch"], meta["batch"])
    try:
        return train_step(state, batches.next(meta))
    except KeyboardInterrupt:
        meta["epoch"], meta["batch"] = position
        raise


def _save_and_stop(run: Run, step: int, state, meta: dict, saved: int | None):
    """Ctrl-C: saves the state after `step` (unless the latest checkpoint holds it) and raises
    `Interrupted` with that step."""
    if saved != step and step > 0:
        run.store.save(step, state, meta)
        saved = step
    interrupts.clear()
    raise Interrupted(saved, run.metrics_path.parent)  # train_and_evaluate tells what the workdir holds


def _val_record(val: dict) -> dict:
    rec = {"val_rmse_m": [round(float(x), 4) for x in val["rmse_m"]],
           "val_mean_rmse_m": round(float(np.mean(val["rmse_m"])), 4),
           "val_geomean_rmse_m": round(geometric_mean(val["rmse_m"]), 4)}
    if "nll" in val:
        rec["val_nll_m"] = [round(float(x), 4) for x in val["nll"]]
    if "maneuver_accuracy" in val:
        acc = val["maneuver_accuracy"]
        rec.update(val_lat_accuracy=round(acc["lateral"], 4), val_lon_accuracy=round(acc["longitudinal"], 4))
    return rec


class _Batches:
    """The training batches in order, across epochs; `next(meta)` advances meta's position."""

    def __init__(self, run: Run):
        self.run, self.epoch, self.plan = run, None, None
        self.to_devices = GlobalBatches(run.prep, run.spec, run.mesh) if run.mesh is not None else None

    def next(self, meta: dict):
        r = self.run
        while True:
            if self.epoch != meta["epoch"]:
                order = epoch_order(r.train_idx, r.config.train.seed, meta["epoch"], True)
                self.epoch = meta["epoch"]
                self.plan = plan_global_batches(r.prep.nbr_counts(), order, r.spec, r.config.train.batch_shards)
            if meta["batch"] < len(self.plan):
                break
            meta["epoch"], meta["batch"] = meta["epoch"] + 1, 0
        subs = self.plan[meta["batch"]]
        meta["batch"] += 1
        if self.to_devices is not None:
            return self.to_devices(subs)
        return device_parts(r.prep, subs, r.spec, 1)[0]  # every sub-batch on the one device


class _Validator:
    """Recomputes batch-norm statistics, then scores the validation subset (RMSE at 1-5 s)."""

    def __init__(self, run: Run):
        cfg = run.config.train
        self.run, self.eval_step, self.recompute_bn = run, make_eval_step(run.model), make_bn_recompute(run.model)
        bn_idx = np.sort(epoch_order(run.train_idx, cfg.seed, 1_000_005, True)[: cfg.bn_batches * cfg.eval_batch_size])
        self.bn_batches = list(iterate_batches(run.prep, bn_idx, run.eval_spec, shuffle=False)) if cfg.bn_batches else []

    def warm_up(self, state) -> None:
        """Compiles the evaluation programs (batch-norm statistics, scoring) in a thread, beside
        the train step's compilation and first steps, on a copy of the variables (the step
        donates the state's)."""
        variables = jax.tree.map(jnp.copy, local_copy(eval_variables(state)))
        spec, val_idx = self.run.eval_spec, self.run.val_idx

        def compile_both():
            try:
                evaluate_split(self.eval_step, variables, self.run.prep, val_idx[: spec.batch_size], spec,
                               devices=eval_devices(self.run.mesh))
                jax.block_until_ready(self.recompute_bn(variables, self.bn_batches[:1]))
            except Exception:  # the evaluation itself compiles them then, and reports what fails
                pass

        threading.Thread(target=compile_both, name="compile-evaluation", daemon=True).start()

    def __call__(self, state, step: int):
        # batch-norm statistics on one local device of each process, from a copy of the replicated
        # state; the scoring across the run's devices where it runs in one process
        stats = self.recompute_bn(local_copy(eval_variables(state)), self.bn_batches)
        state = state.replace(batch_stats=replicate(stats, self.run.mesh))
        variables = local_copy(eval_variables(state))
        if not all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(variables["params"])):
            raise TrainingDivergedError(f"the parameters became NaN or Inf at step {step}; the last good checkpoint "
                                        f"in {self.run.store.latest.directory} is intact. Try a lower --lr")
        val = evaluate_split(self.eval_step, variables, self.run.prep, self.run.val_idx, self.run.eval_spec,
                             devices=eval_devices(self.run.mesh))
        return state, val


def _summarise(run: Run, window: list, step: int, meta: dict, out: "_Progress") -> dict:
    """The metrics.jsonl record of the steps since the last one; stops on a NaN or Inf loss."""
    window = [{k: float(np.asarray(local_copy(v))) for k, v in m.items()} for m in window]
    losses = np.array([m["loss"] for m in window] + [m["nll"] for m in window if "nll" in m])
    if not np.all(np.isfinite(losses)):
        raise TrainingDivergedError(f"the loss became {losses[~np.isfinite(losses)][0]} at or before step {step}; the "
                                    f"last good checkpoint in {run.store.latest.directory} is intact. Try a lower --lr")
    mse = float(np.mean([m["loss"] for m in window]))
    rec = {"step": step, "epoch": meta["epoch"], "loss_ft2": mse, "train_rmse_m": float(np.sqrt(mse) * FT_TO_M),
           "steps_per_s": round(out.rate(step), 2)}
    if meta.get("nll_from") is not None:
        rec["phase"] = "nll" if step > meta["nll_from"] else "mse"
        rec["train_nll_m"] = round(float(nll_ft_to_m(np.mean([m["nll"] for m in window]))), 4)
    elif meta.get("best_from") is not None:  # gail_gru
        rec["phase"] = "gail" if step > meta["best_from"] else "bc"
    if "nbr_loss" in window[0]:  # mats: the neighbours' futures, trained beside the targets'
        rec["train_nbr_rmse_m"] = round(float(np.sqrt(np.mean([m["nbr_loss"] for m in window])) * FT_TO_M), 4)
    # mats-gan: the discriminator's loss and the generator's adversarial term; bc_gru and
    # gail_gru: the cloning NLL, the discriminator's loss and the policy's mean reward (each of
    # gail_gru's only in its phase, NaN outside it)
    for key in ("d_loss", "g_adv", "bc_nll", "reward"):
        got = [float(m[key]) for m in window if key in m and np.isfinite(float(m[key]))]
        if got:
            rec[f"train_{key}"] = round(float(np.mean(got)), 4)
    if "maneuver_ce" in window[0]:
        rec["train_maneuver_ce"] = round(float(np.mean([m["maneuver_ce"] for m in window])), 4)
    out.summary(step, rec)
    return rec


def _may_be_best(meta: dict, step: int, total: int) -> bool:
    """Whether the parameters after `step` may become the best checkpoint: with a Gaussian
    head only once the NLL has trained them (an MSE-phase checkpoint's sigma and rho are
    untrained), unless the run never reaches the NLL phase; for gail_gru only once GAIL has."""
    nll_from = meta.get("nll_from")
    if meta.get("best_from") is not None and step <= meta["best_from"] < total:
        return False  # gail_gru: its cloning phase's checkpoints are bc_gru's, not GAIL's
    return nll_from is None or nll_from >= total or step > nll_from


def _criterion(meta: dict, val: dict):
    """What picks the best checkpoint (its mean, lower is better): the validation NLL per
    horizon for a Gaussian head that reaches its NLL phase (what that phase trains; the lowest
    RMSE there came at the phase's first evaluation, before sigma and rho had learned), else
    the RMSE per horizon (`--train.val_average arithmetic`, the default), or their geometric
    mean (`--train.val_average geometric`)."""
    by = meta.get("best_by")
    if by == "nll":
        return val["nll"]
    return [geometric_mean(val["rmse_m"])] if by == "rmse_geomean" else val["rmse_m"]


def geometric_mean(x) -> float:
    """exp(mean(log x)) of positive numbers: a 1% change of any one moves it alike."""
    return float(np.exp(np.mean(np.log(np.asarray(x, np.float64)))))


def _judge(meta: dict, val, step: int, patience: int, candidate: bool = True) -> tuple[bool, bool]:
    """Updates meta with the validation result: (improved, stop early). An evaluation that
    is not a `candidate` neither improves nor counts towards early stopping."""
    if not candidate:
        return False, False
    v = float(np.mean(val))
    improved = meta["best_val"] is None or v < meta["best_val"]
    if improved:
        meta.update(best_val=v, best_step=step, bad_evals=0)
    else:
        meta["bad_evals"] += 1
    meta["stopped"] = meta["bad_evals"] >= patience
    return improved, meta["stopped"]


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60} min {seconds % 60:02d} s" if seconds >= 60 else f"{seconds} s"


class _Progress:
    """A progress bar on a terminal (80 columns); plain lines every ~5% of training otherwise."""

    def __init__(self, run: Run, step: int, progress: bool):
        self.run, self.bar = run, None
        self.logs = None
        if progress and sys.stderr.isatty() and run.primary:
            from tqdm.auto import tqdm

            # fits 80 columns: "gisnet  45%|███  | 675/1500 [01:10<01:25] ep 4, train 1.95 m, 9.6 st/s"
            self.bar = tqdm(total=run.total, initial=step, desc=run.config.model.name, dynamic_ncols=True,
                            bar_format="{desc} {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}]"
                                       "{postfix}")
            self.logs = logs_above(self.bar)
            self.logs.__enter__()
        self.plain_every = max(LOG_EVERY, (run.total // 20) // LOG_EVERY * LOG_EVERY)
        self.t_last, self.s_last, self.sps = time.perf_counter(), step, 0.0

    def rate(self, step: int) -> float:
        """Steps per second since the last call."""
        now = time.perf_counter()
        self.sps = (step - self.s_last) / max(now - self.t_last, 1e-9)
        self.t_last, self.s_last = now, step
        return self.sps

    def _left(self, step: int) -> str:
        return _duration((self.run.total - step) / max(self.sps, 1e-9))

    def summary(self, step: int, rec: dict) -> None:
        if self.bar is not None:
            self.bar.update(step - self.bar.n)
            self.bar.set_postfix_str(f"ep {rec['epoch']}, train {rec['train_rmse_m']:.2f} m, {self.sps:.1f} st/s")
        elif step % self.plain_every == 0 and step % self.run.config.train.eval_every != 0:
            self.run.log(f"step {step}/{self.run.total}, epoch {rec['epoch']}: train RMSE {rec['train_rmse_m']:.2f} m, "
                         f"{self.sps:.1f} steps/s, about {self._left(step)} left")

    def evaluation(self, step: int, rec: dict, improved: bool) -> None:
        line = (f"step {step}/{self.run.total}: train {rec['train_rmse_m']:.2f} m, val 1-5 s "
                f"{' '.join(f'{x:.2f}' for x in rec['val_rmse_m'])} m" + (" (best)" if improved else ""))
        if self.bar is None:
            self.run.log(f"{line}, {self.sps:.1f} steps/s, about {self._left(step)} left")
        else:
            self.bar.write(line)

    def close(self) -> None:
        if self.logs is not None:
            self.logs.__exit__(None, None, None)
            self.logs = None
        if self.bar is not None:
            self.bar.close()


@contextlib.contextmanager
def logs_above(bar):
    """While the bar is shown, library log records (orbax's "Waiting for previous save", via
    absl) and Python warnings are printed above it, whole, instead of into its line."""
    import logging

    class AboveTheBar(logging.Handler):
        def emit(self, record):
            try:
                bar.write(self.format(record), file=bar.fp)
            except Exception:  # never let a log line stop training
                self.handleError(record)

    handler = AboveTheBar()
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    loggers = [logging.getLogger(), logging.getLogger("absl")]
    saved = [(lg, lg.handlers[:], lg.propagate) for lg in loggers]
    logging.captureWarnings(True)
    try:
        loggers[0].handlers = [handler]
        loggers[1].handlers, loggers[1].propagate = [], True
        yield
    finally:
        logging.captureWarnings(False)
        for lg, handlers, propagate in saved:
            lg.handlers, lg.propagate = handlers, propagate

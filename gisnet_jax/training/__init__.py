"""Training: the jitted step, checkpoints, the run folder and the loop (the configuration
lives in `gisnet_jax.config`).

Layers, each importing only those before it:

    step         TrainState, the train step, optimiser, schedule, batch-norm statistics
    checkpoints  the checkpoint store (latest and best; opening a checkpoint for inference)
    data         where a run's data come from
    workdir      config check on resume, provenance, results, loading and rescoring a run
    loop         train_and_evaluate: the whole job of experiments.train_ngsim
"""

from gisnet_jax.training.checkpoints import CheckpointStore, open_checkpoint
from gisnet_jax.training.data import batch_spec, default_cache_root, load_data
from gisnet_jax.training.loop import train_and_evaluate
from gisnet_jax.training.step import (TrainState, eval_variables, init_state, learning_rate, make_optimizer,
                                      make_train_step, masked_mse, step_weights)
from gisnet_jax.training.workdir import evaluate_workdir, load_run, load_run_config, restore_variables

__all__ = ["CheckpointStore", "open_checkpoint", "batch_spec", "default_cache_root", "load_data",
           "train_and_evaluate", "TrainState", "eval_variables", "init_state", "learning_rate", "make_optimizer",
           "make_train_step", "masked_mse", "step_weights", "evaluate_workdir", "load_run", "load_run_config",
           "restore_variables"]

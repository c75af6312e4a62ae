"""Trains a model on NGSIM (or the embedded synthetic default) and prints its Table I row.

    python -m experiments.train_ngsim                       # GISNet on the synthetic default
    python -m experiments.train_ngsim --data-dir ~/ngsim --model cs_lstm --epochs 5

Writes to --workdir (default runs/<model>-<hash of the options but the budget>): config.json, metrics.jsonl,
checkpoints/ (latest few and best), results.json, rmse_table.md, predictions_test.npz.
Run the same command again to resume after an interruption; a finished run's results are reused,
and the same command with a larger --max-steps or --epochs trains it further.

Several devices and processes (README, "Scaling out"):

    python -m experiments.train_ngsim --devices 2                     # 2 CPU devices, one process
    python -m experiments.train_ngsim --coordinator 127.0.0.1:7777 --num-processes 2 --process-id 0 --workdir runs/x
    srun python -m experiments.train_ngsim --workdir runs/x           # SLURM: processes found by themselves
"""

import argparse
import json
import os
import sys
from pathlib import Path

from gisnet_jax.cli import run_cli
from gisnet_jax.errors import GisnetError
from gisnet_jax.models.factory import MODEL_NAMES
from gisnet_jax.training import train_and_evaluate
from gisnet_jax.training.config import add_flags, config_from_args


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="gisnet", choices=MODEL_NAMES, help="model to train (default gisnet)")
    p.add_argument("--workdir", help="run folder (default runs/<model>-<hash of the options>, so the same command "
                                     "resumes an interrupted run or reuses a finished one)")
    add_flags(p)
    p.add_argument("--no-progress", action="store_true", help="plain log lines instead of a progress bar")
    s = p.add_argument_group("devices and processes (a batch is split across every device of every process)")
    s.add_argument("--devices", type=int, default=1, help="CPU devices in this process (default 1; on a GPU host, "
                                                          "the GPUs are the devices)")
    s.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0, for a run of several processes")
    s.add_argument("--num-processes", type=int, help="processes of the run (with --coordinator)")
    s.add_argument("--process-id", type=int, help="this process's number, 0 .. num-processes - 1")
    return p


def main(argv=None):
    a = build_parser().parse_args(argv)
    from gisnet_jax.training.sharding import configure_local_devices, start_distributed

    configure_local_devices(a.devices)  # before anything starts a JAX backend
    distributed = start_distributed(a.coordinator, a.num_processes, a.process_id)
    import jax

    primary = jax.process_index() == 0
    if "batch_shards" not in vars(a):  # one sub-batch per device, or as the workdir's run was made
        a.batch_shards = _saved_batch_shards(a.workdir) or jax.device_count()
    config = config_from_args(a)
    if config.nll_beta > 0 and config.head != "gaussian":
        raise GisnetError("--nll-beta weighs the NLL, so it needs --head gaussian")
    workdir = a.workdir or f"runs/{config.run_name()}"
    if distributed and a.workdir is None:
        raise GisnetError("a run of several processes needs --workdir (the same shared folder for every process)")
    log = print if primary else (lambda *args: None)
    try:
        res = train_and_evaluate(config, workdir, log=log, progress=not a.no_progress and primary,
                                 devices=jax.device_count())
    except (GisnetError, KeyboardInterrupt):
        raise
    except Exception as e:  # a collective failed: another process died or was cut off
        if not distributed:
            raise
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"error: process {jax.process_index()} lost the other processes of the run ({first[:200]}); start "
              "every process again with the same command to resume from the last checkpoint", file=sys.stderr)
        sys.stderr.flush()
        os._exit(3)  # a normal shutdown would wait for the lost processes
    if primary:
        print(open(f"{workdir}/rmse_table.md").read())
        print(f"results in {workdir}/results.json ({res['seconds']:.0f} s)")


def _saved_batch_shards(workdir):
    path = Path(workdir) / "config.json" if workdir else None
    if path is None or not path.exists():
        return None
    return json.loads(path.read_text()).get("config", {}).get("batch_shards", 1)


if __name__ == "__main__":
    sys.exit(run_cli(main))

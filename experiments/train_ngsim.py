"""Trains a model on NGSIM (or the embedded synthetic default) and prints its Table I row.

    python -m experiments.train_ngsim                                  # GISNet, the default preset
    python -m experiments.train_ngsim --preset paper --model cs_lstm   # CS-LSTM as its authors trained it
    python -m experiments.train_ngsim --data-dir ~/ngsim --model.gcn_norm symmetric

Writes to --workdir (default runs/<model>-<hash of the configuration>): config.json,
metrics.jsonl, checkpoints/, results.json, rmse_table.md, predictions_test.npz. The same
command again resumes an interrupted run or reuses a finished one; with a larger
--max-steps or --epochs it trains the run further. Every flag: docs/cli.md (or --help-all).
"""

import argparse
import os
import sys

from gisnet_jax.cli import add_config_flags, config_from_args, run_cli
from gisnet_jax.errors import GisnetError
from gisnet_jax.evaluate import rmse_summary
from gisnet_jax.training import train_and_evaluate
from gisnet_jax.training.sharding import configure_local_devices, parse_devices, start_distributed


def _seconds(v: str) -> int:
    if not v.isdigit() or int(v) < 10:
        raise argparse.ArgumentTypeError(f"{v!r}: expected a whole number of seconds, at least 10")
    return int(v)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.train_ngsim", description=__doc__, allow_abbrev=False,
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                usage="%(prog)s [--preset NAME] [--model NAME] [--data-dir DIR] [options]")
    p.add_argument("--workdir", help="run folder (default runs/<model>-<hash of the configuration>)")
    p.add_argument("--no-progress", action="store_true", help="plain log lines instead of a progress bar")
    add_config_flags(p)
    s = p.add_argument_group("devices and processes (README, Scaling out)")
    s.add_argument("--devices", type=parse_devices, default="auto",
                   help="auto (default: one per core) or a count of devices")
    s.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0, for a run of several processes")
    s.add_argument("--num-processes", type=int, metavar="N", help="processes of the run (with --coordinator)")
    s.add_argument("--process-id", type=int, metavar="I", help="this process's number, 0 .. N - 1")
    # a process that stops answering is taken as lost after a quarter of it, at least 10 s
    s.add_argument("--process-timeout", type=_seconds, default=120, metavar="SECONDS",
                   help="seconds to wait for the others (default 120)")
    return p


def main(argv=None):
    a = build_parser().parse_args(argv)
    configure_local_devices(a.devices, a.coordinator)  # before anything starts a JAX backend
    distributed = start_distributed(a.coordinator, a.num_processes, a.process_id, a.process_timeout)
    import jax

    primary = jax.process_index() == 0
    config = config_from_args(a)
    workdir = a.workdir or f"runs/{config.run_name()}"
    if distributed and a.workdir is None:
        raise GisnetError("a run of several processes needs --workdir (the same shared folder for every process)")
    log = print if primary else (lambda *args: None)
    try:
        res = train_and_evaluate(config, workdir, log=log, progress=not a.no_progress and primary,
                                 devices=a.devices)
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
        print(rmse_summary([res]))
        print(f"results in {workdir}/results.json, every table in {workdir}/rmse_table.md ({res['seconds']:.0f} s)")


if __name__ == "__main__":
    sys.exit(run_cli(main))

"""Trains a model on NGSIM (or the embedded synthetic default) and prints its Table I row.

    python -m experiments.train_ngsim                       # GISNet on the synthetic default
    python -m experiments.train_ngsim --data-dir ~/ngsim --model cs_lstm --epochs 5

Writes to --workdir (default runs/<model>-<hash of the options but the budget>): config.json, metrics.jsonl,
checkpoints/ (latest few and best), results.json, rmse_table.md, predictions_test.npz.
Run the same command again to resume after an interruption; a finished run's results are reused,
and the same command with a larger --max-steps or --epochs trains it further.
"""

import argparse
import sys

from gisnet_jax.cli import run_cli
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
    return p


def main(argv=None):
    a = build_parser().parse_args(argv)
    config = config_from_args(a)
    workdir = a.workdir or f"runs/{config.run_name()}"
    res = train_and_evaluate(config, workdir, progress=not a.no_progress)
    print(open(f"{workdir}/rmse_table.md").read())
    print(f"results in {workdir}/results.json ({res['seconds']:.0f} s)")


if __name__ == "__main__":
    sys.exit(run_cli(main))

"""Trains the baselines and GISNet's ablations with one data set, one budget and the same seeds.

    python -m experiments.ablation --workdir runs/ablation --max-steps 2000 --seeds 0 1 2
    python -m experiments.ablation --workdir runs/ablation --models cv cs_lstm gisnet gisnet-no_info

Each variant and seed trains in WORKDIR/<variant>-seed<k> (resumable; finished runs are
reused). Writes WORKDIR/ablation.md and ablation.json: RMSE per horizon for every variant,
mean ± std over seeds, and the improvement over cs_lstm and cv in percent.
"""

import argparse
import sys

from gisnet_jax.ablation import DEFAULT_VARIANTS, VARIANTS, run_ablation
from gisnet_jax.cli import run_cli
from gisnet_jax.train import TrainConfig

from experiments.train_ngsim import add_data_flags


def main(argv=None):
    d = TrainConfig()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True, help="folder of the sweep")
    add_data_flags(p)
    p.add_argument("--max-steps", type=int, default=d.max_steps, help=f"training steps per run (default {d.max_steps})")
    p.add_argument("--models", nargs="+", default=list(DEFAULT_VARIANTS), choices=list(VARIANTS), metavar="VARIANT",
                   help=f"variants to run (default: {' '.join(DEFAULT_VARIANTS)}; all: {' '.join(VARIANTS)})")
    p.add_argument("--seeds", nargs="+", type=int, default=[0], help="seeds (default 0)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"scenes per batch (default {d.batch_size})")
    p.add_argument("--eval-every", type=int, default=d.eval_every,
                   help=f"steps between validation and checkpoints (default {d.eval_every})")
    p.add_argument("--no-progress", action="store_true", help="plain log lines instead of progress bars")
    a = p.parse_args(argv)
    base = TrainConfig(data_dir=a.data_dir, synthetic_minutes=a.synthetic_minutes,
                       neighbours_all_splits=a.neighbours_all_splits, merge_us101_lanes=not a.keep_us101_lanes,
                       max_steps=a.max_steps, batch_size=a.batch_size, eval_every=a.eval_every)
    run_ablation(base, a.workdir, a.models, a.seeds, progress=not a.no_progress)
    print(open(f"{a.workdir}/ablation.md").read())


if __name__ == "__main__":
    sys.exit(run_cli(main))

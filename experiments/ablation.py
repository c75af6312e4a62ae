"""Trains the baselines and GISNet's ablations with one data set, one budget and the same seeds.

    python -m experiments.ablation --workdir runs/ablation --max-steps 2000 --seeds 0 1 2
    python -m experiments.ablation --workdir runs/ablation --models cv cs_lstm gisnet gisnet-no_info

Each variant and seed trains in WORKDIR/<variant>-seed<k> (resumable; finished runs are
reused). Writes WORKDIR/ablation.md and ablation.json: RMSE per horizon for every variant,
mean ± std over seeds, and the improvement over cs_lstm and cv in percent.

Across machines (a job array): each job runs its part, then one job merges:

    python -m experiments.ablation --workdir runs/ablation --seeds 0 1 2 --shard 0/2   # job 0
    python -m experiments.ablation --workdir runs/ablation --seeds 0 1 2 --shard 1/2   # job 1
    python -m experiments.ablation --workdir runs/ablation --seeds 0 1 2 --merge
"""

import argparse
import sys

from gisnet_jax.ablation import DEFAULT_VARIANTS, VARIANTS, merge_ablation, run_ablation
from gisnet_jax.cli import run_cli
from gisnet_jax.training.config import add_flags, config_from_args


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True, help="folder of the sweep")
    p.add_argument("--models", nargs="+", default=list(DEFAULT_VARIANTS), choices=list(VARIANTS), metavar="VARIANT",
                   help=f"variants to run (default: {' '.join(DEFAULT_VARIANTS)}; all: {' '.join(VARIANTS)})")
    p.add_argument("--seeds", nargs="+", type=int, default=[0], help="seeds (default 0)")
    # recipe switches (--dropout, --nbr-dropout, ...) apply to every variant, under its own switches
    add_flags(p, groups=("data", "ablation", "train"), exclude=("seed", "init_from"))
    p.add_argument("--init-from", metavar="SWEEP", help="another sweep's --workdir: each run (but cv's) starts from "
                                                       "the parameters of that sweep's run of the same variant and "
                                                       "seed (fine-tuning; not in the paper)")
    p.add_argument("--no-progress", action="store_true", help="plain log lines instead of progress bars")
    part = p.add_mutually_exclusive_group()
    part.add_argument("--shard", type=_shard, metavar="I/N", help="train only every N-th (variant, seed) pair from "
                                                                  "the I-th (0-based), for job arrays")
    part.add_argument("--merge", action="store_true", help="summarise the finished runs of every part; trains nothing")
    a = p.parse_args(argv)
    # every variant and seed trains with these options; the variant's own switches go on top
    base = config_from_args(a)
    if a.merge:
        merge_ablation(base, a.workdir, a.models, a.seeds)
    elif run_ablation(base, a.workdir, a.models, a.seeds, progress=not a.no_progress, shard=a.shard) is None:
        return
    print(open(f"{a.workdir}/ablation.md").read())


def _shard(s: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in s.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected I/N such as 0/2, got {s!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"expected I/N with 0 <= I < N, got {s!r}")
    return i, n


if __name__ == "__main__":
    sys.exit(run_cli(main))

"""Trains the baselines and GISNet's ablations with one data set, one budget and the same seeds.

    python -m experiments.ablation --workdir runs/ablation --seeds 0 1 2
    python -m experiments.ablation --workdir runs/ablation --models cv cs_lstm gisnet cs_lstm-paper gisnet-paper

Each variant and seed trains in WORKDIR/<variant>-seed<k> (resumable; finished runs are
reused). A variant is a preset, a model and config fields (gisnet_jax/ablation.py,
VARIANTS); the sweep's --preset and flags apply to every variant, under its own fields. Writes WORKDIR/ablation.md and ablation.json: RMSE per horizon for every variant,
mean ± std over seeds, and the improvement over cs_lstm and cv in percent.

Across machines (a job array): each job runs its part, then one job merges:

    python -m experiments.ablation --workdir runs/ablation --seeds 0 1 2 --shard 0/2   # job 0
    python -m experiments.ablation --workdir runs/ablation --seeds 0 1 2 --shard 1/2   # job 1
    python -m experiments.ablation --workdir runs/ablation --seeds 0 1 2 --merge
"""

import argparse
import sys

from gisnet_jax.ablation import DEFAULT_VARIANTS, VARIANTS, ablation_summary, merge_ablation, run_ablation
from gisnet_jax.cli import add_config_flags, given_fields, run_cli
from gisnet_jax.training.sharding import configure_local_devices, parse_devices


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.ablation", description=__doc__, allow_abbrev=False,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True, help="folder of the sweep")
    p.add_argument("--models", nargs="+", default=list(DEFAULT_VARIANTS), choices=list(VARIANTS), metavar="VARIANT",
                   help=f"variants to run (default: {' '.join(DEFAULT_VARIANTS)}; all: {' '.join(VARIANTS)})")
    p.add_argument("--seeds", nargs="+", type=int, default=[0], help="seeds (default 0)")
    # every config field but those that each run sets: its model, seed and starting point
    add_config_flags(p, exclude=("model.name", "train.seed", "train.init_from"))
    p.add_argument("--init-from", metavar="SWEEP", help="another sweep's --workdir: each run (but cv's) starts from "
                                                       "the parameters of that sweep's run of the same variant and "
                                                       "seed (fine-tuning; not in the paper)")
    p.add_argument("--no-progress", action="store_true", help="plain log lines instead of progress bars")
    p.add_argument("--devices", type=parse_devices, default="auto",
                   help="devices that share each training batch, as train_ngsim's (default auto: one CPU device per "
                        "core, as many as --batch-shards allows)")
    part = p.add_mutually_exclusive_group()
    part.add_argument("--shard", type=_shard, metavar="I/N", help="train only every N-th (variant, seed) pair from "
                                                                  "the I-th (0-based), for job arrays")
    part.add_argument("--merge", action="store_true", help="summarise the finished runs of every part; trains nothing")
    a = p.parse_args(argv)
    configure_local_devices(a.devices)  # before anything starts a JAX backend
    given = given_fields(a)
    # the command that trains the sweep, recorded in ablation.json (a part's --shard or --merge left out)
    args = list(sys.argv[1:] if argv is None else argv)
    if a.shard is not None:
        del args[args.index("--shard"):args.index("--shard") + 2]
    command = " ".join(["python -m experiments.ablation", *(x for x in args if x != "--merge")])
    if a.merge:
        res = merge_ablation(a.workdir, a.models, a.seeds, a.preset, given, a.init_from, command)
    else:
        res = run_ablation(a.workdir, a.models, a.seeds, a.preset, given, a.init_from, progress=not a.no_progress,
                           shard=a.shard, command=command, devices=a.devices)
        if res is None:
            return
    print(ablation_summary(res))
    print(f"every table in {a.workdir}/ablation.md, the figures in {a.workdir}/ablation.json")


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

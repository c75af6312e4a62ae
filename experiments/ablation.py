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
from gisnet_jax.training.config import add_flags, config_from_args


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True, help="folder of the sweep")
    p.add_argument("--models", nargs="+", default=list(DEFAULT_VARIANTS), choices=list(VARIANTS), metavar="VARIANT",
                   help=f"variants to run (default: {' '.join(DEFAULT_VARIANTS)}; all: {' '.join(VARIANTS)})")
    p.add_argument("--seeds", nargs="+", type=int, default=[0], help="seeds (default 0)")
    add_flags(p, groups=("data", "train"), exclude=("seed",))
    p.add_argument("--no-progress", action="store_true", help="plain log lines instead of progress bars")
    a = p.parse_args(argv)
    # every variant and seed trains with these options; the variant's own switches go on top
    run_ablation(config_from_args(a), a.workdir, a.models, a.seeds, progress=not a.no_progress)
    print(open(f"{a.workdir}/ablation.md").read())


if __name__ == "__main__":
    sys.exit(run_cli(main))

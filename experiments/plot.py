"""Writes PNG figures for a training run or an ablation sweep.

    python -m experiments.plot --workdir runs/gisnet-...

into WORKDIR/plots: trajectories.png (history dashed black, prediction blue, ground truth
red, neighbours drawn; fast, slow, congested and lane-change scenes), learning_curves.png and
rmse_vs_horizon.png (every model of the run or sweep). Needs matplotlib:
pip install -e '.[plot]'.
"""

import argparse
import sys

from gisnet_jax.cli import run_cli
from gisnet_jax.plots import plot_workdir


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True, help="a training run or an ablation folder")
    a = p.parse_args(argv)
    plot_workdir(a.workdir)


if __name__ == "__main__":
    sys.exit(run_cli(main))

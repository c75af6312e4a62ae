"""What a trained run's errors along the road still owe to the traffic ahead of its grid.

    python -m experiments.probe --workdir runs/ablation-synthetic/gisnet-seed0

fits the run's test errors along the road at 1-5 s (its predictions_test.npz) by least squares
on features of the traffic at t, on half of the test vehicles, and prints the share of the
error variance explained on the other half: by the target's speed and its leader within the
grid, then also by the vehicles 90 ft up to --reach ahead in its lane, then in the lanes beside
it (gisnet_jax/probe.py says which features). A diagnostic, not a metric; docs/recipe.md,
section 25.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

from gisnet_jax.cli import run_cli
from gisnet_jax.data.protocol import REACH_FT
from gisnet_jax.errors import GisnetError
from gisnet_jax.io import write_json
from gisnet_jax.probe import probe_residuals, probe_table_md


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True, help="a finished training run's folder")
    p.add_argument("--reach", type=float, default=300.0, metavar="FT",
                   help="how far ahead the traffic beyond the grid is taken (default 300 ft)")
    p.add_argument("--json", help="write the figures to this file")
    a = p.parse_args(argv)
    from gisnet_jax.training import load_data, load_run_config

    wd = Path(a.workdir)
    preds = wd / "predictions_test.npz"
    if not (wd / "config.json").exists() or not preds.exists():
        raise GisnetError(f"{wd}: not a finished run (needs config.json and predictions_test.npz)")
    if not a.reach > REACH_FT:
        raise GisnetError(f"--reach must be more than the grid's {REACH_FT:g} ft, not {a.reach:g}")
    config = load_run_config(wd)
    prep = load_data(config, log=lambda *x: None)[0]
    d = np.load(preds)
    res = probe_residuals(prep, d["pred"], d["fut"], d["mask"], d["sample_index"], reach_ft=a.reach)
    print(probe_table_md(res, f"{wd}: {config.model.name}"), end="")
    if a.json:
        write_json(a.json, res)
        print(f"wrote {a.json}")


if __name__ == "__main__":
    sys.exit(run_cli(main))

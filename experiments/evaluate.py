"""Recomputes a run's RMSE from its best checkpoint, on its own data or on other data.

    python -m experiments.evaluate --workdir runs/gisnet-...                      # its test split
    python -m experiments.evaluate --workdir runs/gisnet-... --data-dir ~/ngsim/i80 --split all

prints the RMSE at 1-5 s beside the paper's row and writes a JSON of results.json's form to
--out (default eval-<data>-<split>.json in the workdir) and every table beside it (.md). The training run's results.json is never touched.
"""

import argparse
import sys
from pathlib import Path

from gisnet_jax.cli import run_cli
from gisnet_jax.evaluate import rmse_summary, rmse_table_md
from gisnet_jax.io import write_atomic_text
from gisnet_jax.training import evaluate_workdir
from gisnet_jax.training.sharding import configure_local_devices, parse_devices


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True, help="a training run's folder")
    p.add_argument("--data-dir", help="other NGSIM data to score (default: the run's own data)")
    p.add_argument("--split", default="test", choices=["train", "val", "test", "all"],
                   help="split to score; 'all' scores every sample (default test)")
    p.add_argument("--out", help="output JSON (default <workdir>/eval-<data>-<split>.json)")
    p.add_argument("--devices", type=parse_devices, default="auto",
                   help="devices that share each batch: auto (default: one per core) or a count")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    configure_local_devices(a.devices)  # before anything starts a JAX backend
    res, out = evaluate_workdir(a.workdir, a.data_dir, a.split, a.out, progress=not a.no_progress,
                                devices=a.devices)
    table = Path(out).with_suffix(".md")
    write_atomic_text(table, rmse_table_md([res], res["data"], res["options"]))
    print(rmse_summary([res]))
    print(f"wrote {out} and {table} (every table)")


if __name__ == "__main__":
    sys.exit(run_cli(main))

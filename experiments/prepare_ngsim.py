"""Reads NGSIM files and prepares CS-LSTM-protocol samples into a cache folder.

    python -m experiments.prepare_ngsim --data-dir ~/ngsim --out cache/ngsim

prints a summary (rows read and dropped, datasets, vehicles, samples per split, mean
neighbours, padding fraction, seconds) and writes it to CACHE_DIR/summary.json. Running it
again reuses the cache while the inputs and options are unchanged. The protocol flags are
the data section's of train_ngsim (docs/cli.md); --graph-ahead defaults to what a training
run of a model with x_info prepares.
"""

import argparse
import json
import sys

from gisnet_jax.cli import add_config_flags, given_fields, run_cli
from gisnet_jax.config import resolve
from gisnet_jax.data.cache import prepare


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.prepare_ngsim", description=__doc__, allow_abbrev=False,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="cache folder")
    p.add_argument("--batch-size", type=int, default=128, help="batch size used for the padding figure")
    p.add_argument("--strict", action="store_true",
                   help="treat anomalies (duplicate rows, repeated vehicle-frame keys, track gaps) as errors")
    add_config_flags(p, sections=("data",), exclude=("data.synthetic_minutes", "data.synthetic_seed"),
                     preset=False)
    a = p.parse_args(argv)
    given = given_fields(a)
    if not given.get("data.data_dir"):
        p.error("--data-dir is required")
    options = resolve(overrides=given).protocol()  # gisnet's: a model with x_info
    _, manifest = prepare(given["data.data_dir"], a.out, options, strict=a.strict, batch_size=a.batch_size)
    print(json.dumps(manifest["summary"], indent=2))


if __name__ == "__main__":
    sys.exit(run_cli(main))

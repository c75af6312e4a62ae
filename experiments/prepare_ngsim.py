"""Reads NGSIM files and prepares CS-LSTM-protocol samples into a cache folder.

    python -m experiments.prepare_ngsim --data-dir ~/ngsim --out cache/ngsim

prints a summary (rows read and dropped, datasets, vehicles, samples per split, mean
neighbours, padding fraction, seconds) and writes it to CACHE_DIR/summary.json. Running it
again reuses the cache while the inputs and options are unchanged.
"""

import argparse
import json
import sys

from gisnet_jax.cli import run_cli
from gisnet_jax.data.cache import prepare
from gisnet_jax.data.protocol import NEIGHBOURS, ProtocolOptions
from gisnet_jax.training.config import TrainConfig, check_graph_ahead


def add_protocol_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--neighbours", choices=NEIGHBOURS, default=TrainConfig.neighbours,
                   help="which vehicles may be neighbours: leak_free (training samples see training vehicles "
                        "only, evaluated samples also those of the splits before theirs), split (the CS-LSTM "
                        f"reference: the sample's own split) or all (default {TrainConfig.neighbours}, as in "
                        "training)")
    p.add_argument("--keep-us101-lanes", action="store_true",
                   help="keep US-101 lane ids >= 6 apart (the reference merges them into lane 6)")
    p.add_argument("--graph-ahead", type=float, metavar="FT", default=TrainConfig.graph_ahead_ft,
                   help="also the vehicles from 90 up to FT ft ahead in the three lanes, for the graph branch "
                        f"(not in the paper; default {TrainConfig.graph_ahead_ft:g}, as a training run of a model "
                        "with x_info gets them); 0: the grid's only, as models without x_info get them")
    p.add_argument("--strict", action="store_true",
                   help="treat anomalies (duplicate rows, repeated vehicle-frame keys, track gaps) as errors")


def protocol_options(a) -> ProtocolOptions:
    check_graph_ahead(a.graph_ahead)
    return ProtocolOptions(neighbours=a.neighbours, merge_us101_lanes=not a.keep_us101_lanes,
                           graph_ahead_ft=a.graph_ahead or None)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", required=True, help="an NGSIM file or a folder of them (raw .txt, CSV, .gz, .zip)")
    p.add_argument("--out", required=True, help="cache folder")
    p.add_argument("--batch-size", type=int, default=128, help="batch size used for the padding figure")
    add_protocol_flags(p)
    a = p.parse_args(argv)
    _, manifest = prepare(a.data_dir, a.out, protocol_options(a), strict=a.strict, batch_size=a.batch_size)
    print(json.dumps(manifest["summary"], indent=2))


if __name__ == "__main__":
    sys.exit(run_cli(main))

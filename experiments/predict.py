"""Writes a trained run's predictions for every sample of a split to a CSV file.

    python -m experiments.predict --workdir runs/gisnet-... --data-dir ~/ngsim --split test --out predictions.csv

One row per sample and future step (0.2 s to 5 s): dataset, vehicle_id, frame (at t), split,
t_s, the predicted position in the data's road frame (x_ft across, y_ft along the road, as
NGSIM's Local_X and Local_Y) and relative to the target at t (dx_ft, dy_ft), the truth
relative to the target where its track has it (true_dx_ft, true_dy_ft), and for a Gaussian
head sigma_x_ft, sigma_y_ft, rho and, with maneuvers, each mode's probability (p_mode0 ...).
The predictions are the run's Predictor's, with its input checks, on one CPU device per
core. The file is written under a
temporary name and renamed when complete.
"""

import argparse
import sys

from gisnet_jax.cli import run_cli


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.predict", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True, help="a training run's folder (its best checkpoint predicts)")
    p.add_argument("--data-dir", help="NGSIM data to predict (default: the run's own data)")
    p.add_argument("--split", default="test", choices=["train", "val", "test", "all"],
                   help="the samples to predict; 'all' predicts every sample (default test)")
    p.add_argument("--out", help="output CSV (default <workdir>/predictions-<data>-<split>.csv)")
    p.add_argument("--batch-size", type=int, default=1024, help="scenes per predictor call (default 1024)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    from gisnet_jax.training.sharding import configure_local_devices

    configure_local_devices("auto")  # a call of 256 scenes or more runs across the CPU devices
    from gisnet_jax.predictions import predict_to_file

    frame, out = predict_to_file(a.workdir, a.data_dir, a.split, a.out, a.batch_size, progress=not a.no_progress)
    print(f"wrote {out}: {len(frame):,} rows ({len(frame) // 25:,} samples x 25 future steps)")


if __name__ == "__main__":
    sys.exit(run_cli(main))

"""Trains a model on NGSIM (or the embedded synthetic default) and prints its Table I row.

    python -m experiments.train_ngsim                       # GISNet on the synthetic default
    python -m experiments.train_ngsim --data-dir ~/ngsim --model cs_lstm --epochs 5

Writes to --workdir (default runs/<model>-<hash of the options but the budget>): config.json, metrics.jsonl,
checkpoints/ (latest few and best), results.json, rmse_table.md, predictions_test.npz.
Run the same command again to resume after an interruption; a finished run's results are reused,
and the same command with a larger --max-steps or --epochs trains it further.
"""

import argparse
import sys

from gisnet_jax.cli import run_cli
from gisnet_jax.models.factory import MODEL_NAMES
from gisnet_jax.models.gisnet import ENC_INPUTS, FUSE_NORMS, OUTPUT_KINDS
from gisnet_jax.train import SCHEDULES, TrainConfig, train_and_evaluate


def _bool(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "on", "yes"):
        return True
    if v in ("0", "false", "off", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected on/off, got {s!r}")


def add_ablation_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("ablation switches (default: the named model's own setting)")
    g.add_argument("--x-traj", dest="use_traj", type=_bool, metavar="on|off", help="the target's own encoding")
    g.add_argument("--x-social", dest="social", choices=["none", "conv", "fc", "attention"],
                   help="social branch: none, conv (CS-LSTM), fc (S-LSTM), attention (NLS-LSTM)")
    g.add_argument("--x-info", dest="use_info", type=_bool, metavar="on|off", help="the GCN branch")
    g.add_argument("--gcn-layers", type=int, help="number of GCN layers (paper: 2)")
    g.add_argument("--gcn-width", type=int, help="width of the GCN layers (paper: 64)")
    g.add_argument("--graph", choices=["star", "full"], help="scene graph: star (paper) or fully connected")
    g.add_argument("--decoder", choices=["repeat", "autoregressive"], help="decoder input")
    g.add_argument("--dropout", type=float, help="dropout rate on the fused encoding (default 0.1)")
    g.add_argument("--fuse-norm", choices=FUSE_NORMS,
                   help="normalisation of the fused encoding: batch (paper), layer or none")
    g.add_argument("--branch-norm", type=_bool, metavar="on|off",
                   help="layer-normalise x_traj, x_social and x_info before they are concatenated")
    g.add_argument("--output", choices=OUTPUT_KINDS,
                   help="decoder output: per-step displacements, positions, or displacements that correct the "
                        "constant-velocity extrapolation")
    g.add_argument("--enc-input", choices=ENC_INPUTS,
                   help="encoder input per history point: (x, y) as in the paper, or also the velocity")


def add_data_flags(p: argparse.ArgumentParser) -> None:
    d = TrainConfig()
    p.add_argument("--data-dir", help="NGSIM file or folder (absent: synthetic US-101-like traffic, generated once)")
    p.add_argument("--synthetic-minutes", type=float, default=d.synthetic_minutes,
                   help=f"simulated minutes of the synthetic default (default {d.synthetic_minutes:g})")
    p.add_argument("--neighbours-all-splits", action="store_true",
                   help="neighbours from all vehicles (the reference drops those of other splits)")
    p.add_argument("--keep-us101-lanes", action="store_true", help="do not merge US-101 lanes >= 6 into lane 6")


def config_from_args(a) -> TrainConfig:
    return TrainConfig(
        model=a.model, use_traj=a.use_traj, social=a.social, use_info=a.use_info, gcn_layers=a.gcn_layers,
        gcn_width=a.gcn_width, graph=a.graph, decoder=a.decoder, dropout=a.dropout, fuse_norm=a.fuse_norm,
        branch_norm=a.branch_norm, output=a.output, enc_input=a.enc_input, schedule=a.schedule,
        warmup_steps=a.warmup_steps, weight_decay=a.weight_decay, ema=a.ema, eval_batches=a.eval_batches,
        data_dir=a.data_dir, synthetic_minutes=a.synthetic_minutes, neighbours_all_splits=a.neighbours_all_splits,
        merge_us101_lanes=not a.keep_us101_lanes, batch_size=a.batch_size, lr=a.lr, seed=a.seed,
        max_steps=None if a.epochs is not None and a.max_steps is None else (a.max_steps or TrainConfig.max_steps),
        epochs=a.epochs, eval_every=a.eval_every, patience=a.patience)


def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="gisnet", choices=MODEL_NAMES, help="model to train (default gisnet)")
    p.add_argument("--workdir", help="run folder (default runs/<model>-<hash of the options>, so the same command "
                                     "resumes an interrupted run or reuses a finished one)")
    add_data_flags(p)
    add_ablation_flags(p)
    p.add_argument("--max-steps", type=int, help=f"training steps (default {d.max_steps}, or --epochs if given)")
    p.add_argument("--epochs", type=float, help="training epochs (used when --max-steps is not given)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"scenes per batch (default {d.batch_size})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"Adam learning rate (default {d.lr:g})")
    p.add_argument("--schedule", choices=SCHEDULES, default=d.schedule,
                   help=f"learning-rate schedule (default {d.schedule})")
    p.add_argument("--warmup-steps", type=int, default=d.warmup_steps,
                   help=f"linear warm-up steps of the cosine schedule (default {d.warmup_steps})")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay,
                   help=f"AdamW weight decay; 0 is plain Adam (default {d.weight_decay:g})")
    p.add_argument("--ema", type=float, default=d.ema,
                   help=f"decay of the parameter average that is evaluated and saved; 0 is off (default {d.ema:g})")
    p.add_argument("--eval-batches", type=int, default=d.eval_batches,
                   help=f"validation batches of {d.eval_batch_size} scenes per evaluation (default {d.eval_batches})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"random seed (default {d.seed})")
    p.add_argument("--eval-every", type=int, default=d.eval_every,
                   help=f"steps between validation and checkpoints (default {d.eval_every})")
    p.add_argument("--patience", type=int, default=d.patience,
                   help=f"early stopping after this many evaluations without improvement (default {d.patience})")
    p.add_argument("--no-progress", action="store_true", help="plain log lines instead of a progress bar")
    return p


def main(argv=None):
    a = build_parser().parse_args(argv)
    config = config_from_args(a)
    workdir = a.workdir or f"runs/{config.run_name()}"
    res = train_and_evaluate(config, workdir, progress=not a.no_progress)
    print(open(f"{workdir}/rmse_table.md").read())
    print(f"results in {workdir}/results.json ({res['seconds']:.0f} s)")


if __name__ == "__main__":
    sys.exit(run_cli(main))

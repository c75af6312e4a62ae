"""Every option of a training run (`TrainConfig`), and the command-line flags made from it.

The flags of every run script come from the tables here, so an option is declared once:
its `TrainConfig` field, and one row in `ABLATION_FLAGS`, `DATA_FLAGS` or `TRAIN_FLAGS`.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json

from gisnet_jax.data.protocol import NEIGHBOURS, REACH_FT, ProtocolOptions
from gisnet_jax.errors import GisnetError
from gisnet_jax.models.factory import ABLATION_FIELDS, legacy_fuse_norm, model_config
from gisnet_jax.models.gisnet import (AUGMENTS, ENC_INPUTS, FUSE_NORMS, GCN_TARGET_ENCODERS, HEADS, MANEUVER_BRANCHES,
                                     NBR_ENCODERS, NBR_FUSE_INITS, OUTPUT_KINDS, SOCIAL_KINDS)
from gisnet_jax.models.graph import GCN_NORMS, GCN_READOUTS, GRAPHS
from gisnet_jax.models.social import SOCIAL_NORMS

__all__ = ["TrainConfig", "SCHEDULES", "VAL_AVERAGES", "build_model", "train_config_from_dict", "add_flags",
           "config_from_args"]

SCHEDULES = ("constant", "cosine")
# how the validation RMSE at 1-5 s is averaged into the one number that picks the best
# checkpoint and counts towards early stopping (docs/recipe.md, section 21)
VAL_AVERAGES = ("geometric", "arithmetic")
# the default peak learning rate, for every head (docs/recipe.md, sections 13 and 14). Runs of a
# Gaussian head saved without a rate of their own before its default rose ran at
# LEGACY_GAUSSIAN_LR; workdir.check_workdir_config knows it, so they are not resumed at another.
DEFAULT_LR, LEGACY_GAUSSIAN_LR = 4e-3, 1e-3
# how far ahead of the grid (ft) the graph of a model with x_info reaches by default
# (docs/recipe.md, sections 25 and 26); 0 gives the paper's graph of the grid's vehicles
DEFAULT_GRAPH_AHEAD_FT = 200.0


def check_graph_ahead(ft: float | None) -> None:
    """--graph-ahead must be 0 or None (the grid's vehicles only) or reach beyond the grid."""
    if ft and not ft > REACH_FT:
        raise GisnetError(f"--graph-ahead must be 0 (the grid's vehicles only) or more than the grid's "
                          f"{REACH_FT:g} ft, not {ft:g}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Every option of a training run; written to ``config.json`` in the workdir."""

    model: str = "gisnet"
    # ablation switches (None: the named model's own setting); see ABLATION_FLAGS
    use_traj: bool | None = None
    social: str | None = None
    use_info: bool | None = None
    gcn_layers: int | None = None
    gcn_width: int | None = None
    graph: str | None = None
    decoder: str | None = None
    dropout: float | None = None
    fuse_norm: str | None = None
    branch_norm: bool | None = None
    output: str | None = None
    enc_input: str | None = None
    head: str | None = None
    maneuvers: bool | None = None
    nbr_dropout: float | None = None
    gcn_cell_embed: bool | None = None
    augment: str | None = None
    nbr_fuse_init: str | None = None
    maneuver_branches: str | None = None
    nbr_encoder: str | None = None
    hist_noise_ft: float | None = None
    social_norm: str | None = None
    gcn_norm: str | None = None
    gcn_target_encoder: str | None = None
    gcn_readout: str | None = None
    # data
    data_dir: str | None = None  # None: the embedded synthetic default
    synthetic_minutes: float = 5.0
    synthetic_seed: int = 0
    # which vehicles may be neighbours (see ProtocolOptions): "leak_free" (default), "split"
    # (the CS-LSTM reference: the sample's own split only) or "all"
    neighbours: str = "leak_free"
    merge_us101_lanes: bool = True
    # for a model with the graph branch (x_info): its graph also holds the vehicles from 90 up
    # to this many ft ahead in the three lanes, which the grid has no cell for (see
    # ProtocolOptions; not in the paper, docs/recipe.md, sections 25 and 26). 0 (or None): the
    # grid's vehicles only, as in the paper. Models without x_info never get them
    graph_ahead_ft: float | None = DEFAULT_GRAPH_AHEAD_FT
    # optimisation
    batch_size: int = 128
    # peak rate of the schedule (None: DEFAULT_LR; see peak_lr); the paper's Adam runs at a
    # constant 1e-3 (docs/recipe.md, sections 13 and 14)
    lr: float | None = None
    # learning-rate schedule: "constant" (the paper's Adam at lr) or "cosine" (linear warm-up
    # over warmup_steps, then cosine decay to lr * lr_end_frac at the last step)
    schedule: str = "cosine"
    warmup_steps: int = 100
    lr_end_frac: float = 0.01
    weight_decay: float = 0.0  # > 0: AdamW's decoupled weight decay
    ema: float = 0.995  # decay of the parameter average that is evaluated and saved (0: the raw parameters)
    clip_norm: float = 10.0
    seed: int = 0
    max_steps: int | None = 2500
    epochs: float | None = None
    eval_every: int = 150
    eval_batches: int = 20  # validation batches (of eval_batch_size) per evaluation during training
    eval_batch_size: int = 512
    patience: int = 6  # evaluations without improvement before early stopping
    # "arithmetic" (default): the best checkpoint has the lowest mean of the validation RMSE at
    # 1-5 s, which the 5 s error dominates (the 1 s error is a tenth of it); "geometric" (not
    # the default: docs/recipe.md, section 21): the lowest geometric mean, so that a 1% change
    # counts alike at every horizon, as the step weights of the loss have it. A Gaussian head's
    # NLL phase is judged by its mean NLL either way
    val_average: str = "arithmetic"
    bn_batches: int = 8  # training batches (of eval_batch_size) for the batch-norm statistics at each evaluation
    keep_checkpoints: int = 3
    # a global batch is this many sub-batches, each with its own neighbour budget; a run on D
    # devices needs D to divide it or be a multiple of it (see training/sharding.py)
    batch_shards: int = 1
    # with the Gaussian head: MSE on the means for this many steps, then the negative
    # log-likelihood (None: the first half of training), as CS-LSTM pre-trains
    mse_steps: int | None = None
    # loss weight of future step k (k = 0 .. 24) proportional to (k + 1)^-power, mean 1, so that
    # the short horizons are not drowned by the squared metres of the long ones; 0: every step
    # alike (the paper's MSE). Not in the paper: see docs/recipe.md, section 8
    step_weight_power: float = 2.0
    # with maneuvers: the weight of the classification loss (1: per scene as much as the mean
    # loss of one future step, as CS-LSTM(M) adds the mean cross-entropy to the mean loss)
    maneuver_weight: float = 1.0
    # with the Gaussian head: beta-NLL's power (0: the plain NLL, as CS-LSTM trains); see
    # training/step.py's weighted_nll
    nll_beta: float = 0.0
    # a training workdir whose best checkpoint's parameters (its average, when it kept one) and
    # batch-norm statistics start this run, for fine-tuning on other data; the optimiser, the
    # schedule and the average start afresh. Not in the paper (docs/recipe.md, section 16)
    init_from: str | None = None

    def __post_init__(self):
        if self.schedule not in SCHEDULES:
            raise GisnetError(f"unknown schedule {self.schedule!r}; valid: {', '.join(SCHEDULES)}")
        if self.val_average not in VAL_AVERAGES:
            raise GisnetError(f"unknown --val-average {self.val_average!r}; valid: {', '.join(VAL_AVERAGES)}")
        if self.nll_beta < 0:
            raise GisnetError(f"--nll-beta must be 0 or more, not {self.nll_beta:g}")
        if self.init_from is not None and self.model == "cv":
            raise GisnetError("--init-from: cv has no parameters to start from")
        check_graph_ahead(self.graph_ahead_ft)
        if self.graph_ahead() is not None and self.model_overrides().get("gcn_cell_embed"):
            raise GisnetError("--graph-ahead: the vehicles ahead of the grid have no cell for --gcn-cell-embed; "
                              "give --graph-ahead 0 with it")

    def graph_ahead(self) -> float | None:
        """How far ahead (ft) the run's graph reaches beyond the grid: graph_ahead_ft for a model
        with x_info, None (the grid only) for a model without it or for 0."""
        if not self.graph_ahead_ft or self.model == "cv":
            return None
        try:
            use_info = model_config(self.model, **self.model_overrides()).use_info
        except ValueError as e:  # an unknown model or switch: one line, not a traceback
            raise GisnetError(str(e)) from None
        return float(self.graph_ahead_ft) if use_info else None

    def peak_lr(self) -> float:
        """The learning rate that the run uses: --lr, or the default."""
        return DEFAULT_LR if self.lr is None else self.lr

    def model_overrides(self) -> dict:
        return {k: getattr(self, k) for k in ABLATION_FIELDS if getattr(self, k) is not None}

    def nll_from(self, total_steps: int) -> int | None:
        """The first step trained by NLL (None: a deterministic model, MSE throughout)."""
        if self.head != "gaussian":
            return None
        return self.mse_steps if self.mse_steps is not None else total_steps // 2

    def protocol(self) -> ProtocolOptions:
        return ProtocolOptions(neighbours=self.neighbours, merge_us101_lanes=self.merge_us101_lanes,
                               graph_ahead_ft=self.graph_ahead())

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def run_name(self) -> str:
        """<model>-<8 hex digits of the options but the budget>: the default workdir name, the
        same for the same options, so that running the same command again resumes or reuses
        the run, and the same command with a larger --max-steps or --epochs extends it."""
        opts = {k: v for k, v in self.to_dict().items()
                if k not in ("max_steps", "epochs") and not (k in _NEUTRAL and v == _NEUTRAL[k])}
        opts["lr"] = self.peak_lr()  # the same run whether the rate is given or the default
        opts.pop("graph_ahead_ft", None)  # what counts is the reach the model gets; none: the name it had
        if self.graph_ahead() is not None:
            opts["graph_ahead_ft"] = self.graph_ahead()
        resolved = model_config(self.model, **self.model_overrides())
        for k, before in _MODEL_DEFAULT_WAS.items():
            if opts.get(k) is None and getattr(resolved, k) != before:
                opts[k] = getattr(resolved, k)  # a new model default is a new run
        return f"{self.model}-{hashlib.sha1(json.dumps(opts, sort_keys=True).encode()).hexdigest()[:8]}"


# options added later that leave a run's name as it was at their default
_NEUTRAL = {"batch_shards": 1, "head": None, "mse_steps": None, "maneuvers": None, "nbr_dropout": None, "gcn_cell_embed": None,
            "augment": None, "nbr_fuse_init": None, "maneuver_branches": None, "nbr_encoder": None,
            "hist_noise_ft": None, "social_norm": None, "gcn_norm": None, "gcn_target_encoder": None, "gcn_readout": None, "init_from": None, "step_weight_power": 0.0, "maneuver_weight": 1.0, "nll_beta": 0.0,
            "val_average": "arithmetic"}
# model defaults that changed after runs were named, with the value they had: a run left at
# the new default is named as if the switch were given, so it never meets an old run's workdir
_MODEL_DEFAULT_WAS = {"enc_input": "position", "maneuver_branches": "labelled", "nbr_fuse_init": "lecun",
                      "social_norm": "sum", "nbr_encoder": "shared", "gcn_norm": "symmetric"}


def build_model(config: TrainConfig):
    """(ModelConfig, flax module) of a run."""
    from gisnet_jax.models.factory import create_model

    mcfg = model_config(config.model, **config.model_overrides())
    return mcfg, create_model(mcfg)


# Options added after the first workdirs were written, with the value that a run without
# them had (so that an old workdir still resumes and rescores as it was trained).
LEGACY_TRAIN_FIELDS = {"schedule": "constant", "warmup_steps": 0, "lr_end_frac": 0.01, "weight_decay": 0.0,
                       "ema": 0.0, "step_weight_power": 0.0, "graph_ahead_ft": 0.0}


def train_config_from_dict(d: dict) -> TrainConfig:
    """The TrainConfig of a saved dict (config.json's config), old workdirs included."""
    d = {**LEGACY_TRAIN_FIELDS, **d}
    if "neighbours" not in d:  # before the three rules, a switch between the first two
        d["neighbours"] = "all" if d.get("neighbours_all_splits") else "split"
    if "batch_norm" in d and "fuse_norm" not in d:
        d["fuse_norm"] = legacy_fuse_norm(d["batch_norm"])
    return TrainConfig(**{k: v for k, v in d.items() if k in TrainConfig.__dataclass_fields__})


# -- flags --------------------------------------------------------------------------------------

def on_off(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "on", "yes"):
        return True
    if v in ("0", "false", "off", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected on/off, got {s!r}")


_ON_OFF = dict(type=on_off, metavar="on|off")

# (flag, TrainConfig field, argparse keywords); the ablation switches default to None: the
# named model's own setting
ABLATION_FLAGS = (
    ("--x-traj", "use_traj", dict(_ON_OFF, help="the target's own encoding")),
    ("--x-social", "social", dict(choices=SOCIAL_KINDS,
                                  help="social branch: none, conv (CS-LSTM), fc (S-LSTM), attention (NLS-LSTM)")),
    ("--x-info", "use_info", dict(_ON_OFF, help="the GCN branch")),
    ("--gcn-layers", "gcn_layers", dict(type=int, help="number of GCN layers (paper: 2)")),
    ("--gcn-width", "gcn_width", dict(type=int, help="width of the GCN layers (paper: 64)")),
    ("--gcn-cell-embed", "gcn_cell_embed", dict(_ON_OFF, help="the GCN's nodes also carry a learned embedding of "
                                                             "their grid cell (not in the paper)")),
    ("--gcn-norm", "gcn_norm", dict(choices=GCN_NORMS, help="the star graph's propagation: symmetric (the "
                                                           "paper's D^-1/2 (A+I) D^-1/2) or mean (D^-1 (A+I): "
                                                           "x_info does not grow with the number of "
                                                           "neighbours; not in the paper; the default)")),
    ("--gcn-readout", "gcn_readout", dict(choices=GCN_READOUTS, help="x_info, the star graph's output at the "
                                                                     "target: node (the paper's), neighbours (its "
                                                                     "own self loop left out of the last layer) or "
                                                                     "node_with_neighbours (the paper's, zero for "
                                                                     "a target without neighbours); the last two "
                                                                     "not in the paper")),
    ("--graph", "graph", dict(choices=GRAPHS, help="scene graph: star (paper), fully connected, or self (no "
                                                   "edges: x_info from the target's encoding alone, a control)")),
    ("--decoder", "decoder", dict(choices=["repeat", "autoregressive"], help="decoder input")),
    ("--dropout", "dropout", dict(type=float, help="dropout rate on the fused encoding (default 0.1)")),
    ("--fuse-norm", "fuse_norm", dict(choices=FUSE_NORMS,
                                      help="normalisation of the fused encoding: batch (paper), layer or none")),
    ("--nbr-fuse-init", "nbr_fuse_init", dict(choices=NBR_FUSE_INITS, help="initial fuse-layer weights of the "
                                                                           "neighbour branches: zero_info (default; "
                                                                           "x_info's start at zero, so gisnet starts "
                                                                           "as cs_lstm); zero (x_social's too: the "
                                                                           "model starts as v_lstm); lecun (drawn like "
                                                                           "every other weight, the paper's)")),
    ("--nbr-encoder", "nbr_encoder", dict(choices=NBR_ENCODERS, help="the LSTM of the neighbours' histories: "
                                                                     "a separate one of the same size (default; not "
                                                                     "in the paper) or shared with the target's "
                                                                     "(paper)")),
    ("--gcn-target-encoder", "gcn_target_encoder", dict(choices=GCN_TARGET_ENCODERS, help="with the separate "
                                                   "neighbour encoder, the LSTM of the target's own graph node: "
                                                   "the target's (default; its encoding is also x_traj's) or the "
                                                   "neighbours' (every graph node in one representation space; "
                                                   "not in the paper)")),
    ("--social-norm", "social_norm", dict(choices=SOCIAL_NORMS, help="the social conv's windows: occupancy "
                                                                     "(default: averaged over the occupied cells, "
                                                                     "so that dense scenes stay in the range of "
                                                                     "sparse ones; not in the paper) or sum "
                                                                     "(CS-LSTM)")),
    ("--branch-norm", "branch_norm", dict(_ON_OFF, help="layer-normalise x_traj, x_social and x_info before "
                                                       "they are concatenated")),
    ("--output", "output", dict(choices=OUTPUT_KINDS, help="decoder output: per-step displacements, positions, "
                                                           "displacements that correct the constant-velocity "
                                                           "extrapolation, or velocity changes that correct it")),
    ("--enc-input", "enc_input", dict(choices=ENC_INPUTS, help="encoder input per history point: (x, y) as in the "
                                                               "paper, or also the velocity (of every vehicle; "
                                                               "for neighbours relative to their target's, the "
                                                               "default; or of the target only)")),
    ("--head", "head", dict(choices=HEADS, help="output per step: deterministic (x, y), or a bivariate normal "
                                                "(mu_x, mu_y, sigma_x, sigma_y, rho) trained by NLL after --mse-steps")),
    ("--nbr-dropout", "nbr_dropout", dict(type=float, help="in training, hide each neighbour from the social and "
                                                          "graph branches with this probability (default 0)")),
    ("--hist-noise", "hist_noise_ft", dict(type=float, metavar="FT",
                                           help="in training, add Gaussian noise of this standard deviation (ft) to "
                                                "every history point of the target and its neighbours (not in the "
                                                "paper; default 0)")),
    ("--augment", "augment", dict(choices=AUGMENTS, help="in training, mirror each scene across the target's lane "
                                                         "with probability 1/2 (not in the paper; default none)")),
    ("--maneuvers", "maneuvers", dict(_ON_OFF, help="with --head gaussian: CS-LSTM(M)'s maneuver head (3 lateral, 2 "
                                                    "longitudinal classes) and a decoder branch per maneuver")),
    ("--maneuver-branches", "maneuver_branches",
     dict(choices=MANEUVER_BRANCHES, help="with --maneuvers on: the decoder branches that training feeds: the "
                                          "labelled maneuver's (CS-LSTM(M)), or also the most likely mode's "
                                          "where that is another (default; not in CS-LSTM); with _mean only "
                                          "that mode's means learn from it")),
)

DATA_FLAGS = (
    ("--data-dir", "data_dir", dict(help="NGSIM file or folder (absent: synthetic US-101-like traffic, generated "
                                         "once)")),
    ("--synthetic-minutes", "synthetic_minutes", dict(type=float, help="simulated minutes of the synthetic default")),
    ("--neighbours", "neighbours",
     dict(choices=NEIGHBOURS, help="which vehicles may be neighbours: leak_free (training samples see training "
                                   "vehicles only, evaluated samples also those of the splits before theirs), "
                                   "split (the CS-LSTM reference: the sample's own split) or all")),
    ("--keep-us101-lanes", "merge_us101_lanes",
     dict(action="store_false", help="do not merge US-101 lanes >= 6 into lane 6")),
    ("--graph-ahead", "graph_ahead_ft",
     dict(type=float, metavar="FT", help="a model with the graph branch also gets the vehicles from 90 up to FT "
                                         "ft ahead in the target's lane and the two beside it, which its graph "
                                         "sees and the social grid has no cell for (not in the paper; default "
                                         f"{DEFAULT_GRAPH_AHEAD_FT:g}); 0: the grid's vehicles only, as in the paper")),
)

TRAIN_FLAGS = (
    ("--max-steps", "max_steps", dict(type=int, help="training steps (or --epochs if given)")),
    ("--epochs", "epochs", dict(type=float, help="training epochs (used when --max-steps is not given)")),
    ("--batch-size", "batch_size", dict(type=int, help="scenes per batch")),
    ("--lr", "lr", dict(type=float, help=f"peak learning rate (default {DEFAULT_LR:g})")),
    ("--schedule", "schedule", dict(choices=SCHEDULES, help="learning-rate schedule")),
    ("--warmup-steps", "warmup_steps", dict(type=int, help="linear warm-up steps of the cosine schedule")),
    ("--weight-decay", "weight_decay", dict(type=float, help="AdamW weight decay; 0 is plain Adam")),
    ("--ema", "ema", dict(type=float, help="decay of the parameter average that is evaluated and saved; 0 is off. "
                                           "Update t uses min(EMA, (1 + t) / (10 + t)), which reaches EMA at "
                                           "t = (10 EMA - 1) / (1 - EMA): 1,790 for 0.995")),
    ("--eval-batches", "eval_batches", dict(type=int, help="validation batches of 512 scenes per evaluation")),
    ("--seed", "seed", dict(type=int, help="random seed")),
    ("--eval-every", "eval_every", dict(type=int, help="steps between validation and checkpoints")),
    ("--patience", "patience", dict(type=int, help="early stopping after this many evaluations without "
                                                  "improvement")),
    ("--val-average", "val_average", dict(choices=VAL_AVERAGES, help="how the validation RMSE at 1-5 s is averaged "
                                                                     "to pick the best checkpoint: arithmetic "
                                                                     "(default; dominated by 5 s) or geometric (every "
                                                                     "horizon alike in relative terms)")),
    ("--mse-steps", "mse_steps", dict(type=int, help="with --head gaussian: MSE steps before the NLL (default: "
                                                    "half of training)")),
    ("--step-weight-power", "step_weight_power", dict(type=float, help="weigh future step k's loss by (k + 1)^-P, "
                                                                      "scaled to mean 1 (not in the paper); 0 weighs "
                                                                      "every step alike, as the paper does")),
    ("--maneuver-weight", "maneuver_weight", dict(type=float, help="with --maneuvers on: weight of the maneuver "
                                                                  "classification loss")),
    ("--nll-beta", "nll_beta", dict(type=float, help="with --head gaussian: weigh each step's NLL by its "
                                                    "predicted ellipse area (sigma_x sigma_y sqrt(1 - rho^2)) to this "
                                                    "power, as beta-NLL does, so that the means of uncertain samples "
                                                    "learn as under MSE (not in CS-LSTM); 0 is the plain NLL")),
    ("--init-from", "init_from", dict(metavar="WORKDIR", help="start from the parameters of this training run's best "
                                                             "checkpoint (fine-tuning; the same model, trained on "
                                                             "other data, for example); not in the paper")),
    ("--batch-shards", "batch_shards", dict(type=int, help="sub-batches per batch, each with its own neighbour "
                                                          "budget: one per device (default: --devices)")),
)

FLAG_GROUPS = {"data": DATA_FLAGS, "ablation": ABLATION_FLAGS, "train": TRAIN_FLAGS}


def add_flags(p: argparse.ArgumentParser, groups=("data", "ablation", "train"), exclude=()) -> None:
    """Adds the flags of `groups` (but those of the fields in `exclude`), with TrainConfig's
    defaults in their help."""
    d = TrainConfig()
    titles = {"ablation": "ablation switches (default: the named model's own setting)"}
    for group in groups:
        target = p.add_argument_group(titles[group]) if group in titles else p
        for flag, field, kw in FLAG_GROUPS[group]:
            if field in exclude:
                continue
            kw = dict(kw)
            default = getattr(d, field)
            if group != "ablation" and kw.get("action") is None and default is not None and "(default" not in kw["help"]:
                kw["help"] += f" (default {default:g})" if isinstance(default, float) else f" (default {default})"
            # unset flags keep the base config's value
            kw["default"] = None if group == "ablation" else argparse.SUPPRESS
            target.add_argument(flag, dest=field, **kw)


def config_from_args(a: argparse.Namespace, base: TrainConfig | None = None, **fixed) -> TrainConfig:
    """`base` (default TrainConfig()) with every flag that was given, then `fixed`."""
    base = base or TrainConfig()
    fields = set(TrainConfig.__dataclass_fields__)
    given = {k: v for k, v in vars(a).items() if k in fields and v is not None}  # unset flags are absent or None
    if "epochs" in given and "max_steps" not in given:
        given["max_steps"] = None  # --epochs alone sets the budget
    return dataclasses.replace(base, **{**given, **fixed})

"""The one configuration of a run: `Config` = model + data + train, each a frozen dataclass.

Every field carries its help text, its choices or bound, and (for the options users type
most) a short flag, as field metadata; the run scripts' flags, the checks, the run name and
docs/cli.md are all made from these fields. A switch is therefore written once: its field
here, and its use site.

A configuration is resolved in three layers (`resolve`):

    the preset (gisnet_jax/configs/<name>.py)  ->  the model's architecture (MODELS)  ->  overrides

and any field can be overridden on the command line by its dotted name
(``--model.gcn_norm symmetric``, ``--train.lr 1e-3``, ``--data.neighbours split``).

config.json records `SCHEMA_VERSION`. A workdir of another version is refused with one line
(train again, or check out the commit that wrote it, which config.json records); there is no
code that upgrades old workdirs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import typing

from gisnet_jax.data.protocol import NEIGHBOURS, REACH_FT, ProtocolOptions
from gisnet_jax.errors import GisnetError

__all__ = ["SCHEMA_VERSION", "ModelConfig", "DataConfig", "TrainConfig", "Config", "ConfigError", "MODELS",
           "MODEL_NAMES", "resolve", "make_config", "model_config", "fields_of", "flag_of", "SECTIONS", "BUDGET_FIELDS"]

# Raise by one whenever a field is added, removed or renamed, or a default changes what a
# configuration computes: a workdir written under another version is then refused, not guessed at.
SCHEMA_VERSION = 2  # 2: no bias before batch norm, two sub-batches per batch


class ConfigError(GisnetError):
    """A configuration value out of its choices or bounds, or two that do not go together."""


# -- choices -------------------------------------------------------------------------------------

SOCIAL_KINDS = ("none", "conv", "fc", "attention")
OUTPUT_KINDS = ("displacement", "position", "cv_residual", "cv_acceleration")
ENC_INPUTS = ("position", "position_velocity", "position_relative_velocity", "position_target_velocity")
FUSE_NORMS = ("batch", "layer", "none")
HEADS = ("deterministic", "gaussian")
AUGMENTS = ("none", "mirror")
NBR_FUSE_INITS = ("lecun", "zero", "zero_info")
NBR_ENCODERS = ("shared", "separate")
GCN_TARGET_ENCODERS = ("target", "neighbour")
MANEUVER_BRANCHES = ("labelled", "labelled_and_likeliest", "labelled_and_likeliest_mean")
DECODERS = ("repeat", "autoregressive")
# the star graph's propagation: "symmetric" (the paper's D^-1/2 (A+I) D^-1/2) or "mean" (D^-1 (A+I))
GCN_NORMS = ("symmetric", "mean")
# "star": each target's node joined with each of its neighbours (the paper's); "full": every
# pair of a scene's vehicles; "self": no edges, x_info from the target's own encoding (a control)
GRAPHS = ("star", "full", "self")
# x_info, the star graph's output at the target: "node" (the paper's), "neighbours" (its own
# self loop left out of the last layer) or "node_with_neighbours" (zero without neighbours)
GCN_READOUTS = ("node", "neighbours", "node_with_neighbours")
# the social conv's windows: "sum" (CS-LSTM) or "occupancy" (averaged over the occupied cells)
SOCIAL_NORMS = ("sum", "occupancy")
SCHEDULES = ("constant", "cosine")
VAL_AVERAGES = ("geometric", "arithmetic")


def opt(default, help: str, *, choices=None, flag: str | None = None, check: tuple | None = None,
        metavar: str | None = None):
    """A config field: its default, its help text, and what is allowed (`choices`, or `check` =
    (predicate, what it must be)); `flag`: a short command-line name besides the dotted one."""
    return dataclasses.field(default=default, metadata=dict(help=help, choices=choices, flag=flag, check=check,
                                                            metavar=metavar))


_NON_NEGATIVE = (lambda v: v >= 0, "0 or more")
_POSITIVE = (lambda v: v > 0, "more than 0")
_RATE = (lambda v: 0.0 <= v < 1.0, "in [0, 1)")
_OPTIONAL_POSITIVE = (lambda v: v is None or v > 0, "more than 0")


# -- the three sections ----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Sizes and switches of a model (Fig. 2 of the paper; the project's default recipe)."""

    name: str = opt("gisnet", "model to train (README, Models)", choices=("cv", "v_lstm", "s_lstm", "cs_lstm",
                                                                          "nls_lstm", "gisnet", "mats", "mats-gan", "bc_gru",
                                                                          "gail_gru"),
                    flag="--model")
    use_traj: bool = opt(True, "x_traj: the target's own encoding", flag="--x-traj")
    social: str = opt("conv", "x_social: none, conv (CS-LSTM), fc (S-LSTM) or attention (NLS-LSTM)",
                      choices=SOCIAL_KINDS, flag="--x-social")
    use_info: bool = opt(True, "x_info: the GCN branch", flag="--x-info")
    gcn_layers: int = opt(2, "GCN layers (paper: 2)", check=_POSITIVE)
    gcn_width: int = opt(64, "width of the GCN layers (paper: 64)", check=_POSITIVE)
    graph: str = opt("star", "scene graph: star (paper), full (every pair of a scene's vehicles) or self (no "
                             "edges: a control)", choices=GRAPHS)
    gcn_cell_embed: bool = opt(False, "the GCN's nodes also carry a learned embedding of their grid cell (not in "
                                      "the paper)")
    gcn_norm: str = opt("mean", "the star graph's propagation: symmetric (the paper's D^-1/2 (A+I) D^-1/2) or "
                                "mean (D^-1 (A+I), so x_info does not grow with the number of neighbours; not in "
                                "the paper)", choices=GCN_NORMS)
    gcn_readout: str = opt("node", "x_info at the target: node (the paper's), neighbours (its self loop left out "
                                   "of the last layer) or node_with_neighbours (the paper's, zero without "
                                   "neighbours); the last two not in the paper", choices=GCN_READOUTS)
    decoder: str = opt("repeat", "decoder input: the fused encoding at every step (repeat) or also the previous "
                                 "output (autoregressive)", choices=DECODERS)
    emb_dim: int = opt(32, "width of the encoder's input embedding", check=_POSITIVE)
    enc_dim: int = opt(64, "width of the encoder LSTM", check=_POSITIVE)
    dyn_dim: int = opt(32, "width of x_traj", check=_POSITIVE)
    dec_dim: int = opt(128, "width of the decoder LSTM", check=_POSITIVE)
    fuse_dim: int = opt(128, "width of the Dense projection of [x_traj, x_social, x_info] before its "
                             "normalisation (0: none)", check=_NON_NEGATIVE)
    dropout: float = opt(0.1, "dropout rate on the fused encoding", check=_RATE)
    pos_scale_ft: tuple = opt((10.0, 100.0), "fixed rescaling (lateral, longitudinal; ft) of positions into and "
                                             "out of the network, so activations are of order one",
                              metavar="FT")
    output: str = opt("cv_residual", "decoder output: per-step displacements summed into positions "
                                     "(displacement, the paper's), positions, displacements that correct the "
                                     "constant-velocity extrapolation (cv_residual) or velocity changes that "
                                     "correct it (cv_acceleration)", choices=OUTPUT_KINDS)
    enc_input: str = opt("position_relative_velocity", "encoder input per history point: (x, y) (position, the "
                                                       "paper's), or also the velocity: of every vehicle, of "
                                                       "neighbours relative to their target's, or of the target "
                                                       "only", choices=ENC_INPUTS)
    fuse_norm: str = opt("batch", "normalisation of the fused encoding: batch (paper), layer or none",
                         choices=FUSE_NORMS)
    branch_norm: bool = opt(False, "layer-normalise x_traj, x_social and x_info before they are concatenated")
    nbr_fuse_init: str = opt("zero_info", "initial fuse-layer rows of the neighbour branches: zero_info (x_info's "
                                          "at zero, so gisnet starts as cs_lstm), zero (x_social's too) or lecun "
                                          "(drawn like every other weight, the paper's)", choices=NBR_FUSE_INITS)
    nbr_encoder: str = opt("separate", "the neighbours' LSTM: separate (one of their own; not in the paper) or "
                                       "shared with the target's (paper)", choices=NBR_ENCODERS)
    gcn_target_encoder: str = opt("target", "with the separate neighbour encoder, the LSTM of the target's own "
                                            "graph node: the target's, or the neighbours' (not in the paper)",
                                  choices=GCN_TARGET_ENCODERS)
    head: str = opt("deterministic", "output per step: deterministic (x, y), or a bivariate normal (mu_x, mu_y, "
                                     "sigma_x, sigma_y, rho) trained by NLL after --train.mse_steps",
                    choices=HEADS, flag="--head")
    maneuvers: bool = opt(False, "with --head gaussian: CS-LSTM(M)'s maneuver head (3 lateral, 2 longitudinal "
                                 "classes) and a decoder branch per maneuver")
    maneuver_branches: str = opt("labelled_and_likeliest", "with maneuvers: the decoder branches training feeds: "
                                                           "the labelled maneuver's (CS-LSTM(M)), or also the most "
                                                           "likely mode's (with _mean: its means only)",
                                 choices=MANEUVER_BRANCHES)
    nbr_dropout: float = opt(0.0, "in training, hide each neighbour from the social and graph branches with this "
                                  "probability", check=_RATE)
    augment: str = opt("none", "in training, mirror each scene across the target's lane with probability 1/2 "
                               "(not in the paper)", choices=AUGMENTS)
    hist_noise_ft: float = opt(0.0, "in training, Gaussian noise of this standard deviation (ft) on every history "
                                    "point (not in the paper)", check=_NON_NEGATIVE, metavar="FT")
    social_norm: str = opt("occupancy", "the social conv's windows: occupancy (averaged over the occupied cells; "
                                        "not in the paper) or sum (CS-LSTM)", choices=SOCIAL_NORMS)

    def __post_init__(self):
        _check_fields(self, "model")
        _check_rules(self, _MODEL_RULES)
        for field, value, moot in _MOOT:  # a switch that changes nothing here is recorded at one value
            if moot(self):
                object.__setattr__(self, field, value)

    @property
    def needs_neighbours(self) -> bool:
        return self.social != "none" or self.use_info

    @property
    def trainable(self) -> bool:
        return self.name != "cv"

    @property
    def joint(self) -> bool:
        """Whether the model predicts every vehicle of the scene, not only the target."""
        return self.name in ("mats", "mats-gan")

    @property
    def adversarial(self) -> bool:
        """Whether a discriminator trains beside the model (mats-gan)."""
        return self.name == "mats-gan"

    @property
    def policy(self) -> bool:
        """Whether the model is a driving policy rolled out in the replay simulator (bc_gru, gail_gru)."""
        return self.name in ("bc_gru", "gail_gru")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the samples come from and how the protocol cuts them (docs/protocol.md)."""

    data_dir: str | None = opt(None, "NGSIM file or folder (absent: synthetic US-101-like traffic, generated once)",
                               flag="--data-dir", metavar="DIR")
    synthetic_minutes: float = opt(5.0, "simulated minutes of the synthetic default", check=_POSITIVE,
                                   flag="--synthetic-minutes")
    synthetic_seed: int = opt(0, "seed of the synthetic default's traffic")
    neighbours: str = opt("leak_free", "which vehicles may be neighbours: leak_free (training samples see training "
                                       "vehicles only), split (the CS-LSTM reference: the sample's own split) or all",
                          choices=NEIGHBOURS, flag="--neighbours")
    merge_us101_lanes: bool = opt(True, "merge US-101 lanes >= 6 into lane 6, as the reference does")
    graph_ahead_ft: float = opt(200.0, "a model with x_info also gets the vehicles from 90 up to this many ft "
                                       "ahead in the three lanes, which its graph sees and the grid has no cell "
                                       "for (not in the paper); 0: the grid's vehicles only, as in the paper",
                                check=(lambda v: v == 0 or v > REACH_FT, f"0 or more than the grid's {REACH_FT:g} ft"),
                                flag="--graph-ahead", metavar="FT")

    def __post_init__(self):
        _check_fields(self, "data")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation, evaluation during training, and checkpoints."""

    batch_size: int = opt(128, "scenes per batch", check=_POSITIVE, flag="--batch-size")
    lr: float = opt(4e-3, "peak learning rate (the paper's Adam: a constant 1e-3)", check=_NON_NEGATIVE, flag="--lr")
    schedule: str = opt("cosine", "learning-rate schedule: constant, or cosine (linear warm-up, then cosine decay "
                                  "to lr * lr_end_frac at the last step)", choices=SCHEDULES)
    warmup_steps: int = opt(100, "linear warm-up steps of the cosine schedule", check=_NON_NEGATIVE)
    lr_end_frac: float = opt(0.01, "the cosine schedule's last rate, as a fraction of lr", check=_NON_NEGATIVE)
    weight_decay: float = opt(0.0, "AdamW's decoupled weight decay; 0 is plain Adam", check=_NON_NEGATIVE)
    ema: float = opt(0.995, "decay of the parameter average that is evaluated and saved (0: the raw parameters); "
                            "update t uses min(ema, (1 + t) / (10 + t))", check=_RATE)
    clip_norm: float = opt(10.0, "gradients are clipped to this global norm", check=_POSITIVE)
    seed: int = opt(0, "random seed of the parameters, the batches and dropout", flag="--seed")
    max_steps: int | None = opt(2500, "training steps (none: --epochs decides)", check=_OPTIONAL_POSITIVE,
                                flag="--max-steps")
    epochs: float | None = opt(None, "training epochs, used when --max-steps is none", check=_OPTIONAL_POSITIVE,
                               flag="--epochs")
    eval_every: int = opt(150, "steps between validation and checkpoints", check=_POSITIVE, flag="--eval-every")
    eval_batches: int = opt(20, "validation batches (of eval_batch_size) per evaluation", check=_POSITIVE,
                            flag="--eval-batches")
    eval_batch_size: int = opt(512, "scenes per evaluation batch", check=_POSITIVE)
    patience: int = opt(6, "early stop after this many evaluations without improvement", check=_POSITIVE)
    val_average: str = opt("arithmetic", "how the validation RMSE at 1-5 s is averaged to pick the best "
                                         "checkpoint: arithmetic (dominated by 5 s) or geometric (every horizon "
                                         "alike in relative terms)", choices=VAL_AVERAGES)
    bn_batches: int = opt(8, "training batches (of eval_batch_size) for the batch-norm statistics at each "
                             "evaluation", check=_NON_NEGATIVE)
    keep_checkpoints: int = opt(3, "latest checkpoints kept (the best is kept besides)", check=_POSITIVE)
    batch_shards: int = opt(2, "sub-batches per batch, each with its own neighbour budget; a run's numbers depend "
                               "on it, not on --devices", check=_POSITIVE, flag="--batch-shards")
    mse_steps: int | None = opt(None, "with --head gaussian: MSE steps before the NLL (none: half of training)",
                                check=(lambda v: v is None or v >= 0, "0 or more"))
    step_weight_power: float = opt(2.0, "weigh future step k's loss by (k + 1)^-P, scaled to mean 1 (not in the "
                                        "paper); 0 weighs every step alike, as the paper does", check=_NON_NEGATIVE)
    maneuver_weight: float = opt(1.0, "with maneuvers: weight of the maneuver classification loss",
                                 check=_NON_NEGATIVE)
    nll_beta: float = opt(0.0, "with --head gaussian: beta-NLL's power, each step's NLL weighed by its predicted "
                               "ellipse area to this power (0: the plain NLL, as CS-LSTM trains)", check=_NON_NEGATIVE)
    init_from: str | None = opt(None, "start from the parameters of this training run's best checkpoint "
                                      "(fine-tuning; not in the paper)", flag="--init-from", metavar="WORKDIR")

    def __post_init__(self):
        _check_fields(self, "train")


SECTIONS = {"model": ModelConfig, "data": DataConfig, "train": TrainConfig}
# the fields whose change only lengthens a run: a larger budget extends a finished workdir
BUDGET_FIELDS = ("train.max_steps", "train.epochs")


@dataclasses.dataclass(frozen=True)
class Config:
    """A run's whole configuration, as config.json records it (with `preset`, the preset it was
    resolved from, which is provenance only: two presets that resolve alike give one run)."""

    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    preset: str = "default"

    def __post_init__(self):
        if self.data.graph_ahead_ft and not (self.model.trainable and self.model.use_info):
            # only the graph branch sees the vehicles ahead of the grid: for a model without it
            # the reach changes nothing, and is recorded as the grid's (and so prepared)
            object.__setattr__(self, "data", dataclasses.replace(self.data, graph_ahead_ft=0.0))
        _check_rules(self, _RUN_RULES)

    # -- derived values ---------------------------------------------------------------------
    def graph_ahead(self) -> float | None:
        """How far ahead (ft) the run's graph reaches beyond the grid (None: the grid only)."""
        return float(self.data.graph_ahead_ft) if self.data.graph_ahead_ft else None

    def protocol(self) -> ProtocolOptions:
        return ProtocolOptions(neighbours=self.data.neighbours, merge_us101_lanes=self.data.merge_us101_lanes,
                               graph_ahead_ft=self.graph_ahead())

    def nll_from(self, total_steps: int) -> int | None:
        """The first step trained by NLL (None: a deterministic model, MSE throughout)."""
        if self.model.head != "gaussian":
            return None
        return self.train.mse_steps if self.train.mse_steps is not None else total_steps // 2

    # -- records ------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def flat(self) -> dict:
        """{"model.name": ..., "train.lr": ...}: every field by its dotted name."""
        return {f"{s}.{f.name}": getattr(getattr(self, s), f.name) for s, f in fields_of()}

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        """The Config of config.json's "config" (of this SCHEMA_VERSION; unknown fields are errors)."""
        parts = {}
        for section, kind in SECTIONS.items():
            given = dict(d.get(section, {}))
            names = {f.name for f in dataclasses.fields(kind)}
            unknown = sorted(set(given) - names)
            if unknown:
                raise ConfigError(f"unknown {section} field(s) {', '.join(unknown)}")
            for f in dataclasses.fields(kind):  # JSON has lists where the fields have tuples
                if f.name in given and isinstance(f.default, tuple):
                    given[f.name] = tuple(given[f.name])
            parts[section] = kind(**given)
        return cls(**parts, preset=d.get("preset", "default"))

    def replace(self, **fields) -> "Config":
        """This config with fields changed by dotted or flat name (``train.lr=...``, ``lr=...``),
        resolved again from its preset: what it changed there, then `fields`."""
        return resolve(self.preset, self.model.name, {**self.changes(), **_canonical_keys(fields)})

    def run_name(self) -> str:
        """<model>-<8 hex digits of the resolved config but its budget, and SCHEMA_VERSION>: the
        default workdir name, the same for the same run, so that running the same command again
        resumes or reuses it, and the same command with a larger budget extends it."""
        opts = {k: v for k, v in self.flat().items() if k not in BUDGET_FIELDS}
        blob = json.dumps({"version": SCHEMA_VERSION, **opts}, sort_keys=True, default=list)
        return f"{self.model.name}-{hashlib.sha1(blob.encode()).hexdigest()[:8]}"

    def changes(self) -> dict:
        """The dotted fields in which this config differs from its preset's plain resolution for
        its model: what a sweep's variant or a user's flags changed."""
        plain = resolve(self.preset, self.model.name).flat()
        return {k: v for k, v in self.flat().items() if plain[k] != v}


# -- checks and the fields that a configuration makes moot -----------------------------------------

def _check_fields(obj, section: str) -> None:
    for f in dataclasses.fields(obj):
        v, meta = getattr(obj, f.name), f.metadata
        if meta.get("choices") and v not in meta["choices"]:
            raise ConfigError(f"{flag_of(section, f)}: unknown value {v!r}; valid: {', '.join(meta['choices'])}")
        if meta.get("check") and not meta["check"][0](v):
            raise ConfigError(f"{flag_of(section, f)} must be {meta['check'][1]}, not {v!r}")


def _check_rules(obj, rules) -> None:
    for broken, message in rules:
        if broken(obj):
            raise ConfigError(message)


_MODEL_RULES = (
    (lambda m: m.maneuvers and m.head != "gaussian", "--model.maneuvers needs the Gaussian head (--head gaussian)"),
    (lambda m: m.policy and m.head != "deterministic",
     "bc_gru and gail_gru predict by rollouts of their policy: they take no --head"),
    (lambda m: not (m.use_traj or m.social != "none" or m.use_info),
     "at least one of x_traj, x_social and x_info must be on"),
    (lambda m: m.nbr_fuse_init in ("zero", "zero_info") and m.use_info and not m.fuse_dim,
     "a zero --model.nbr_fuse_init needs the fuse layer (--model.fuse_dim > 0)"),
)
_RUN_RULES = (
    (lambda c: c.train.nll_beta > 0 and c.model.head != "gaussian",
     "--train.nll_beta weighs the NLL, so it needs --head gaussian"),
    (lambda c: c.train.init_from is not None and not c.model.trainable,
     "--init-from: cv has no parameters to start from"),
    (lambda c: c.graph_ahead() is not None and c.model.gcn_cell_embed,
     "--graph-ahead: the vehicles ahead of the grid have no cell for --model.gcn_cell_embed; give --graph-ahead 0 "
     "with it"),
)

# (field, the value it is recorded at, when it changes nothing): so that two configurations
# that compute the same thing are one run
_MOOT = (
    ("nbr_fuse_init", "lecun", lambda m: m.nbr_fuse_init == "zero_info" and (not m.use_info or not m.trainable)),
    ("enc_input", "position_target_velocity",
     lambda m: m.enc_input == "position_relative_velocity" and not m.needs_neighbours),
    ("nbr_encoder", "shared", lambda m: not m.needs_neighbours or not m.trainable),
    ("gcn_target_encoder", "target", lambda m: m.nbr_encoder == "shared" or not m.use_info),
    ("social_norm", "sum", lambda m: m.social != "conv"),
    ("gcn_norm", "symmetric", lambda m: not m.use_info or m.graph != "star" or not m.trainable),
    ("gcn_readout", "node", lambda m: not m.use_info or m.graph != "star" or not m.trainable),
    ("maneuver_branches", "labelled", lambda m: not m.maneuvers),
)


# -- fields, flags and resolution --------------------------------------------------------------------

def fields_of():
    """(section, field) of every config field, in order."""
    return [(s, f) for s, kind in SECTIONS.items() for f in dataclasses.fields(kind)]


def flag_of(section: str, f) -> str:
    """The flag a user knows a field by: its short flag, else its dotted name."""
    return f.metadata.get("flag") or f"--{section}.{f.name}"


def field_type(section: str, f) -> type:
    """The value type of a field (bool, int, float, str or tuple), from its annotation."""
    hint = typing.get_type_hints(SECTIONS[section])[f.name]
    args = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
    return args[0]


# the architecture of each named model: how it differs from GISNet. cv has no parameters
_MATS = dict(use_info=False, nbr_encoder="shared", fuse_dim=0, fuse_norm="none", dropout=0.0, dec_dim=64)
_POLICY = dict(use_info=False, nbr_encoder="shared", fuse_dim=0, fuse_norm="none", dropout=0.0)
MODELS = {
    "cv": {},
    "v_lstm": dict(social="none", use_info=False),
    "s_lstm": dict(social="fc", use_info=False),
    "cs_lstm": dict(social="conv", use_info=False),
    "nls_lstm": dict(social="attention", use_info=False),
    "gisnet": {},
    # MATF (gisnet_jax/models/mats.py): one LSTM for every vehicle, no graph, no fuse layer; a
    # decoder of 64 (GISNet's 128 took 1.6x the step time here: it decodes every vehicle, about
    # six times as many rows as the targets)
    "mats": _MATS,
    "mats-gan": _MATS,
    # Kuefler et al.'s GRU driving policy (gisnet_jax/models/policy.py): none of the switches
    # above; it observes its neighbours through the replay's beams
    "bc_gru": _POLICY,
    "gail_gru": _POLICY,
}

MODEL_NAMES = tuple(MODELS)
assert MODEL_NAMES == dataclasses.fields(ModelConfig)[0].metadata["choices"]

_FLAT = {f.name: f"{s}.{f.name}" for s, f in fields_of()}
_FLAT["model"] = "model.name"
assert len(_FLAT) == len(fields_of()) + 1, "field names must be unique across sections"
_DOTTED = set(_FLAT.values())


def _canonical_keys(values: dict) -> dict:
    """{dotted name: value} of fields given by dotted or flat name ("model" for the model's name)."""
    out = {}
    for k, v in values.items():
        key = k if "." in k else _FLAT.get(k)
        if key not in _DOTTED:
            raise ConfigError(f"unknown config field {k!r}")
        out[key] = v
    return out


def _build(preset: str, values: dict) -> Config:
    """A Config made at once from dotted field values (the rest at their defaults): each section
    is constructed once, so that its moot rules see every value given."""
    parts = {section: kind(**{k.split(".", 1)[1]: v for k, v in values.items() if k.split(".", 1)[0] == section})
             for section, kind in SECTIONS.items()}
    return Config(**parts, preset=preset)


def resolve(preset: str = "default", model: str = "gisnet", overrides: dict | None = None) -> Config:
    """The configuration of `model` under `preset`, with `overrides` (dotted or flat field names)
    on top: preset -> the model's architecture (MODELS) -> overrides."""
    from gisnet_jax.configs import preset_overrides

    overrides = _canonical_keys(overrides or {})
    model = overrides.pop("model.name", model)
    if model not in MODELS:
        raise ConfigError(f"unknown model {model!r}; valid models: {', '.join(MODEL_NAMES)}")
    values = {**preset_overrides(preset), **{f"model.{k}": v for k, v in MODELS[model].items()},
              "model.name": model, **overrides}
    return _build(preset, values)


def make_config(preset: str = "default", model: str = "gisnet", **fields) -> Config:
    """`resolve` with the overrides as keywords, by flat or dotted name:
    ``make_config(model="cs_lstm", max_steps=500, **{"model.dropout": 0.2})``."""
    return resolve(preset, model, fields)


def model_config(name: str = "gisnet", **overrides) -> ModelConfig:
    """The default preset's ModelConfig of a named model, with model-field `overrides` (the
    model section alone: the run's checks across sections are Config's)."""
    from gisnet_jax.configs import preset_overrides

    if name not in MODELS:
        raise ConfigError(f"unknown model {name!r}; valid models: {', '.join(MODEL_NAMES)}")
    preset = {k.split(".", 1)[1]: v for k, v in preset_overrides("default").items() if k.startswith("model.")}
    return ModelConfig(**{**preset, **MODELS[name], "name": name, **overrides})

"""One factory for every named model: GISNet, the Table I baselines, and ablations of GISNet."""

from __future__ import annotations

import dataclasses

from gisnet_jax.models.cv import ConstantVelocityKF
from gisnet_jax.models.gisnet import ModelConfig, TrajectoryModel

__all__ = ["MODEL_NAMES", "model_config", "create_model", "is_trainable"]

# name -> how it differs from GISNet
_BASE = {
    "cv": None,
    "v_lstm": dict(social="none", use_info=False),
    "s_lstm": dict(social="fc", use_info=False),
    "cs_lstm": dict(social="conv", use_info=False),
    "nls_lstm": dict(social="attention", use_info=False),
    "gisnet": dict(),
}
MODEL_NAMES = tuple(_BASE)
ABLATION_FIELDS = ("use_traj", "social", "use_info", "gcn_layers", "gcn_width", "graph", "decoder", "dropout",
                   "fuse_norm", "branch_norm", "output", "enc_input", "head", "maneuvers", "nbr_dropout",
                   "gcn_cell_embed", "augment", "nbr_fuse_init", "maneuver_branches", "nbr_encoder", "hist_noise_ft",
                   "social_norm", "gcn_norm", "gcn_target_encoder", "gcn_readout")


def model_config(name: str, **overrides) -> ModelConfig:
    """The config of a named model; `overrides` (ablation switches) apply on top."""
    if name not in _BASE:
        raise ValueError(f"unknown model {name!r}; valid models: {', '.join(MODEL_NAMES)}")
    if name == "cv":
        return ModelConfig(name="cv", **overrides)
    fields = dict(_BASE[name])
    fields.update({k: v for k, v in overrides.items() if v is not None})
    return ModelConfig(name=name, **fields)


def is_trainable(config: ModelConfig) -> bool:
    return config.name != "cv"


def create_model(config: ModelConfig | str, axis_name: str | None = None):
    """A flax module for `config` (or a model name): `init(rngs, batch)`, `apply(vars, batch, train)`.

    `axis_name`: the mesh axis a sharded train step splits the batch over (see
    `gisnet_jax.training.step.make_sharded_train_step`)."""
    if isinstance(config, str):
        config = model_config(config)
    if config.name == "cv":
        return ConstantVelocityKF()
    if config.name not in _BASE:
        raise ValueError(f"unknown model {config.name!r}; valid models: {', '.join(MODEL_NAMES)}")
    return TrajectoryModel(config, axis_name)


# Fields added after the first workdirs were written, with the value that a run without
# them had; `batch_norm` (on/off) became `fuse_norm`.
LEGACY_MODEL_FIELDS = {"enc_input": "position", "branch_norm": False, "head": "deterministic", "maneuvers": False,
                       "nbr_dropout": 0.0, "gcn_cell_embed": False, "augment": "none",
                       "nbr_fuse_init": "lecun", "maneuver_branches": "labelled", "nbr_encoder": "shared",
                       "hist_noise_ft": 0.0, "social_norm": "sum", "gcn_norm": "symmetric",
                       "gcn_target_encoder": "target", "gcn_readout": "node"}


def legacy_fuse_norm(batch_norm):
    return None if batch_norm is None else ("batch" if batch_norm else "none")


def config_from_dict(d: dict) -> ModelConfig:
    """The ModelConfig of a saved dict (config.json's model_config), old workdirs included."""
    d = {**LEGACY_MODEL_FIELDS, **d}
    if "fuse_norm" not in d:
        d["fuse_norm"] = legacy_fuse_norm(d.get("batch_norm", True))
    names = {f.name for f in dataclasses.fields(ModelConfig)}
    return ModelConfig(**{k: v for k, v in d.items() if k in names})

"""Model blocks (one file per box of the paper's Fig. 2) and the assembled models."""

from gisnet_jax.models.cv import ConstantVelocityKF
from gisnet_jax.models.decoder import Decoder
from gisnet_jax.models.encoder import LSTM, TrajectoryEncoder
from gisnet_jax.models.factory import MODEL_NAMES, create_model, is_trainable, model_config
from gisnet_jax.config import ModelConfig
from gisnet_jax.models.gisnet import TrajectoryModel
from gisnet_jax.models.graph import GCN, fully_connected_propagate, gcn_propagate, star_graph
from gisnet_jax.models.social import ConvSocial, FCSocial, NonLocalAttention, social_grid

__all__ = [
    "ConstantVelocityKF", "Decoder", "LSTM", "TrajectoryEncoder", "MODEL_NAMES", "create_model", "is_trainable",
    "model_config", "ModelConfig", "TrajectoryModel", "GCN", "fully_connected_propagate", "gcn_propagate",
    "star_graph", "ConvSocial", "FCSocial", "NonLocalAttention", "social_grid",
]

"""NGSIM reading, the CS-LSTM protocol, the prepared-data cache, batching and synthetic traffic."""

from gisnet_jax.data.batching import Batch, BatchSpec, iterate_batches, make_batch, nbr_budget, plan_batches
from gisnet_jax.data.cache import load_prepared, prepare
from gisnet_jax.data.errors import DataAnomalyError, GisnetError, NGSIMFormatError
from gisnet_jax.data.protocol import Prepared, ProtocolOptions, build_samples
from gisnet_jax.data.reader import RawDataset, read_ngsim
from gisnet_jax.data.synthetic import SimConfig, make_synthetic, simulate

__all__ = [
    "Batch", "BatchSpec", "iterate_batches", "make_batch", "nbr_budget", "plan_batches",
    "load_prepared", "prepare", "DataAnomalyError", "GisnetError", "NGSIMFormatError",
    "Prepared", "ProtocolOptions", "build_samples", "RawDataset", "read_ngsim",
    "SimConfig", "make_synthetic", "simulate",
]

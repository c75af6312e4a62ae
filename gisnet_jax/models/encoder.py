"""Trajectory encoder: an LSTM over each vehicle's history (Fig. 2, left).

The LSTM (`gisnet_jax.models.lstm.lstm_final`) runs over a flat set of vehicles (the paper's
shared encoder: targets and the neighbour budget of a batch together; by default the
neighbours have an encoder of their own, a second instance), so the work is proportional to
the real neighbour count, not to 39 cells per scene. `encode_together` runs several encoders
in one recurrence (`lstm_final_groups`): the targets' and the neighbours' encoders step
together instead of in two loops.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from gisnet_jax.models.lstm import leaky_relu, lstm_final, lstm_final_groups

Array = jax.Array

__all__ = ["LSTM", "DenseParams", "TrajectoryEncoder", "encode_together", "leaky_relu"]


class LSTM(nn.Module):
    """A single-layer LSTM over time. Gates i, f, g, o; one bias per gate."""

    hidden: int

    def __call__(self, xs: Array) -> Array:
        """xs: time-major inputs [T, V, F] -> final hidden state [V, H]."""
        return lstm_final(xs, *self.weights(xs.shape[-1], xs.dtype))

    @nn.compact
    def weights(self, in_features: int, dtype) -> tuple[Array, Array, Array]:
        """(input kernel [F, 4H], recurrent kernel [H, 4H], bias [4H])."""
        h4 = 4 * self.hidden
        wx, b = DenseParams(h4, name="input")(in_features, dtype)
        return wx, self.param("recurrent", nn.initializers.orthogonal(), (self.hidden, h4), dtype), b


class DenseParams(nn.Module):
    """The kernel and bias of an `nn.Dense` (same names, initialisers and random streams),
    for code that applies them itself."""

    features: int

    @nn.compact
    def __call__(self, in_features: int, dtype) -> tuple[Array, Array]:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (in_features, self.features), dtype)
        return kernel, self.param("bias", nn.initializers.zeros, (self.features,), dtype)


class TrajectoryEncoder(nn.Module):
    """Embeds (x, y) per step (Dense + LeakyReLU), then encodes with the LSTM; the embedding
    is formed step by step inside the recurrence (`lstm_final_groups`), its parameters those
    of an `nn.Dense` named "embed".

    Input: histories [V, 16, 2] in feet relative to the target's position at t.
    Output: encodings [V, enc_dim].
    """

    emb_dim: int = 32
    enc_dim: int = 64

    def __call__(self, hist: Array) -> Array:
        return encode_together((self, hist))[0]

    @nn.compact
    def lstm_inputs(self, hist: Array) -> tuple:
        """The recurrence's group (`lstm_final_groups`): the time-major raw points, the
        embedding's kernel and bias, the LSTM's kernels and bias."""
        xs = jnp.swapaxes(hist, 0, 1)
        embed = DenseParams(self.emb_dim, name="embed")(xs.shape[-1], xs.dtype)
        return (xs, embed) + LSTM(self.enc_dim, name="lstm").weights(self.emb_dim, xs.dtype)


def encode_together(*pairs: tuple[TrajectoryEncoder, Array]) -> tuple[Array, ...]:
    """(encoder, histories) pairs -> each encoder's encodings, the same as `encoder(hist)`
    one by one, from one recurrence over them all."""
    return lstm_final_groups(tuple(encoder.lstm_inputs(hist) for encoder, hist in pairs))

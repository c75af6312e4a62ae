"""Trajectory encoder: one LSTM with shared weights over every vehicle's history (Fig. 2, left).

The LSTM is a `lax.scan` with the input projection hoisted out of the loop. It runs over
the flat set of all vehicles of a batch (targets and the neighbour budget together), so
the work is proportional to the real neighbour count, not to 39 cells per scene.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import flax.linen as nn

Array = jax.Array

__all__ = ["LSTM", "TrajectoryEncoder", "leaky_relu"]


def leaky_relu(x: Array) -> Array:
    return nn.leaky_relu(x, 0.1)


class LSTM(nn.Module):
    """A single-layer LSTM over time. Gates i, f, g, o; one bias per gate."""

    hidden: int

    @nn.compact
    def __call__(self, xs: Array) -> tuple[Array, Array]:
        """xs: [V, T, F] -> (hidden states [V, T, H], final hidden [V, H])."""
        gx = nn.Dense(4 * self.hidden, name="input")(jnp.swapaxes(xs, 0, 1))  # hoisted: one matmul for all steps
        wh = self.param("recurrent", nn.initializers.orthogonal(), (self.hidden, 4 * self.hidden), xs.dtype)
        hs = lstm_time_major(gx, wh, jnp.zeros((xs.shape[0], self.hidden), xs.dtype))
        return jnp.swapaxes(hs, 0, 1), hs[-1]


def _unroll_setting():
    """Scan unrolling: "full" (default) runs fastest on XLA:CPU for these short, fixed
    sequences; a small integer (GISNET_LSTM_UNROLL=1) compiles about 2-3x faster."""
    v = os.environ.get("GISNET_LSTM_UNROLL", "full")
    return True if v == "full" else int(v)


UNROLL = _unroll_setting()
BWD_UNROLL = int(os.environ.get("GISNET_LSTM_BWD_UNROLL", "1"))


def _cell(z, c):
    i, f, g, o = jnp.split(z, 4, axis=-1)
    i, f, g, o = jax.nn.sigmoid(i), jax.nn.sigmoid(f), jnp.tanh(g), jax.nn.sigmoid(o)
    c_new = f * c + i * g
    return (i, f, g, o), c_new, o * jnp.tanh(c_new)


def lstm_step(carry, gx_t, wh):
    """One step: carry (h, c), input gates gx_t [V, 4H] -> ((h, c), h)."""
    h, c = carry
    _, c, h = _cell(gx_t + h @ wh, c)
    return (h, c), h


@jax.custom_vjp
def lstm_time_major(gx: Array, wh: Array, h0: Array) -> Array:
    """The recurrence over precomputed input gates gx [T, V, 4H]; returns hs [T, V, H]."""
    return _forward(gx, wh, h0)[0]


def _forward(gx, wh, h0):
    def step(carry, g):
        (h, c), h = lstm_step(carry, g, wh)
        return (h, c), (h, c)

    _, (hs, cs) = jax.lax.scan(step, (h0, jnp.zeros_like(h0)), gx, unroll=UNROLL)
    return hs, cs


def _lstm_fwd(gx, wh, h0):
    hs, cs = _forward(gx, wh, h0)
    return hs, (gx, wh, h0, hs, cs)


def _lstm_bwd(saved, dhs):
    """Reverse pass. Gate activations are recomputed from (gx, h_prev) instead of stored, and
    the recurrent weight gradient is one matmul over all steps and vehicles afterwards
    (autodiff of a scan would accumulate it step by step); only dz @ W_h^T stays in the loop."""
    gx, wh, h0, hs, cs = saved
    h_prev = jnp.concatenate([h0[None], hs[:-1]])
    c_prev = jnp.concatenate([jnp.zeros_like(h0)[None], cs[:-1]])

    def step(carry, xs):
        dh, dc = carry
        dh_t, g_t, hp, cp = xs
        (i, f, g, o), c, _ = _cell(g_t + hp @ wh, cp)
        dh = dh + dh_t
        tc = jnp.tanh(c)
        dc = dc + dh * o * (1.0 - tc * tc)
        dz = jnp.concatenate([dc * g * i * (1.0 - i), dc * cp * f * (1.0 - f), dc * i * (1.0 - g * g),
                              dh * tc * o * (1.0 - o)], -1)
        return (dz @ wh.T, dc * f), dz

    zero = jnp.zeros_like(h0)
    (dh0, _), dz = jax.lax.scan(step, (zero, zero), (dhs, gx, h_prev, c_prev), reverse=True, unroll=BWD_UNROLL)
    dwh = jnp.einsum("tvh,tvk->hk", h_prev, dz)
    return dz, dwh, dh0


lstm_time_major.defvjp(_lstm_fwd, _lstm_bwd)


class TrajectoryEncoder(nn.Module):
    """Embeds (x, y) per step (Dense + LeakyReLU), then encodes with the shared LSTM.

    Input: histories [V, 16, 2] in feet relative to the target's position at t.
    Output: encodings [V, enc_dim].
    """

    emb_dim: int = 32
    enc_dim: int = 64

    @nn.compact
    def __call__(self, hist: Array) -> Array:
        e = leaky_relu(nn.Dense(self.emb_dim, name="embed")(hist))
        _, h = LSTM(self.enc_dim, name="lstm")(e)
        return h

"""Trajectory generation (Fig. 2, right): an LSTM decoder that emits 25 (x, y) points.

"repeat" feeds the fused encoding at every step (CS-LSTM); "autoregressive" also feeds
the previous predicted point (the mean, with a Gaussian head). Output: [B, 25, out_dim] per
step, 5 Hz.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from gisnet_jax.models.lstm import UNROLL, lstm_repeat, lstm_step

Array = jax.Array

__all__ = ["Decoder"]


class Decoder(nn.Module):
    hidden: int = 128
    steps: int = 25
    mode: str = "repeat"
    out_dim: int = 2  # per step: (x, y), or the 5 parameters of a bivariate normal

    @nn.compact
    def __call__(self, enc: Array, cond: Array | None = None) -> Array:
        """enc [B, F]; cond [B, C]: conditioning codes (the maneuver's one-hots) added to the
        input, or None."""
        b = enc.shape[0]
        if self.mode not in ("repeat", "autoregressive"):
            raise ValueError(f"unknown decoder mode {self.mode!r}; valid: 'repeat', 'autoregressive'")
        # The input is the same at every step: its gate projection is computed once.
        ge = nn.Dense(4 * self.hidden, name="input")(enc)
        if cond is not None:
            ge = ge + nn.Dense(4 * self.hidden, use_bias=False, name="condition")(cond)
        wh = self.param("recurrent", nn.initializers.orthogonal(), (self.hidden, 4 * self.hidden), enc.dtype)
        if self.mode == "repeat":
            hs = lstm_repeat(ge, wh, self.steps)  # [T, B, H]
            return jnp.swapaxes(nn.Dense(self.out_dim, name="out")(hs), 0, 1)
        wp = self.param("prev_point", nn.initializers.lecun_normal(), (2, 4 * self.hidden), enc.dtype)
        kernel = self.param("out_kernel", nn.initializers.lecun_normal(), (self.hidden, self.out_dim), enc.dtype)
        bias = self.param("out_bias", nn.initializers.zeros, (self.out_dim,), enc.dtype)

        def step(carry, _):
            h, c, prev = carry
            (h, c), _ = lstm_step((h, c), ge + prev @ wp, wh)
            p = h @ kernel + bias
            return (h, c, p[:, :2]), p

        z = jnp.zeros((b, self.hidden), enc.dtype)
        _, ps = jax.lax.scan(step, (z, z, jnp.zeros((b, 2), enc.dtype)), None, length=self.steps,
                             unroll=UNROLL)
        return jnp.swapaxes(ps, 0, 1)

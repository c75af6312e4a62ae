"""Batch norm and dropout that give the same numbers whether a batch runs on one device or is
split across several (`axis_name` set, under `shard_map`).

* `MaskedBatchNorm`: statistics over the real samples of the whole (global) batch: the
  masked sums and counts are summed across devices before dividing. Variables and defaults
  are those of `flax.linen.BatchNorm` (batch_stats mean/var, params scale/bias), so
  checkpoints are interchangeable with it.
* `SlotDropout`: the mask is drawn for the global batch and each device takes its own rows,
  so a scene slot gets the same mask on any number of devices.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

Array = jax.Array

__all__ = ["MaskedBatchNorm", "SlotDropout", "psum_as_one"]


def psum_as_one(tree, axis_name: str | None):
    """`tree` summed across `axis_name` (unchanged for None) as one flat buffer.

    On CPU devices each leaf of an all-reduce is a rendezvous of its own (about 40 us apiece
    on a 2-core host), and XLA's combiner only gathers the psums of a step into one
    all-reduce of many leaves: gisnet's gradients and loss sums, 27 leaves, took 1.2 ms a
    step that way (of 29). Concatenated they take one rendezvous. The sums are the same
    element by element, so the step is bit for bit what it was. The buffer has the leaves'
    promoted dtype (float32 for float32 and int32 leaves: integers are exact below 2**24),
    and each leaf is cast back to its own."""
    if axis_name is None:
        return tree
    leaves, treedef = jax.tree.flatten(tree)
    flat = jax.lax.psum(jnp.concatenate([jnp.ravel(x) for x in leaves]), axis_name)
    out, start = [], 0
    for x in leaves:
        out.append(flat[start:start + x.size].reshape(x.shape).astype(x.dtype))
        start += x.size
    return jax.tree.unflatten(treedef, out)


class MaskedBatchNorm(nn.Module):
    """Batch norm over axis 0 of x [B, F], counting only rows where mask [B] (or [B, 1]) is True."""

    use_running_average: bool
    momentum: float = 0.9
    epsilon: float = 1e-3
    axis_name: str | None = None

    @nn.compact
    def __call__(self, x: Array, mask: Array) -> Array:
        f = x.shape[-1]
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros(f, jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones(f, jnp.float32))
        scale = self.param("scale", nn.initializers.ones, (f,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (f,), jnp.float32)
        if self.use_running_average:
            mean, var = ra_mean.value, ra_var.value
        else:
            m = jnp.broadcast_to(mask.reshape(-1, 1), x.shape[:1] + (1,)).astype(x.dtype)
            # the sums as products and one reciprocal: a reduction's order, and whether XLA
            # rewrites a division as a product, depend on how it fuses them, which differs
            # between a batch on one device and its parts on several; in these forms a batch's
            # statistics came out bit-identical with its parts vmapped on one device or sharded
            # on two
            n, s1, s2 = psum_as_one((jnp.sum(m), jnp.einsum("bo,bf->f", m, x), jnp.einsum("bo,bf->f", m, x * x)),
                                    self.axis_name)
            inv_n = 1.0 / jnp.maximum(n, 1.0)
            mean, mean2 = s1 * inv_n, s2 * inv_n
            var = jnp.maximum(0.0, mean2 - mean * mean)
            if not self.is_initializing():
                ra_mean.value = self.momentum * ra_mean.value + (1.0 - self.momentum) * mean
                ra_var.value = self.momentum * ra_var.value + (1.0 - self.momentum) * var
        return (x - mean) * (jax.lax.rsqrt(var + self.epsilon) * scale) + bias


class SlotDropout(nn.Module):
    """Inverted dropout of x [B, F]; the same random stream as `flax.linen.Dropout` on one device."""

    rate: float
    deterministic: bool
    axis_name: str | None = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        if self.deterministic or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        rng = self.make_rng("dropout")
        if self.axis_name is None:
            mask = jax.random.bernoulli(rng, keep, x.shape)
        else:
            n, i = jax.lax.axis_size(self.axis_name), jax.lax.axis_index(self.axis_name)
            full = jax.random.bernoulli(rng, keep, (n * x.shape[0],) + x.shape[1:])
            mask = jax.lax.dynamic_slice_in_dim(full, i * x.shape[0], x.shape[0], 0)
        return jnp.where(mask, x / keep, jnp.zeros_like(x))

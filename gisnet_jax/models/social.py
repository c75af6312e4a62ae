"""Social pooling over the 13 x 3 grid (Fig. 2, middle) and the baselines' variants.

Neighbour encodings are scattered into their cells, zeros where no vehicle is; the
convolutional social net (CS-LSTM's sizes: 3x3 conv with 64 channels, 3x1 conv with 16,
(2, 1) max-pool) turns the grid into x_social. `FCSocial` (S-LSTM) flattens the same grid
into a fully connected layer; `NonLocalAttention` (NLS-LSTM) attends from the target over
the neighbours with segment sums.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from gisnet_jax.config import SOCIAL_NORMS
from gisnet_jax.models.encoder import leaky_relu

Array = jax.Array

__all__ = ["social_grid", "valid_conv", "partial_conv", "ConvSocial", "GridConv", "PartialConv", "FCSocial", "NonLocalAttention"]

GRID_ROWS, GRID_COLS = 13, 3


def social_grid(nbr_enc: Array, nbr_cell: Array, nbr_scene: Array, nbr_mask: Array, n_scenes: int) -> Array:
    """Scatters neighbour encodings [N, C] into grids [n_scenes, 13 rows, 3 columns, C].

    Cell c = 13 * column + row. Padding neighbours (scene == n_scenes, mask False) land in a
    dummy scene that is dropped.
    """
    c = nbr_enc.shape[-1]
    vals = jnp.where(nbr_mask[:, None], nbr_enc, 0.0)
    grid = jnp.zeros((n_scenes + 1, GRID_COLS * GRID_ROWS, c), nbr_enc.dtype)
    grid = grid.at[nbr_scene, nbr_cell].add(vals)  # cells hold at most one vehicle
    grid = grid[:n_scenes].reshape(n_scenes, GRID_COLS, GRID_ROWS, c)
    return jnp.transpose(grid, (0, 2, 1, 3))  # NHWC: rows as height, columns as width


def valid_conv(x: Array, kernel: Array) -> Array:
    """A VALID convolution of stride 1, x [B, H, W, C] (NHWC) by kernel [kh, kw, C, O] (HWIO),
    as one matmul: every output position's window, its rows, columns and channels stacked in
    the kernel's order, times the kernel as a [kh * kw * C, O] matrix. On the 13 x 3 grid
    XLA:CPU's own convolution took about 3 times as long, forward and backward; the train step
    and batch inference ran 9-17% faster so (2026-12-24, docs/history.md)."""
    kh, kw, c, o = kernel.shape
    oh, ow = x.shape[1] - kh + 1, x.shape[2] - kw + 1
    windows = jnp.concatenate([x[:, i:i + oh, j:j + ow] for i in range(kh) for j in range(kw)], -1)
    return windows @ kernel.reshape(kh * kw * c, o).astype(x.dtype)


def partial_conv(x: Array, valid: Array, kernel: Array, bias: Array) -> tuple[Array, Array]:
    """`PartialConv` on its parameters: (`valid_conv` of x over the number of valid inputs of
    each window, plus the bias; 1 where a window has a valid input)."""
    count = valid_conv(valid, jnp.ones(kernel.shape[:2] + (1, 1), valid.dtype))
    return valid_conv(x, kernel) / jnp.maximum(count, 1.0) + bias, (count > 0).astype(x.dtype)


def _kernel_and_bias(module: nn.Module, window: tuple, in_features: int, features: int) -> tuple[Array, Array]:
    """An `nn.Conv`'s parameters: the same names, initialisers, order and so the same draws."""
    kernel = module.param("kernel", nn.initializers.lecun_normal(), window + (in_features, features))
    return kernel, module.param("bias", nn.initializers.zeros_init(), (features,))


class ConvSocial(nn.Module):
    """Conv social pooling: [B, 13, 3, C] -> x_social [B, 5 * conv2] (80 by default).

    `norm`: "sum" (CS-LSTM): each convolution sums over the cells of its window, so its
    output grows with the number of vehicles there. "occupancy" (not in CS-LSTM): a partial
    convolution; each window's weighted sum is divided by the number of occupied cells in it
    (of valid positions, for the second convolution), the bias added after, and a window with
    nothing in it gives zeros. In the first convolution a window with one vehicle computes what
    "sum" computes and a denser one averages its vehicles' terms, so the features stay in the
    range that sparse training scenes set. Needs `occupied` [B, 13, 3, 1] (1 where a cell holds
    a vehicle)."""

    conv1: int = 64
    conv2: int = 16
    norm: str = "sum"

    @nn.compact
    def __call__(self, grid: Array, occupied: Array | None = None) -> Array:
        if self.norm == "sum":
            x = leaky_relu(GridConv(self.conv1, (3, 3), name="conv3x3")(grid))  # 11 x 1
            x = leaky_relu(GridConv(self.conv2, (3, 1), name="conv3x1")(x))  # 9 x 1
        else:
            x, valid = PartialConv(self.conv1, (3, 3), name="conv3x3")(grid, occupied)
            x, valid = PartialConv(self.conv2, (3, 1), name="conv3x1")(leaky_relu(x) * valid, valid)
            x = leaky_relu(x) * valid
        x = nn.max_pool(x, (2, 1), strides=(2, 1), padding=((1, 1), (0, 0)))  # 5 x 1
        return x.reshape(x.shape[0], -1)


class GridConv(nn.Module):
    """`nn.Conv(features, window, padding="VALID")`, its parameters and their draws the same,
    computed by `valid_conv`."""

    features: int
    window: tuple

    @nn.compact
    def __call__(self, x: Array) -> Array:
        kernel, bias = _kernel_and_bias(self, self.window, x.shape[-1], self.features)
        return valid_conv(x, kernel) + bias


class PartialConv(nn.Module):
    """A VALID convolution normalised by the valid inputs of its window: (x, valid [.., 1]) ->
    (out, out's validity). The bias is added after the division; a window without a valid
    input gives validity 0 (the caller zeroes it)."""

    features: int
    window: tuple

    @nn.compact
    def __call__(self, x: Array, valid: Array) -> tuple[Array, Array]:
        return partial_conv(x, valid, *_kernel_and_bias(self, self.window, x.shape[-1], self.features))


class FCSocial(nn.Module):
    """S-LSTM-style pooling: the flattened grid through one fully connected layer."""

    out_dim: int = 80

    @nn.compact
    def __call__(self, grid: Array) -> Array:
        return leaky_relu(nn.Dense(self.out_dim, name="pool")(grid.reshape(grid.shape[0], -1)))


class NonLocalAttention(nn.Module):
    """Multi-head attention of each target over its neighbours (NLS-LSTM).

    Keys and values see the neighbour's encoding plus an embedding of its grid cell.
    Softmax over a scene's neighbours uses segment max / sum; a scene without neighbours
    gets zeros.
    """

    heads: int = 4
    head_dim: int = 16
    out_dim: int = 80

    @nn.compact
    def __call__(self, target_enc: Array, nbr_enc: Array, nbr_cell: Array, nbr_scene: Array, nbr_mask: Array) -> Array:
        b = target_enc.shape[0]
        h, d = self.heads, self.head_dim
        pos = nn.Embed(GRID_ROWS * GRID_COLS, nbr_enc.shape[-1], name="cell_embed")(nbr_cell)
        kv_in = nbr_enc + pos
        q = nn.Dense(h * d, name="query")(target_enc).reshape(b, h, d)
        k = nn.Dense(h * d, name="key")(kv_in).reshape(-1, h, d)
        v = nn.Dense(h * d, name="value")(kv_in).reshape(-1, h, d)
        q_pad = jnp.concatenate([q, jnp.zeros((1, h, d), q.dtype)])
        scores = jnp.sum(q_pad[nbr_scene] * k, -1) / jnp.sqrt(d)  # [N, h]
        scores = jnp.where(nbr_mask[:, None], scores, -1e30)
        smax = jax.ops.segment_max(scores, nbr_scene, num_segments=b + 1)
        w = jnp.where(nbr_mask[:, None], jnp.exp(scores - smax[nbr_scene]), 0.0)
        z = jax.ops.segment_sum(w, nbr_scene, num_segments=b + 1)
        w = w / jnp.maximum(z[nbr_scene], 1e-30)
        out = jax.ops.segment_sum(w[..., None] * v, nbr_scene, num_segments=b + 1)[:b]
        return leaky_relu(nn.Dense(self.out_dim, name="out")(out.reshape(b, h * d)))

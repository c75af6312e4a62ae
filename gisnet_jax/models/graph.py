"""Graph information sharing (Fig. 2, top): a two-layer GCN over each scene's graph.

Batched graphs use jraph's `GraphsTuple` form, padded to static sizes: the nodes of a
batch are its B targets, its N neighbour slots and one padding node; senders/receivers
index across the whole batch, which is the paper's block-diagonal "fusion graph".
Aggregation is a segment sum, so each layer is

    H' = D^-1/2 (A + I) D^-1/2 H W            (the paper's eq. 6, one layer)

with D the degree of A + I. Padding edges carry weight 0, so padding changes no real
output. `norm="mean"` (not in the paper) uses D^-1 (A + I) instead: each node averages itself
and its neighbours, so a target's output stays in one range however many vehicles surround it
(with the symmetric form the neighbours' share grows as sqrt(n) with n neighbours).
`star_graph` builds the paper's target-neighbour star; `fully_connected_propagate` gives the
ablation with every vehicle of a scene joined to every other, in closed form (A + I is all
ones, so the layer is a per-scene mean of HW); `graph="self"` drops every edge (a control).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import flax.linen as nn
import jraph

from gisnet_jax.config import GCN_NORMS, GCN_READOUTS, GRAPHS
from gisnet_jax.models.social import GRID_COLS, GRID_ROWS

Array = jax.Array
N_CELLS = GRID_ROWS * GRID_COLS

__all__ = ["StarGraph", "star_graph", "gcn_propagate",
           "fully_connected_propagate", "GCN"]


class StarGraph(NamedTuple):
    """A padded batch of star graphs with self loops, plus the edge weights (1 real, 0 padding)."""

    graph: jraph.GraphsTuple
    edge_weight: Array  # [E]


def star_graph(sample_mask: Array, nbr_scene: Array, nbr_mask: Array) -> StarGraph:
    """Star graphs of a batch: node b is target b, node B + i is neighbour slot i, and node
    B + N absorbs padding. Edges: neighbour <-> its target, and a self loop on every node."""
    b, n = sample_mask.shape[0], nbr_scene.shape[0]
    pad = b + n
    nbr_nodes = b + jnp.arange(n)
    tgt = jnp.where(nbr_mask, nbr_scene, pad)
    nbr = jnp.where(nbr_mask, nbr_nodes, pad)
    self_nodes = jnp.arange(b + n)
    self_ok = jnp.concatenate([sample_mask, nbr_mask])
    senders = jnp.concatenate([nbr, tgt, jnp.where(self_ok, self_nodes, pad)])
    receivers = jnp.concatenate([tgt, nbr, jnp.where(self_ok, self_nodes, pad)])
    weight = jnp.concatenate([nbr_mask, nbr_mask, self_ok]).astype(jnp.float32)
    graph_of_node = jnp.concatenate([jnp.arange(b), jnp.where(nbr_mask, nbr_scene, b), jnp.array([b])])
    n_node = jax.ops.segment_sum(jnp.ones(b + n + 1, jnp.int32), graph_of_node, num_segments=b + 1)
    n_edge = jax.ops.segment_sum(weight.astype(jnp.int32), graph_of_node[receivers], num_segments=b + 1)
    g = jraph.GraphsTuple(nodes=None, edges=None, senders=senders, receivers=receivers, globals=None,
                          n_node=n_node, n_edge=n_edge)
    return StarGraph(g, weight)


def gcn_propagate(g: StarGraph, hw: Array, norm: str = "symmetric", drop_target_self: bool = False) -> Array:
    """D^-1/2 (A+I) D^-1/2 ("symmetric", the paper's) or D^-1 (A+I) ("mean") applied to node
    features hw [V, F] by segment sums over edges. `drop_target_self`: the targets' self loops
    carry no message (the degrees still count them)."""
    s, r, w = g.graph.senders, g.graph.receivers, g.edge_weight
    v = hw.shape[0]
    deg = jax.ops.segment_sum(w, r, num_segments=v)
    if norm == "symmetric":
        inv = jnp.where(deg > 0, jax.lax.rsqrt(jnp.maximum(deg, 1e-12)), 0.0)
        coef = w * inv[s] * inv[r]
    elif norm == "mean":
        coef = w * jnp.where(deg > 0, 1.0 / jnp.maximum(deg, 1e-12), 0.0)[r]
    else:
        raise ValueError(f"unknown GCN normalisation {norm!r}; valid: {', '.join(GCN_NORMS)}")
    if drop_target_self:  # nodes 0 .. B-1 are the targets (B: the graphs, padding's one aside)
        coef = jnp.where((s == r) & (r < g.graph.n_node.shape[0] - 1), 0.0, coef)
    return jax.ops.segment_sum(hw[s] * coef[:, None], r, num_segments=v)


def fully_connected_propagate(hw: Array, node_scene: Array, node_mask: Array, n_scenes: int) -> Array:
    """The same operator for fully connected scene graphs with self loops: a per-scene mean."""
    m = node_mask.astype(hw.dtype)
    tot = jax.ops.segment_sum(hw * m[:, None], node_scene, num_segments=n_scenes + 1)
    cnt = jax.ops.segment_sum(m, node_scene, num_segments=n_scenes + 1)
    mean = tot / jnp.maximum(cnt, 1.0)[:, None]
    return jnp.where(node_mask[:, None], mean[node_scene], 0.0)


class GCN(nn.Module):
    """`layers` graph convolutions of `width`, ReLU between them (none after the last).

    Nodes: targets [B, F] then neighbours [N, F]. Returns the target nodes' outputs, x_info.
    graph: "star" (the paper's), "full" (fully connected scene graph) or "self" (no edges; see GRAPHS).
    norm: the star graph's propagation, "symmetric" (the paper's) or "mean" (see the module
    docstring); the fully connected graph's is a mean either way.
    readout: the star graph's output at the targets, "node" (the paper's), "neighbours" or
    "node_with_neighbours" (see GCN_READOUTS).
    """

    layers: int = 2
    width: int = 64
    graph: str = "star"
    # add a learned embedding of each node's grid cell (the target: one of its own) to its
    # features, so that the propagation can tell the leader from a follower (not in the paper)
    cell_embed: bool = False
    norm: str = "symmetric"
    readout: str = "node"

    @nn.compact
    def __call__(self, target_enc: Array, nbr_enc: Array, sample_mask: Array, nbr_scene: Array,
                 nbr_mask: Array, nbr_cell: Array | None = None) -> Array:
        b = target_enc.shape[0]
        if self.cell_embed:
            emb = nn.Embed(N_CELLS + 1, target_enc.shape[1], name="cell_embed")
            target_enc = target_enc + emb(jnp.full((b,), N_CELLS, jnp.int32))
            nbr_enc = nbr_enc + emb(nbr_cell)
        h = jnp.concatenate([target_enc, nbr_enc, jnp.zeros((1, target_enc.shape[1]), target_enc.dtype)])
        if self.graph == "self":  # Â = I, D = I: the targets' rows alone
            h, prop = target_enc, lambda hw, last=False: hw
        elif self.graph == "star":
            g = star_graph(sample_mask, nbr_scene, nbr_mask)
            prop = lambda hw, last=False: gcn_propagate(g, hw, self.norm, last and self.readout == "neighbours")
        elif self.graph == "full":
            node_scene = jnp.concatenate([jnp.arange(b), jnp.where(nbr_mask, nbr_scene, b), jnp.array([b])])
            node_mask = jnp.concatenate([sample_mask, nbr_mask, jnp.array([False])])
            prop = lambda hw, last=False: fully_connected_propagate(hw, node_scene, node_mask, b)
        else:
            raise ValueError(f"unknown graph {self.graph!r}; valid: {', '.join(GRAPHS)}")
        for i in range(self.layers):
            h = prop(nn.Dense(self.width, use_bias=False, name=f"w{i}")(h), last=i == self.layers - 1)
            if i < self.layers - 1:
                h = nn.relu(h)
        if self.graph == "star" and self.readout == "node_with_neighbours":
            has = jax.ops.segment_sum(nbr_mask.astype(h.dtype), jnp.where(nbr_mask, nbr_scene, b), num_segments=b + 1)
            return jnp.where(has[:b, None] > 0, h[:b], 0.0)
        return h[:b]

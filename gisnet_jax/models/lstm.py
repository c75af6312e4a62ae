"""LSTM recurrences with hand-written backward passes, and the plain references they equal.

Two shapes of recurrence occur in the models:

* `lstm_final`: the encoder. Raw inputs xs [T, V, F] (every vehicle of a batch), only the
  final hidden state is used; `lstm_final_groups` steps several such encoders in one loop,
  each with its per-point embedding (Dense + LeakyReLU) formed inside it.
* `lstm_repeat`: the decoder. The same input gates at every step (the fused encoding's
  projection), every hidden state is used.

Both compute each step's gates as one matmul and, in the backward pass, recompute the gates
from the saved states and accumulate the weight gradients inside the loop. On XLA:CPU this
is about twice as fast as autodiff of a scan, or as projecting all inputs at once: nothing of
size [T, V, 4H] is materialised, and the per-step gradients are used while still in cache.
`lstm_final_reference` and `lstm_repeat_reference` are the same functions through plain
autodiff; tests hold the two to each other.

Gates are ordered i, f, g, o, with one bias per gate.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp

Array = jax.Array

__all__ = ["leaky_relu", "lstm_step", "lstm_final", "lstm_final_groups", "lstm_repeat", "lstm_final_reference", "lstm_final_groups_reference", "lstm_repeat_reference", "UNROLL", "TRAIN_UNROLL"]


def _unroll_setting():
    """Forward unrolling: "full" (default) runs fastest on XLA:CPU for these short, fixed
    sequences; a small integer (GISNET_LSTM_UNROLL=1) compiles about 2-3x faster."""
    v = os.environ.get("GISNET_LSTM_UNROLL", "full")
    return True if v == "full" else int(v)


UNROLL = _unroll_setting()
# the forward passes that a gradient follows (training): a rolled loop (one step per
# iteration) ran as fast as four steps or a full unroll and compiled the train step fastest
# (one device: 7.0-7.1 s against 7.2-10.6 s with four and 10.4-12.3 s fully unrolled; the loss
# and parameters bit for bit the same; 2026-12-23, docs/history.md). Inference and evaluation
# keep UNROLL: a batch of 1,024 ran 5-12% slower with four.
TRAIN_UNROLL = int(os.environ.get("GISNET_LSTM_TRAIN_UNROLL", "1"))
# backward passes: one step per loop iteration, fastest since the encoders' groups and their
# embedding share the loop (calls interleaved in one process, 2026-12-24: gisnet on 2 devices
# 3,844 against 3,696 samples/s with two steps and 3,431 with four; docs/history.md)
BWD_UNROLL = int(os.environ.get("GISNET_LSTM_BWD_UNROLL", "1"))


def _unroll(grad: bool):
    """The forward scan's unroll: TRAIN_UNROLL where a gradient follows (`grad`), else UNROLL;
    with UNROLL an integer (GISNET_LSTM_UNROLL, the tests' 1) the smaller of the two."""
    if not grad:
        return UNROLL
    return TRAIN_UNROLL if UNROLL is True else min(UNROLL, TRAIN_UNROLL)


def _cell(z, c):
    """Gate activations, new cell and hidden state. One tanh over all four gates (sigmoid(x)
    = (1 + tanh(x / 2)) / 2): XLA:CPU then runs the activations as one fused loop."""
    h = z.shape[-1] // 4
    half = jnp.concatenate([jnp.full(2 * h, 0.5), jnp.ones(h), jnp.full(h, 0.5)]).astype(z.dtype)
    t = jnp.tanh(z * half)
    a = jnp.where(half < 1.0, 0.5 * t + 0.5, t)
    i, f, g, o = a[..., :h], a[..., h:2 * h], a[..., 2 * h:3 * h], a[..., 3 * h:]
    c_new = f * c + i * g
    return (i, f, g, o), c_new, o * jnp.tanh(c_new)


def _gate_grad(z, c_prev, dh, dc):
    """From the gates' pre-activations z and the incoming (dh, dc): (dz, dc for the step before)."""
    return _gate_grad_from(_cell(z, c_prev)[0], c_prev, dh, dc)


def _gate_grad_from(gates, c_prev, dh, dc):
    """The same from the gate activations (i, f, g, o)."""
    i, f, g, o = gates
    tc = jnp.tanh(f * c_prev + i * g)
    dc = dc + dh * o * (1.0 - tc * tc)
    dz = jnp.concatenate([dc * g * i * (1.0 - i), dc * c_prev * f * (1.0 - f), dc * i * (1.0 - g * g),
                          dh * tc * o * (1.0 - o)], -1)
    return dz, dc * f


def lstm_step(carry, gx_t, wh):
    """One step: carry (h, c), input gates gx_t [V, 4H] -> ((h, c), h)."""
    h, c = carry
    _, c, h = _cell(gx_t + h @ wh, c)
    return (h, c), h


# -- encoder: raw inputs, final state ---------------------------------------------------------

LEAKY_SLOPE = 0.1


def leaky_relu(x: Array) -> Array:
    """The models' LeakyReLU, also the encoders' embedding inside the recurrence."""
    return jnp.where(x >= 0, x, LEAKY_SLOPE * x)


def lstm_final(xs: Array, wx: Array, wh: Array, b: Array) -> Array:
    """xs [T, V, F], input kernel wx [F, 4H], recurrent kernel wh [H, 4H], bias b [4H] -> the
    final hidden state [V, H], from zero initial states."""
    return lstm_final_groups(((xs, None, wx, wh, b),))[0]


@jax.custom_vjp
def lstm_final_groups(groups):
    """Independent LSTMs over the same T steps, advanced together: `groups` a tuple of
    (xs [T, V, F], embed, wx, wh, b) -> a tuple of their final hidden states [V, H].

    `embed` None: xs are the LSTM's inputs, as `lstm_final` takes them. `embed` (kernel
    [F, E], bias [E]), the encoders' per-point embedding: the inputs are leaky_relu(xs @ kernel
    + bias), formed step by step inside the loop from the narrow raw points, so that neither
    the embedded inputs [T, V, E] nor their gradient is ever stored (and `wx` is [E, 4H]).

    One loop serves every group, so a small group (the targets' encoder beside the
    neighbours') adds its arithmetic to each step but not a loop of its own: 16 small steps
    forward and back cost XLA:CPU more in fixed per-operation time than in work."""
    return _final_fwd(groups)[0]


def _embedded(x, embed):
    """A step's LSTM inputs from its raw points x [V, F], and the embedding's pre-activation
    (None without one). F is a handful (positions, displacements): a sum of F broadcast
    products, which XLA fuses with the concatenation that follows, where a dot would be an
    operation of its own per step."""
    if embed is None:
        return x, None
    kernel, bias = embed
    pre = functools.reduce(lambda a, f: a + x[:, f:f + 1] * kernel[f], range(x.shape[-1]), bias)
    return leaky_relu(pre), pre


def _final_fwd(groups, grad=False):
    ws = tuple(jnp.concatenate([wx, wh]) for _, _, wx, wh, _ in groups)
    xss = tuple(g[0] for g in groups)
    zeros = tuple(jnp.zeros((xs.shape[1], wh.shape[0]), xs.dtype) for xs, _, _, wh, _ in groups)

    def step(carry, xs):
        new = []
        for (h, c), x, (_, embed, _, _, b), w in zip(carry, xs, groups, ws):
            _, c_new, h_new = _cell(jnp.concatenate([_embedded(x, embed)[0], h], -1) @ w + b, c)
            new.append((h_new, c_new))
        return tuple(new), carry  # the states each step starts from, for the backward pass

    final, states = jax.lax.scan(step, tuple((z, z) for z in zeros), xss, unroll=_unroll(grad))
    return tuple(h for h, _ in final), (groups, ws, states)


def _final_bwd(saved, dh_last):
    groups, ws, states = saved

    def step(carry, inp):
        new, dxs = [], []
        for (dh, dc, dw, db, dembed), x, (hp, cp), (_, embed, _, _, b), w in zip(carry, *inp, groups, ws):
            e, pre = _embedded(x, embed)
            xh = jnp.concatenate([e, hp], -1)
            dz, dc = _gate_grad(xh @ w + b, cp, dh, dc)
            dxh = dz @ w.T
            de = dxh[:, :e.shape[-1]]
            if embed is not None:  # through the LeakyReLU and the embedding's affine map
                de = jnp.where(pre >= 0, de, LEAKY_SLOPE * de)  # leaky_relu's derivative
                dembed = (dembed[0] + x.T @ de, dembed[1] + de.sum(0))
                de = de @ embed[0].T
            new.append((dxh[:, e.shape[-1]:], dc, dw + xh.T @ dz, db + dz.sum(0), dembed))
            dxs.append(de)
        return tuple(new), tuple(dxs)

    init = tuple((dh, jnp.zeros_like(dh), jnp.zeros_like(w), jnp.zeros_like(g[4]), jax.tree.map(jnp.zeros_like, g[1]))
                 for dh, w, g in zip(dh_last, ws, groups))
    final, dxss = jax.lax.scan(step, init, (tuple(g[0] for g in groups), states), reverse=True, unroll=BWD_UNROLL)
    grads = []
    for (_, _, dw, db, dembed), dxs, g in zip(final, dxss, groups):
        f = g[2].shape[0]
        grads.append((dxs, dembed, dw[:f], dw[f:], db))
    return (tuple(grads),)


lstm_final_groups.defvjp(functools.partial(_final_fwd, grad=True), _final_bwd)


def lstm_final_reference(xs: Array, wx: Array, wh: Array, b: Array) -> Array:
    """`lstm_final` as a plain scan, differentiated by JAX."""
    h0 = jnp.zeros((xs.shape[1], wh.shape[0]), xs.dtype)
    (h, _), _ = jax.lax.scan(lambda carry, x: lstm_step(carry, x @ wx + b, wh), (h0, h0), xs)
    return h


def lstm_final_groups_reference(groups):
    """`lstm_final_groups` as one plain scan per group after its embedding, differentiated by JAX."""
    return tuple(lstm_final_reference(xs if embed is None else leaky_relu(xs @ embed[0] + embed[1]), wx, wh, b)
                 for xs, embed, wx, wh, b in groups)


# -- decoder: one input repeated, every state -------------------------------------------------

@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def lstm_repeat(ge: Array, wh: Array, steps: int) -> Array:
    """Input gates ge [B, 4H], the same at every step, recurrent kernel wh [H, 4H] -> hidden
    states [steps, B, H], from zero initial states."""
    return _repeat_fwd(ge, wh, steps)[0]


def _repeat_fwd(ge, wh, steps, grad=False):
    h0 = jnp.zeros((ge.shape[0], wh.shape[0]), ge.dtype)

    def step(carry, _):
        h, c = carry
        gates, c_new, h_new = _cell(ge + h @ wh, c)
        return (h_new, c_new), (h_new, h, c, jnp.concatenate(gates, -1))

    _, (hs, h_prev, c_prev, gates) = jax.lax.scan(step, (h0, h0), None, length=steps, unroll=_unroll(grad))
    return hs, (wh, h_prev, c_prev, gates)


def _repeat_bwd(steps, saved, dhs):
    # with a batch of scenes (not of vehicles) the saved gates are small, and reading them
    # back is cheaper than recomputing them
    wh, h_prev, c_prev, gates = saved

    def step(carry, inp):
        dh, dc, dge, dwh = carry
        dh_t, hp, cp, a = inp
        dz, dc = _gate_grad_from(jnp.split(a, 4, axis=-1), cp, dh + dh_t, dc)
        return (dz @ wh.T, dc, dge + dz, dwh + hp.T @ dz), None

    zero = jnp.zeros_like(h_prev[0])
    init = (zero, zero, jnp.zeros((zero.shape[0], wh.shape[1]), wh.dtype), jnp.zeros_like(wh))
    (_, _, dge, dwh), _ = jax.lax.scan(step, init, (dhs, h_prev, c_prev, gates), reverse=True, unroll=BWD_UNROLL)
    return dge, dwh


lstm_repeat.defvjp(functools.partial(_repeat_fwd, grad=True), _repeat_bwd)


def lstm_repeat_reference(ge: Array, wh: Array, steps: int) -> Array:
    """`lstm_repeat` as a plain scan, differentiated by JAX."""
    h0 = jnp.zeros((ge.shape[0], wh.shape[0]), ge.dtype)
    _, hs = jax.lax.scan(lambda carry, _: lstm_step(carry, ge, wh), (h0, h0), None, length=steps)
    return hs

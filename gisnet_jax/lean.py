"""The lean one-scene path of `Predictor.predict_scene`: one scene, few kernels, one argument.

    lean = LeanScene(model_config, variables, graph_ahead_ft)  # where lean_unsupported(model_config) is None
    future = lean(hist_ft, nbr_ft, nbr_cell, check=True)       # [25, 2] feet, or None: take the general path

The general predictor runs the flax model on a padded batch: for one scene about 340 kernels,
and the variables' 27 leaves passed on every call. Here, per neighbour bucket, one program
compiled ahead of time:

* the parameters are folded once and compiled in as constants: batch norm's running
  statistics into the fuse layer, the constant-velocity Kalman filter (linear in the history,
  its gains fixed) into one [16, 25] matrix;
* the encoders project every input step in one matmul, leaving per recurrent step one matmul
  and two fused loops; the grid is a one-hot product, the star graph's propagation closed form;
* the input is one packed array [1 + N, 34] (history, cell, in use), the output one array;
* the input checks run inside the program: finiteness, the cells' range and uniqueness, and
  the frame checks of `frame_terms`, the same conditions `frame_problems` reports. When one
  fires, the call returns None and the predictor's general path raises its message.

It covers the models of the gisnet family with a deterministic head and the repeat decoder
(`lean_unsupported` names what it does not); `tests/test_lean.py` holds it to `Predictor.predict`.
What is left of its time is the arithmetic: the neighbours' encoder and the decoder's 25
matrix-vector products (docs/history.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gisnet_jax.data.batching import Batch
from gisnet_jax.data.protocol import AHEAD_CELL, N_CELLS, T_FUT, T_HIST
from gisnet_jax.models.cv import ConstantVelocityKF
from gisnet_jax.models.encoder import leaky_relu
from gisnet_jax.models.gisnet import CV_OUTPUTS, decoder_future, encoder_input
from gisnet_jax.models.social import partial_conv, valid_conv

__all__ = ["LeanScene", "lean_unsupported"]

ROW = 2 * T_HIST + 2  # a packed row: the history's 32 coordinates, the cell, 1 where the row is in use


def lean_unsupported(cfg) -> str | None:
    """Why the model of `cfg` has no lean path, or None where it has one."""
    if cfg is None or getattr(cfg, "name", None) is None:
        return "no model configuration"
    rules = [(cfg.name in ("cv", "mats", "mats-gan", "bc_gru", "gail_gru"), f"model {cfg.name}"),
             (cfg.head != "deterministic" or cfg.maneuvers, "a Gaussian or maneuver head"),
             (cfg.decoder != "repeat", "the autoregressive decoder"),
             (cfg.social not in ("none", "conv"), f"x_social {cfg.social}"),
             (cfg.use_info and (cfg.graph != "star" or cfg.gcn_cell_embed), "a graph other than the plain star"),
             (cfg.fuse_norm == "layer" or cfg.branch_norm, "layer norm")]
    return next((why for bad, why in rules if bad), None)


def _cv_matrix() -> np.ndarray:
    """[16, 25]: the constant-velocity filter's prediction per axis is hist[:, axis] @ this
    (the filter is linear in its measurements; its gains do not depend on them)."""
    eye = np.repeat(np.eye(T_HIST, dtype=np.float32)[:, :, None], 2, -1)
    basis = Batch(*([None] * len(Batch._fields)))._replace(hist=jnp.asarray(eye))
    return np.asarray(ConstantVelocityKF(steps=T_FUT).apply({}, basis))[..., 0]


def _fold(cfg, variables) -> dict:
    """The parameters the lean program needs, as numpy arrays, batch norm folded into the fuse
    layer (or, without one, into an affine map of the fused encoding)."""
    p = jax.tree.map(np.asarray, variables["params"])
    enc = lambda name: (p[name]["embed"]["kernel"], p[name]["embed"]["bias"], p[name]["lstm"]["input"]["kernel"],
                        p[name]["lstm"]["input"]["bias"], p[name]["lstm"]["recurrent"])
    c = {"encoder": enc("encoder"), "cv": _cv_matrix()}
    if cfg.needs_neighbours and cfg.nbr_encoder == "separate":
        c["nbr_encoder"] = enc("nbr_encoder")
    if cfg.use_traj:
        c["x_traj"] = (p["x_traj"]["kernel"], p["x_traj"].get("bias", np.zeros(cfg.dyn_dim, np.float32)))
    if cfg.social == "conv":
        c["social"] = [(p["social"][n]["kernel"], p["social"][n]["bias"]) for n in ("conv3x3", "conv3x1")]
    if cfg.use_info:
        c["gcn"] = [p["gcn"][f"w{i}"]["kernel"] for i in range(cfg.gcn_layers)]
    if cfg.fuse_dim:
        kernel = p["fuse"]["kernel"]
        w, b = kernel, p["fuse"].get("bias", np.zeros(kernel.shape[1], np.float32))
    else:
        w = b = None
    if cfg.fuse_norm == "batch":
        stats = variables["batch_stats"]["bn"]
        s = p["bn"]["scale"] / np.sqrt(np.asarray(stats["var"]) + np.float32(1e-3))
        shift = p["bn"]["bias"] - np.asarray(stats["mean"]) * s
        w, b = (np.diag(s), shift) if w is None else (w * s, b * s + shift)
    if w is not None:
        c["fuse"] = (w.astype(np.float32), b.astype(np.float32))
    d = p["decoder"]
    c["decoder"] = (d["input"]["kernel"], d["input"]["bias"], d["recurrent"], d["out"]["kernel"], d["out"]["bias"])
    return c


def _cell(z, c):
    """The LSTM cell of `gisnet_jax.models.lstm` (gates i, f, g, o; sigmoid(x) = (1 +
    tanh(x / 2)) / 2), written so that XLA fuses each step into two loops, the new cell and
    the new state, where the training cell's one activation over all gates took three."""
    h = c.shape[-1]
    sig = lambda x: 0.5 * jnp.tanh(0.5 * x) + 0.5
    c = sig(z[:, h:2 * h]) * c + sig(z[:, :h]) * jnp.tanh(z[:, 2 * h:3 * h])
    return c, sig(z[:, 3 * h:]) * jnp.tanh(c)


def _encode(params, inp):
    """An encoder's final states [V, H] from its inputs [T, V, F]: every step's input gates
    in one product, then per step one matmul and the two fused loops of `_cell`."""
    we, be, wx, bx, wh = params
    gx = leaky_relu(inp @ we + be) @ wx + bx
    h = c = jnp.zeros((inp.shape[1], wh.shape[0]), inp.dtype)
    for t in range(inp.shape[0]):
        c, h = _cell(gx[t] if t == 0 else gx[t] + h @ wh, c)
    return h


def _social(params, norm: str, enc, in_grid, cell):
    """x_social [1, 80] of one scene: the 13 x 3 grid as a one-hot product, the model's two
    convolutions (`valid_conv`), the (2, 1) max-pool."""
    onehot = ((cell[:, None] == jnp.arange(N_CELLS)) & in_grid[:, None]).astype(enc.dtype)  # [N, 39]
    nhwc = lambda a: jnp.swapaxes(a.reshape(3, 13, -1), 0, 1)[None]  # [1, 13, 3, C]: row, lane, channel
    grid, occupied = nhwc(onehot.T @ enc), nhwc(onehot.sum(0)[:, None])
    (k1, b1), (k2, b2) = params
    if norm == "sum":
        x = leaky_relu(valid_conv(grid, k1) + b1)  # [1, 11, 1, 64]
        x = leaky_relu(valid_conv(x, k2) + b2)  # [1, 9, 1, 16]
    else:  # partial convolutions, as ConvSocial chains them
        x, valid = partial_conv(grid, occupied, k1, b1)
        x, valid = partial_conv(leaky_relu(x) * valid, valid, k2, b2)
        x = leaky_relu(x) * valid
    x = x.reshape(-1, x.shape[-1])  # [9, 16]
    pad = jnp.full((1, x.shape[1]), -jnp.inf, x.dtype)  # windows (pad, 0), (1, 2), ..., (7, 8)
    x = jnp.concatenate([pad, x]).reshape(-1, 2, x.shape[1]).max(1)  # [5, 16]
    return x.reshape(1, -1)


def _info(weights, cfg, target, nbrs, m):
    """x_info [1, W]: the star graph's propagation in closed form (self loops; the target's
    degree 1 + n, each neighbour's 2); `m` [N, 1] marks the neighbours in use."""
    n = m.sum()
    if cfg.gcn_norm == "mean":
        to_t, self_t, to_n, self_n = 1.0 / (1.0 + n), 1.0 / (1.0 + n), 0.5, 0.5
    else:
        to_t = to_n = jax.lax.rsqrt(2.0 * (1.0 + n))
        self_t, self_n = 1.0 / (1.0 + n), 0.5
    h_t, h_n = target, nbrs
    for i, w in enumerate(weights):
        hw_t, hw_n = h_t @ w, (h_n @ w) * m
        last = i == len(weights) - 1
        h_t = (0.0 if last and cfg.gcn_readout == "neighbours" else self_t) * hw_t + to_t * hw_n.sum(0, keepdims=True)
        if not last:
            h_n = self_n * hw_n + to_n * hw_t
            h_t, h_n = jax.nn.relu(h_t), jax.nn.relu(h_n)
    if cfg.gcn_readout == "node_with_neighbours":
        h_t = jnp.where(n > 0, h_t, 0.0)
    return h_t


def _program(cfg, c, graph_ahead_ft, packed):
    """[52]: the future [25, 2] in feet, flattened, then 1 where the inputs are well-formed and
    1 where the frame checks pass, of one packed scene (one output, one transfer)."""
    hist = packed[0, :2 * T_HIST].reshape(T_HIST, 2)
    nbr = packed[1:, :2 * T_HIST].reshape(-1, T_HIST, 2)
    cellf, valid = packed[1:, 2 * T_HIST], packed[1:, 2 * T_HIST + 1] > 0
    top = AHEAD_CELL if graph_ahead_ft is not None else N_CELLS - 1
    cell = jnp.clip(cellf, 0, top).astype(jnp.int32)
    in_grid = valid & (cell < N_CELLS)
    per_cell = ((cell[:, None] == jnp.arange(N_CELLS)) & in_grid[:, None]).sum(0)
    formed = (jnp.isfinite(hist).all() & (jnp.isfinite(nbr).all((1, 2)) | ~valid).all()
              & (~valid | ((cellf >= 0) & (cellf <= top))).all() & (per_cell <= 1).all())
    from gisnet_jax.inference import NEIGHBOUR_CHECKS, TARGET_CHECKS, frame_terms

    t = frame_terms(jnp, hist[None], nbr, cell, valid, graph_ahead_ft)
    in_frame = ~jnp.stack([t[k].any() for k in TARGET_CHECKS + (NEIGHBOUR_CHECKS if nbr.shape[0] else ())]).any()

    scale = jnp.asarray(cfg.pos_scale_ft, packed.dtype)
    # the model's own encoder input of the target and its neighbours, time-major: [T, 1 + N, F]
    inp = jnp.swapaxes(encoder_input(jnp.concatenate([hist[None], nbr]), scale, cfg.enc_input,
                                     jnp.zeros(nbr.shape[0], jnp.int32)), 0, 1)
    inp_t, inp_n = inp[:, :1], inp[:, 1:]
    m = valid[:, None].astype(packed.dtype)
    if not cfg.needs_neighbours:
        target = gcn_target = _encode(c["encoder"], inp_t)
    elif cfg.nbr_encoder == "shared":
        enc = _encode(c["encoder"], inp)
        target = gcn_target = enc[:1]
        nbrs = enc[1:]
    else:
        target = gcn_target = _encode(c["encoder"], inp_t)
        if cfg.gcn_target_encoder == "neighbour":
            enc = _encode(c["nbr_encoder"], inp)
            gcn_target, nbrs = enc[:1], enc[1:]
        else:
            nbrs = _encode(c["nbr_encoder"], inp_n)
    feats = []
    if cfg.use_traj:
        feats.append(leaky_relu(target @ c["x_traj"][0] + c["x_traj"][1]))
    if cfg.social == "conv":
        feats.append(_social(c["social"], cfg.social_norm, nbrs, in_grid, jnp.minimum(cell, N_CELLS - 1)))
    if cfg.use_info:
        feats.append(_info(c["gcn"], cfg, gcn_target, nbrs, m))
    z = jnp.concatenate(feats, -1)
    if "fuse" in c:
        z = z @ c["fuse"][0] + c["fuse"][1]
    if cfg.fuse_dim:
        z = leaky_relu(z)
    wi, bi, wh, wo, bo = c["decoder"]
    ge = z @ wi + bi
    h = cc = jnp.zeros((1, wh.shape[0]), z.dtype)
    hs = []
    for i in range(T_FUT):
        cc, h = _cell(ge if i == 0 else ge + h @ wh, cc)
        hs.append(h)
    raw = jnp.concatenate(hs) @ wo + bo  # [25, 2]
    cv = (c["cv"].T @ hist)[None] if cfg.output in CV_OUTPUTS else None
    out = decoder_future(raw[None], cv, scale, cfg)[0]
    return jnp.concatenate([out.reshape(-1), jnp.stack([formed, in_frame]).astype(out.dtype)])


class LeanScene:
    """One scene in feet -> its future [25, 2] in feet, through a program per neighbour
    bucket, compiled on first use and kept."""

    def __init__(self, cfg, variables, graph_ahead_ft: float | None = None):
        self.cfg, self.graph_ahead_ft = cfg, graph_ahead_ft
        self.device = jax.devices("cpu")[0]
        consts = jax.device_put(_fold(cfg, variables), self.device)
        # XLA's default options (its YNNPACK dots): unlike the general predictor's batches
        # (INFERENCE_COMPILER_OPTIONS), this program ran faster with them, 714 against 873 us
        # p50 in turn (2026-12-22); its largest product, every input step's gates at once, took
        # 66 against 154 us alone
        self._jit = jax.jit(lambda packed: _program(cfg, consts, graph_ahead_ft, packed))
        self.programs: dict = {}  # neighbour slots -> compiled program
        self._slots: dict = {}  # neighbours -> slots

    def program(self, slots: int):
        if slots not in self.programs:
            spec = jax.ShapeDtypeStruct((1 + slots, ROW), jnp.float32, sharding=jax.sharding.SingleDeviceSharding(
                self.device))
            self.programs[slots] = self._jit.lower(spec).compile()
        return self.programs[slots]

    def __call__(self, hist, nbr_hist, nbr_cell, scale: float = 1.0, check: bool = True):
        """hist [16, 2], nbr_hist [k, 16, 2] or None, nbr_cell [k] in units of `scale` feet ->
        [25, 2] feet, or None where the input is not well-formed or (with `check`) out of frame."""
        n = 0 if nbr_hist is None else len(nbr_hist)
        if n and (nbr_cell is None or nbr_hist.shape[1:] != (T_HIST, 2) or nbr_cell.shape != (n,)
                  or nbr_hist.dtype.kind not in "fiu" or nbr_cell.dtype.kind not in "iu"):
            return None
        if hist.dtype.kind not in "fiu":
            return None
        if n not in self._slots:
            from gisnet_jax.inference import _nbr_bucket

            self._slots[n] = _nbr_bucket(n)
        packed = np.zeros((1 + self._slots[n], ROW), np.float32)
        packed[0, :2 * T_HIST] = hist.reshape(-1)
        if n:
            packed[1:n + 1, :2 * T_HIST] = nbr_hist.reshape(n, -1)
            packed[1:n + 1, 2 * T_HIST] = nbr_cell  # as float32 a cell out of range stays out of range
            packed[1:n + 1, 2 * T_HIST + 1] = 1.0
        if scale != 1.0:
            packed[:n + 1, :2 * T_HIST] *= np.float32(scale)
        out = np.asarray(self.program(len(packed) - 1)(packed))
        if not out[-2] or (check and not out[-1]):
            return None
        return out[:-2].reshape(T_FUT, 2)

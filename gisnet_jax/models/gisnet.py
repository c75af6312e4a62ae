"""The assembled models: GISNet and the Table I baselines that share its blocks.

    encoder LSTM -> x_traj (target); the neighbours' LSTM (by default their own; the paper's
    shares the target's) -> neighbour encodings
    neighbour encodings -> 13 x 3 grid -> social net -> x_social
    target + neighbours -> star-graph GCN -> x_info
    [x_traj, x_social, x_info] -> Dense, batch norm, LeakyReLU, dropout -> LSTM decoder -> 25 x (x, y)

`TrajectoryModel.__call__` reads as the figure: augment (training only) -> encode -> social
-> graph -> fuse -> decode, each a function of this file but the graph (graph.py).

Every branch can be switched off for ablations; the baselines are configurations of the
same module (`gisnet_jax.config.MODELS`), and `ModelConfig` (in `gisnet_jax.config`) holds
every switch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from gisnet_jax.config import ModelConfig
from gisnet_jax.models.cv import ConstantVelocityKF
from gisnet_jax.models.decoder import Decoder
from gisnet_jax.models.encoder import TrajectoryEncoder, encode_together, leaky_relu
from gisnet_jax.models.graph import GCN, N_CELLS
from gisnet_jax.models.layers import MaskedBatchNorm, SlotDropout
from gisnet_jax.models.social import GRID_COLS, GRID_ROWS, ConvSocial, FCSocial, NonLocalAttention, social_grid

Array = jax.Array
# a neighbour's cell N_CELLS (the protocol's AHEAD_CELL) is a vehicle ahead of the grid, which
# the graph branch sees and the social branches do not

__all__ = ["TrajectoryModel", "augment", "encode", "social", "fuse", "decode", "N_LAT", "N_LON", "N_MODES",
           "maneuver_classes", "mode_codes", "mirror_batch", "mirror_output"]

CV_OUTPUTS = ("cv_residual", "cv_acceleration")  # the outputs that correct the CV extrapolation
# maneuvers (CS-LSTM(M)): lateral keep, left, right; longitudinal normal, braking. Mode
# m = N_LAT * lon + lat, as CS-LSTM orders its six decoder branches
N_LAT, N_LON = 3, 2
N_MODES = N_LAT * N_LON


def maneuver_classes(mode):
    """(lateral class, longitudinal class) of maneuver or mode indices m = N_LAT * lon + lat."""
    return mode % N_LAT, mode // N_LAT


def mode_codes(dtype=jnp.float32) -> Array:
    """The decoder's conditioning codes [6, 5] of the six modes: lateral then longitudinal one-hot."""
    lat, lon = maneuver_classes(jnp.arange(N_MODES))
    return jnp.concatenate([jax.nn.one_hot(lat, N_LAT, dtype=dtype), jax.nn.one_hot(lon, N_LON, dtype=dtype)], axis=-1)


class TrajectoryModel(nn.Module):
    """(variables, batch) -> predicted future [B, 25, 2] in feet, or with the Gaussian head
    [B, 25, 5]: (mu_x, mu_y, sigma_x, sigma_y, rho), means and deviations in feet.

    With maneuvers, a dict: "lat_logp" [B, 3] and "lon_logp" [B, 2] (log-probabilities), and
    "pred" [B, 25, 5]: in training the branch of the labelled maneuver (`batch.maneuver`), in
    evaluation that of the most likely mode; in evaluation also "modes" [B, 6, 25, 5] and
    "mode_logp" [B, 6], every branch and its log-probability. In training with
    `maneuver_branches` other than "labelled" also "pred_likeliest" [B, 25, 5], the most likely
    mode's branch (with "_mean", its sigma and rho gradient-free), and "likeliest_differs" [B]."""

    config: ModelConfig
    # the mesh axis the batch is split over (under shard_map), or None on one device: batch
    # norm and dropout then see the global batch
    axis_name: str | None = None

    @nn.compact
    def __call__(self, batch, train: bool = False) -> Array:
        cfg = self.config
        batch, flip = augment(self, batch, train)
        scale = jnp.asarray(cfg.pos_scale_ft, batch.hist.dtype)
        target_enc, nbr_enc, gcn_target_enc = encode(cfg, batch, scale)
        feats = [leaky_relu(nn.Dense(cfg.dyn_dim, use_bias=not before_batch_norm(cfg), name="x_traj")(target_enc))
                 ] if cfg.use_traj else []
        feats += social(cfg, batch, target_enc, nbr_enc)
        if cfg.use_info:
            gcn = GCN(cfg.gcn_layers, cfg.gcn_width, cfg.graph, cfg.gcn_cell_embed, cfg.gcn_norm, cfg.gcn_readout,
                      name="gcn")
            feats.append(gcn(
                gcn_target_enc, nbr_enc, batch.sample_mask, batch.nbr_scene, batch.nbr_mask, batch.nbr_cell))
        x = fuse(cfg, feats, batch, train, self.axis_name)
        return decode(cfg, x, batch, scale, train, flip)


def augment(module: nn.Module, batch, train: bool):
    """The training augmentations (neighbour dropout, history noise, the mirror image), each
    drawn from the module's "dropout" rng; (batch, flip): `flip` [B] marks the mirrored scenes
    (None without the mirror)."""
    cfg = module.config
    if not train:
        return batch, None
    if cfg.nbr_dropout > 0 and cfg.needs_neighbours:
        batch = batch._replace(nbr_mask=batch.nbr_mask & neighbour_keep(module.make_rng("dropout"), batch,
                                                                        cfg.nbr_dropout))
    if cfg.hist_noise_ft > 0:
        batch = noisy_histories(module.make_rng("dropout"), batch, cfg.hist_noise_ft)
    flip = None
    if cfg.augment == "mirror":
        flip = mirror_draw(module.make_rng("dropout"), batch)
        batch = mirror_batch(batch, flip)
    return batch, flip


def encode(cfg: ModelConfig, batch, scale: Array):
    """The encoder LSTM(s): (the targets' encodings [B, enc], the neighbour slots' [N, enc] or
    None, the encodings of the targets' own graph nodes [B, enc])."""
    b = batch.hist.shape[0]
    encoder = TrajectoryEncoder(cfg.emb_dim, cfg.enc_dim, name="encoder")
    if not cfg.needs_neighbours:
        target_enc = encoder(encoder_input(batch.hist, scale, cfg.enc_input))
        return target_enc, None, target_enc
    inp = encoder_input(jnp.concatenate([batch.hist, batch.nbr_hist]), scale, cfg.enc_input, batch.nbr_scene)
    if cfg.nbr_encoder == "shared":  # one pass of the shared LSTM over targets and the neighbour budget together
        enc = encoder(inp)
        return enc[:b], enc[b:], enc[:b]
    nbr_encoder = TrajectoryEncoder(cfg.emb_dim, cfg.enc_dim, name="nbr_encoder")
    if cfg.gcn_target_encoder == "neighbour":  # the targets' graph nodes in the same pass
        target_enc, enc = encode_together((encoder, inp[:b]), (nbr_encoder, inp))
        return target_enc, enc[b:], enc[:b]
    target_enc, nbr_enc = encode_together((encoder, inp[:b]), (nbr_encoder, inp[b:]))
    return target_enc, nbr_enc, target_enc


def social(cfg: ModelConfig, batch, target_enc: Array, nbr_enc: Array | None) -> list:
    """[x_social] from the 13 x 3 grid (conv or fc) or by attention; [] without a social branch.
    The vehicles ahead of the grid (AHEAD_CELL) are the graph's only."""
    if cfg.social == "none":
        return []
    b = batch.hist.shape[0]
    in_grid = batch.nbr_mask & (batch.nbr_cell < N_CELLS)
    grid_cell = jnp.minimum(batch.nbr_cell, N_CELLS - 1)
    if cfg.social == "attention":
        return [NonLocalAttention(name="social")(target_enc, nbr_enc, grid_cell, batch.nbr_scene, in_grid)]
    grid = social_grid(nbr_enc, grid_cell, batch.nbr_scene, in_grid, b)
    if cfg.social == "fc":
        return [FCSocial(name="social")(grid)]
    if cfg.social_norm == "sum":
        return [ConvSocial(name="social")(grid)]
    ones = jnp.ones((nbr_enc.shape[0], 1), nbr_enc.dtype)
    occupied = social_grid(ones, grid_cell, batch.nbr_scene, in_grid, b)
    return [ConvSocial(norm=cfg.social_norm, name="social")(grid, occupied)]


def before_batch_norm(cfg: ModelConfig) -> bool:
    """Whether the fuse layer and x_traj go without a bias: batch norm after them re-centres
    the fuse bias away, and x_traj's on every unit whose pre-activation keeps one sign over
    the batch (LeakyReLU is linear there). Their gradients are zero in exact arithmetic; Adam
    turned the float noise in them into full-size steps, and two equal runs on one and on two
    devices parted by 1% of the loss within 40 steps (docs/history.md)."""
    return cfg.fuse_norm == "batch"


def fuse(cfg: ModelConfig, feats: list, batch, train: bool, axis_name: str | None) -> Array:
    """[x_traj, x_social, x_info] -> (branch norms) -> Dense -> batch norm -> LeakyReLU -> dropout."""
    if cfg.branch_norm:
        feats = [nn.LayerNorm(epsilon=1e-3, name=f"branch_norm{i}")(f) for i, f in enumerate(feats)]
    x = jnp.concatenate(feats, axis=-1)
    if cfg.fuse_dim:
        init = nn.initializers.lecun_normal()
        silent = 0  # the last rows of the kernel, those of the branches that start at zero
        if cfg.nbr_fuse_init == "zero":  # x_social and x_info: every branch after x_traj
            silent = x.shape[-1] - (feats[0].shape[-1] if cfg.use_traj else 0)
        elif cfg.nbr_fuse_init == "zero_info" and cfg.use_info:  # x_info, the last branch
            silent = feats[-1].shape[-1]
        if silent:
            init = _zero_rows_after(init, x.shape[-1] - silent)
        # a linear projection of the fused encoding, normalised, then the activation:
        # normalising raw branch outputs (many near-constant LeakyReLU units) made the
        # running statistics of eval mode drift far from the batch statistics of training
        x = nn.Dense(cfg.fuse_dim, kernel_init=init, use_bias=not before_batch_norm(cfg), name="fuse")(x)
    if cfg.fuse_norm == "batch":
        x = MaskedBatchNorm(not train, momentum=0.9, epsilon=1e-3, axis_name=axis_name, name="bn")(
            x, batch.sample_mask)
    elif cfg.fuse_norm == "layer":
        x = nn.LayerNorm(epsilon=1e-3, name="ln")(x)
    if cfg.fuse_dim:
        x = leaky_relu(x)
    if cfg.dropout > 0:
        x = SlotDropout(cfg.dropout, deterministic=not train, axis_name=axis_name, name="Dropout_0")(x)
    return x


def decode(cfg: ModelConfig, x: Array, batch, scale: Array, train: bool, flip: Array | None):
    """The LSTM decoder and the output head: the future [B, 25, 2 or 5] in feet (mirrored back
    where `flip`), or with maneuvers the dict of TrajectoryModel's docstring."""
    b = x.shape[0]
    gaussian = cfg.head == "gaussian"
    decoder = Decoder(cfg.dec_dim, 25, cfg.decoder, out_dim=5 if gaussian else 2, name="decoder")
    cv = ConstantVelocityKF(steps=25)(batch) if cfg.output in CV_OUTPUTS else None
    future = lambda raw, cv: decoder_future(raw, cv, scale, cfg)
    if not cfg.maneuvers:
        return mirror_output(future(decoder(x), cv), flip)
    lat_logp = jax.nn.log_softmax(nn.Dense(N_LAT, name="lat_head")(x))
    lon_logp = jax.nn.log_softmax(nn.Dense(N_LON, name="lon_head")(x))
    codes = mode_codes(x.dtype)
    if train:  # the labelled maneuver's branch, as CS-LSTM trains
        extra = {}
        if cfg.maneuver_branches == "labelled":
            pred = future(decoder(x, codes[batch.maneuver]), cv)
        else:  # and the most likely mode's, in one decoder pass; the choice takes no gradient
            likeliest = (jnp.argmax(lon_logp, -1) * N_LAT + jnp.argmax(lat_logp, -1)).astype(batch.maneuver.dtype)
            twice = lambda a: None if a is None else jnp.concatenate([a, a])
            both = future(decoder(twice(x), codes[jnp.concatenate([batch.maneuver, likeliest])]), twice(cv))
            pred, other = both[:b], both[b:]
            if cfg.maneuver_branches == "labelled_and_likeliest_mean":  # its means alone learn from it
                other = jnp.concatenate([other[..., :2], jax.lax.stop_gradient(other[..., 2:])], axis=-1)
            extra = {"pred_likeliest": mirror_output(other, flip), "likeliest_differs": likeliest != batch.maneuver}
        if flip is not None:  # back to the scene as it was: left and right lane changes swap back
            pred, lat_logp = mirror_output(pred, flip), jnp.where(flip[:, None], lat_logp[:, _MIRROR_LAT], lat_logp)
        return {"pred": pred, "lat_logp": lat_logp, "lon_logp": lon_logp, **extra}
    # every branch: the six modes stacked along the batch axis, mode-major
    rep = lambda a: None if a is None else jnp.tile(a, (N_MODES,) + (1,) * (a.ndim - 1))
    modes = future(decoder(rep(x), jnp.repeat(codes, b, axis=0)), rep(cv))
    modes = jnp.swapaxes(modes.reshape((N_MODES, b) + modes.shape[1:]), 0, 1)  # [B, 6, 25, 5]
    mode_logp = (lon_logp[:, :, None] + lat_logp[:, None, :]).reshape(b, N_MODES)
    best = jnp.argmax(lon_logp, -1) * N_LAT + jnp.argmax(lat_logp, -1)
    pred = jnp.take_along_axis(modes, best[:, None, None, None], axis=1)[:, 0]
    return {"pred": pred, "modes": modes, "mode_logp": mode_logp, "lat_logp": lat_logp, "lon_logp": lon_logp}


def _zero_rows_after(init, rows: int):
    """`init` with every kernel row from `rows` on set to zero (the same draw for the rest)."""
    return lambda key, shape, dtype=jnp.float32: init(key, shape, dtype).at[rows:].set(0.0)


def neighbour_keep(rng, batch, rate: float) -> Array:
    """[N] True for the neighbours that stay: one uniform draw per (sample, cell), from `rng`."""
    return _draw_per_id(rng, _neighbour_ids(batch)) >= rate


def _neighbour_ids(batch) -> Array:
    """[N] 64 * the sample index of each neighbour's scene + its grid cell (< 39): an id that does
    not depend on where the batch put the neighbour. A vehicle ahead of the grid (AHEAD_CELL)
    gets 39 + its place among its scene's neighbours (the prepared order, which a batch keeps)
    modulo 24, so that only a scene with more than 24 of them shares draws."""
    n_scenes = batch.sample_index.shape[0]
    scene = jnp.clip(batch.nbr_scene, 0, n_scenes - 1)
    slot = jnp.arange(batch.nbr_cell.shape[0])
    first = jax.ops.segment_min(slot, batch.nbr_scene, num_segments=n_scenes + 1)[batch.nbr_scene]
    cell = jnp.where(batch.nbr_cell < N_CELLS, batch.nbr_cell, N_CELLS + (slot - first) % (64 - N_CELLS - 1))
    return batch.sample_index[scene] * 64 + cell


def noisy_histories(rng, batch, sigma_ft: float):
    """The batch with N(0, sigma_ft^2) added to every history coordinate of the targets and the
    real neighbours. One draw per id (the sample, or the sample and the neighbour's cell), so
    that the noise does not depend on where the batch put a scene."""
    draw = lambda ids, a: sigma_ft * _draw_per_id(rng, ids, jax.random.normal, a.shape[1:]).astype(a.dtype)
    hist = batch.hist + draw(batch.sample_index * 64, batch.hist)
    noise = draw(_neighbour_ids(batch) + 1, batch.nbr_hist)  # + 1: the target rows keep 64 * id
    nbr_hist = batch.nbr_hist + jnp.where(batch.nbr_mask[:, None, None], noise, 0.0)
    return batch._replace(hist=hist, nbr_hist=nbr_hist)


def _draw_per_id(rng, ids: Array, sample=jax.random.uniform, shape=()) -> Array:
    """One draw of `sample` (of `shape`) per id, the same for the same id wherever it sits in the batch."""
    return jax.vmap(lambda i: sample(jax.random.fold_in(rng, i), shape))(ids)


# the lateral classes keep, left, right as seen in the mirror
_MIRROR_LAT = [0, 2, 1]


def mirror_draw(rng, batch) -> Array:
    """[B] True for the scenes that are mirrored: one draw per sample index, so that the
    choice does not depend on where the batch put the scene (or on the device layout)."""
    return _draw_per_id(rng, batch.sample_index) < 0.5


def mirror_batch(batch, flip: Array):
    """The batch with the scenes where `flip` [B] is set mirrored across the target's lane:
    lateral positions negated, grid columns swapped (left lane <-> right lane), and the
    maneuver label's left and right lane changes swapped. Mirroring twice is the identity."""
    nbr_flip = jnp.concatenate([flip, jnp.zeros((1,), bool)])[jnp.clip(batch.nbr_scene, 0, flip.shape[0])]
    col, row = batch.nbr_cell // GRID_ROWS, batch.nbr_cell % GRID_ROWS
    cell = jnp.where(nbr_flip & (batch.nbr_cell < N_CELLS), (GRID_COLS - 1 - col) * GRID_ROWS + row,
                     batch.nbr_cell).astype(batch.nbr_cell.dtype)  # AHEAD_CELL has no side
    lat, lon = maneuver_classes(batch.maneuver)
    mirrored = N_LAT * lon + jnp.asarray(_MIRROR_LAT)[lat]
    maneuver = jnp.where(flip, mirrored, batch.maneuver).astype(batch.maneuver.dtype)
    return batch._replace(hist=_neg_lateral(batch.hist, flip), fut=_neg_lateral(batch.fut, flip),
                          nbr_hist=_neg_lateral(batch.nbr_hist, nbr_flip),
                          nbr_cell=cell, maneuver=maneuver)


def _neg_lateral(a: Array, flip: Array) -> Array:
    """a [R, T, C] with the lateral coordinate (channel 0) negated in the rows where flip [R] is set."""
    return jnp.asarray(a).at[..., 0].multiply(jnp.where(flip, -1.0, 1.0).astype(a.dtype)[:, None])


def mirror_output(out: Array, flip: Array | None) -> Array:
    """A prediction [B, 25, 2 or 5] of mirrored scenes mirrored back: the lateral mean and,
    with the Gaussian head, the correlation change sign."""
    if flip is None:
        return out
    out = _neg_lateral(out, flip)
    return out.at[..., 4].multiply(jnp.where(flip, -1.0, 1.0).astype(out.dtype)[:, None]) if out.shape[-1] == 5 else out


def decoder_future(raw: Array, cv: Array | None, scale: Array, cfg: ModelConfig) -> Array:
    """Positions [R, 25, 2] in feet (with the Gaussian head also the deviations and the
    correlation, [R, 25, 5]) from the decoder's raw output; `cv` is the constant-velocity
    extrapolation that the CV_OUTPUTS correct."""
    out = raw[..., :2]
    if cfg.output == "position":
        out = out * scale
    elif cfg.output == "cv_acceleration":  # velocity changes per 0.2 s step: a hundredth of the scale
        out = jnp.cumsum(jnp.cumsum(out * (scale / 100.0), axis=1), axis=1)
    else:
        out = jnp.cumsum(out * (scale / 10.0), axis=1)  # steps of 0.2 s: a tenth of the scale
    if cfg.output in CV_OUTPUTS:
        out = out + cv
    if cfg.head != "gaussian":
        return out
    # deviations of the order of a step's scale at zero output; rho strictly inside (-1, 1)
    sigma = jnp.exp(jnp.clip(raw[..., 2:4], -8.0, 8.0)) * (scale / 10.0)
    rho = 0.99 * jnp.tanh(raw[..., 4:5])
    return jnp.concatenate([out, sigma, rho], axis=-1)


def encoder_input(hist: Array, scale: Array, kind: str, nbr_scene: Array | None = None) -> Array:
    """Per-point encoder input [V, T, 2 or 4] from histories [V, T, 2] in feet: the targets,
    then (with `nbr_scene`, the scene of each further row) their neighbours.

    "position": the scaled positions; "position_velocity": also the scaled displacement
    since the previous point (0 at the first point), times 10 so that it is of order one;
    "position_relative_velocity": the same, but a neighbour's displacement minus its target's;
    "position_target_velocity": the target's displacement, zeros for the neighbours.
    """
    x = hist / scale
    if kind == "position":
        return x
    d = jnp.concatenate([jnp.zeros_like(x[:, :1]), x[:, 1:] - x[:, :-1]], axis=1) * 10.0
    if kind != "position_velocity" and nbr_scene is not None:
        b = hist.shape[0] - nbr_scene.shape[0]
        own, nbr = d[:b], d[b:]
        if kind == "position_relative_velocity":
            nbr = nbr - own[jnp.minimum(nbr_scene, b - 1)]  # padding rows: any target
        else:  # "position_target_velocity"
            nbr = jnp.zeros_like(nbr)
        d = jnp.concatenate([own, nbr])
    return jnp.concatenate([x, d], axis=-1)

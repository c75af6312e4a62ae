"""The train step: state, loss, optimiser and schedule, and batch-norm statistics.

`make_train_step` jits one step of the whole model (forward, hand-written LSTM backward
passes, clipping, Adam, the parameter average); `make_bn_recompute` gives the population
batch-norm statistics that evaluation uses.
"""

from __future__ import annotations

from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax

from gisnet_jax.data.protocol import T_FUT
from gisnet_jax.evaluate import FT_TO_M, gaussian_terms
from gisnet_jax.models.gisnet import maneuver_classes
from gisnet_jax.models.layers import psum_as_one
from gisnet_jax.config import TrainConfig

__all__ = ["TrainState", "init_state", "start_from", "eval_variables", "masked_mse", "step_weights", "weighted_nll",
           "make_train_step", "make_bn_recompute", "learning_rate", "make_optimizer"]


@flax.struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    ema_params: Any  # average of `params` that is evaluated and saved; {} when the average is off
    batch_stats: Any
    opt_state: Any
    rng: jax.Array  # raw uint32[2] key; per-step keys are fold_in(rng, step)
    # mats-gan: the discriminator's {"params", "opt_state"} (gisnet_jax/training/adversarial.py); {} otherwise
    adversary: Any = flax.struct.field(default_factory=dict)


def init_state(model, tx, example_batch, seed: int, ema: float = 0.0) -> TrainState:
    rng = jax.random.PRNGKey(seed)
    p_rng, d_rng = jax.random.split(rng)
    variables = jax.jit(lambda r, b: model.init(r, b, train=False))({"params": p_rng, "dropout": d_rng},
                                                                     example_batch)
    params = variables.get("params", {})
    ema_params = jax.tree.map(jnp.copy, params) if ema > 0 else {}
    adversary = {}
    if getattr(model, "policy", False) and model.gail:  # gail_gru's discriminator
        from gisnet_jax.training.imitation import init_adversary as init_policy_adversary

        adversary = init_policy_adversary(jax.random.fold_in(rng, 2))
    if getattr(model, "adversarial", False):  # mats-gan's discriminator, with its own optimiser state
        from gisnet_jax.training.adversarial import init_adversary

        adversary = init_adversary(model, tx, jax.random.fold_in(rng, 2))
    return TrainState(step=jnp.array(0, jnp.int32), params=params, ema_params=ema_params,
                      batch_stats=variables.get("batch_stats", {}), opt_state=tx.init(params),
                      rng=jax.random.fold_in(rng, 1), adversary=adversary)


def start_from(state: TrainState, variables: dict, tx) -> TrainState:
    """`state` at step 0 with `variables`' parameters and batch-norm statistics (its average,
    when it keeps one, starts at them too) and a fresh optimiser state."""
    params = jax.tree.map(jnp.asarray, variables["params"])
    ema_params = jax.tree.map(jnp.copy, params) if jax.tree.leaves(state.ema_params) else {}
    return state.replace(params=params, ema_params=ema_params, opt_state=tx.init(params),
                         batch_stats=jax.tree.map(jnp.asarray, variables["batch_stats"]))


def eval_variables(state: TrainState) -> dict:
    """The variables that are evaluated, saved as best and used for inference."""
    return {"params": state.ema_params if jax.tree.leaves(state.ema_params) else state.params,
            "batch_stats": state.batch_stats}


def masked_mse(pred, batch):
    """Mean squared error (ft^2) over valid future steps of real scenes."""
    mask = batch.fut_mask & batch.sample_mask[:, None]
    err = jnp.sum((pred[..., :2] - batch.fut) ** 2, -1)  # the means, for a Gaussian head
    return jnp.sum(jnp.where(mask, err, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def step_weights(power: float) -> jax.Array | None:
    """Per-future-step loss weights proportional to (k + 1)^-power for steps k = 0 .. 24,
    scaled to a mean of 1; None for power 0 (every step alike, the paper's loss)."""
    if power == 0:
        return None
    w = jnp.arange(1, T_FUT + 1, dtype=jnp.float32) ** -power
    return w / jnp.mean(w)


def weighted_nll(nll, pred, mask, beta: float = 0.0, axis: str | None = None):
    """The NLL summed over the entries of `mask`; with beta > 0, beta-NLL (Seitzer et al.,
    ICLR 2022): each entry weighed by stop_gradient(sigma_x sigma_y sqrt(1 - rho^2))^beta, the
    square root of its covariance's determinant to the power beta, over the mean weight of
    the batch's entries (summed across `axis` under shard_map, so that a split batch weighs as
    the whole one).

    Plain NLL (beta 0) divides each squared error by the predicted variance, so the means of
    the uncertain, hard samples learn least, and those dominate RMSE. At beta = 1 and equal
    sigmas with rho = 0 the means get the squared error's gradient; the weights take no
    gradient, so each entry's likelihood optimum (its sigma) is unchanged."""
    if beta == 0:
        return jnp.sum(jnp.where(mask, nll, 0.0))
    area = pred[..., 2] * pred[..., 3] * jnp.sqrt(1.0 - pred[..., 4] ** 2)
    w = jnp.where(mask, jax.lax.stop_gradient(area) ** beta, 0.0)
    total, count = jnp.sum(w), jnp.sum(mask).astype(w.dtype)
    if axis is not None:
        total, count = jax.lax.psum(total, axis), jax.lax.psum(count, axis)
    mean_w = jnp.maximum(total, 1e-30) / jnp.maximum(count, 1.0)
    return jnp.sum(jnp.where(mask, w * nll, 0.0)) / mean_w


def maneuver_cross_entropy(out: dict, batch):
    """(summed cross-entropy of the lateral and the longitudinal class, number of real scenes)."""
    lat, lon = maneuver_classes(batch.maneuver)
    ce = -(jnp.take_along_axis(out["lat_logp"], lat[:, None], -1)[:, 0]
           + jnp.take_along_axis(out["lon_logp"], lon[:, None], -1)[:, 0])
    real = batch.sample_mask
    return jnp.sum(jnp.where(real, ce, 0.0)), jnp.sum(real).astype(ce.dtype)


def make_train_step(model, tx, ema: float = 0.0, nll_from: int | None = None, weights=None,
                    maneuver_weight: float = 1.0, nll_beta: float = 0.0, mesh=None, total_steps: int | None = None):
    """train_step(state, batch) -> (state, metrics); jitted, donating the state. With `mesh`,
    the batch is split across its devices (see `_sharded_train_step`); `model` must then be
    built with the mesh's axis name.

    The loss is the masked MSE of the (mean) positions; for a Gaussian head from step
    `nll_from` on, the negative log-likelihood. `weights` (from `step_weights`, None: all
    equal) weigh each future step's term of the loss; the reported loss stays the plain MSE.
    With maneuvers, the classification loss is added times `maneuver_weight`. With ema > 0
    the state also keeps an exponential moving average of the parameters, with decay
    min(ema, (1 + step) / (10 + step)) so that early steps are not averaged in for long.
    """

    if getattr(model, "policy", False):  # bc_gru, gail_gru: `total_steps` places gail_gru's phases
        from gisnet_jax.training.imitation import make_policy_train_step

        return make_policy_train_step(model, tx, ema, total_steps or 1, mesh)
    if getattr(model, "adversarial", False):
        from gisnet_jax.training.adversarial import make_gan_train_step

        return make_gan_train_step(model, tx, ema, weights, mesh)
    if mesh is not None:
        return _sharded_train_step(model, tx, ema, mesh, nll_from, weights, maneuver_weight, nll_beta)

    def train_step(state: TrainState, batch):
        rng = jax.random.fold_in(state.rng, state.step)
        (_, sums), grads = _loss_and_grads(model, state, rng, batch, nll_from, weights, maneuver_weight, nll_beta)
        return _apply_gradients(state, tx, ema, sums, jax.tree.map(lambda g: g / grad_count(sums), grads))

    return jax.jit(train_step, donate_argnums=0)


def _sharded_train_step(model, tx, ema: float, mesh, nll_from: int | None, weights, maneuver_weight: float,
                        nll_beta: float):
    """The step with the batch split across the devices of `mesh` (leading axis of every
    batch leaf: one device part each). `model` must be built with the mesh's axis name, so
    that batch norm and dropout see the global batch. The loss sums, valid-step counts and
    gradients are summed across devices before the mean: the step is that of the global
    batch, to float tolerance."""
    from jax.sharding import PartitionSpec as P

    from gisnet_jax.training.sharding import AXIS

    def local(state, rng, batch):
        batch = jax.tree.map(lambda x: x[0], batch)
        (_, sums), grads = _loss_and_grads(model, state, rng, batch, nll_from, weights, maneuver_weight, nll_beta,
                                           axis=AXIS)
        stats = sums.pop("batch_stats")
        sums, grads = psum_as_one((sums, grads), AXIS)
        return {**sums, "batch_stats": stats}, jax.tree.map(lambda g: g / grad_count(sums), grads)

    # check_vma=False: gradients of the replicated parameters are not summed implicitly; the
    # explicit psum above is the only reduction (see docs: a doubled gradient otherwise)
    sharded = jax.shard_map(local, mesh=mesh, in_specs=(P(), P(), P(AXIS)), out_specs=(P(), P()), check_vma=False)

    def train_step(state: TrainState, batch):
        sums, grads = sharded(state, jax.random.fold_in(state.rng, state.step), batch)
        return _apply_gradients(state, tx, ema, sums, grads)

    return jax.jit(train_step, donate_argnums=0)


def grad_count(sums: dict):
    """What the summed loss's gradient is divided by: the valid future steps of the targets, or
    of every vehicle for a model that predicts them all."""
    return sums.get("grad_count", sums["count"])


def _loss_and_grads(model, state: TrainState, rng, batch, nll_from: int | None, weights=None,
                    maneuver_weight: float = 1.0, nll_beta: float = 0.0, axis: str | None = None, extra=None):
    """(summed loss, sums), and the gradient of the summed loss: sums holds the squared error
    (ft^2) and, for a Gaussian head, the NLL over valid future steps, their count and the new
    batch-norm statistics. With `weights` the squared error weighs each future step by its
    weight (the NLL does not); the sums stay unweighted. `extra(out)` -> (a summed loss term,
    sums of its own), added (mats-gan's adversarial term)."""

    def loss_fn(p):
        return loss_of_output(*forward(model, state, p, rng, batch), state, batch, nll_from, weights,
                              maneuver_weight, nll_beta, axis, extra)

    return jax.value_and_grad(loss_fn, has_aux=True)(state.params)


def forward(model, state: TrainState, params, rng, batch):
    """(output, batch-norm updates) of the model in training mode with `params`."""
    return model.apply({"params": params, "batch_stats": state.batch_stats}, batch, train=True,
                       rngs={"dropout": rng}, mutable=["batch_stats"])


def loss_of_output(out, updates, state: TrainState, batch, nll_from: int | None, weights=None,
                   maneuver_weight: float = 1.0, nll_beta: float = 0.0, axis: str | None = None, extra=None):
    """(summed loss, sums) of a training-mode output (see `_loss_and_grads`)."""
    pred = out["pred"] if isinstance(out, dict) else out
    mask = batch.fut_mask & batch.sample_mask[:, None]
    total = lambda x: jnp.sum(jnp.where(mask, x, 0.0))
    sq_err_of = lambda p, fut: jnp.sum((p[..., :2] - fut) ** 2, -1)  # of the (mean) positions
    sq_err = lambda p: sq_err_of(p, batch.fut)
    sse = total(sq_err(pred))
    sums = {"sse": sse, "count": jnp.maximum(jnp.sum(mask), 1).astype(sse.dtype),
            "batch_stats": updates.get("batch_stats", state.batch_stats)}

    weighted = lambda se, mask: jnp.sum(jnp.where(mask, se if weights is None else weights * se, 0.0))

    def phase_loss(pred, mask):  # the summed loss of the current phase over `mask`
        loss = weighted(sq_err(pred), mask)
        if nll_from is None:
            return loss, None
        nll = gaussian_terms(pred, batch.fut)[0]
        # the step weights balance squared metres, which grow with the horizon; the NLL is
        # in log units and is not reweighed (weighed, the last steps' sigma barely learned)
        return jnp.where(state.step >= nll_from, weighted_nll(nll, pred, mask, nll_beta, axis), loss), nll

    loss, nll = phase_loss(pred, mask)
    if nll is not None:
        sums["nll"] = total(nll)
    if isinstance(out, dict) and "nbr_pred" in out:  # every vehicle of the scene (mats): each like a target
        nbr_mask = batch.nbr_fut_mask & batch.nbr_mask[:, None]
        nbr_se = sq_err_of(out["nbr_pred"], batch.nbr_fut)
        loss = loss + weighted(nbr_se, nbr_mask)
        sums["nbr_sse"] = jnp.sum(jnp.where(nbr_mask, nbr_se, 0.0))
        sums["nbr_count"] = jnp.sum(nbr_mask).astype(sse.dtype)
        sums["grad_count"] = sums["count"] + sums["nbr_count"]  # the gradient: the mean over every vehicle
    if isinstance(out, dict) and "pred_likeliest" in out:
        # the most likely mode's branch too, on the samples where it is not the labelled one
        loss = loss + phase_loss(out["pred_likeliest"], mask & out["likeliest_differs"][:, None])[0]
    if isinstance(out, dict) and "lat_logp" in out:  # maneuvers: the classification loss, in both phases
        sums["maneuver_ce"], sums["scenes"] = maneuver_cross_entropy(out, batch)
        # per scene it weighs as much as the mean loss of one future step (CS-LSTM adds
        # the mean cross-entropy to the mean NLL), times maneuver_weight; the gradient is
        # divided by the step count
        loss = loss + maneuver_weight * T_FUT * sums["maneuver_ce"]
    if extra is not None:
        term, more = extra(out)
        loss = loss + term
        sums.update(more)
    return loss, sums


def _apply_gradients(state: TrainState, tx, ema: float, sums: dict, grads):
    """The optimiser and average update from mean gradients; metrics from the sums."""
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    if ema > 0:
        t = state.step.astype(jnp.float32)
        d = jnp.minimum(ema, (1.0 + t) / (10.0 + t))
        ema_params = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, state.ema_params, params)
    else:
        ema_params = state.ema_params
    mse = sums["sse"] / sums["count"]
    metrics = {"loss": mse, "rmse_m": jnp.sqrt(mse) * FT_TO_M, "grad_norm": optax.tree.norm(grads)}
    if "nll" in sums:
        metrics["nll"] = sums["nll"] / sums["count"]
    if "nbr_sse" in sums:
        metrics["nbr_loss"] = sums["nbr_sse"] / jnp.maximum(sums["nbr_count"], 1.0)
    if "maneuver_ce" in sums:
        metrics["maneuver_ce"] = sums["maneuver_ce"] / jnp.maximum(sums["scenes"], 1.0)
    return state.replace(step=state.step + 1, params=params, ema_params=ema_params,
                         batch_stats=sums["batch_stats"], opt_state=opt_state), metrics


def make_bn_recompute(model):
    """Population batch-norm statistics for the current parameters ("precise BN").

    The running averages that training keeps lag behind parameters that move quickly, and
    eval mode then normalises with stale statistics. Before every evaluation and checkpoint
    the statistics are recomputed over fixed training batches with the parameters frozen:
    the mean of the batch means and the total variance.
    """

    @jax.jit
    def batch_moments(variables, batch):
        zeros = jax.tree.map(jnp.zeros_like, variables["batch_stats"])
        _, upd = model.apply({**variables, "batch_stats": zeros}, batch, train=True, mutable=["batch_stats"],
                             rngs={"dropout": jax.random.PRNGKey(0)})
        return upd["batch_stats"]

    def recompute(variables, batches, momentum: float = 0.9):
        if not batches or not jax.tree.leaves(variables.get("batch_stats", {})):
            return variables.get("batch_stats", {})
        # with zero running statistics, one train-mode pass leaves (1 - momentum) * batch moment
        moments = [jax.tree.map(lambda x: x / (1.0 - momentum), batch_moments(variables, b)) for b in batches]
        stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *moments)

        def population(node):
            if set(node) == {"mean", "var"}:
                m, v = node["mean"], node["var"]
                return {"mean": m.mean(0), "var": (v + m ** 2).mean(0) - m.mean(0) ** 2}
            return {k: population(x) for k, x in node.items()}

        return population(stacked)

    return recompute


def learning_rate(config: TrainConfig, total_steps: int):
    """The learning rate as a function of the step (an optax schedule) or a constant."""
    if config.schedule == "constant":
        return config.lr
    warm = min(config.warmup_steps, max(total_steps - 1, 0))  # "cosine"
    lr = config.lr
    return optax.warmup_cosine_decay_schedule(0.0 if warm else lr, lr, warm, max(total_steps, warm + 1),
                                              lr * config.lr_end_frac)


def make_optimizer(config: TrainConfig, total_steps: int | None = None):
    """Global-norm clipping, then Adam (AdamW with weight_decay > 0) at the schedule's rate.

    `total_steps` is where the schedule ends (default: `config.max_steps`)."""
    lr = learning_rate(config, total_steps or config.max_steps or 1)
    opt = optax.adamw(lr, weight_decay=config.weight_decay) if config.weight_decay > 0 else optax.adam(lr)
    return optax.chain(optax.clip_by_global_norm(config.clip_norm), opt)

"""The model blocks against the paper's equations, and the invariances batching must keep."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from conftest import jit_init, small_batch
from gisnet_jax.data.batching import Batch
from gisnet_jax.models import GCN, MODEL_NAMES, create_model, model_config
from gisnet_jax.models.factory import is_trainable
from gisnet_jax.config import TrainConfig
from gisnet_jax.training import init_state, make_optimizer, make_train_step, masked_mse

TRAINABLE = [m for m in MODEL_NAMES if m != "cv"]
# the driving policies' generic checks (ten closed-loop rollouts each, a minute of the tier on
# 2 cores) run in the full suite only; tests/test_replay.py covers them in both tiers
MODEL_PARAMS = [pytest.param(m, marks=pytest.mark.slow) if m in ("bc_gru", "gail_gru") else m for m in MODEL_NAMES]


def _vars(model, batch, seed=0):
    return jit_init(model, {"params": jax.random.PRNGKey(seed), "dropout": jax.random.PRNGKey(1)}, batch, train=False)


def _random_graph_batch(rng, b, max_k, feat=5):
    ks = rng.integers(0, max_k + 1, size=b)
    n = int(ks.sum()) + 3  # three padding slots
    scene = np.full(n, b, np.int32)
    scene[: ks.sum()] = np.repeat(np.arange(b), ks)
    mask = np.arange(n) < ks.sum()
    xt = rng.normal(size=(b, feat)).astype(np.float32)
    xn = rng.normal(size=(n, feat)).astype(np.float32)
    return ks, xt, xn, scene, mask


def _dense_gcn(x, a_hat, weights, norm="symmetric", readout="node"):
    """Node 0 (the target) of the dense GCN; with readout "neighbours" its own term left out of
    the last layer's sum, the operator's entries as they were; with "node_with_neighbours"
    zeros for a target alone."""
    d = a_hat.sum(1)
    op = a_hat / np.sqrt(np.outer(d, d)) if norm == "symmetric" else a_hat / d[:, None]
    h = x
    for i, w in enumerate(weights):
        last = op.copy()
        if i == len(weights) - 1 and readout == "neighbours":
            last[0, 0] = 0.0
        h = last @ h @ w
        if i < len(weights) - 1:
            h = np.maximum(h, 0.0)
    return np.zeros_like(h) if readout == "node_with_neighbours" and len(x) == 1 else h


@pytest.mark.parametrize("graph,norm,readout", [("star", "symmetric", "node"), ("star", "mean", "node"),
                                                ("star", "symmetric", "neighbours"), ("star", "mean", "neighbours"),
                                                ("star", "symmetric", "node_with_neighbours"),
                                                ("full", "symmetric", "node"), ("self", "symmetric", "node")])
@pytest.mark.parametrize("layers", [1, 2, 3])
def test_gcn_equals_dense_formula(graph, norm, readout, layers):
    """The paper's eq. 6 (D^-1/2 (A+I) D^-1/2 H W), or with --gcn-norm mean D^-1 (A+I) H W
    (with --graph full A + I is all ones, with --graph self A = 0),
    scene by scene against dense matrices; with --gcn-readout neighbours the target's own term
    is left out of the last layer, so that a target without neighbours gets zeros, and with
    node_with_neighbours such a target alone gets zeros."""
    rng = np.random.default_rng(layers)
    b = 6
    ks, xt, xn, scene, mask = _random_graph_batch(rng, b, 9)
    if readout != "node":
        ks[0] = 0  # a target without neighbours: x_info is zero
        scene[scene == 0] = b
        mask = mask & (scene < b)
    gcn = GCN(layers=layers, width=7, graph=graph, norm=norm, readout=readout)
    v = gcn.init(jax.random.PRNGKey(0), xt, xn, np.ones(b, bool), scene, mask)
    out = np.asarray(gcn.apply(v, xt, xn, np.ones(b, bool), scene, mask))
    ws = [np.asarray(v["params"][f"w{i}"]["kernel"]) for i in range(layers)]
    for s in range(b):
        x = np.concatenate([xt[s:s + 1], xn[(scene == s) & mask]])
        n = len(x)
        if graph == "star":
            a = np.zeros((n, n))
            a[0, 1:] = a[1:, 0] = 1.0
            a_hat = a + np.eye(n)
        elif graph == "self":  # no edges: the target's own encoding alone
            a_hat = np.eye(n)
        else:
            a_hat = np.ones((n, n))
        np.testing.assert_allclose(out[s], _dense_gcn(x, a_hat, ws, norm, readout)[0], rtol=2e-5, atol=2e-5)
    if readout != "node":
        np.testing.assert_array_equal(out[0], 0.0)
        assert np.abs(out[ks > 0]).min(axis=1).max() > 0.0


def test_mean_gcn_norm_gives_a_crowd_of_like_vehicles_the_output_of_one():
    """With --gcn-norm mean a scene whose vehicles all carry one encoding gets the same x_info
    however many they are; with the paper's symmetric form the output grows with their number."""
    feat, b = 5, 3
    x = np.random.default_rng(0).normal(size=(1, feat)).astype(np.float32)
    xt = np.repeat(x, b, 0)
    ks = np.array([1, 4, 16])
    scene = np.repeat(np.arange(b), ks).astype(np.int32)
    xn = np.repeat(x, len(scene), 0)
    mask = np.ones(len(scene), bool)
    outs = {}
    for norm in ("mean", "symmetric"):
        gcn = GCN(layers=2, width=7, norm=norm)
        v = gcn.init(jax.random.PRNGKey(0), xt, xn, np.ones(b, bool), scene, mask)
        outs[norm] = np.asarray(gcn.apply(v, xt, xn, np.ones(b, bool), scene, mask))
    np.testing.assert_allclose(outs["mean"][1:], np.repeat(outs["mean"][:1], b - 1, 0), rtol=1e-5, atol=1e-6)
    norms = np.linalg.norm(outs["symmetric"], axis=1)
    assert norms[0] < norms[1] < norms[2]


def test_gcn_norm_is_recorded_only_where_a_star_graph_propagates():
    assert model_config("gisnet", gcn_norm="mean").gcn_norm == "mean"
    assert model_config("gisnet", gcn_norm="mean", graph="full").gcn_norm == "symmetric"  # a mean already
    assert model_config("cs_lstm", gcn_norm="mean").gcn_norm == "symmetric"  # no GCN
    with pytest.raises(ValueError, match="--model.gcn_norm: unknown value"):
        model_config("gisnet", gcn_norm="row")
    assert model_config("gisnet", gcn_readout="neighbours").gcn_readout == "neighbours"
    assert model_config("gisnet", gcn_readout="neighbours", graph="full").gcn_readout == "node"
    assert model_config("cs_lstm", gcn_readout="neighbours").gcn_readout == "node"
    with pytest.raises(ValueError, match="--model.gcn_readout: unknown value"):
        model_config("gisnet", gcn_readout="all")
    assert model_config("gisnet", gcn_target_encoder="neighbour").gcn_target_encoder == "neighbour"
    for name, kw in (("gisnet", {"nbr_encoder": "shared"}), ("cs_lstm", {}), ("v_lstm", {})):  # nothing to choose
        assert model_config(name, gcn_target_encoder="neighbour", **kw).gcn_target_encoder == "target"
    with pytest.raises(ValueError, match="--model.gcn_target_encoder: unknown value"):
        model_config("gisnet", gcn_target_encoder="both")


def _pred(out):
    """The targets' prediction of a model's output (mats: a dict that also holds the neighbours')."""
    return out["pred"] if isinstance(out, dict) else out


def _pad_batch(b: Batch, extra_nbrs: int, extra_scenes: int) -> Batch:
    B = b.hist.shape[0]
    B2 = B + extra_scenes
    pad = lambda a, k, v=0: np.concatenate([a, np.full((k,) + a.shape[1:], v, a.dtype)])
    scene = np.where(b.nbr_mask, b.nbr_scene, B2)
    return Batch(pad(b.hist, extra_scenes, 3.0), pad(b.fut, extra_scenes, 7.0), pad(b.fut_mask, extra_scenes, True),
                 pad(b.sample_mask, extra_scenes, False), pad(b.nbr_hist, extra_nbrs, 5.0),
                 pad(b.nbr_cell, extra_nbrs, 4), pad(scene, extra_nbrs, B2), pad(b.nbr_mask, extra_nbrs, False),
                 pad(b.sample_index, extra_scenes, -1), pad(b.maneuver, extra_scenes, 5),
                 pad(b.nbr_fut, extra_nbrs, 9.0), pad(b.nbr_fut_mask, extra_nbrs, True), pad(b.road, extra_scenes, 1.0),
                 pad(b.dims, extra_scenes, 20.0), pad(b.nbr_dims, extra_nbrs, 20.0),
                 pad(b.markings, extra_scenes, 2.0))


@pytest.mark.parametrize("name", MODEL_PARAMS)
def test_padding_changes_no_output_and_no_gradient(name, prepared):
    b = small_batch(prepared[0], 8)
    bp = _pad_batch(b, 17, 5)
    cfg = model_config(name) if name == "cv" else model_config(name, dropout=0.0)
    model = create_model(cfg)
    v = _vars(model, b)
    f = jax.jit(lambda v, x: _pred(model.apply(v, x, train=False)))
    np.testing.assert_allclose(f(v, bp)[:8], f(v, b), rtol=1e-5, atol=1e-4)
    if not is_trainable(cfg):
        return

    # train mode: batch statistics over real scenes only
    def loss(p, x):  # with the neighbours' futures, for a model that predicts them (mats)
        out = model.apply({**v, "params": p}, x, train=True, mutable=["batch_stats"], rngs={"dropout": jax.random.PRNGKey(3)})[0]
        nbr = 0.0
        if isinstance(out, dict) and "nbr_pred" in out:
            m = x.nbr_fut_mask & x.nbr_mask[:, None]
            nbr = jnp.sum(jnp.where(m, jnp.sum((out["nbr_pred"] - x.nbr_fut) ** 2, -1), 0.0)) / jnp.maximum(m.sum(), 1)
        return masked_mse(_pred(out), x) + nbr, _pred(out)

    g = jax.jit(jax.grad(loss, has_aux=True))
    (ga, pa), (gb, pb) = g(v["params"], b), g(v["params"], bp)
    np.testing.assert_allclose(pb[:8], pa, rtol=1e-5, atol=1e-4)
    scale = max(float(np.abs(x).max()) for x in jax.tree.leaves(ga))
    for x, y in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        # the same sums in another order: float32 rounding only
        np.testing.assert_allclose(y, x, rtol=1e-3, atol=1e-5 * scale)


@pytest.mark.parametrize("name", ["gisnet", "cs_lstm", "s_lstm", "nls_lstm"])
def test_neighbour_order_does_not_matter(name, prepared):
    b = small_batch(prepared[0], 8)
    model = create_model(model_config(name))
    v = _vars(model, b)
    perm = np.random.default_rng(0).permutation(len(b.nbr_cell))
    bq = b._replace(nbr_hist=b.nbr_hist[perm], nbr_cell=b.nbr_cell[perm], nbr_scene=b.nbr_scene[perm],
                    nbr_mask=b.nbr_mask[perm])
    np.testing.assert_allclose(model.apply(v, bq), model.apply(v, b), rtol=1e-5, atol=1e-4)
    if name == "gisnet":  # the GCN branch alone, too
        gcn_out = lambda x: model.apply(v, x, capture_intermediates=lambda m, _: isinstance(m, GCN))[1]
        ia = jax.tree.leaves(gcn_out(b))[0]
        ib = jax.tree.leaves(gcn_out(bq))[0]
        np.testing.assert_allclose(ia, ib, rtol=1e-5, atol=1e-5)
    # and the social branch does see the cells: moving neighbours to other cells changes the output
    if name != "gisnet":
        moved = b._replace(nbr_cell=(b.nbr_cell + 13) % 39)
        assert not np.allclose(model.apply(v, moved), model.apply(v, b), atol=1e-4)


def _scene(b: Batch, s: int, budget: int = 39) -> Batch:
    sel = np.flatnonzero(b.nbr_mask & (b.nbr_scene == s))
    k = len(sel)
    idx = np.r_[sel, np.zeros(budget - k, int)]
    m = np.arange(budget) < k
    return Batch(b.hist[s:s + 1], b.fut[s:s + 1], b.fut_mask[s:s + 1], b.sample_mask[s:s + 1],
                 np.where(m[:, None, None], b.nbr_hist[idx], 0.0), np.where(m, b.nbr_cell[idx], 0).astype(np.int32),
                 np.where(m, 0, 1).astype(np.int32), m, b.sample_index[s:s + 1], b.maneuver[s:s + 1],
                 np.where(m[:, None, None], b.nbr_fut[idx], 0.0), m[:, None] & b.nbr_fut_mask[idx], b.road[s:s + 1],
                 b.dims[s:s + 1], np.where(m[:, None], b.nbr_dims[idx], 1.0), b.markings[s:s + 1])


@pytest.mark.parametrize("name", MODEL_PARAMS)
def test_batched_equals_vmap_and_loop_over_scenes(name, prepared):
    b = small_batch(prepared[0], 8)
    model = create_model(model_config(name))
    v = _vars(model, b)
    apply = jax.jit(lambda v, x: _pred(model.apply(v, x)))
    batched = np.asarray(apply(v, b))
    scenes = [_scene(b, s) for s in range(8)]
    loop = np.concatenate([np.asarray(apply(v, sc)) for sc in scenes])
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *scenes)
    vmapped = np.asarray(jax.jit(jax.vmap(lambda sc: _pred(model.apply(v, sc))))(stacked))[:, 0]
    np.testing.assert_allclose(batched, loop, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(vmapped, loop, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("name", MODEL_PARAMS)
def test_eager_equals_jit(name, prepared):
    b = small_batch(prepared[0], 8)
    model = create_model(model_config(name))
    v = _vars(model, b)
    with jax.disable_jit():
        eager = np.asarray(_pred(model.apply(v, b)))
    np.testing.assert_allclose(jax.jit(lambda v, b: _pred(model.apply(v, b)))(v, b), eager, rtol=1e-5, atol=1e-4)


def test_second_batch_of_same_shapes_does_not_retrace(prepared):
    prep = prepared[0]
    b1, b2 = small_batch(prep, 8, budget=64), small_batch(prep, 8, budget=64, offset=8)
    model = create_model("gisnet")
    tx = make_optimizer(TrainConfig())
    state = init_state(model, tx, b1, 0)
    step = make_train_step(model, tx)
    state, _ = step(state, b1)
    state, _ = step(state, b2)
    assert step._cache_size() == 1


# Exact parameter counts of every named model at the default sizes (the neighbour models' own
# encoder for the neighbours' histories: 24,992 of them; the paper's shared one has none).
# x_traj (32) and the fuse layer (128) have no bias: batch norm follows them
_NO_BIAS = 32 + 128
PARAM_COUNTS = {"cv": 0, "v_lstm": 163_394 - _NO_BIAS, "s_lstm": 398_386 - _NO_BIAS, "cs_lstm": 238_642 - _NO_BIAS,
                "nls_lstm": 218_802 - _NO_BIAS, "gisnet": 255_026 - _NO_BIAS,
                # the U-Net's 16 and 32 channels on 64 + 3 inputs, a decoder of 64; mats-gan's decoder
                # also takes 16 noise inputs (16 * 4 * 64 weights); its discriminator is state, not params
                "mats": 108_178, "mats-gan": 108_178 + 16 * 4 * 64,
                # the driving policy: embedding 50 -> 64, a GRU of 64, the action mean and log std,
                # the value MLP; gail_gru's discriminator is state, not params
                "bc_gru": 28_421 + 64 * 64 + 64, "gail_gru": 28_421 + 64 * 64 + 64}
NBR_ENCODER_PARAMS = 4 * 32 + 32 + 4 * 64 * (32 + 64) + 4 * 64  # embedding 4 -> 32, LSTM 32 -> 64, one bias a gate


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_parameter_counts(name, prepared):
    v = _vars(create_model(name), small_batch(prepared[0], 8))
    assert sum(x.size for x in jax.tree.leaves(v.get("params", {}))) == PARAM_COUNTS[name]


def test_ablation_switches_change_the_model(prepared):
    b = small_batch(prepared[0], 8)
    count = lambda **kw: sum(x.size for x in jax.tree.leaves(_vars(create_model(model_config("gisnet", **kw)),
                                                                     b)["params"]))
    base = count()
    assert count(use_info=False) == PARAM_COUNTS["cs_lstm"]
    assert count(nbr_encoder="shared") == base - NBR_ENCODER_PARAMS
    assert count(enc_input="position") == base - 2 * 2 * 32  # each encoder embedding's two velocity inputs
    assert count(enc_input="position_velocity") == base
    assert count(gcn_layers=3) == base + 64 * 64
    assert count(gcn_width=32) != base
    assert count(use_traj=False) == base - 64 * 32 - 32 * 128  # x_traj (no bias) and its rows of the fuse layer
    assert count(graph="full") == base and count(decoder="autoregressive") == base + 2 * 4 * 128 - 0
    out = create_model(model_config("gisnet", graph="full")).apply(_vars(create_model(model_config(
        "gisnet", graph="full")), b), b)
    assert out.shape == (8, 25, 2)


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(ValueError, match="valid models: cv, v_lstm, s_lstm, cs_lstm, nls_lstm, gisnet"):
        model_config("transformer")
    with pytest.raises(ValueError, match="valid: star, full"):
        model_config("gisnet", graph="ring")


def test_cv_is_exact_on_constant_velocity():
    t = np.arange(-15, 26, dtype=np.float32)[None, :, None] * 0.2
    vel = np.array([[[1.5, 60.0]], [[-0.5, 20.0]], [[0.0, 0.0]]], np.float32)
    track = vel * t  # position 0 at t = 0
    b = Batch(track[:, :16], track[:, 16:], np.ones((3, 25), bool), np.ones(3, bool), np.zeros((1, 16, 2), np.float32),
              np.zeros(1, np.int32), np.full(1, 3, np.int32), np.zeros(1, bool), np.arange(3, dtype=np.int32),
              np.zeros(3, np.int32))
    out = create_model("cv").apply({}, b)
    np.testing.assert_allclose(out, track[:, 16:], atol=1e-3)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow)
                                  if n in ("s_lstm", "nls_lstm", "mats", "mats-gan") else n
                                  for n in TRAINABLE if n not in ("bc_gru", "gail_gru")])  # the lineage's other
# baselines: the full suite; the policies, trained on actions, have a cloning test of their own (test_replay.py)
def test_overfits_eight_scenes(name, prepared):
    b = small_batch(prepared[0], 8, moving=True)
    # the paper's output form: with the default CV residual these near-constant-velocity
    # scenes start close to the truth, and the test is of the networks' capacity
    model = create_model(model_config(name, dropout=0.0, output="displacement"))
    tx = optax.adam(3e-3)
    state = init_state(model, tx, b, 0)
    step = make_train_step(model, tx)
    first = None
    for i in range(100):
        state, m = step(state, b)
        assert np.isfinite(float(m["loss"])) and np.isfinite(float(m["grad_norm"]))
        first = first if first is not None else float(m["loss"])
    v = {"params": state.params, "batch_stats": state.batch_stats}
    final = float(masked_mse(_pred(model.apply(v, b, train=False)), b))
    assert final < 0.01 * first, (first, final)  # each model gets under 1e-3 of it


@pytest.mark.parametrize("unroll, bwd_unroll", [(1, 1), (True, 2)])  # each setting of each: 1 the default backward
def test_lstm_kernels_equal_autodiff_of_a_plain_scan(unroll, bwd_unroll, monkeypatch):
    """The hand-written backward passes give the plain scan's values and gradients."""
    from gisnet_jax.models import lstm

    monkeypatch.setattr(lstm, "UNROLL", unroll)
    monkeypatch.setattr(lstm, "BWD_UNROLL", bwd_unroll)
    rng = np.random.default_rng(0)
    normal = lambda *shape, s=1.0: jnp.asarray(rng.normal(size=shape).astype(np.float32) * s)
    xs, wx, wh, b = normal(16, 9, 5), normal(5, 32, s=0.5), normal(8, 32, s=0.3), normal(32, s=0.1)
    w = normal(9, 8)
    got = jax.jit(jax.value_and_grad(lambda *a: jnp.sum(lstm.lstm_final(*a) * w), argnums=(0, 1, 2, 3)))(xs, wx, wh, b)
    want = jax.value_and_grad(lambda *a: jnp.sum(lstm.lstm_final_reference(*a) * w), argnums=(0, 1, 2, 3))(xs, wx, wh, b)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-5)
    for a, r in zip(got[1], want[1]):
        np.testing.assert_allclose(a, r, rtol=1e-4, atol=1e-6)

    # groups in one recurrence (the targets' and the neighbours' encoders), one of them with
    # the encoders' embedding inside the loop: each as its own plain scan after the embedding
    groups = ((xs, None, wx, wh, b),
              (normal(16, 4, 3), (normal(3, 6), normal(6, s=0.5)), normal(6, 16, s=0.5), normal(4, 16, s=0.3),
               normal(16, s=0.1)))
    ws = (w, normal(4, 4))
    got = jax.jit(jax.value_and_grad(lambda g: sum(jnp.sum(h * v) for h, v in zip(lstm.lstm_final_groups(g), ws))))(
        groups)
    want = jax.value_and_grad(lambda g: sum(jnp.sum(h * v) for h, v in zip(
        lstm.lstm_final_groups_reference(g), ws)))(groups)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-5)
    for a, r in zip(jax.tree.leaves(got[1]), jax.tree.leaves(want[1])):
        np.testing.assert_allclose(a, r, rtol=1e-4, atol=1e-6)

    ge, whd, wd = normal(7, 24, s=0.5), normal(6, 24, s=0.3), normal(25, 7, 6)
    got = jax.jit(jax.value_and_grad(lambda *a: jnp.sum(lstm.lstm_repeat(*a, 25) * wd), argnums=(0, 1)))(ge, whd)
    want = jax.value_and_grad(lambda *a: jnp.sum(lstm.lstm_repeat_reference(*a, 25) * wd), argnums=(0, 1))(ge, whd)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-5)
    for a, r in zip(got[1], want[1]):
        np.testing.assert_allclose(a, r, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("name", ["gisnet", "cs_lstm"])
def test_optimised_model_equals_the_plain_autodiff_model(name, prepared, monkeypatch):
    """Loss, gradients and predictions of a whole model with the hand-written LSTM kernels
    equal those of the same model with plain-scan LSTMs differentiated by JAX."""
    from gisnet_jax.models import decoder, encoder, lstm

    b = small_batch(prepared[0], 8)
    model = create_model(model_config(name))
    variables = jit_init(model, {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, b)

    def run():
        def loss(params):
            pred, _ = model.apply({**variables, "params": params}, b, train=True, mutable=["batch_stats"],
                                  rngs={"dropout": jax.random.PRNGKey(2)})
            return masked_mse(pred, b)

        return jax.jit(jax.value_and_grad(loss))(variables["params"]), jax.jit(model.apply)(variables, b)

    (loss, grads), pred = run()
    monkeypatch.setattr(encoder, "lstm_final", lstm.lstm_final_reference)
    monkeypatch.setattr(encoder, "lstm_final_groups", lstm.lstm_final_groups_reference)
    monkeypatch.setattr(decoder, "lstm_repeat", lstm.lstm_repeat_reference)
    (loss_ref, grads_ref), pred_ref = run()
    np.testing.assert_allclose(loss, loss_ref, rtol=1e-4)
    np.testing.assert_allclose(pred, pred_ref, rtol=1e-4, atol=1e-4)
    # float order differs, so compare on the scale of the whole gradient (the fuse layer's bias
    # has a zero gradient in exact arithmetic: batch norm removes it)
    scale = max(float(jnp.max(jnp.abs(r))) for r in jax.tree.leaves(grads_ref))
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        r = dict(jax.tree_util.tree_leaves_with_path(grads_ref))[path]
        np.testing.assert_allclose(g, r, rtol=1e-3, atol=1e-4 * scale, err_msg=jax.tree_util.keystr(path))


@pytest.mark.parametrize("name", ["cs_lstm", "gisnet"])
def test_a_separate_neighbour_encoder_is_the_shared_one_with_its_own_weights(name, prepared):
    """--nbr-encoder separate (the default): the neighbours' histories go through an LSTM of their own. Given
    the target encoder's weights it is the paper's shared encoder, to the bit; its own weights
    reach the output through the neighbours only, and the target's encoder takes no gradient
    from the neighbour branches in cs_lstm."""
    b = small_batch(prepared[0], 8)
    shared, separate = (create_model(model_config(name, nbr_encoder=kind)) for kind in ("shared", "separate"))
    v = _vars(separate, b)
    p = v["params"]
    assert jax.tree.map(jnp.shape, p["nbr_encoder"]) == jax.tree.map(jnp.shape, p["encoder"])
    tied = {**v, "params": {**p, "nbr_encoder": p["encoder"]}}
    np.testing.assert_array_equal(separate.apply(tied, b), shared.apply(tied, b))
    other = {**v, "params": {**p, "nbr_encoder": jax.tree.map(lambda x: 2.0 * x, p["nbr_encoder"])}}
    assert np.abs(np.asarray(separate.apply(v, b)) - np.asarray(separate.apply(other, b))).max() > 1e-4
    no_nbrs = b._replace(nbr_mask=jnp.zeros_like(b.nbr_mask))
    np.testing.assert_array_equal(separate.apply(v, no_nbrs), separate.apply(other, no_nbrs))
    if name == "cs_lstm":  # with x_traj cut, the target's encoder reaches nothing; shared, it feeds the grid
        def grad_norm(model):
            cut = {**p, "x_traj": jax.tree.map(jnp.zeros_like, p["x_traj"])}
            loss = lambda enc: jnp.sum(model.apply({**v, "params": {**cut, "encoder": enc}}, b) ** 2)
            return max(float(jnp.abs(x).max()) for x in jax.tree.leaves(jax.grad(loss)(p["encoder"])))
        assert grad_norm(separate) == 0.0
        assert grad_norm(shared) > 0.0


def test_the_gcn_target_node_through_the_neighbour_encoder(prepared):
    """--gcn-target-encoder neighbour: the target's own graph node is encoded by the neighbours'
    LSTM. With that LSTM tied to the target's it is the default model, to the bit; untied, the
    neighbours' LSTM reaches x_info even in scenes without neighbours, which by default it does not."""
    b = small_batch(prepared[0], 8)
    default, node = (create_model(model_config("gisnet", gcn_target_encoder=kind)) for kind in ("target", "neighbour"))
    v = _vars(node, b)
    p = v["params"]
    assert jax.tree.map(jnp.shape, p) == jax.tree.map(jnp.shape, _vars(default, b)["params"])
    tied = {**v, "params": {**p, "nbr_encoder": p["encoder"]}}
    np.testing.assert_array_equal(node.apply(tied, b), default.apply(tied, b))
    fuse = p["fuse"]["kernel"]  # x_info's rows start at zero: give them weight so that x_info shows
    live = {**v, "params": {**p, "fuse": {**p["fuse"], "kernel": fuse.at[-64:].set(0.1)}}}
    other = {**live, "params": {**live["params"], "nbr_encoder": jax.tree.map(lambda x: 2.0 * x, p["nbr_encoder"])}}
    no_nbrs = b._replace(nbr_mask=jnp.zeros_like(b.nbr_mask))
    assert np.abs(np.asarray(node.apply(live, no_nbrs)) - np.asarray(node.apply(other, no_nbrs))).max() > 1e-4
    np.testing.assert_array_equal(default.apply(live, no_nbrs), default.apply(other, no_nbrs))


@pytest.mark.parametrize("name, init, live", [("cs_lstm", "zero", 32), ("gisnet", "zero", 32),
                                              ("gisnet", "zero_info", 32 + 80)])
def test_a_zero_neighbour_fuse_init_starts_as_the_model_without_those_branches(name, init, live, prepared):
    """--nbr-fuse-init zero / zero_info: the fuse layer's rows of x_social and x_info (of x_info)
    start at zero, the rest as the default draws them, so the first output is that of the
    model without those branches; a few train steps later the rows have moved and count."""
    b = small_batch(prepared[0], 8)
    model = create_model(model_config(name, nbr_fuse_init=init))
    v = _vars(model, b)
    w, w0 = v["params"]["fuse"]["kernel"], _vars(create_model(name), b)["params"]["fuse"]["kernel"]
    np.testing.assert_array_equal(w[live:], 0.0)  # rows: x_traj (32), x_social (80), x_info (64)
    np.testing.assert_array_equal(w[:live], w0[:live])
    moved = b._replace(nbr_hist=b.nbr_hist + 5.0)
    if init == "zero":  # nothing from the neighbours reaches the output
        np.testing.assert_array_equal(model.apply(v, b), model.apply(v, moved))
    else:  # the graph branch is silent: its weights do not reach the output yet
        v_gcn3 = jax.tree.map(lambda x: x, v)
        v_gcn3["params"]["gcn"] = jax.tree.map(lambda x: 3.0 * x, v["params"]["gcn"])
        np.testing.assert_array_equal(model.apply(v, b), model.apply(v_gcn3, b))
    tx = make_optimizer(TrainConfig(warmup_steps=1), 10)
    step, state = make_train_step(model, tx), init_state(model, tx, b, 0)
    for _ in range(3):  # the warm-up's first step has a learning rate of zero
        state, _ = step(state, b)
    assert np.abs(np.asarray(state.params["fuse"]["kernel"][live:])).max() > 0
    v1 = {"params": state.params, "batch_stats": state.batch_stats}
    assert np.abs(np.asarray(model.apply(v1, b)) - np.asarray(model.apply(v1, moved))).max() > 1e-4


@pytest.mark.parametrize("window", [(3, 3), (3, 1)])
def test_the_grid_convolution_is_flax_conv(window):
    """GridConv (the social net's convolutions as one matmul) draws the parameters that
    nn.Conv draws and computes what it computes, forward and backward."""
    import flax.linen as nn

    from gisnet_jax.models.social import GridConv

    x = jax.random.normal(jax.random.PRNGKey(0), (4, 13, 3, 8))
    ours, flax_conv = GridConv(5, window), nn.Conv(5, window, padding="VALID")
    v = ours.init(jax.random.PRNGKey(1), x)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), v, flax_conv.init(jax.random.PRNGKey(1), x)))
    v = jax.tree.map(lambda a: a + 0.1, v)  # a bias other than zero
    np.testing.assert_allclose(ours.apply(v, x), flax_conv.apply(v, x), rtol=1e-5, atol=1e-5)
    loss = lambda conv: lambda v, x: (jnp.sin(conv.apply(v, x)) ** 2).sum()
    got, want = jax.grad(loss(ours), (0, 1))(v, x), jax.grad(loss(flax_conv), (0, 1))(v, x)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5), got, want)


def test_the_occupancy_social_conv_averages_each_window_over_its_vehicles():
    """--social-norm occupancy: each window of the first convolution is the mean, over its
    occupied cells, of what the CS-LSTM convolution sums, plus the bias; an empty window is
    zero. So a scene's features stay put when every vehicle of a window is copied into that
    window's empty cells, where the sum's grow."""
    import flax.linen as nn

    from gisnet_jax.models.social import ConvSocial, PartialConv

    rng = np.random.default_rng(0)
    occ = (rng.random((4, 13, 3, 1)) < 0.3).astype(np.float32)
    occ[0] = 0.0  # a scene without neighbours
    grid = rng.normal(size=(4, 13, 3, 8)).astype(np.float32) * occ
    conv = PartialConv(5, (3, 3))
    v = conv.init(jax.random.PRNGKey(0), grid, occ)
    v = {"params": {**v["params"], "bias": jnp.arange(5.0)}}
    out, valid = conv.apply(v, grid, occ)
    k, bias = np.asarray(v["params"]["kernel"]), np.arange(5.0)
    for s in range(4):
        for r in range(11):
            cells = [(r + i, j) for i in range(3) for j in range(3) if occ[s, r + i, j, 0]]
            assert valid[s, r, 0, 0] == (len(cells) > 0)
            if cells:
                want = sum(grid[s, a, c] @ k[a - r, c] for a, c in cells) / len(cells) + bias
                np.testing.assert_allclose(out[s, r, 0], want, rtol=1e-5, atol=1e-5)
    # the same kernel and bias as a flax Conv: CS-LSTM's sum, where a window holds one vehicle
    one = np.zeros_like(occ)
    one[:, 6, 1] = 1.0
    summed = nn.Conv(5, (3, 3), padding="VALID").apply(v, grid * one)
    np.testing.assert_allclose(conv.apply(v, grid * one, one)[0][:, 4:7], summed[:, 4:7], rtol=1e-5, atol=1e-5)
    # one vehicle type everywhere: the social features of a full grid equal those of one vehicle
    enc = rng.normal(size=(8,)).astype(np.float32)
    net = ConvSocial(norm="occupancy")
    full, lone = np.ones((1, 13, 3, 1), np.float32), one[:1]
    params = net.init(jax.random.PRNGKey(1), full * enc, full)["params"]
    # a kernel that is the same at every offset sees no difference between one copy and nine
    const = {"params": {layer: {"bias": p["bias"], "kernel": jnp.broadcast_to(p["kernel"][:1, :1], p["kernel"].shape)}
                        for layer, p in params.items()}}
    f_full = net.apply(const, full * enc, full)
    f_sum = ConvSocial().apply(const, full * enc)
    f_lone_sum = ConvSocial().apply(const, lone * enc)
    assert np.abs(np.asarray(f_full)).max() > 0
    mid = net.apply(const, lone * enc, lone).reshape(5, 16)[2]  # the pooled row around the vehicle
    np.testing.assert_allclose(np.asarray(f_full).reshape(5, 16)[2], mid, rtol=1e-5, atol=1e-5)
    assert np.abs(np.asarray(f_sum) - np.asarray(f_lone_sum)).max() > 1e-3  # the sum's features move
    with pytest.raises(ValueError, match="valid: sum, occupancy"):
        model_config("cs_lstm", social_norm="mean")
    assert model_config("v_lstm", social_norm="occupancy").social_norm == "sum"  # no grid to average


@pytest.fixture(scope="module")
def ahead_batch(synth_dir):
    """A batch of the protocol with --graph-ahead 200 (vehicles ahead of the grid in AHEAD_CELL),
    and the same scenes with the grid's neighbours only."""
    from gisnet_jax.data.batching import BatchSpec, make_batch
    from gisnet_jax.data.protocol import AHEAD_CELL, ProtocolOptions, build_samples
    from gisnet_jax.data.reader import read_ngsim

    prep = build_samples(read_ngsim(synth_dir)[0], ProtocolOptions(neighbours="leak_free", graph_ahead_ft=200.0))
    counts = prep.nbr_counts()
    ahead = np.bincount(np.repeat(np.arange(prep.n_samples), counts)[prep.nbr_cell == AHEAD_CELL],
                        minlength=prep.n_samples)
    idx = np.flatnonzero((ahead > 0) & (counts > ahead) & (prep.s_split == 0))[::97][:8]
    b = make_batch(prep, idx, BatchSpec(8, int(counts[idx].sum()) + 3))
    grid = b.nbr_cell < AHEAD_CELL
    order = np.r_[np.flatnonzero(grid), np.flatnonzero(~grid)]  # the grid's first, those ahead as padding
    hide = lambda a, v: np.where(np.broadcast_to(grid[order].reshape(-1, *[1] * (a.ndim - 1)), a[order].shape),
                                 a[order], v)
    b_grid = b._replace(nbr_hist=hide(b.nbr_hist, 0.0), nbr_cell=hide(b.nbr_cell, 0).astype(np.int32),
                        nbr_scene=hide(b.nbr_scene, 8).astype(np.int32), nbr_mask=hide(b.nbr_mask, False))
    assert (~grid & b.nbr_mask).sum() >= 8
    return b, b_grid


@pytest.mark.parametrize("name", ["cs_lstm", "s_lstm", "nls_lstm", "gisnet"])
def test_vehicles_ahead_of_the_grid_reach_the_graph_branch_only(name, ahead_batch):
    """AHEAD_CELL neighbours: no social branch sees them (its features are those of the grid's
    neighbours alone); gisnet's x_info does."""
    from gisnet_jax.models.social import ConvSocial, FCSocial, NonLocalAttention

    b, b_grid = ahead_batch
    model = create_model(model_config(name, nbr_fuse_init="lecun"))  # x_info enters the output at once
    v = _vars(model, b)
    out = lambda x, kind: jax.tree.leaves(model.apply(v, x, capture_intermediates=lambda m, _: isinstance(m, kind))[1])[0]
    social = (ConvSocial, FCSocial, NonLocalAttention)
    np.testing.assert_allclose(out(b, social), out(b_grid, social), rtol=1e-5, atol=1e-6)
    if name == "gisnet":
        assert not np.allclose(out(b, GCN), out(b_grid, GCN), atol=1e-4)
        assert not np.allclose(model.apply(v, b), model.apply(v, b_grid), atol=1e-4)
    else:
        np.testing.assert_allclose(model.apply(v, b), model.apply(v, b_grid), rtol=1e-5, atol=1e-4)


def test_vehicles_ahead_of_the_grid_keep_their_cell_and_own_draws(ahead_batch):
    """Mirroring keeps AHEAD_CELL (it has no side); every neighbour of a scene gets its own
    dropout and noise draw."""
    from gisnet_jax.data.protocol import AHEAD_CELL
    from gisnet_jax.models.gisnet import _neighbour_ids, mirror_batch

    b, _ = ahead_batch
    flip = np.ones(8, bool)
    m = mirror_batch(b, flip)
    ahead = b.nbr_cell == AHEAD_CELL
    np.testing.assert_array_equal(np.asarray(m.nbr_cell)[ahead], AHEAD_CELL)
    assert (np.asarray(m.nbr_cell)[~ahead] < AHEAD_CELL).all()
    np.testing.assert_array_equal(np.asarray(mirror_batch(m, flip).nbr_cell), b.nbr_cell)
    ids = np.asarray(_neighbour_ids(b))[b.nbr_mask]
    assert len(np.unique(ids)) == b.nbr_mask.sum()
    assert (ids % 64 < 63).all()  # + 1 (the noise's neighbour ids) stays inside the scene's 64

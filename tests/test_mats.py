"""MATS (Multi-Agent Tensor Fusion): the multi-agent tensor, the U-Net, joint prediction and
mats-gan's adversarial training."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from conftest import jit_init, same_budget_batches, small_batch, straight_and_resumed
from gisnet_jax.data.batching import FUT_OFFSETS
from gisnet_jax.models import create_model, model_config
from gisnet_jax.models.mats import BEV_ROW_FT, PADDED_ROWS, TARGET_ROW, UNet, agent_tensor
from gisnet_jax.training import init_state, make_train_step
from gisnet_jax.training.adversarial import discriminator_loss, generator_adversarial_loss, tracks

SMALL = dict(emb_dim=8, enc_dim=16, dec_dim=16)


def _variables_and_apply(name, batch, **kw):
    model = create_model(model_config(name, **SMALL, **kw))
    variables = jit_init(model, {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, batch)
    return model, variables


def test_neighbour_futures_are_their_tracks(prepared):
    """The batch's neighbour futures: each neighbour's own positions 0.2 s k later, relative to
    its target at t, and masked where its track has no such row."""
    prep = prepared[0]
    b = small_batch(prep, 8)
    n = int(b.nbr_mask.sum())
    rows = prep.s_row[b.sample_index[:8]].astype(np.int64)
    idx = b.sample_index[:8]
    flat = np.concatenate([np.arange(prep.nbr_ptr[i], prep.nbr_ptr[i + 1]) for i in idx])
    checked = 0
    for j in range(n):
        r = int(prep.nbr_row[flat[j]])
        t = rows[b.nbr_scene[j]]
        for k, off in enumerate(FUT_OFFSETS):
            same = (r + off < len(prep.x) and prep.row_vid[r + off] == prep.row_vid[r]
                    and prep.row_frame[r + off] == prep.row_frame[r] + off)
            assert b.nbr_fut_mask[j, k] == same
            if same:
                checked += 1
                np.testing.assert_allclose(b.nbr_fut[j, k], [prep.x[r + off] - prep.x[t], prep.y[r + off] - prep.y[t]],
                                           atol=1e-4)
    assert checked > 100
    assert not b.nbr_fut_mask[n:].any()


def test_each_vehicle_lands_in_its_own_cell_and_two_in_one_are_summed(prepared):
    b = small_batch(prepared[0], 4)
    n = int(b.nbr_mask.sum())
    nb, c = b.nbr_mask.shape[0], 5
    target_enc = jnp.arange(4 * c, dtype=jnp.float32).reshape(4, c) + 1.0
    nbr_enc = jnp.asarray(np.random.default_rng(0).normal(size=(nb, c)), jnp.float32)
    t = np.asarray(agent_tensor(target_enc, nbr_enc, b))
    assert t.shape == (4, PADDED_ROWS, 3, c + 3)
    expect = np.zeros((4, PADDED_ROWS, 3, c))
    expect[np.arange(4), TARGET_ROW, 1] += np.asarray(target_enc)
    count = np.zeros((4, PADDED_ROWS, 3))
    count[np.arange(4), TARGET_ROW, 1] += 1
    for j in range(n):  # by hand: the lane column of its grid cell, its row by 5 ft at t
        if b.nbr_cell[j] >= 39:
            continue
        row = int(np.clip(np.round((b.nbr_hist[j, -1, 1] + 90.0) / BEV_ROW_FT), 0, 36))
        expect[b.nbr_scene[j], row, b.nbr_cell[j] // 13] += np.asarray(nbr_enc[j])
        count[b.nbr_scene[j], row, b.nbr_cell[j] // 13] += 1
    np.testing.assert_allclose(t[..., :c], expect, atol=1e-5)
    np.testing.assert_array_equal(t[..., c], count)
    # the road: the target's lane is a lane of the road on every row of the grid, no padding row is
    assert (t[:, :37, 1, c + 1] == 1).all() and (t[:, 37:, :, c + 1:] == 0).all()
    # two vehicles in one cell: put the first neighbour where its scene's target is
    hist = b.nbr_hist.copy()
    hist[0, -1] = 0.0
    cell = b.nbr_cell.copy()
    cell[0] = 13 + 6
    t2 = np.asarray(agent_tensor(target_enc, nbr_enc, b._replace(nbr_hist=hist, nbr_cell=cell)))
    s = b.nbr_scene[0]
    np.testing.assert_allclose(t2[s, TARGET_ROW, 1, :c], np.asarray(target_enc[s] + nbr_enc[0]), rtol=1e-6)
    assert t2[s, TARGET_ROW, 1, c] == 2


def test_unet_keeps_the_spatial_size():
    x = jnp.ones((2, PADDED_ROWS, 3, 7))
    net = UNet(width=4, out=9)
    y = net.apply(net.init(jax.random.PRNGKey(0), x), x)
    assert y.shape == (2, PADDED_ROWS, 3, 9)


@pytest.mark.parametrize("name", ["mats", "mats-gan"])
def test_neighbour_order_and_padding_change_no_prediction(prepared, name):
    """Permuting the neighbour slots permutes the neighbours' predictions and leaves the
    targets' unchanged; more padding slots change nothing."""
    b = small_batch(prepared[0], 6)
    model, variables = _variables_and_apply(name, b)
    out = model.apply(variables, b)
    nb = b.nbr_mask.shape[0]
    perm = np.random.default_rng(1).permutation(nb)
    fields = ("nbr_hist", "nbr_cell", "nbr_scene", "nbr_mask", "nbr_fut", "nbr_fut_mask")
    shuffled = b._replace(**{f: getattr(b, f)[perm] for f in fields})
    out_p = model.apply(variables, shuffled)
    np.testing.assert_allclose(out_p["pred"], out["pred"], rtol=1e-5, atol=1e-4)
    real = b.nbr_mask[perm]
    np.testing.assert_allclose(np.asarray(out_p["nbr_pred"])[real], np.asarray(out["nbr_pred"])[perm][real],
                               rtol=1e-5, atol=1e-4)
    pad = lambda x, fill: np.concatenate([x, np.full((7,) + x.shape[1:], fill, x.dtype)])
    padded = b._replace(nbr_hist=pad(b.nbr_hist, 3.0), nbr_cell=pad(b.nbr_cell, 4), nbr_scene=pad(b.nbr_scene, 6),
                        nbr_mask=pad(b.nbr_mask, False), nbr_fut=pad(b.nbr_fut, 1.0),
                        nbr_fut_mask=pad(b.nbr_fut_mask, True))
    out_pad = model.apply(variables, padded)
    np.testing.assert_allclose(out_pad["pred"], out["pred"], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out_pad["nbr_pred"])[:nb][b.nbr_mask],
                               np.asarray(out["nbr_pred"])[b.nbr_mask], rtol=1e-5, atol=1e-4)
    if name == "mats-gan":  # ten samples whose mean is the prediction
        assert out["modes"].shape == (6, 10, 25, 2)
        np.testing.assert_allclose(out["modes"].mean(1), out["pred"], rtol=1e-5, atol=1e-4)
        assert float(jnp.std(out["modes"], axis=1).mean()) > 0  # the noise reaches the output


def test_adversarial_losses_against_the_formula():
    real, fake = jnp.array([2.0, -1.0, 0.5]), jnp.array([-0.3, 1.2, 4.0])
    scored = jnp.array([True, True, False])
    sig = lambda x: 1 / (1 + np.exp(-np.asarray(x, np.float64)))
    d = -(np.log(sig(real[:2])) + np.log(1 - sig(fake[:2]))).mean()
    np.testing.assert_allclose(float(discriminator_loss(real, fake, scored)), d, rtol=1e-6)
    np.testing.assert_allclose(float(generator_adversarial_loss(fake, scored)), -np.log(sig(fake[:2])).sum(), rtol=1e-6)


def test_tracks_are_in_each_vehicles_own_frame(prepared):
    b = small_batch(prepared[0], 4)
    t, scored = tracks(b, b.fut, b.nbr_fut)
    assert t.shape == (4 + b.nbr_mask.shape[0], 41, 2)
    np.testing.assert_array_equal(np.asarray(t[:, 15]), 0.0)  # every vehicle at 0 at t
    n = int(b.nbr_mask.sum())
    np.testing.assert_allclose(t[4:4 + n, 16:], b.nbr_fut[:n] - b.nbr_hist[:n, -1:], atol=1e-5)
    assert not bool(scored[4 + n:].any())


def test_joint_training_learns_every_vehicle(prepared):
    """A few mats steps lower the neighbours' loss too: their futures are in the loss."""
    prep = prepared[0]
    b = small_batch(prep, 16)
    model = create_model(model_config("mats", **SMALL))
    tx = optax.adam(3e-3)
    state = init_state(model, tx, b, 0)
    step = make_train_step(model, tx)
    losses = []
    for _ in range(30):
        state, m = step(state, b)
        losses.append(float(m["nbr_loss"]))
    assert losses[-1] < 0.7 * losses[0]


def test_gan_resume_is_bit_exact(prepared, tmp_path):
    """mats-gan: 6 steps straight equal 3 steps, a checkpoint, a restore into a fresh state and
    3 more, to the bit, discriminator and its optimiser state included."""
    batches = same_budget_batches(prepared[0], 6)
    model = create_model(model_config("mats-gan", **SMALL))
    tx = optax.adam(1e-3)
    a, b = straight_and_resumed(make_train_step(model, tx), lambda: init_state(model, tx, batches[0], 0), batches,
                                tmp_path, at=3)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert len(jax.tree.leaves(a.adversary)) > 4


@pytest.mark.skipif(jax.device_count() < 2, reason="needs 2 CPU devices (tests/conftest.py makes them)")
def test_sharded_mats_step_equals_one_device(prepared):
    """mats on 2 devices (one sub-batch each) against one device on the same global batches,
    with Adam: mats has no batch norm, so no gradient is float noise alone."""
    from gisnet_jax.data.batching import epoch_order, make_batch
    from gisnet_jax.training.sharding import (AXIS, GlobalBatches, concat_batches, make_mesh, plan_global_batches,
                                              replicate, sub_spec)

    prep = prepared[0]
    sub = sub_spec(prep, 32, 2)
    plan = plan_global_batches(prep.nbr_counts(), epoch_order(prep.split_indices("train"), 0, 0, True), sub, 2)[:10]
    mcfg = model_config("mats", **SMALL)
    tx = optax.chain(optax.clip_by_global_norm(10.0), optax.adam(1e-3))
    mesh = make_mesh()
    one = lambda subs: concat_batches([make_batch(prep, s, sub) for s in subs])
    model = create_model(mcfg)
    state = init_state(model, tx, one(plan[0]), 0)
    step1 = make_train_step(model, tx)
    step2 = make_train_step(create_model(mcfg, AXIS), tx, mesh=mesh)
    to_devices = GlobalBatches(prep, sub, mesh)
    s1, s2 = state, replicate(jax.tree.map(jnp.copy, state), mesh)
    for subs in plan:
        s1, m1 = step1(s1, one(subs))
        s2, m2 = step2(s2, to_devices(subs))
        for k in ("loss", "nbr_loss"):
            np.testing.assert_allclose(float(m2[k]), float(m1[k]), rtol=1e-5, err_msg=k)
    for x, y in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s2.params)):
        x, y = np.asarray(x), np.asarray(y)
        assert np.max(np.abs(x - y)) <= 1e-4 * max(np.max(np.abs(x)), 1e-3)


@pytest.mark.parametrize("name", ["mats", "mats-gan"])
def test_joint_prediction_from_python_equals_the_model(prepared, name):
    """Predictor.predict(..., all_agents=True) gives the model's prediction of every vehicle of
    the scenes, in the units asked for; predict_scene the same for one scene."""
    from gisnet_jax.inference import Predictor, PredictorInputError

    b = small_batch(prepared[0], 4, split="test")
    model, variables = _variables_and_apply(name, b)
    # the predictor gives every scene sample index 0: mats-gan's draws then do not depend on
    # where a scene sits in the call
    out = model.apply(variables, b._replace(sample_index=np.zeros_like(b.sample_index)))
    n = int(b.nbr_mask.sum())
    pred = Predictor(model, variables, model_config(name, **SMALL))
    got = pred.predict(b.hist, b.nbr_hist[:n], b.nbr_cell[:n], b.nbr_scene[:n], all_agents=True, road=b.road,
                       check=False)
    np.testing.assert_allclose(got["target"], np.asarray(out["pred"]), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(got["neighbours"], np.asarray(out["nbr_pred"])[:n], rtol=1e-4, atol=1e-3)
    m = pred.predict(b.hist * 0.3048, b.nbr_hist[:n] * 0.3048, b.nbr_cell[:n], b.nbr_scene[:n], all_agents=True,
                     road=b.road, units="m", check=False)
    np.testing.assert_allclose(m["neighbours"], got["neighbours"] * 0.3048, rtol=1e-4, atol=1e-3)
    s0 = b.nbr_scene[:n] == 0
    one = pred.predict_scene(b.hist[0], b.nbr_hist[:n][s0], b.nbr_cell[:n][s0], all_agents=True, road=b.road[0],
                             check=False)
    np.testing.assert_allclose(one["target"], got["target"][0], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(one["neighbours"], got["neighbours"][s0], rtol=1e-4, atol=1e-3)
    with pytest.raises(PredictorInputError, match="road"):
        pred.predict(b.hist, b.nbr_hist[:n], b.nbr_cell[:n], b.nbr_scene[:n], all_agents=True, road=b.road[:2],
                     check=False)


def test_all_agents_needs_a_joint_model(prepared):
    from gisnet_jax.inference import Predictor, PredictorInputError

    b = small_batch(prepared[0], 2)
    model, variables = _variables_and_apply("cs_lstm", b)
    with pytest.raises(PredictorInputError, match="mats"):
        Predictor(model, variables, model_config("cs_lstm", **SMALL)).predict(b.hist, all_agents=True)


def test_mats_trains_end_to_end_and_writes_the_neighbours_rmse(synth_dir, tmp_path):
    """A short mats run through train_and_evaluate: results.json holds the neighbours' test
    RMSE beside the target's; mats-gan asked for two devices is refused before anything is written."""
    from gisnet_jax.config import make_config
    from gisnet_jax.errors import GisnetError
    from gisnet_jax.training import train_and_evaluate

    kw = dict(data_dir=str(synth_dir), batch_size=16, max_steps=20, eval_every=10, eval_batches=1,
              eval_batch_size=256, patience=100, **{f"model.{k}": v for k, v in SMALL.items()})
    res = train_and_evaluate(make_config(model="mats", **kw), tmp_path / "m", log=lambda *a: None, progress=False)
    assert len(res["nbr_rmse_m"]) == 5 and res["n_nbr"] > 0 and all(np.isfinite(res["nbr_rmse_m"]))
    with pytest.raises(GisnetError, match="one device"):
        train_and_evaluate(make_config(model="mats-gan", batch_shards=2, **kw), tmp_path / "g", log=lambda *a: None,
                           progress=False, devices=2)
    assert not (tmp_path / "g").exists()

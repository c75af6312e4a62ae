"""What the training recipe promises: the schedule's rate, the parameter average that is
evaluated and saved, the constant-velocity residual output and the encoder's velocity input."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from conftest import jit_init, small_batch
from gisnet_jax.config import TrainConfig, make_config
from gisnet_jax.models import create_model, model_config
from gisnet_jax.training import (eval_variables, init_state, learning_rate, make_optimizer, make_train_step,
                                 restore_variables, train_and_evaluate)


def test_cosine_schedule_matches_its_definition():
    cfg = TrainConfig(lr=2e-3, schedule="cosine", warmup_steps=100, lr_end_frac=0.05)
    total = 1100
    lr = learning_rate(cfg, total)

    def by_hand(step):
        if step < 100:
            return 2e-3 * step / 100
        frac = min((step - 100) / (total - 100), 1.0)
        end = 2e-3 * 0.05
        return end + (2e-3 - end) * 0.5 * (1 + math.cos(math.pi * frac))

    for step in (0, 50, 100, 350, 600, 1099, 1100, 1500):
        assert float(lr(step)) == pytest.approx(by_hand(step), rel=1e-5, abs=1e-9), step
    assert float(lr(100)) == pytest.approx(2e-3) and float(lr(total)) == pytest.approx(1e-4)
    assert learning_rate(TrainConfig(lr=3e-4, schedule="constant"), total) == 3e-4  # the paper's plain Adam


def test_the_optimizer_steps_with_the_scheduled_rate(prepared):
    """Adam's first update is lr * sign(grad) (to its epsilon): with warm-up it is 0 at step 0."""
    b = small_batch(prepared[0], 8)
    model = create_model(model_config("v_lstm", dropout=0.0, fuse_norm="none"))
    for warmup, expect in ((0, TrainConfig().lr), (10, 0.0)):
        cfg = TrainConfig(schedule="cosine", warmup_steps=warmup, clip_norm=1e9)
        tx = make_optimizer(cfg, 100)
        state = init_state(model, tx, b, 0)
        before = jax.tree.map(np.asarray, state.params)
        state, _ = make_train_step(model, tx)(state, b)
        k0, k1 = before["decoder"]["out"]["bias"], np.asarray(state.params["decoder"]["out"]["bias"])
        np.testing.assert_allclose(np.abs(k1 - k0), expect, rtol=1e-3, atol=1e-9)


def test_ema_parameters_follow_their_definition(prepared):
    b = small_batch(prepared[0], 8)
    model = create_model(model_config("cs_lstm", dropout=0.0))
    tx = make_optimizer(TrainConfig(schedule="constant"))
    decay = 0.3  # the ramp (1 + t) / (10 + t) for t = 0, 1, 2, the decay itself from t = 3 on
    state = init_state(model, tx, b, 0, ema=decay)
    step = make_train_step(model, tx, ema=decay)
    ema = jax.tree.map(np.asarray, state.params)
    for t in range(6):
        state, _ = step(state, b)
        d = min(decay, (1 + t) / (10 + t))
        ema = jax.tree.map(lambda e, p: d * e + (1 - d) * np.asarray(p), ema, state.params)
    jax.tree.map(lambda a, e: np.testing.assert_allclose(a, e, rtol=1e-5, atol=1e-7), state.ema_params, ema)
    # the average is what gets evaluated, and it is not the raw parameters
    assert eval_variables(state)["params"] is state.ema_params
    diff = max(float(jnp.max(jnp.abs(a - p))) for a, p in zip(jax.tree.leaves(state.ema_params),
                                                             jax.tree.leaves(state.params)))
    assert diff > 1e-5
    # without an average the raw parameters are evaluated
    plain = init_state(model, tx, b, 0)
    assert eval_variables(plain)["params"] is plain.params and jax.tree.leaves(plain.ema_params) == []


@pytest.mark.slow
def test_ema_parameters_are_saved_and_scored(synth_dir, tmp_path):
    cfg = make_config(model="cs_lstm", data_dir=str(synth_dir), batch_size=16, max_steps=20, eval_every=10,
                      eval_batches=1, eval_batch_size=256, patience=100, ema=0.9, schedule="cosine",
                      warmup_steps=5)
    res = train_and_evaluate(cfg, tmp_path, log=lambda *a: None, progress=False)
    from gisnet_jax.data.batching import iterate_batches
    from gisnet_jax.training import batch_spec, load_data

    prep, _, _ = load_data(cfg, log=lambda *a: None)
    model = create_model(cfg.model)
    spec = batch_spec(prep, cfg.train.eval_batch_size)
    example = next(iterate_batches(prep, prep.split_indices("test")[:1], spec, shuffle=False))
    best, meta = restore_variables(tmp_path, model, cfg, example)
    # the restored "params" of the best checkpoint are the average, not the raw parameters
    from gisnet_jax.training import CheckpointStore

    state = init_state(model, make_optimizer(cfg.train), example, cfg.train.seed, cfg.train.ema)
    with CheckpointStore(tmp_path) as store:
        raw, _ = store.restore_for_eval(state)
    jax.tree.map(np.testing.assert_array_equal, best["params"], raw.ema_params)
    assert any(not np.array_equal(a, p) for a, p in zip(jax.tree.leaves(raw.ema_params),
                                                        jax.tree.leaves(raw.params)))
    # and the test split's predictions are those of the average
    d = np.load(tmp_path / "predictions_test.npz")
    batch = next(iterate_batches(prep, d["sample_index"][:64], spec, shuffle=False))
    pred = np.asarray(model.apply(best, batch, train=False))[:64]
    np.testing.assert_allclose(pred, d["pred"][:64], rtol=1e-4, atol=1e-3)
    assert json.loads((tmp_path / "config.json").read_text())["config"]["train"]["ema"] == 0.9 and res["n_test"] > 0


@pytest.mark.parametrize("output", ["cv_residual", "cv_acceleration"])
def test_cv_residual_with_a_silent_decoder_is_the_cv_filter(prepared, output):
    b = small_batch(prepared[0], 8, moving=True)
    model = create_model(model_config("gisnet", output=output))
    v = jit_init(model, {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, b, train=False)
    params = jax.tree.map(lambda x: x, v["params"])
    params["decoder"]["out"] = jax.tree.map(jnp.zeros_like, params["decoder"]["out"])
    out = model.apply({**v, "params": params}, b)
    cv = create_model("cv").apply({}, b)
    np.testing.assert_allclose(out, cv, rtol=1e-6, atol=1e-5)
    # with the trained-from-scratch decoder it is a correction, not the filter itself
    assert float(jnp.max(jnp.abs(model.apply(v, b) - cv))) > 1e-3


def test_cv_acceleration_sums_velocity_changes_twice():
    from gisnet_jax.models.gisnet import decoder_future

    raw = np.zeros((1, 25, 2), np.float32)
    raw[0, 0, 1] = 1.0  # one velocity change at the first step: + 1 ft per step along the road from then on
    raw[0, 3, 0] = -2.0  # and one across it at the fourth: - 0.2 ft per step from then on
    cv = np.zeros((1, 25, 2), np.float32)
    out = np.asarray(decoder_future(jnp.asarray(raw), jnp.asarray(cv), jnp.asarray([10.0, 100.0]),
                                    model_config("gisnet", output="cv_acceleration")))
    k = np.arange(25)
    np.testing.assert_allclose(out[0, :, 1], k + 1.0, rtol=1e-6)
    np.testing.assert_allclose(out[0, :, 0], np.where(k >= 3, -0.2 * (k - 2), 0.0), rtol=1e-5, atol=1e-6)
    # the displacement residual of the same raw output jumps at once and stays
    disp = np.asarray(decoder_future(jnp.asarray(raw), jnp.asarray(cv), jnp.asarray([10.0, 100.0]),
                                     model_config("gisnet", output="cv_residual")))
    np.testing.assert_allclose(disp[0, :, 1], np.full(25, 10.0), rtol=1e-6)


def test_velocity_input_is_the_scaled_finite_difference():
    from gisnet_jax.models.gisnet import encoder_input

    t = np.arange(-15, 1, dtype=np.float32)[:, None] * 0.2
    hist = np.hstack([0.5 * t, 60.0 * t])[None]  # 0.5 ft/s sideways, 60 ft/s ahead
    scale = jnp.asarray([10.0, 100.0])
    x = np.asarray(encoder_input(jnp.asarray(hist), scale, "position_velocity"))
    assert x.shape == (1, 16, 4)
    np.testing.assert_allclose(x[0, :, :2], hist[0] / [10.0, 100.0], rtol=1e-6)
    np.testing.assert_allclose(x[0, 1:, 2:], np.broadcast_to([0.1, 1.2], (15, 2)), rtol=1e-4)  # 10 * 0.2 s * v / scale
    np.testing.assert_array_equal(x[0, 0, 2:], 0.0)
    np.testing.assert_allclose(encoder_input(jnp.asarray(hist), scale, "position"), hist / [10.0, 100.0], rtol=1e-6)
    # relative: two targets (60 and 40 ft/s ahead), a neighbour of each at 70 ft/s and a padding row
    hists = np.concatenate([hist, hist * [1.0, 40 / 60], hist * [0.0, 70 / 60] + [12.0, 30.0],
                            hist * [0.0, 70 / 60], np.zeros_like(hist)])
    rel = np.asarray(encoder_input(jnp.asarray(hists), scale, "position_relative_velocity", jnp.asarray([0, 1, 2])))
    np.testing.assert_allclose(rel[:2], encoder_input(jnp.asarray(hists[:2]), scale, "position_velocity"), rtol=1e-6)
    np.testing.assert_allclose(rel[2:4, 1:, 2:], [np.broadcast_to([-0.1, 0.2], (15, 2)), np.broadcast_to([-0.1, 0.6], (15, 2))],
                               rtol=1e-4, atol=1e-6)  # 10 * 0.2 s * (v_nbr - v_target) / scale
    np.testing.assert_allclose(rel[:, :, :2], hists / [10.0, 100.0], rtol=1e-6)
    own = np.asarray(encoder_input(jnp.asarray(hists), scale, "position_target_velocity", jnp.asarray([0, 1, 2])))
    np.testing.assert_array_equal(own[:2], rel[:2])
    np.testing.assert_array_equal(own[2:, :, 2:], 0.0)


@pytest.mark.parametrize("kw", [dict(fuse_norm="layer"), dict(fuse_norm="none"), dict(branch_norm=True),
                                dict(enc_input="position_velocity"), dict(enc_input="position_relative_velocity"),
                                dict(enc_input="position_target_velocity"),
                                dict(gcn_cell_embed=True)])
def test_recipe_switches_keep_padding_invariance(prepared, kw):
    """Extra neighbour padding changes no real output for the new switches."""
    prep = prepared[0]
    b1 = small_batch(prep, 8)
    b2 = small_batch(prep, 8, budget=int(b1.nbr_mask.sum()) + 40)
    model = create_model(model_config("gisnet", **kw))
    v = jit_init(model, {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, b1, train=False)
    np.testing.assert_allclose(model.apply(v, b1), model.apply(v, b2), rtol=1e-5, atol=1e-4)


def test_unknown_recipe_values_are_refused():
    with pytest.raises(ValueError, match="valid: displacement, position, cv_residual, cv_acceleration"):
        model_config("gisnet", output="velocity")
    with pytest.raises(ValueError, match="valid: batch, layer, none"):
        model_config("gisnet", fuse_norm="group")
    from gisnet_jax.data.errors import GisnetError

    with pytest.raises(GisnetError, match="valid: constant, cosine"):
        TrainConfig(schedule="step")


@pytest.mark.slow
def test_neighbour_dropout_hides_the_same_neighbours_wherever_the_batch_puts_them(prepared):
    from gisnet_jax.models.gisnet import neighbour_keep

    prep = prepared[0]
    b = small_batch(prep, 8)
    n = int(b.nbr_mask.sum())
    perm = np.r_[np.random.default_rng(0).permutation(n), np.arange(n, len(b.nbr_mask))]
    shuffled = b._replace(nbr_hist=b.nbr_hist[perm], nbr_cell=b.nbr_cell[perm], nbr_scene=b.nbr_scene[perm],
                          nbr_mask=b.nbr_mask[perm])
    padded = small_batch(prep, 8, budget=len(b.nbr_mask) + 40)
    model = create_model(model_config("gisnet", nbr_dropout=0.5, dropout=0.0, fuse_norm="none"))
    v = jit_init(model, {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, b, train=False)
    run = lambda x: model.apply(v, x, train=True, rngs={"dropout": jax.random.PRNGKey(7)})
    np.testing.assert_allclose(run(shuffled), run(b), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(run(padded), run(b), rtol=1e-5, atol=1e-4)
    # it hides some neighbours in training only; evaluation sees every neighbour
    plain = create_model(model_config("gisnet", dropout=0.0, fuse_norm="none"))
    assert np.abs(run(b) - plain.apply(v, b, train=True)).max() > 1e-3
    np.testing.assert_array_equal(model.apply(v, b), plain.apply(v, b))
    keep = neighbour_keep(jax.random.PRNGKey(3), small_batch(prep, 64), 0.3)
    real = np.asarray(small_batch(prep, 64).nbr_mask)
    assert 0.55 < float(np.asarray(keep)[real].mean()) < 0.85


@pytest.mark.slow
def test_history_noise_is_drawn_per_vehicle_in_training_only(prepared):
    """`hist_noise_ft`: N(0, sigma^2) on every history point of targets and real neighbours, the
    same noise for a vehicle wherever the batch puts it, none on the future, none in evaluation."""
    from gisnet_jax.models.gisnet import noisy_histories

    prep = prepared[0]
    b = small_batch(prep, 64)
    rng = jax.random.PRNGKey(5)
    noisy = noisy_histories(rng, b, 2.0)
    d_t, d_n = np.asarray(noisy.hist - b.hist), np.asarray(noisy.nbr_hist - b.nbr_hist)
    real = np.asarray(b.nbr_mask)
    assert 1.8 < d_t.std() < 2.2 and abs(d_t.mean()) < 0.1 and 1.8 < d_n[real].std() < 2.2
    assert not d_n[~real].any()  # padding rows stay zero
    np.testing.assert_array_equal(noisy.fut, b.fut)
    # wherever the batch puts a neighbour, it gets the same noise
    n = int(real.sum())
    perm = np.r_[np.random.default_rng(0).permutation(n), np.arange(n, len(real))]
    shuffled = b._replace(nbr_hist=b.nbr_hist[perm], nbr_cell=b.nbr_cell[perm], nbr_scene=b.nbr_scene[perm],
                          nbr_mask=b.nbr_mask[perm])
    np.testing.assert_allclose(np.asarray(noisy_histories(rng, shuffled, 2.0).nbr_hist), np.asarray(noisy.nbr_hist)[perm],
                               rtol=1e-6)
    # the target's noise differs from each of its neighbours'
    assert not np.allclose(d_t[np.asarray(b.nbr_scene)[0]], d_n[0])
    model = create_model(model_config("gisnet", hist_noise_ft=1.0, dropout=0.0, fuse_norm="none"))
    plain = create_model(model_config("gisnet", dropout=0.0, fuse_norm="none"))
    v = jit_init(model, {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, b, train=False)
    run = lambda m: m.apply(v, b, train=True, rngs={"dropout": jax.random.PRNGKey(7)})
    assert np.abs(run(model) - run(plain)).max() > 1e-3
    np.testing.assert_array_equal(model.apply(v, b), plain.apply(v, b))
    with pytest.raises(ValueError, match="--model.hist_noise_ft must be 0 or more"):
        model_config("gisnet", hist_noise_ft=-1.0)


def _mirrored_by_hand(b):
    """The batch's scenes mirrored in numpy: x negated, grid columns swapped, left <-> right."""
    neg = lambda a: np.asarray(a) * np.array([-1.0, 1.0], np.float32)
    cell = np.asarray(b.nbr_cell)
    lat, lon = np.asarray(b.maneuver) % 3, np.asarray(b.maneuver) // 3
    return b._replace(hist=neg(b.hist), fut=neg(b.fut), nbr_hist=neg(b.nbr_hist),
                      nbr_cell=((2 - cell // 13) * 13 + cell % 13).astype(cell.dtype),
                      maneuver=(3 * lon + np.array([0, 2, 1])[lat]).astype(np.asarray(b.maneuver).dtype))


@pytest.mark.parametrize("maneuvers", [False, True])
@pytest.mark.slow
def test_mirror_augmentation_predicts_each_scene_or_its_mirror_image_mirrored_back(prepared, maneuvers):
    """With `augment="mirror"` a training-mode prediction is, scene by scene, either the plain
    model's prediction or the plain model's prediction of the hand-mirrored scene, mirrored
    back (lateral mean and correlation negated, left and right lane-change probabilities
    swapped); both occur. Evaluation is untouched, and the draw follows the sample, not its slot."""
    from gisnet_jax.models.gisnet import mirror_batch

    b = small_batch(prepared[0], 16)
    kw = dict(dropout=0.0, fuse_norm="none", head="gaussian", maneuvers=maneuvers)
    aug = create_model(model_config("gisnet", augment="mirror", **kw))
    plain = create_model(model_config("gisnet", **kw))
    v = jit_init(plain, {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, b, train=False)
    rngs = {"dropout": jax.random.PRNGKey(7)}
    get = lambda out: (out["pred"], out["lat_logp"]) if maneuvers else (out, None)
    (p_aug, l_aug) = get(aug.apply(v, b, train=True, rngs=rngs))
    (p_a, l_a) = get(plain.apply(v, b, train=True, rngs=rngs))
    (p_m, l_m) = get(plain.apply(v, _mirrored_by_hand(b), train=True, rngs=rngs))
    p_b = np.asarray(p_m) * np.array([-1.0, 1.0, 1.0, 1.0, -1.0], np.float32)
    same_a = np.all(np.isclose(p_aug, p_a, rtol=1e-4, atol=1e-3), axis=(1, 2))
    same_b = np.all(np.isclose(p_aug, p_b, rtol=1e-4, atol=1e-3), axis=(1, 2))
    assert np.all(same_a | same_b) and same_a.sum() >= 2 and same_b.sum() >= 2, (same_a, same_b)
    assert not np.any(same_a & same_b)  # the model itself is not mirror-symmetric, so the check can tell
    if maneuvers:
        np.testing.assert_allclose(np.asarray(l_aug)[same_b], np.asarray(l_m)[same_b][:, [0, 2, 1]], atol=1e-5)
        np.testing.assert_allclose(np.asarray(l_aug)[same_a], np.asarray(l_a)[same_a], atol=1e-5)
    # the same draw wherever the neighbours sit; evaluation sees the scene as it is
    padded = small_batch(prepared[0], 16, budget=len(b.nbr_mask) + 40)
    np.testing.assert_allclose(get(aug.apply(v, padded, train=True, rngs=rngs))[0], p_aug, rtol=1e-5, atol=1e-4)
    ev = lambda m: get(m.apply(v, b))[0]
    np.testing.assert_array_equal(ev(aug), ev(plain))
    flip = jnp.arange(16) % 3 == 0
    twice = mirror_batch(mirror_batch(b, flip), flip)
    for name in ("hist", "fut", "nbr_hist", "nbr_cell", "maneuver"):
        np.testing.assert_array_equal(getattr(twice, name), getattr(b, name), err_msg=name)


def test_step_weights_weigh_each_future_step_of_the_loss(prepared):
    """With --step-weight-power P the update is that of the loss sum_k w_k * se_k, w_k
    proportional to (k + 1)^-P with mean 1; the reported loss stays the plain MSE."""
    from gisnet_jax.training import step_weights

    assert step_weights(0.0) is None
    w = np.asarray(step_weights(1.0))
    np.testing.assert_allclose(w.mean(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(w[0] / w[4], 5.0, rtol=1e-6)
    b = small_batch(prepared[0], 8)
    model = create_model(model_config("cs_lstm", dropout=0.0, fuse_norm="none"))
    tx = optax.sgd(1.0)  # the update is minus the gradient
    state = init_state(model, tx, b, 0)

    def reference(p):  # plain autodiff of the hand-weighted mean loss
        pred = model.apply({"params": p, "batch_stats": state.batch_stats}, b, train=True)
        mask = jnp.asarray(b.fut_mask & b.sample_mask[:, None])
        se = jnp.sum((pred - b.fut) ** 2, -1)
        return jnp.sum(jnp.where(mask, w * se, 0.0)) / jnp.sum(mask), jnp.sum(jnp.where(mask, se, 0.0)) / jnp.sum(mask)

    (_, mse), g = jax.value_and_grad(reference, has_aux=True)(state.params)
    expect = jax.tree.map(lambda p, d: np.asarray(p - d), state.params, g)
    new, metrics = make_train_step(model, tx, weights=jnp.asarray(w))(state, b)
    np.testing.assert_allclose(float(metrics["loss"]), float(mse), rtol=1e-5)
    jax.tree.map(lambda a, e: np.testing.assert_allclose(a, e, rtol=1e-4, atol=1e-5), new.params, expect)
    # and the weights matter: the unweighted step goes elsewhere
    plain, _ = make_train_step(model, tx)(init_state(model, tx, b, 0), b)
    assert max(float(jnp.max(jnp.abs(a - c))) for a, c in zip(jax.tree.leaves(plain.params),
                                                             jax.tree.leaves(new.params))) > 1e-6


@pytest.mark.slow
def test_a_run_started_from_another_starts_at_its_parameters(synth_dir, tmp_path):
    """--init-from: the new run's step 0 holds the source's best (averaged) parameters; with a
    rate of 0 they are what it saves. A sweep's runs each start from their namesake, cv from
    nothing; a source of another model is refused with what differs, and leaves no workdir."""
    from gisnet_jax.ablation import run_ablation
    from gisnet_jax.data.batching import iterate_batches
    from gisnet_jax.errors import GisnetError
    from gisnet_jax.training import batch_spec, load_data
    from gisnet_jax.training.workdir import initial_variables

    quiet = dict(log=lambda *a: None, progress=False)
    tiny = {"data.data_dir": str(synth_dir), "train.batch_size": 16, "train.max_steps": 6, "train.eval_every": 6,
            "train.eval_batches": 1, "train.eval_batch_size": 256, "train.patience": 100}
    run_ablation(tmp_path / "a", ["cs_lstm"], [0], given=tiny, **quiet)
    frozen = {**tiny, "train.lr": 0.0, "train.schedule": "constant", "train.warmup_steps": 0, "train.ema": 0.0}
    res = run_ablation(tmp_path / "b", ["cv", "cs_lstm"], [0], given=frozen, init_from=str(tmp_path / "a"), **quiet)
    assert res["options"]["init_from"] == str(tmp_path / "a")
    saved = lambda v: json.loads((tmp_path / "b" / f"{v}-seed0" / "config.json").read_text())["config"]["train"][
        "init_from"]
    source_dir = str(tmp_path / "a" / "cs_lstm-seed0")
    assert saved("cv") is None and saved("cs_lstm") == source_dir

    cfg = make_config(model="cs_lstm", **tiny)
    prep, _, _ = load_data(cfg, log=lambda *a: None)
    mcfg, model = cfg.model, create_model(cfg.model)
    example = next(iterate_batches(prep, prep.split_indices("test")[:1], batch_spec(prep, 256), shuffle=False))
    source, _ = restore_variables(tmp_path / "a" / "cs_lstm-seed0", model, cfg, example)
    started, _ = restore_variables(tmp_path / "b" / "cs_lstm-seed0", model, make_config(model="cs_lstm", **frozen),
                                   example)
    jax.tree.map(np.testing.assert_array_equal, started["params"], source["params"])
    fresh = init_state(model, make_optimizer(cfg.train), example, cfg.train.seed)  # the control: not the seed's own start
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(fresh.params),
                                                        jax.tree.leaves(source["params"])))

    # a source whose options differ where no shape does is taken, and what differs is said
    taken, changed = initial_variables(source_dir, model_config("cs_lstm", dropout=0.3), source)
    assert changed == "dropout: 0.1 there, 0.3 here"
    jax.tree.map(np.testing.assert_array_equal, taken["params"], source["params"])
    other = make_config(model="v_lstm", init_from=source_dir, **tiny)
    with pytest.raises(GisnetError, match=r"--init-from .*cs_lstm-seed0: its model's parameters do not fit .*social"):
        train_and_evaluate(other, tmp_path / "c", **quiet)
    assert not (tmp_path / "c").exists()
    with pytest.raises(GisnetError, match="cv has no parameters"):
        make_config(model="cv", init_from=source_dir)
    with pytest.raises(GisnetError, match="no config.json"):
        initial_variables(str(tmp_path / "nowhere"), mcfg, source)
    with pytest.raises(GisnetError, match="a run of cv, which has no parameters"):
        initial_variables(str(tmp_path / "b" / "cv-seed0"), mcfg, source)


def test_val_average_geometric_picks_the_best_checkpoint_by_the_geometric_mean():
    """With --val-average geometric a 1% gain at 1 s counts as much as a 1% gain at 5 s: the
    real slice's gisnet seed 1 (docs/recipe.md, section 21) had the lower plain mean at step
    1,050, the default's pick, and the lower geometric mean at step 1,500, better at 1-3 s."""
    from gisnet_jax.training.loop import _criterion, _judge, geometric_mean

    evals = {1050: [0.6627, 1.7001, 3.0917, 4.8304, 6.8808], 1500: [0.6614, 1.6964, 3.0906, 4.8339, 6.8844]}
    assert geometric_mean([1.0, 4.0]) == pytest.approx(2.0) and geometric_mean([2.0] * 5) == pytest.approx(2.0)
    picked, best = {}, {}
    for by in ("rmse_geomean", "rmse"):
        meta = {"best_val": None, "best_step": None, "bad_evals": 0, "stopped": False, "best_by": by}
        for step, rmse in evals.items():
            _judge(meta, _criterion(meta, {"rmse_m": rmse}), step, 6)
        picked[by], best[by] = meta["best_step"], meta["best_val"]
    assert picked == {"rmse_geomean": 1500, "rmse": 1050}
    assert best == {"rmse_geomean": pytest.approx(geometric_mean(evals[1500])),
                    "rmse": pytest.approx(np.mean(evals[1050]))}
    # the default keeps the plain mean; the other is another run
    assert make_config().train.val_average == "arithmetic"
    assert make_config().run_name() == make_config(val_average="arithmetic").run_name()
    assert make_config().run_name() != make_config(val_average="geometric").run_name()
    from gisnet_jax.data.errors import GisnetError

    with pytest.raises(GisnetError, match="--train.val_average: unknown value 'median'; valid: geometric, arithmetic"):
        make_config(val_average="median")


def test_the_budget_is_left_out_of_the_run_name_so_a_larger_one_extends_the_run(tmp_path):
    """The default budget is 2,500 steps (docs/recipe.md). The run name leaves the budget out,
    so a finished shorter run is the plain command's run, extended; a smaller budget than
    the workdir's is refused."""
    import gisnet_jax.training.workdir as wdmod
    from gisnet_jax.data.batching import BatchSpec
    from gisnet_jax.errors import ConfigMismatchError

    cfg = make_config()
    assert cfg.train.max_steps == 2500 and cfg.train.epochs is None
    assert cfg.run_name() == make_config(max_steps=1500).run_name()
    # the cosine schedule of a default run ends at its last step, at 1% of the peak
    lr = learning_rate(cfg.train, cfg.train.max_steps)
    assert float(lr(cfg.train.max_steps)) == pytest.approx(0.01 * 4e-3) and float(lr(1500)) > 0.3 * 4e-3
    old = make_config(max_steps=1500)
    wdmod.write_run_config(tmp_path, old, "test data", BatchSpec(8, 64))
    assert wdmod.check_workdir_config(tmp_path, cfg) == "extend"
    assert wdmod.check_workdir_config(tmp_path, old) == "resume"
    with pytest.raises(ConfigMismatchError, match="--max-steps: 1500 there, 1000 now"):
        wdmod.check_workdir_config(tmp_path, make_config(max_steps=1000))

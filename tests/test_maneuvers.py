"""Maneuver-conditioned modes (CS-LSTM(M) style): the one-hot changes only its own branch,
padding changes nothing, the metrics are the ones they claim to be, and a run reports,
predicts and plots them."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from conftest import predicted_distribution, small_batch
from gisnet_jax.evaluate import make_eval_step, maneuver_accuracy
from gisnet_jax.models import create_model, model_config
from gisnet_jax.models.gisnet import N_MODES
from gisnet_jax.config import make_config
from gisnet_jax.training import train_and_evaluate

apply_eval = lambda model: jax.jit(lambda v, x: model.apply(v, x, train=False))


def _model(**kw):
    from test_models import _vars

    model = create_model(model_config("gisnet", head="gaussian", maneuvers=True, dropout=0.0, **kw))
    return model, _vars


def test_maneuvers_need_the_gaussian_head():
    with pytest.raises(ValueError, match="Gaussian head"):
        model_config("gisnet", maneuvers=True)


@pytest.mark.slow
def test_the_one_hot_changes_only_its_own_branch(prepared):
    # no batch norm, so that training mode (the labelled branch) and evaluation mode (all
    # branches) normalise alike and can be compared
    model, init = _model(fuse_norm="none")
    b = small_batch(prepared[0], 8)
    v = init(model, b)
    train = jax.jit(lambda v, x: model.apply(v, x, train=True, rngs={"dropout": jax.random.PRNGKey(0)}))
    out = apply_eval(model)(v, b)
    assert out["modes"].shape == (8, N_MODES, 25, 5) and out["mode_logp"].shape == (8, N_MODES)
    np.testing.assert_allclose(np.exp(out["mode_logp"]).sum(-1), 1.0, rtol=1e-5)
    for labels in (np.zeros(8, np.int32), np.arange(8, dtype=np.int32) % N_MODES):
        got = train(v, b._replace(maneuver=labels))["pred"]
        np.testing.assert_allclose(got, np.asarray(out["modes"])[np.arange(8), labels], rtol=1e-4, atol=1e-3)
    # one scene's label moves that scene's prediction and no other
    base = np.asarray(train(v, b._replace(maneuver=np.zeros(8, np.int32)))["pred"])
    moved = np.asarray(train(v, b._replace(maneuver=np.r_[0, 0, 0, 4, 0, 0, 0, 0].astype(np.int32)))["pred"])
    np.testing.assert_array_equal(np.delete(moved, 3, 0), np.delete(base, 3, 0))
    assert np.abs(moved[3] - base[3]).max() > 1e-3
    # evaluation does not read the labels; the most likely mode is the returned prediction
    other = apply_eval(model)(v, b._replace(maneuver=np.full(8, 5, np.int32)))
    np.testing.assert_array_equal(other["modes"], out["modes"])
    best = np.argmax(np.asarray(out["mode_logp"]), -1)
    np.testing.assert_array_equal(out["pred"], np.asarray(out["modes"])[np.arange(8), best])


def test_maneuver_heads_are_padding_invariant(prepared):
    from test_models import _pad_batch

    model, init = _model()
    b = small_batch(prepared[0], 8)
    bp = _pad_batch(b, 17, 5)
    v = init(model, b)
    out, outp = apply_eval(model)(v, b), apply_eval(model)(v, bp)
    for k in ("modes", "mode_logp", "pred"):
        np.testing.assert_allclose(np.asarray(outp[k])[:8], out[k], rtol=1e-5, atol=1e-4)


def test_mixture_nll_displacements_and_confusion(prepared):
    model, init = _model()
    # every one of the six maneuvers among the labels, so that a mode index taken wrongly shows
    b = small_batch(prepared[0], 8)._replace(maneuver=np.r_[0, 1, 2, 3, 4, 5, 1, 3].astype(np.int32))
    v = init(model, b)
    out = {k: np.asarray(x, np.float64) for k, x in apply_eval(model)(v, b).items()}
    _, sums = make_eval_step(model)(v, b)
    sums = {k: np.asarray(x, np.float64) for k, x in sums.items()}
    mask = b.fut_mask & b.sample_mask[:, None]
    # the mixture density written out: sum over modes of p_m times each bivariate normal
    m = out["modes"]
    mx, my, sx, sy, r = (m[..., i] for i in range(5))
    dx, dy = (b.fut[:, None, :, 0] - mx) / sx, (b.fut[:, None, :, 1] - my) / sy
    dens = np.exp(-(dx ** 2 + dy ** 2 - 2 * r * dx * dy) / (2 * (1 - r ** 2))) / (2 * np.pi * sx * sy * np.sqrt(1 - r ** 2))
    nll = -np.log((np.exp(out["mode_logp"])[:, :, None] * dens).sum(1))
    np.testing.assert_allclose(sums["nll"], np.where(mask, nll, 0).sum(0), rtol=1e-4, atol=1e-3)
    # minADE / minFDE: the best of the six modes, per scene
    dist = np.linalg.norm(m[..., :2] - b.fut[:, None], axis=-1)
    n = mask.sum(-1)
    ade = (np.where(mask[:, None], dist, 0).sum(-1) / n[:, None]).min(1)
    fde = dist[np.arange(8), :, n - 1].min(1)
    np.testing.assert_allclose([sums["ade"], sums["fde"], sums["scenes"]], [ade.sum(), fde.sum(), 8], rtol=1e-4)
    # the probability-weighted mean
    w = (np.exp(out["mode_logp"])[:, :, None, None] * m[..., :2]).sum(1)
    np.testing.assert_allclose(sums["sq_weighted"], np.where(mask, ((w - b.fut) ** 2).sum(-1), 0).sum(0), rtol=1e-4,
                               atol=1e-2)
    # the labelled maneuver's mode: lateral class + 3 x longitudinal class
    lat_true, lon_true = b.maneuver % 3, b.maneuver // 3
    own = m[np.arange(8), lat_true + 3 * lon_true, :, :2]
    np.testing.assert_allclose(sums["sq_labelled"], np.where(mask, ((own - b.fut) ** 2).sum(-1), 0).sum(0), rtol=1e-4,
                               atol=1e-2)
    # confusion: rows true, columns predicted; one count per real scene
    want = np.zeros((3, 3), int)
    np.add.at(want, (lat_true, np.argmax(out["lat_logp"], -1)), 1)
    np.testing.assert_array_equal(sums["confusion_lat"], want)
    assert sums["confusion_lon"].sum() == 8
    acc = maneuver_accuracy(sums["confusion_lat"], sums["confusion_lon"])
    assert acc["lateral"] == pytest.approx(np.trace(want) / 8)


def test_labels_in_batches_are_the_protocols(prepared):
    prep = prepared[0]
    b = small_batch(prep, 64)
    k = b.sample_mask
    idx = b.sample_index[k]
    np.testing.assert_array_equal(b.maneuver[k] % 3, prep.s_lat[idx] - 1)
    np.testing.assert_array_equal(b.maneuver[k] // 3, prep.s_lon[idx] - 1)


@pytest.mark.slow
def test_a_maneuver_run_reports_predicts_and_plots(synth_dir, tmp_path):
    """(Resume across the switch from MSE to NLL is tests/test_gaussian.py's; the maneuver
    heads add parameters, not loop state.)"""
    cfg = make_config(data_dir=str(synth_dir), head="gaussian", maneuvers=True, mse_steps=15, batch_size=16,
                      max_steps=30, eval_every=10, eval_batches=1, eval_batch_size=256, patience=100)
    train_and_evaluate(cfg, tmp_path / "a", log=lambda *a: None, progress=False)
    res = json.loads((tmp_path / "a" / "results.json").read_text())
    for k in ("nll", "coverage_1sigma", "coverage_2sigma", "rmse_weighted_m", "rmse_labelled_m"):
        assert len(res[k]) == 5
    acc = res["maneuver_accuracy"]
    assert sum(map(sum, acc["confusion_lateral"])) == res["n_test"] == sum(map(sum, acc["confusion_longitudinal"]))
    assert 0 < res["minade_m"] <= res["minfde_m"]
    recs = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert all("train_maneuver_ce" in r for r in recs)
    assert all("val_lat_accuracy" in r for r in recs if "val_rmse_m" in r)

    _, _, _, dist = predicted_distribution(tmp_path / "a", synth_dir, tmp_path / "c")
    assert dist["mode_mean"].shape == (4, N_MODES, 25, 2) and dist["mode_prob"].shape == (4, N_MODES)
    np.testing.assert_allclose(dist["mode_prob"].sum(-1), 1.0, rtol=1e-5)
    best = dist["mode_prob"].argmax(-1)
    np.testing.assert_allclose(dist["mean"], dist["mode_mean"][np.arange(4), best], rtol=1e-6)

    from gisnet_jax.plots import plot_workdir

    written = plot_workdir(tmp_path / "a", log=lambda *a: None)
    assert sorted(p.name for p in written) == ["learning_curves.png", "rmse_vs_horizon.png", "trajectories.png",
                                               "uncertainty.png"]
    assert all(p.stat().st_size > 10_000 for p in written)


@pytest.mark.slow
def test_maneuver_weight_scales_the_classification_loss_only(prepared):
    """The maneuver heads learn from the classification loss alone, so their gradient scales
    with --maneuver-weight; the decoder learns from the trajectory loss alone, so its
    gradient does not change."""
    from gisnet_jax.training import init_state, make_train_step

    model = create_model(model_config("gisnet", head="gaussian", maneuvers=True, dropout=0.0, fuse_norm="none"))
    b = small_batch(prepared[0], 8)
    tx = optax.sgd(1.0)  # the update is minus the gradient
    state = init_state(model, tx, b, 0)
    before = jax.tree.map(np.asarray, state.params)
    moved = {}
    for w in (1.0, 3.0):
        new, _ = make_train_step(model, tx, maneuver_weight=w)(init_state(model, tx, b, 0), b)
        moved[w] = jax.tree.map(lambda a, p: np.asarray(a) - p, new.params, before)
    # an update is a difference of two float32 parameters: exact to a few of their ulps
    ulps = lambda p: 4 * np.spacing(np.abs(p).max())
    for head in ("lat_head", "lon_head"):
        g1 = moved[1.0][head]["kernel"]
        assert np.abs(g1).max() > 1e-6
        np.testing.assert_allclose(moved[3.0][head]["kernel"], 3.0 * g1, rtol=1e-4, atol=ulps(before[head]["kernel"]))
    np.testing.assert_allclose(moved[3.0]["decoder"]["out"]["kernel"], moved[1.0]["decoder"]["out"]["kernel"],
                               rtol=1e-5, atol=ulps(before["decoder"]["out"]["kernel"]))


def _half_mislabelled(prepared, model):
    """(state, variables, batch, likeliest): a batch of 8 scenes whose first 4 labels are
    their most likely mode under `model`'s initial parameters and whose last 4 are not."""
    from gisnet_jax.training import init_state

    plain, _ = _model(fuse_norm="none", maneuver_branches="labelled")
    b = small_batch(prepared[0], 8)
    state = init_state(model, optax.sgd(1.0), b, 0)
    v = {"params": state.params, "batch_stats": state.batch_stats}
    best = np.argmax(np.asarray(apply_eval(plain)(v, b)["mode_logp"]), -1).astype(np.int32)
    b = b._replace(maneuver=np.where(np.arange(8) < 4, best, (best + 1) % N_MODES).astype(np.int32))
    return state, v, b, best


@pytest.mark.parametrize("nll_from", [10**6, 0], ids=["mse_phase", "nll_phase"])
@pytest.mark.slow
def test_the_likeliest_branch_is_trained_where_it_is_not_the_labelled_one(prepared, nll_from):
    """`maneuver_branches="labelled_and_likeliest"` adds, per scene whose most likely mode is
    not its label, that mode's branch's loss: the summed loss and its gradient are those of
    the labelled branch plus those of the likeliest branch on exactly those scenes."""
    from gisnet_jax.training import step_weights
    from gisnet_jax.training.step import _loss_and_grads

    both, _ = _model(fuse_norm="none", maneuver_branches="labelled_and_likeliest")
    plain, _ = _model(fuse_norm="none", maneuver_branches="labelled")
    state, v, b, best = _half_mislabelled(prepared, both)
    labels = np.asarray(b.maneuver)
    out = both.apply(v, b, train=True, rngs={"dropout": jax.random.PRNGKey(0)})
    np.testing.assert_array_equal(out["likeliest_differs"], np.arange(8) >= 4)
    modes = np.asarray(apply_eval(plain)(v, b)["modes"])
    np.testing.assert_allclose(out["pred_likeliest"], modes[np.arange(8), best], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(out["pred"], modes[np.arange(8), labels], rtol=1e-4, atol=1e-3)

    rng, w = jax.random.PRNGKey(1), step_weights(2.0)
    loss_grads = lambda model, batch: _loss_and_grads(model, state, rng, batch, nll_from, w, maneuver_weight=0.0)
    (got, _), g_got = loss_grads(both, b)
    (lab, _), g_lab = loss_grads(plain, b)
    (lik, _), g_lik = loss_grads(plain, b._replace(maneuver=best, sample_mask=b.sample_mask & (np.arange(8) >= 4)))
    assert abs(float(lik)) > 1e-3
    np.testing.assert_allclose(got, lab + lik, rtol=1e-5)
    close = lambda a, x, y: np.testing.assert_allclose(a, x + y, rtol=1e-3, atol=1e-4 * np.abs(x + y).max() + 1e-6)
    jax.tree.map(close, g_got, g_lab, g_lik)
    # where every label is the most likely mode, nothing is added
    (same, _), _ = loss_grads(both, b._replace(maneuver=best))
    (ref, _), _ = loss_grads(plain, b._replace(maneuver=best))
    np.testing.assert_allclose(same, ref, rtol=1e-6)


@pytest.mark.slow
def test_the_likeliest_branch_can_teach_its_means_alone(prepared):
    """With "labelled_and_likeliest_mean" the likeliest branch's term (NLL phase) has the same
    value, but only the decoder's mean outputs learn from it: the output layer's sigma and rho
    columns get the labelled branch's gradient alone, its mean columns both terms'."""
    from gisnet_jax.training.step import _loss_and_grads

    full, _ = _model(fuse_norm="none", maneuver_branches="labelled_and_likeliest")
    means, _ = _model(fuse_norm="none", maneuver_branches="labelled_and_likeliest_mean")
    plain, _ = _model(fuse_norm="none", maneuver_branches="labelled")
    state, _, b, _ = _half_mislabelled(prepared, full)
    loss_grads = lambda model: _loss_and_grads(model, state, jax.random.PRNGKey(1), b, 0, maneuver_weight=0.0)
    (l_full, _), g_full = loss_grads(full)
    (l_means, _), g_means = loss_grads(means)
    (l_lab, _), g_lab = loss_grads(plain)
    np.testing.assert_allclose(l_means, l_full, rtol=1e-6)
    out = lambda g: np.asarray(g["decoder"]["out"]["kernel"])
    np.testing.assert_allclose(out(g_means)[:, 2:], out(g_lab)[:, 2:], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(out(g_means)[:, :2], out(g_full)[:, :2], rtol=1e-4, atol=1e-4 * np.abs(out(g_full)).max())
    assert np.abs(out(g_full)[:, 2:] - out(g_lab)[:, 2:]).max() > 1e-4 * np.abs(out(g_lab)[:, 2:]).max()


def test_the_likeliest_mode_is_the_default_of_maneuver_runs_only():
    assert model_config("gisnet", head="gaussian", maneuvers=True).maneuver_branches == "labelled_and_likeliest"
    # one decoder: the field is recorded as "labelled" whatever is asked, and names do not move
    assert model_config("gisnet", maneuver_branches="labelled_and_likeliest").maneuver_branches == "labelled"
    assert make_config().run_name() == make_config(maneuver_branches="labelled").run_name()
    # a maneuver run at the default is another run than one trained on the labelled branch alone
    man = dict(head="gaussian", maneuvers=True)
    assert make_config(**man).run_name() == make_config(**man, maneuver_branches="labelled_and_likeliest").run_name()
    assert make_config(**man).run_name() != make_config(**man, maneuver_branches="labelled").run_name()

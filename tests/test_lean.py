"""The lean one-scene path (gisnet_jax/lean.py) predicts what `Predictor.predict` predicts, and
refuses exactly what it refuses."""

import jax
import numpy as np
import pytest

from conftest import jit_init, small_batch
from experiments.bench import plausible_scenes
from gisnet_jax.inference import Predictor, PredictorInputError
from gisnet_jax.lean import lean_unsupported
from gisnet_jax.models import create_model, model_config


def predictor(prepared, name="gisnet", graph_ahead_ft=None, **overrides):
    """A predictor whose every parameter and batch statistic is drawn away from its
    initial value (zero rows, unit variances), so that each enters the prediction."""
    mcfg = model_config(name, **overrides)
    model = create_model(mcfg)
    variables = jit_init(model, {"params": jax.random.PRNGKey(0)}, small_batch(prepared[0], 8), train=False)
    leaves, tree = jax.tree.flatten(variables)
    keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    variables = jax.tree.unflatten(tree, [x + 0.1 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])
    if "batch_stats" in variables:
        bn = variables["batch_stats"]["bn"]
        bn["var"] = np.abs(bn["var"]) + 0.5
    return Predictor(model, variables, mcfg, graph_ahead_ft)


def scenes(prepared, k=6):
    """k test scenes with their neighbours (counts differ; the last has none)."""
    b = small_batch(prepared[0], k, split="test")
    n = int(b.nbr_mask.sum())
    hist, nbr, cell, scene = (np.asarray(a) for a in (b.hist, b.nbr_hist[:n], b.nbr_cell[:n], b.nbr_scene[:n]))
    out = [(hist[i], nbr[scene == i], cell[scene == i]) for i in range(k - 1)]
    return out + [(hist[k - 1], nbr[:0], cell[:0])]


def assert_lean_is_general(pred, cases, **kw):
    assert pred.lean is not None
    for hist, nbr, cell in cases:
        lean = pred.predict_scene(hist, nbr, cell, **kw)
        general = pred.predict(hist[None], nbr, cell, **kw)[0]
        np.testing.assert_allclose(lean, general, rtol=1e-4, atol=2e-3)
    assert pred.lean.programs  # the lean path ran


@pytest.mark.slow  # the not-slow tier holds it to predict() on the benchmark's scene: test_it_refuses_exactly_...
def test_the_default_model_predicts_as_predict_does(prepared):
    pred = predictor(prepared)
    hist, nbr, cell, _ = plausible_scenes(1, 12)  # the benchmark's: 12 neighbours
    assert_lean_is_general(pred, scenes(prepared) + [(hist[0], nbr, cell)])
    hist, nbr, cell = scenes(prepared)[0]
    assert_lean_is_general(pred, [(hist * 0.3048, nbr * 0.3048, cell)], units="m")


@pytest.mark.slow
@pytest.mark.parametrize("name, graph_ahead_ft, overrides", [
    ("cs_lstm", None, {}),
    ("v_lstm", None, {}),
    ("gisnet", None, {"enc_input": "position", "nbr_encoder": "shared", "social_norm": "sum", "gcn_norm": "symmetric",
                      "output": "displacement", "nbr_fuse_init": "lecun"}),  # the paper's
    ("gisnet", 200.0, {"gcn_readout": "neighbours", "gcn_target_encoder": "neighbour", "output": "cv_acceleration"}),
    ("gisnet", None, {"gcn_readout": "node_with_neighbours", "enc_input": "position_target_velocity",
                      "fuse_norm": "none", "use_traj": False, "output": "position", "gcn_layers": 3}),
    ("gisnet", None, {"fuse_dim": 0, "social": "none", "enc_input": "position_velocity", "nbr_fuse_init": "lecun"}),
])
def test_each_configuration_it_covers_predicts_as_predict_does(prepared, name, graph_ahead_ft, overrides):
    pred = predictor(prepared, name, graph_ahead_ft, **overrides)
    cases = scenes(prepared)
    if graph_ahead_ft:  # two vehicles ahead of the grid in the first scene
        hist, nbr, cell = cases[0]
        ahead = hist[None] + np.array([[[-12.0, 130.0]], [[0.0, 170.0]]], np.float32)
        cases[0] = (hist, np.concatenate([nbr, ahead]), np.r_[cell, 39, 39])
    assert_lean_is_general(pred, cases)


def test_what_it_does_not_cover_is_named(prepared):
    assert lean_unsupported(model_config("gisnet", head="gaussian")) == "a Gaussian or maneuver head"
    assert lean_unsupported(model_config("nls_lstm")) == "x_social attention"
    assert lean_unsupported(model_config("mats")) == "model mats"
    assert lean_unsupported(model_config("gisnet")) is None


def test_it_refuses_exactly_what_predict_refuses(prepared):
    """Damaged copies of real scenes: the lean program's checks (inside the compiled program)
    fire on the same ones as `predict`'s, which then names what is wrong; with check=False
    only the shape, NaN, range and one-per-cell checks stay."""
    pred = predictor(prepared)
    rng = np.random.default_rng(0)
    hist, nbr, cell, _ = plausible_scenes(1, 12)  # the benchmark's: 12 neighbours
    hist = hist[0]
    damages = [
        lambda h, n, c: (h + 5.0, n, c),  # the history does not end at (0, 0)
        lambda h, n, c: (h * 5.0, n * 5.0, c),  # too fast
        lambda h, n, c: (h[:, ::-1].copy(), n[:, :, ::-1].copy(), c),  # axes swapped
        lambda h, n, c: ((h[::-1] - h[0]).copy(), n[:, ::-1] - h[0], c),  # time reversed
        lambda h, n, c: (h * 0.3048, n * 0.3048, c),  # metres as feet
        lambda h, n, c: (h, n + [0.0, 40.0], c),  # neighbours off their rows
        lambda h, n, c: (h, n * [-1.0, 1.0], c),  # neighbours on the wrong side
        lambda h, n, c: (h, n, np.r_[c[:-1], c[0]]),  # two in one cell
        lambda h, n, c: (h, n, np.r_[c[:-1], 39]),  # ahead of the grid, for a grid-only model
        lambda h, n, c: (h, n, np.r_[c[:-1], -1]),  # no such cell
        lambda h, n, c: (np.where(np.arange(16)[:, None] == 3, np.nan, h), n, c),
        lambda h, n, c: (h, np.where(np.arange(16)[:, None] == 0, np.inf, n), c),
        lambda h, n, c: (h, n + rng.normal(0, 3.0, n.shape).astype(np.float32), c),  # noise: may or may not fire
        # each of these fires one check alone: a right-lane car beside the target; three side-lane
        # cars 6 ft to the side (lanes of metres, far enough ahead and behind to pass)
        lambda h, n, c: (h, (h + [3.0, 5.0])[None], np.array([2 * 13 + 6])),
        lambda h, n, c: (h, h[None] + np.array([[[-6.0, 40.0]], [[6.0, -60.0]], [[6.0, 75.0]]], np.float32),
                         np.array([9, 2 * 13 + 2, 2 * 13 + 11])),
        lambda h, n, c: (h, n, c),
    ]
    refused = {True: 0, False: 0}
    for damage in damages:
        h, n, c = damage(hist, nbr, cell)
        for check in (True, False):
            fast = pred.lean(h, n, c, check=check)
            try:
                general = pred.predict(h[None], n, c, check=check)[0]
            except PredictorInputError:
                refused[check] += 1
                assert fast is None
                with pytest.raises(PredictorInputError):
                    pred.predict_scene(h, n, c, check=check)  # the message comes through
            else:
                assert fast is not None
                np.testing.assert_allclose(fast, general, rtol=1e-4, atol=2e-3)
    assert refused[True] >= 13 and refused[False] == 5  # with the checks off: the cells, NaN and Inf

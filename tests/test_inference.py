"""The predictor takes its units explicitly and refuses input that is out of its frame."""

import jax
import numpy as np
import pytest

from conftest import jit_init, small_batch
from gisnet_jax.inference import Predictor, PredictorInputError
from gisnet_jax.models import create_model, model_config

FT = 0.3048


@pytest.fixture(scope="module")
def predictor(prepared):
    mcfg = model_config("gisnet")
    model = create_model(mcfg)
    b = small_batch(prepared[0], 8)
    variables = jit_init(model, {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, b, train=False)
    return Predictor(model, variables, mcfg)


def scene():
    """README's example: 60 ft/s straight ahead, one neighbour in the right lane 30 ft ahead."""
    t = np.arange(-15, 1)[:, None] * 0.2
    hist = np.hstack([0 * t, 60.0 * t]).astype(np.float32)
    nbr = (hist + [12.0, 30.0]).astype(np.float32)[None]
    return hist, nbr, np.array([2 * 13 + 8])


def test_a_plausible_scene_passes_and_metres_give_metres(predictor):
    hist, nbr, cell = scene()
    ft = predictor.predict_scene(hist, nbr, cell)
    assert ft.shape == (25, 2) and np.all(np.isfinite(ft))
    m = predictor.predict_scene(hist * FT, nbr * FT, cell, units="m")
    np.testing.assert_allclose(m, ft * FT, rtol=1e-4, atol=1e-4)
    alone = predictor.predict(hist[None] * FT, units="m")  # a lone target: the units say what it is
    np.testing.assert_allclose(alone[0], predictor.predict(hist[None])[0] * FT, rtol=1e-4, atol=1e-4)
    with pytest.raises(PredictorInputError, match="units='furlong'; expected one of ft, m"):
        predictor.predict_scene(hist, units="furlong")


@pytest.mark.parametrize("case, msg", [
    ("metres_as_feet", "overlapping the target: metres given as feet"),
    ("swapped", "sideways in 3 s.*swapped"),
    ("reversed", "drives backwards.*time reversed"),
    ("off_origin", r"last point must be \(0, 0\)"),
    ("too_fast", "a speed of 300 ft/s"),
    ("wrong_row", "30 ft ahead at t but its cell 28 is row 2"),
    ("wrong_side", "in the left lane"),
    ("wrong_lane", "-12.0 ft to the side at t but its cell 21 is in the own lane"),
    ("side_lanes_in_metres", "median.*metres given as feet"),
    ("beyond_grid", "lie 150 ft ahead or behind"),
])
def test_out_of_frame_input_is_refused_with_what_looks_wrong(predictor, case, msg):
    hist, nbr, cell = scene()
    if case == "metres_as_feet":
        hist, nbr = hist * FT, nbr * FT
    elif case == "swapped":
        hist, nbr = hist[:, ::-1].copy(), nbr[:, :, ::-1].copy()
        cell = np.array([1 * 13 + 7])  # the neighbour then sits 12 ft "ahead" in the own lane
    elif case == "reversed":
        hist = (hist[::-1] - hist[0]).astype(np.float32)
        nbr = None
    elif case == "off_origin":
        hist = hist + 5.0
    elif case == "too_fast":
        hist, nbr = hist * 5.0, None
    elif case == "wrong_row":
        cell = np.array([2 * 13 + 2])
    elif case == "wrong_side":
        cell = np.array([0 * 13 + 8])
    elif case == "wrong_lane":  # a left-lane neighbour given an own-lane cell
        nbr = (hist + [-12.0, 30.0]).astype(np.float32)[None]
        cell = np.array([1 * 13 + 8])
    elif case == "side_lanes_in_metres":
        offs = np.array([[-3.7, 40.0], [3.7, -60.0], [3.7, 75.0]], np.float32)  # metres-sized lanes, far apart
        nbr = (hist[None] + offs[:, None]).astype(np.float32)
        cell = np.array([0 * 13 + 9, 2 * 13 + 2, 2 * 13 + 11])
    elif case == "beyond_grid":
        nbr = (hist + [12.0, 150.0]).astype(np.float32)[None]
        cell = np.array([2 * 13 + 12])
    with pytest.raises(PredictorInputError, match=msg) as e:
        predictor.predict_scene(hist, nbr, cell)
    assert "check=False" in str(e.value)
    # the documented escape for expert use
    out = predictor.predict_scene(hist, nbr, cell, check=False)
    assert out.shape == (25, 2)


def test_a_missing_argument_is_named(predictor):
    hist, nbr, _ = scene()
    with pytest.raises(PredictorInputError, match=r"nbr_cell is missing: 1 neighbours given"):
        predictor.predict_scene(hist, nbr)


def test_predict_scene_takes_what_predict_takes(prepared):
    """return_distribution=True: the one scene's mean, sigma and rho, as predict gives them."""
    mcfg = model_config("gisnet", head="gaussian")
    model = create_model(mcfg)
    variables = jit_init(model, {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)},
                           small_batch(prepared[0], 8), train=False)
    pred = Predictor(model, variables, mcfg)
    hist, nbr, cell = scene()
    one = pred.predict_scene(hist, nbr, cell, return_distribution=True)
    many = pred.predict(hist[None], nbr, cell, return_distribution=True)
    assert set(one) == {"mean", "sigma", "rho"} and one["mean"].shape == (25, 2) and one["rho"].shape == (25,)
    for k in one:
        np.testing.assert_array_equal(one[k], many[k][0])


def test_shape_and_nan_checks_stay_on_without_the_frame_checks(predictor):
    hist, nbr, cell = scene()
    with pytest.raises(PredictorInputError, match="NaN"):
        predictor.predict_scene(np.where(np.arange(16)[:, None] == 3, np.nan, hist), check=False)
    with pytest.raises(PredictorInputError, match="two neighbours of one scene in the same cell"):
        predictor.predict_scene(hist, np.concatenate([nbr, nbr]), np.r_[cell, cell], check=False)


def test_the_predictor_compiles_with_its_xla_options_and_computes_the_same(predictor, prepared):
    """The predictor's executables use INFERENCE_COMPILER_OPTIONS (no YNNPACK dot fusions, where
    this XLA has them), and give the model's own jitted output to float tolerance."""
    from gisnet_jax.inference import _apply, inference_compiler_options

    if not inference_compiler_options():
        pytest.skip("this XLA has no YNNPACK fusions to turn off")
    b = small_batch(prepared[0], 8)
    n = int(b.nbr_mask.sum())
    args = (predictor.variables, np.asarray(b.hist), np.asarray(b.nbr_hist), np.asarray(b.nbr_cell),
            np.where(b.nbr_mask, b.nbr_scene, 0).astype(np.int32), np.array([8, n], np.int32))
    plain = jax.jit(lambda *a: _apply(predictor.model, *a))
    if "ynn" not in plain.lower(*args).compile().as_text():
        pytest.skip("XLA:CPU fuses no dots with YNNPACK on this machine")  # nothing for the options to change
    assert "ynn" not in predictor._fn.lower(*args).compile().as_text()
    got = predictor.predict(b.hist, b.nbr_hist[:n], b.nbr_cell[:n], b.nbr_scene[:n], check=False)
    np.testing.assert_allclose(got, np.asarray(plain(*args))[:8], rtol=1e-5, atol=1e-4)


def test_vehicles_ahead_of_the_grid_only_for_a_model_trained_with_them(predictor, prepared):
    """Cell 39 (AHEAD_CELL): refused by a grid-only model; taken by one trained with
    --graph-ahead, any number of them, from 90 ft up to its reach ahead."""
    hist, nbr, cell = scene()
    mcfg = model_config("gisnet", nbr_fuse_init="lecun")  # x_info in the output from the start
    model = create_model(mcfg)
    variables = jit_init(model, {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)},
                           small_batch(prepared[0], 8), train=False)
    far = np.concatenate([nbr, nbr + [-12.0, 100.0], nbr + [-12.0, 140.0]])  # 130, 170 ft ahead in the own lane
    cells = np.r_[cell, 39, 39]
    with pytest.raises(PredictorInputError, match="only for a model trained with --graph-ahead"):
        predictor.predict_scene(hist, far, cells)
    ahead = Predictor(model, variables, mcfg, graph_ahead_ft=200.0)
    out = ahead.predict_scene(hist, far, cells)
    assert out.shape == (25, 2) and np.all(np.isfinite(out))
    assert not np.allclose(out, ahead.predict_scene(hist, nbr, cell), atol=1e-6)  # the graph sees them
    with pytest.raises(PredictorInputError, match="cell 39 holds vehicles from 90 up to 200 ft ahead"):
        ahead.predict_scene(hist, far + [0.0, 60.0], cells)
    with pytest.raises(PredictorInputError, match="values 34..40, expected 0..39"):
        ahead.predict_scene(hist, far, np.r_[cell, 39, 40])


@pytest.mark.skipif(jax.device_count("cpu") < 2, reason="needs 2 CPU devices (tests/conftest.py makes them)")
def test_a_large_call_is_split_across_devices_and_predicts_as_one(predictor, prepared, monkeypatch):
    """From SHARD_MIN_SCENES scenes on, a call runs as one part per CPU device, each with its
    own neighbours (here the scenes' counts differ, so the parts' neighbour slots do); the
    predictions are those of one call on one device, to float rounding, in the same order."""
    import gisnet_jax.inference as inference

    b = small_batch(prepared[0], 256, split="test")
    n = int(b.nbr_mask.sum())
    args = (b.hist, b.nbr_hist[:n], b.nbr_cell[:n], b.nbr_scene[:n])
    split = predictor.predict(*args, check=False)
    assert any(len(s) == 3 for s in predictor.compiled_shapes)  # (devices, scenes, neighbour slots)
    monkeypatch.setattr(inference, "SHARD_MIN_SCENES", 10 ** 9)
    whole = predictor.predict(*args, check=False)
    assert split.shape == whole.shape == (256, 25, 2)
    np.testing.assert_allclose(split, whole, rtol=1e-5, atol=1e-3)
    assert not np.allclose(split[:128], split[128:])  # each part predicted its own scenes

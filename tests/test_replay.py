"""GAIL-GRU's replay simulator and its policies: kinematics, beams, the replay of recorded
tracks, the lanes, the GAIL reward and advantages, deterministic rollouts, bit-exact resume."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from conftest import jit_init, same_budget_batches, small_batch, straight_and_resumed
from gisnet_jax.data.batching import lane_markings
from gisnet_jax.models import create_model, model_config
from gisnet_jax.sim import replay as R
from gisnet_jax.training import init_state, make_train_step
from gisnet_jax.training.imitation import gae, gail_reward


def _state(x=0.0, y=0.0, speed=50.0, heading=0.0):
    return R.EgoState(jnp.array([x, y]), jnp.asarray(speed), jnp.asarray(heading), jnp.asarray(0.0))


def test_kinematic_step_against_the_formula():
    s = _state(1.0, 2.0, 40.0, 0.05)
    a, w, dt = 3.0, -0.4, R.DT
    got = R.kinematic_step(s, jnp.array([a, w]))
    v, th = 40.0 + a * dt, 0.05 + w * dt
    np.testing.assert_allclose(float(got.speed), v, rtol=1e-6)
    np.testing.assert_allclose(float(got.heading), th, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(got.pos), [1.0 + v * dt * np.sin(th), 2.0 + v * dt * np.cos(th)], rtol=1e-6)
    assert float(got.accel) == a


def _beams(nbr_pos, nbr_vel=None, dims=(15.0, 6.0), ego=None):
    ego = ego or _state()
    pos = jnp.array(nbr_pos, jnp.float32).reshape(-1, 2)
    vel = jnp.zeros_like(pos) if nbr_vel is None else jnp.array(nbr_vel, jnp.float32).reshape(-1, 2)
    d = jnp.broadcast_to(jnp.array(dims, jnp.float32), pos.shape)
    origin = ego.pos - 0.5 * 15.0 * jnp.array([jnp.sin(ego.heading), jnp.cos(ego.heading)])
    ego_vel = ego.speed * jnp.array([jnp.sin(ego.heading), jnp.cos(ego.heading)])
    rng, rate = R.beams(origin, ego.heading, ego_vel, pos, vel, d, jnp.ones(pos.shape[0], bool))
    return np.asarray(rng), np.asarray(rate)


def test_beams_on_hand_made_scenes():
    """From the ego's centre (front centre at 0, 15 ft long: centre at y = -7.5)."""
    # none: every beam at its range, no range rate
    rng, rate = _beams(np.zeros((0, 2)))
    assert np.all(rng == R.BEAM_RANGE_FT) and np.all(rate == 0)
    # a car straight ahead, front at y = 50 (rear at 35), 10 ft/s faster: beam 0 meets its rear
    rng, rate = _beams([[0.0, 50.0]], [[0.0, 60.0]])
    np.testing.assert_allclose(rng[0], 35.0 + 7.5, rtol=1e-6)
    np.testing.assert_allclose(rate[0], 10.0, rtol=1e-5)
    assert rng[R.N_BEAMS // 2] == R.BEAM_RANGE_FT  # nothing behind
    # beam 1, 18 degrees to the right, passes the car: at its rear (42.5 ft on) it is 13.8 ft
    # aside, beyond the box's 3 ft
    assert rng[1] == R.BEAM_RANGE_FT and rate[1] == 0
    # a car beside on the right: front centre (12, 0), 6 ft wide: its left side at x = 9,
    # spanning y -15 .. 0, which the ray at y = -7.5 meets; the car beside runs at the ego's speed
    rng, rate = _beams([[12.0, 0.0]], [[0.0, 50.0]])
    np.testing.assert_allclose(rng[R.N_BEAMS // 4], 9.0, rtol=1e-6)
    np.testing.assert_allclose(rate[R.N_BEAMS // 4], 0.0, atol=1e-4)
    assert rng[3 * R.N_BEAMS // 4] == R.BEAM_RANGE_FT  # nothing on the left
    # two cars ahead in one line: the nearer one
    rng, _ = _beams([[0.0, 100.0], [0.0, 50.0]])
    np.testing.assert_allclose(rng[0], 42.5, rtol=1e-6)
    # turned 90 degrees to the right, the ego's first beam points at the car beside
    ego = R.EgoState(jnp.array([7.5, -7.5]), jnp.asarray(0.0), jnp.asarray(np.pi / 2), jnp.asarray(0.0))
    rng, _ = _beams([[12.0, 0.0]], ego=ego)
    np.testing.assert_allclose(rng[0], 9.0, rtol=1e-5)


def _scenes(prep, n=16):
    b = small_batch(prep, n, moving=True)
    return b, R.scene_of_batch(jax.tree.map(lambda x: None if x is None else jnp.asarray(x), b))


def test_the_kinematics_replay_the_recorded_tracks(prepared):
    """From the recorded state at t, the actions read off a track give back its future points."""
    b, scene = _scenes(prepared[0])
    actions = jax.vmap(R.expert_actions)(scene.ego)[:, R.T_START - 1:]
    start = jax.vmap(lambda tr: R.ego_state_at(tr, R.T_START))(scene.ego)
    pos = np.asarray(jax.vmap(R.replay)(start, actions))
    rec = b.fut_mask & b.sample_mask[:, None]  # each point depends on the actions before it only
    assert rec.sum() >= 100
    np.testing.assert_allclose(pos[rec], b.fut[rec], atol=1e-3)
    assert np.abs(b.fut[rec]).max() > 50.0  # the tracks move


def test_scenes_hold_each_scenes_neighbours_nearest_first(prepared):
    b, scene = _scenes(prepared[0])
    assert np.bincount(b.nbr_scene[b.nbr_mask], minlength=16).max() <= R.SLOTS  # none left out here
    for s in range(16):
        mine = np.flatnonzero(b.nbr_mask & (b.nbr_scene == s))
        order = mine[np.argsort(np.sum(b.nbr_hist[mine, -1] ** 2, -1), kind="stable")]
        n = len(order)
        np.testing.assert_array_equal(np.asarray(scene.nbrs[s, :n, :16]), b.nbr_hist[order])
        np.testing.assert_array_equal(np.asarray(scene.nbrs[s, :n, 16:]), b.nbr_fut[order])
        np.testing.assert_array_equal(np.asarray(scene.nbr_valid[s, :n, 16:]), b.nbr_fut_mask[order])
        np.testing.assert_array_equal(np.asarray(scene.nbr_dims[s, :n]), b.nbr_dims[order])
        assert not np.asarray(scene.nbr_valid[s, n:]).any()
    assert int(b.nbr_mask.sum()) > 16


def test_lane_markings_of_the_synthetic_road(prepared):
    """The synthetic road's lanes are 12 ft wide with centres at 6, 18, ...: its boundaries at
    multiples of 12, the right edge repeated to the table's end."""
    prep = prepared[0]
    marks = lane_markings(prep)[int(prep.row_ds[0])]
    top = int(prep.row_lane.max())
    np.testing.assert_allclose(marks[: top + 1], 12.0 * np.arange(top + 1), atol=0.6)
    assert np.all(marks[top + 1:] == marks[top])
    x = 12.0 * 2.5  # inside lane 3: its markings at 24 and 36
    left, right = R._lane_of(jnp.asarray(x), jnp.asarray(marks))
    np.testing.assert_allclose([float(left), float(right)], [24.0, 36.0], atol=0.6)
    left, right = R._lane_of(jnp.asarray(1e4), jnp.asarray(marks))  # off the road: the outer lane
    np.testing.assert_allclose(float(right), marks[top])


def test_reward_has_gails_sign_and_gae_matches_a_loop():
    logits = jnp.linspace(-5, 5, 11)
    r = np.asarray(gail_reward(logits))
    d = 1 / (1 + np.exp(-np.asarray(logits)))
    np.testing.assert_allclose(r, -np.log(1 - d), rtol=1e-5)
    assert np.all(np.diff(r) > 0) and np.all(r > 0)  # the more recorded a pair looks, the more reward
    rng = np.random.default_rng(0)
    reward, value = rng.normal(size=(3, 6)), rng.normal(size=(3, 6))
    adv, ret = gae(jnp.asarray(reward), jnp.asarray(value), jnp.ones((3, 6), bool), 0.9, 0.8)
    expect = np.zeros((3, 6))
    for b in range(3):
        a = 0.0
        for t in reversed(range(6)):
            nxt = value[b, t + 1] if t + 1 < 6 else 0.0
            a = reward[b, t] + 0.9 * nxt - value[b, t] + 0.9 * 0.8 * a
            expect[b, t] = a
    np.testing.assert_allclose(np.asarray(adv), expect, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), expect + value, rtol=1e-5)


@pytest.mark.parametrize("name", [pytest.param("bc_gru", marks=pytest.mark.slow), "gail_gru"])  # one module
def test_rollouts_are_deterministic_and_do_not_depend_on_the_batch(prepared, name):
    """A scene's rollouts depend on its sample index only: the same twice, and the same in a
    batch of other scenes; the prediction is the mean of the rollouts."""
    prep = prepared[0]
    a, b = small_batch(prep, 8), small_batch(prep, 8, offset=4)
    model = create_model(model_config(name))
    variables = jit_init(model, jax.random.PRNGKey(0), a)
    apply = jax.jit(lambda v, x: model.apply(v, x, train=False))
    out1, out2, other = apply(variables, a), apply(variables, a), apply(variables, b)
    np.testing.assert_array_equal(np.asarray(out1["pred"]), np.asarray(out2["pred"]))
    np.testing.assert_allclose(np.asarray(out1["modes"][4:8]), np.asarray(other["modes"][0:4]), atol=1e-4)
    np.testing.assert_allclose(np.asarray(out1["pred"]), np.asarray(out1["modes"]).mean(1), rtol=1e-5, atol=1e-5)
    assert np.std(np.asarray(out1["modes"])[:, :, -1], axis=1).min() > 0  # the rollouts differ


def test_gail_resume_is_bit_exact(prepared, tmp_path):
    """gail_gru over its cloning phase and into GAIL: 6 steps straight equal 3 steps, a checkpoint, a
    restore into a fresh state and 3 more, to the bit, the discriminator's state included."""
    batches = same_budget_batches(prepared[0], 6)
    model = create_model(model_config("gail_gru"))
    tx = optax.adam(1e-3)
    step = make_train_step(model, tx, total_steps=4)  # steps 0, 1 clone; 2 .. 5 GAIL
    fresh = lambda: init_state(model, tx, batches[0], 0)
    cloning = step(fresh(), batches[0])[1]  # step 0
    gail = step(fresh().replace(step=jnp.array(2, jnp.int32)), batches[0])[1]
    assert np.isfinite(float(cloning["bc_nll"])) and np.isnan(float(cloning["d_loss"]))
    assert np.isfinite(float(gail["d_loss"])) and np.isnan(float(gail["bc_nll"]))
    a, b = straight_and_resumed(step, fresh, batches, tmp_path, at=3)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert len(jax.tree.leaves(a.adversary)) >= 6


def test_cloning_learns_the_recorded_actions(prepared):
    """bc_gru's cloning loss falls over 30 steps on a few batches."""
    batches = same_budget_batches(prepared[0], 3, 16)
    model = create_model(model_config("bc_gru"))
    tx = optax.adam(3e-3)
    step = make_train_step(model, tx, total_steps=30)
    state = init_state(model, tx, batches[0], 0)
    nll = []
    for i in range(30):
        state, m = step(state, batches[i % 3])
        nll.append(float(m["bc_nll"]))
    assert np.mean(nll[-3:]) < np.mean(nll[:3]) - 0.3


def test_the_predictor_rolls_the_policy_out_as_the_model_does(prepared):
    """Predictor.predict with the scenes' neighbour futures, sizes and lanes gives the model's
    rollouts (the predictor keys every scene's draws by index 0); without futures the
    neighbours hold their last velocity."""
    from gisnet_jax.inference import Predictor, PredictorInputError

    prep = prepared[0]
    b = small_batch(prep, 8, moving=True)
    cfg = model_config("gail_gru")
    model = create_model(cfg)
    variables = jit_init(model, jax.random.PRNGKey(3), b)
    n = int(b.nbr_mask.sum())
    # the predictor's neighbours have all 25 future points
    same = b._replace(sample_index=np.zeros_like(b.sample_index), fut_mask=np.ones_like(b.fut_mask),
                      nbr_fut_mask=np.broadcast_to(b.nbr_mask[:, None], b.nbr_fut_mask.shape))
    want = np.asarray(jax.jit(lambda v, x: model.apply(v, x, train=False))(variables, same)["pred"])
    pred = Predictor(model, variables, cfg)
    got = pred.predict(b.hist, b.nbr_hist[:n], b.nbr_cell[:n], b.nbr_scene[:n], check=False, nbr_fut=b.nbr_fut[:n],
                       dims=b.dims, nbr_dims=b.nbr_dims[:n], markings=b.markings)
    np.testing.assert_allclose(got, want, atol=1e-3)
    # the default: constant velocity from each neighbour's last history step
    step = b.nbr_hist[:n, -1] - b.nbr_hist[:n, -2]
    cv = b.nbr_hist[:n, -1, None] + step[:, None] * np.arange(1, 26)[None, :, None]
    a = pred.predict(b.hist, b.nbr_hist[:n], b.nbr_cell[:n], b.nbr_scene[:n], check=False, dims=b.dims,
                     nbr_dims=b.nbr_dims[:n], markings=b.markings)
    c = pred.predict(b.hist, b.nbr_hist[:n], b.nbr_cell[:n], b.nbr_scene[:n], check=False, nbr_fut=cv,
                     dims=b.dims, nbr_dims=b.nbr_dims[:n], markings=b.markings)
    np.testing.assert_allclose(a, c, atol=1e-4)
    one = pred.predict_scene(b.hist[0], check=False)  # no neighbours, the default road and sizes
    assert one.shape == (25, 2) and np.isfinite(one).all()
    with pytest.raises(PredictorInputError, match="markings"):
        pred.predict(b.hist[:1], check=False, markings=np.zeros((1, 9)))


@pytest.mark.slow
def test_policies_train_end_to_end_and_load_for_prediction(synth_dir, tmp_path):
    """A short gail_gru run through train_and_evaluate (both phases) writes one rollout's RMSE
    beside the mean's, its best checkpoint is from the GAIL phase, and load_predictor rolls it
    out; asked for two devices it is refused before anything is written."""
    from gisnet_jax.config import make_config
    from gisnet_jax.errors import GisnetError
    from gisnet_jax.inference import load_predictor
    from gisnet_jax.training import train_and_evaluate

    kw = dict(data_dir=str(synth_dir), batch_size=16, max_steps=8, eval_every=2, eval_batches=1,
              eval_batch_size=64, patience=100)
    res = train_and_evaluate(make_config(model="gail_gru", **kw), tmp_path / "g", log=lambda *a: None, progress=False)
    assert len(res["rmse_one_sample_m"]) == 5 and all(np.isfinite(res["rmse_m"])) and res["best_step"] > 4
    recs = [json.loads(x) for x in (tmp_path / "g" / "metrics.jsonl").read_text().splitlines()]
    assert [r["phase"] for r in recs if r["step"] in (4, 6)] == ["bc", "gail"]
    assert "train_bc_nll" in recs[0] and "train_d_loss" in recs[-1] and "train_reward" in recs[-1]
    t = np.arange(-15, 1)[:, None] * 0.2
    hist = np.hstack([0 * t, 60.0 * t]).astype(np.float32)
    future = load_predictor(tmp_path / "g").predict_scene(hist)
    assert future.shape == (25, 2) and future[-1, 1] > 100.0  # it drives on
    with pytest.raises(GisnetError, match="one device"):
        train_and_evaluate(make_config(model="bc_gru", batch_shards=2, **kw), tmp_path / "b", log=lambda *a: None,
                           progress=False, devices=2)
    assert not (tmp_path / "b").exists()

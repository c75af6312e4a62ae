"""Data parallelism: a batch split across devices (or processes) gives the single-device numbers."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import jit_init
from gisnet_jax.config import TrainConfig, make_config
from gisnet_jax.data.batching import epoch_order, make_batch
from gisnet_jax.models import create_model, model_config
from gisnet_jax.training import init_state, make_optimizer, make_train_step
from gisnet_jax.training.sharding import (AXIS, GlobalBatches, concat_batches, make_mesh, plan_global_batches,
                                          replicate, sub_spec)

needs_two = pytest.mark.skipif(jax.device_count() < 2, reason="needs 2 CPU devices (tests/conftest.py makes them)")


def _close(a, b, rtol):
    """Leaves of two trees equal to `rtol` relative to each leaf's scale (at least 1e-3)."""
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b)):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        scale = max(np.max(np.abs(y)), 1e-3)
        assert np.max(np.abs(x - y)) <= rtol * scale, (jax.tree_util.keystr(path), np.max(np.abs(x - y)) / scale)


@needs_two
@pytest.mark.parametrize("shards, variant", [(2, "default"), (1, "default"), (2, "beta-nll")])
def test_sharded_step_equals_the_single_device_step(prepared, shards, variant):
    """20 steps of the default recipe (Adam on its schedule, the parameter average) on 2
    devices (2 sub-batches: one each; 1 sub-batch: half of it each) against one device on the
    same global batches; clipping is active, so a wrongly scaled gradient would show, and
    dropout is on (each scene slot draws the same mask either way). "beta-nll": a Gaussian
    head trained by beta-NLL, whose weights are normalised over the global batch, with
    x_info's fuse rows drawn rather than zero, so that the graph branch enters the loss from
    the first step and a sharding defect in its segment sums would show at once.

    The two agree to float rounding, not to the bit (XLA fuses the two programs' reductions
    differently): the losses to 2e-5 over the 20 steps, where 1e-4 is asked. Adam would
    amplify that rounding into whole steps in a parameter whose gradient is zero in exact
    arithmetic; none is left (gisnet_jax/models/gisnet.py, before_batch_norm)."""
    prep = prepared[0]
    cfg = TrainConfig(batch_size=32, clip_norm=0.5, batch_shards=shards)
    sub = sub_spec(prep, cfg.batch_size, shards)
    plan = plan_global_batches(prep.nbr_counts(), epoch_order(prep.split_indices("train"), 0, 0, True), sub, shards)[:20]
    gaussian = variant == "beta-nll"
    mcfg = model_config("gisnet", **(dict(head="gaussian", nbr_fuse_init="lecun") if gaussian else {}))
    loss_kw = {"nll_from": 0, "nll_beta": 1.0} if gaussian else {}
    model, tx = create_model(mcfg), make_optimizer(cfg, len(plan))
    mesh = make_mesh()
    to_devices = GlobalBatches(prep, sub, mesh)
    one = lambda subs: concat_batches([make_batch(prep, s, sub) for s in subs])
    state = init_state(model, tx, one(plan[0]), 0, cfg.ema)
    step1 = make_train_step(model, tx, cfg.ema, **loss_kw)
    step2 = make_train_step(create_model(mcfg, AXIS), tx, cfg.ema, mesh=mesh, **loss_kw)
    s1, s2 = state, replicate(jax.tree.map(jnp.copy, state), mesh)
    clipped = 0
    for subs in plan:
        s1, m1 = step1(s1, one(subs))
        s2, m2 = step2(s2, to_devices(subs))
        clipped += float(m1["grad_norm"]) > cfg.clip_norm
        for k in ("loss", "grad_norm") + (("nll",) if gaussian else ()):
            np.testing.assert_allclose(float(m2[k]), float(m1[k]), rtol=1e-4, err_msg=k)
    assert clipped >= 10  # the check above would see a gradient off by a factor
    for a, b in ((s2.params, s1.params), (s2.ema_params, s1.ema_params), (s2.batch_stats, s1.batch_stats),
                 (s2.opt_state, s1.opt_state)):
        _close(a, b, rtol=1e-4)


@needs_two
def test_psum_as_one_sums_every_leaf_in_one_rendezvous():
    """The step's psums as one flat buffer: each leaf (any shape, float or int) the sum of the
    devices' leaves, and the compiled program a single all-reduce of a single operand (a
    tuple all-reduce costs a rendezvous per leaf on CPU devices)."""
    from jax.sharding import PartitionSpec as P

    from gisnet_jax.models.layers import psum_as_one

    mesh = make_mesh()
    rng = np.random.default_rng(0)
    tree = {"w": rng.normal(size=(2, 3, 4)).astype(np.float32), "b": rng.normal(size=(2, 5)).astype(np.float32),
            "n": np.array([[3], [4]], np.int32), "s": rng.normal(size=(2, 1)).astype(np.float32)}
    f = jax.jit(jax.shard_map(lambda t: psum_as_one(jax.tree.map(lambda x: x[0], t), AXIS), mesh=mesh,
                              in_specs=P(AXIS), out_specs=P(), check_vma=False))
    out = f(tree)
    for k, x in tree.items():
        assert out[k].dtype == x.dtype and out[k].shape == x.shape[1:], k
        np.testing.assert_allclose(np.asarray(out[k]), x.sum(0), rtol=1e-6, err_msg=k)
    hlo = f.lower(tree).compile().as_text()
    reduces = [line for line in hlo.splitlines() if " all-reduce(" in line]
    assert len(reduces) == 1 and reduces[0].split(" all-reduce(")[1].split(")")[0].count("%") == 1, reduces
    assert psum_as_one(tree, None) is tree


@pytest.mark.slow
def test_two_processes_equal_one_device(synth_dir, tmp_path):
    """Two processes on 127.0.0.1 (gloo, one CPU device each) against one device on the same
    global batches: per-step loss and gradient norm, and the parameters after 20 steps of the
    default recipe, to the tolerance of test_sharded_step_equals_the_single_device_step."""
    import socket
    import subprocess
    import sys
    from pathlib import Path

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    worker = Path(__file__).with_name("distributed_worker.py")
    env = {**__import__("os").environ, "PYTHONPATH": str(worker.parents[1])}
    procs = [subprocess.Popen(["timeout", "-s", "KILL", "240", sys.executable, str(worker), str(port), str(i),
                               str(synth_dir), str(tmp_path)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for i in range(2)]
    outs = [p.communicate()[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs

    import importlib.util

    spec = importlib.util.spec_from_file_location("distributed_worker", worker)
    w = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(w)
    from gisnet_jax.data.cache import prepare

    prep, _ = prepare(synth_dir, tmp_path / "cache_single", log=lambda *a: None)
    sub, plan = w.global_batches(prep)
    mcfg = model_config("gisnet", **w.MODEL)
    tx, model = w.optimizer(), create_model(mcfg)
    one = lambda subs: concat_batches([make_batch(prep, s, sub) for s in subs])
    state = init_state(model, tx, make_batch(prep, plan[0][0], sub), 0, 0.995)
    step = make_train_step(model, tx, 0.995)
    losses = []
    for subs in plan:
        state, m = step(state, one(subs))
        losses.append([float(m["loss"]), float(m["grad_norm"])])
    got = np.load(tmp_path / "params.npz")
    np.testing.assert_allclose(got["losses"], np.array(losses), rtol=1e-4)
    assert sum(g > w.CLIP for _, g in losses) >= 10
    flat = {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(state.params)}
    _close([got[k] for k in flat], list(flat.values()), rtol=1e-4)


@needs_two
@pytest.mark.parametrize("first, then", [(2, 1), (1, 2)])
@pytest.mark.slow
def test_a_run_resumes_on_another_device_count(synth_dir, tmp_path, first, then):
    """Interrupted after its step-13 Ctrl-C (its latest checkpoint is step 10) on `first`
    devices and resumed on `then`: the continuation gives the uninterrupted run's losses, to
    the float rounding in which one and two devices differ (test_sharded_step_equals_the_single_device_step)."""
    from gisnet_jax.training import train_and_evaluate

    cfg = make_config(data_dir=str(synth_dir), batch_size=16, batch_shards=2, max_steps=20, eval_every=10,
                      eval_batches=1, eval_batch_size=256, patience=100)
    quiet = dict(log=lambda *a: None, progress=False)

    def record(into):
        return lambda step, m: into.__setitem__(step, float(m["loss"]))

    straight = {}
    train_and_evaluate(cfg, tmp_path / "straight", devices=first, on_step=record(straight), **quiet)

    before = {}

    def stop(step, m):
        before[step] = float(m["loss"])
        if step == 13:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_and_evaluate(cfg, tmp_path / "b", devices=first, on_step=stop, **quiet)
    assert before == {s: straight[s] for s in range(1, 14)}  # the same run up to the interruption
    resumed, logs = {}, []
    res = train_and_evaluate(cfg, tmp_path / "b", devices=then, on_step=record(resumed), log=logs.append,
                             progress=False)
    assert any("resuming from step 10" in str(m) for m in logs) and sorted(resumed) == list(range(11, 21))
    np.testing.assert_allclose([resumed[s] for s in range(11, 21)], [straight[s] for s in range(11, 21)], rtol=1e-4)
    assert res["train_steps"] == 20


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_a_lost_process_stops_the_other_and_a_restart_resumes(synth_dir, tmp_path):
    """Two training processes; one is killed after the first checkpoint. The other leaves
    within 2 minutes (it takes the other as lost after --process-timeout / 4 = 10 s),
    non-zero, with one line saying what happened; the same two commands then resume from the
    checkpoint and finish."""
    import os
    import subprocess
    import sys
    import time

    wd = tmp_path / "run"
    port = _free_port()
    args = ["--data-dir", str(synth_dir), "--batch-size", "16", "--max-steps", "20", "--eval-every", "10",
            "--eval-batches", "1", "--train.eval_batch_size", "256", "--train.bn_batches", "1",
            "--train.patience", "100", "--no-progress", "--workdir", str(wd),
            "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-timeout", "40"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}

    def start(i, port_args=args):
        return subprocess.Popen([sys.executable, "-m", "experiments.train_ngsim", *port_args, "--process-id", str(i)],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    procs = [start(0), start(1)]
    try:
        deadline = time.time() + 180
        while not any(p.name.isdigit() for p in (wd / "checkpoints" / "latest").glob("*")) and time.time() < deadline:
            assert procs[0].poll() is None, procs[0].communicate()
            time.sleep(0.1)
        procs[1].kill()
        t0 = time.time()
        out, err = procs[0].communicate(timeout=120)
        assert time.time() - t0 < 120
    finally:
        for p in procs:
            p.kill()
    # our one line and our exit status (a library may log a failed background checkpoint
    # write before it, when the kill lands during a save)
    assert procs[0].returncode == 3, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: process 0 lost the other processes") and "start every process again" in last
    args[args.index(f"127.0.0.1:{port}")] = f"127.0.0.1:{_free_port()}"
    procs = [start(0, args), start(1, args)]
    try:
        outs = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    assert "resuming from step" in outs[0][0]
    assert json.loads((wd / "results.json").read_text())["train_steps"] == 20


@needs_two
@pytest.mark.slow
def test_one_and_two_devices_give_the_same_test_rmse(synth_dir, tmp_path):
    """40 steps of the default recipe (its batch too) on one device and on two: the test RMSE
    at every horizon within 1e-3 relative, as README states for any run of 40 steps."""
    from gisnet_jax.training import train_and_evaluate

    cfg = make_config(data_dir=str(synth_dir), max_steps=40, eval_every=20, eval_batches=1)
    quiet = dict(log=lambda *a: None, progress=False)
    one, two = (train_and_evaluate(cfg, tmp_path / f"d{n}", devices=n, **quiet) for n in (1, 2))
    assert one["train_steps"] == two["train_steps"] == 40
    np.testing.assert_allclose(two["rmse_m"], one["rmse_m"], rtol=1e-3)


@needs_two
@pytest.mark.parametrize("n_samples, parts", [(600, 3), (1000, 4)])
def test_scoring_on_two_devices_gives_the_one_device_figures_and_predictions(prepared, n_samples, parts):
    """evaluate_split with each batch split across 2 devices: the same RMSE, NLL and context
    figures to float rounding, and the same predictions in the same sample order; also where
    the last batch has one device's part only."""
    from gisnet_jax.data.batching import plan_batches
    from gisnet_jax.evaluate import evaluate_split, make_eval_step
    from gisnet_jax.training.data import batch_spec

    prep = prepared[0]
    idx = prep.split_indices("test")[:n_samples]
    assert len(plan_batches(prep.nbr_counts(), idx, batch_spec(prep, 256))) == parts  # 3: the last on one device
    model = create_model(model_config("gisnet", head="gaussian"))
    first = make_batch(prep, idx[:8], sub_spec(prep, 8, 1))
    variables = jit_init(model, {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, first, train=False)
    step, spec = make_eval_step(model), batch_spec(prep, 512)
    one = evaluate_split(step, variables, prep, idx, spec, collect=True)
    two = evaluate_split(step, variables, prep, idx, spec, collect=True, devices=tuple(jax.devices()[:2]))
    assert one["n"] == two["n"] == n_samples
    np.testing.assert_array_equal(two["sample_index"], one["sample_index"])
    np.testing.assert_allclose(two["pred"], one["pred"], rtol=1e-5, atol=1e-4)
    for k in ("rmse_m_per_step", "nll_per_step", "coverage_2sigma"):
        np.testing.assert_allclose(two[k], one[k], rtol=1e-5)
    for group, rec in one["rmse_m_by_context"].items():
        assert two["rmse_m_by_context"][group]["n"] == rec["n"]
        np.testing.assert_allclose(two["rmse_m_by_context"][group]["rmse_m"], rec["rmse_m"], rtol=1e-5)


def test_auto_takes_the_most_devices_the_sub_batches_allow(prepared):
    """--devices auto: every device that can share the batch's sub-batches (the count divides
    the shard count, or is a multiple of it that divides the sub-batch); one for the models
    whose step is not sharded; a count that cannot share them is refused with the rule."""
    import argparse

    from gisnet_jax.errors import GisnetError
    from gisnet_jax.training.loop import _mesh
    from gisnet_jax.training.sharding import fitting_devices, parse_devices

    assert [fitting_devices(n, 2, 64) for n in (1, 2, 3, 4, 5, 6, 8)] == [1, 2, 2, 4, 4, 4, 8]
    assert fitting_devices(8, 2, 6) == 6 and fitting_devices(3, 3, 5) == 3
    assert parse_devices("auto") == "auto" and parse_devices("3") == 3
    for bad in ("0", "two"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected auto or a device count"):
            parse_devices(bad)
    sub = sub_spec(prepared[0], 32, 2)
    if jax.device_count() >= 2:
        assert _mesh(make_config(), sub, "auto").size == 2
    assert _mesh(make_config(model="bc_gru"), sub, "auto") is None
    assert _mesh(make_config(), sub, 1) is None
    with pytest.raises(GisnetError, match="bc_gru trains on one device"):
        _mesh(make_config(model="bc_gru"), sub, 2)
    with pytest.raises(GisnetError, match="this process sees"):
        _mesh(make_config(), sub, jax.device_count() + 1)

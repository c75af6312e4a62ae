"""End to end: train -> checkpoint -> evaluate, resume, refusal, results, predictor."""

import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import SHARED_NGSIM, small_batch
from experiments.bench import REFERENCE
from gisnet_jax.inference import PredictorInputError, load_predictor
from gisnet_jax.errors import ConfigMismatchError, TrainingDivergedError
from gisnet_jax.config import Config, make_config
from gisnet_jax.training import evaluate_workdir, train_and_evaluate

# run_reference looks for the reference script before it starts the interpreter it is given
needs_reference = pytest.mark.skipif(not REFERENCE.exists(), reason=f"{REFERENCE} (the PyTorch reference, beside the "
                                     "project in shared/bench) is not there")


def tiny(synth_dir, **kw):
    base = dict(model="gisnet", data_dir=str(synth_dir), batch_size=16, max_steps=30, eval_every=10,
                eval_batches=1, eval_batch_size=256, patience=100)
    base.update(kw)
    return make_config(**base)


@pytest.fixture(scope="module")
def run_a(synth_dir, tmp_path_factory):
    wd = tmp_path_factory.mktemp("run_a")
    res = train_and_evaluate(tiny(synth_dir), wd, log=lambda *a: None, progress=False)
    return wd, res


def test_outputs_of_a_run(run_a, synth_dir):
    wd, res = run_a
    for f in ("config.json", "metrics.jsonl", "results.json", "rmse_table.md", "predictions_test.npz"):
        assert (wd / f).exists(), f
    cfg = json.loads((wd / "config.json").read_text())
    assert Config.from_dict(cfg["config"]) == tiny(synth_dir) and cfg["schema_version"] >= 1
    assert "jax" in cfg["versions"] and "flax" in cfg["versions"]
    saved = json.loads((wd / "results.json").read_text())
    assert saved["model"] == "gisnet" and saved["split"] == "test" and saved["horizons_s"] == [1, 2, 3, 4, 5]
    assert len(saved["rmse_m"]) == 5 and saved["n_test"] > 0 and "options" in saved and saved["data"]
    recs = [json.loads(line) for line in (wd / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs if "val_rmse_m" in r] == [10, 20, 30]
    assert sorted(p.name for p in (wd / "checkpoints" / "latest").iterdir() if p.name.isdigit()) == ["10", "20", "30"]
    assert len([p for p in (wd / "checkpoints" / "best").iterdir() if p.name.isdigit()]) == 1


def test_results_agree_with_rmse_by_hand(run_a):
    wd, res = run_a
    d = np.load(wd / "predictions_test.npz")
    pred, fut, mask = d["pred"].astype(np.float64), d["fut"].astype(np.float64), d["mask"]
    assert len(pred) == res["n_test"]
    by_hand = []
    for j in (4, 9, 14, 19, 24):
        m = mask[:, j]
        se = (pred[m, j, 0] - fut[m, j, 0]) ** 2 + (pred[m, j, 1] - fut[m, j, 1]) ** 2
        by_hand.append(np.sqrt(se.sum() / m.sum()) * 0.3048)
    saved = json.loads((wd / "results.json").read_text())
    np.testing.assert_allclose(saved["rmse_m"], by_hand, atol=1e-4)
    along = [np.sqrt(((pred[mask[:, j], j, 1] - fut[mask[:, j], j, 1]) ** 2).mean()) * 0.3048 for j in (4, 9, 14, 19, 24)]
    np.testing.assert_allclose(saved["rmse_m_components"]["along"], along, atol=1e-4)
    table = (wd / "rmse_table.md").read_text()
    row = next(line for line in table.splitlines() if "this run" in line)
    # the saved figures (by hand to 1e-4, above) to two decimals
    assert re.findall(r"\| (\d+\.\d\d)", row) == [f"{v:.2f}" for v in saved["rmse_m"]]
    assert "published" in table and "| GISNet | published" in table


@pytest.mark.slow
def test_evaluate_recomputes_from_the_best_checkpoint(run_a, synth_dir, tmp_path):
    wd, res = run_a
    before = (wd / "results.json").read_text()
    again, out = evaluate_workdir(wd, log=lambda *a: None, progress=False)
    np.testing.assert_allclose(again["rmse_m"], res["rmse_m"], atol=1e-4)
    assert out.name == "eval-own-test.json" and (wd / "results.json").read_text() == before
    assert again["checkpoint"] == {"kind": "best", "step": res["best_step"]}
    other = tmp_path / "other"
    from gisnet_jax.data.synthetic import make_synthetic

    make_synthetic(other, minutes=0.5, seed=99)
    r = subprocess.run([sys.executable, "-m", "experiments.evaluate", "--workdir", str(wd), "--data-dir", str(other),
                        "--split", "all", "--no-progress"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    ev = json.loads((wd / "eval-other-all.json").read_text())
    assert ev["split"] == "all" and ev["n_test"] > 0 and "this run" in r.stdout
    assert (wd / "results.json").read_text() == before


@pytest.mark.slow
def test_the_predictions_file_holds_the_predictors_output_for_every_test_sample(run_a, tmp_path):
    import pandas as pd

    from gisnet_jax.data.batching import BatchSpec, make_batch
    from gisnet_jax.training import load_data, load_run_config

    wd, res = run_a
    out = tmp_path / "predictions.csv"
    r = subprocess.run([sys.executable, "-m", "experiments.predict", "--workdir", str(wd), "--out", str(out),
                        "--no-progress"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    back = pd.read_csv(out)
    assert len(back) == 25 * res["n_test"] and set(back["split"]) == {"test"}
    assert f"wrote {out}: {len(back):,} rows" in r.stdout
    # the predictor itself on 8 test samples, their batch built by hand
    prep = load_data(load_run_config(wd), log=lambda *a: None)[0]
    idx = prep.split_indices("test")[100:108]
    b = make_batch(prep, idx, BatchSpec(8, int(prep.nbr_counts()[idx].sum()) + 1))
    n = int(b.nbr_mask.sum())
    want = load_predictor(wd).predict(b.hist[:8], b.nbr_hist[:n], b.nbr_cell[:n], b.nbr_scene[:n])
    rows = np.asarray(prep.s_row)[idx]
    for i, row in enumerate(rows):  # the file's 4 decimals: within 1e-3 ft
        got = back[(back["dataset"] == prep.row_ds[row]) & (back["vehicle_id"] == prep.row_vid[row])
                   & (back["frame"] == prep.row_frame[row])].sort_values("t_s")
        assert len(got) == 25 and list(got["t_s"])[:2] == [0.2, 0.4]
        np.testing.assert_allclose(got[["dx_ft", "dy_ft"]].to_numpy(), want[i], atol=1e-3)
        np.testing.assert_allclose(got["x_ft"].to_numpy(), prep.x[row] + want[i][:, 0], atol=1e-3)
        np.testing.assert_allclose(got[["true_dx_ft", "true_dy_ft"]].to_numpy()[b.fut_mask[i]], b.fut[i][b.fut_mask[i]],
                                   atol=1e-3)


def test_first_steps_stay_near_constant_velocity(run_a, synth_dir):
    """The default output corrects the CV extrapolation, so even 30 steps of training keep the
    first predicted steps close to CV's on the same test samples. (The paper's summed
    displacements, trained the same way, measured 2.2 m at 0.2 s against CV's 0.28 m here,
    and after 1,500 steps on the synthetic default 0.50 m against 0.24 m. The barely trained
    neighbour branches still add noise: 0.33 m against 0.28 m at 0.2 s with the leak-free
    neighbour rule, whose test scenes hold more neighbours than the reference rule's, and the
    unweighted loss.)"""
    wd, res = run_a
    from gisnet_jax.evaluate import evaluate_split, make_eval_step, rmse_from_predictions
    from gisnet_jax.models import create_model
    from gisnet_jax.training import batch_spec, load_data

    d = np.load(wd / "predictions_test.npz")
    prep, _, _ = load_data(tiny(synth_dir), log=lambda *a: None)
    cv_rmse = evaluate_split(make_eval_step(create_model("cv")), {}, prep, d["sample_index"],
                             batch_spec(prep, 256))["rmse_m_per_step"]
    ours = np.asarray(res["rmse_m_per_step"])
    np.testing.assert_allclose(ours, rmse_from_predictions(d["pred"], d["fut"], d["mask"]), atol=1e-4)
    assert ours[0] <= 1.3 * cv_rmse[0] and np.all(ours[:5] <= 2.0 * cv_rmse[:5]), (ours[:5], cv_rmse[:5])
    assert np.all(np.diff(ours[:5]) > 0), ours[:5]  # the error rises with the horizon


@pytest.mark.slow
def test_resume_after_interruption_matches_uninterrupted_run(run_a, synth_dir, tmp_path):
    wd_a, res_a = run_a
    wd_b = tmp_path / "b"

    def die(step, metrics):
        if step == 25:
            raise KeyboardInterrupt  # killed between checkpoints 20 and 30

    with pytest.raises(KeyboardInterrupt):
        train_and_evaluate(tiny(synth_dir), wd_b, log=lambda *a: None, progress=False, on_step=die)
    assert not (wd_b / "results.json").exists()
    logs = []
    res_b = train_and_evaluate(tiny(synth_dir), wd_b, log=logs.append, progress=False)
    assert any("resuming from step 20" in str(m) for m in logs)
    np.testing.assert_allclose(res_b["rmse_m_per_step"], res_a["rmse_m_per_step"], rtol=1e-5, atol=1e-5)
    val = lambda wd: [r["val_rmse_m"] for r in map(json.loads, (wd / "metrics.jsonl").read_text().splitlines())
                      if "val_rmse_m" in r]
    np.testing.assert_allclose(val(wd_b)[-1], val(wd_a)[-1], rtol=1e-5)
    steps = lambda wd: [json.loads(x)["step"] for x in (wd / "metrics.jsonl").read_text().splitlines()]
    assert steps(wd_b) == steps(wd_a)  # records written after the last checkpoint were dropped and redone
    pa, pb = np.load(wd_a / "predictions_test.npz")["pred"], np.load(wd_b / "predictions_test.npz")["pred"]
    np.testing.assert_allclose(pb, pa, rtol=1e-4, atol=1e-3)


def test_changed_config_is_refused(run_a, synth_dir):
    wd, _ = run_a
    with pytest.raises(ConfigMismatchError, match=r"--lr: 0.004 there, 0.01 now.*--seed: 0 there, 1 now"):
        train_and_evaluate(tiny(synth_dir, lr=1e-2, seed=1), wd, log=lambda *a: None, progress=False)


def test_a_finished_run_is_reused_not_rescored(run_a, synth_dir):
    wd, res = run_a
    before = {f: (wd / f).stat().st_mtime_ns for f in ("results.json", "metrics.jsonl", "predictions_test.npz")}
    logs = []
    again = train_and_evaluate(tiny(synth_dir), wd, log=logs.append, progress=False)
    assert again == json.loads((wd / "results.json").read_text()) and again["rmse_m"] == res["rmse_m"]
    assert any("finished: reusing its results.json" in str(m) for m in logs), logs
    assert {f: (wd / f).stat().st_mtime_ns for f in before} == before


def test_a_run_that_fails_before_training_leaves_no_workdir(tmp_path):
    from gisnet_jax.data.errors import NGSIMFormatError

    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    wd = tmp_path / "run"
    with pytest.raises(NGSIMFormatError):
        train_and_evaluate(make_config(data_dir=str(bad)), wd, log=lambda *a: None, progress=False)
    assert not wd.exists()
    r = subprocess.run([sys.executable, "-m", "experiments.train_ngsim", "--data-dir", str(bad), "--no-progress"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "bad.txt" in r.stderr, r.stderr
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_default_workdir_follows_the_options():
    from experiments.train_ngsim import build_parser
    from gisnet_jax.cli import config_from_args

    name = lambda *argv: config_from_args(build_parser().parse_args(list(argv))).run_name()
    assert name() == name() and name().startswith("gisnet-")
    assert name("--seed", "1") != name() and name("--model", "cs_lstm").startswith("cs_lstm-")
    assert name("--train.ema", "0") != name()
    assert name("--max-steps", "3000") == name()  # a larger budget extends the same run


@pytest.mark.slow
def test_a_larger_budget_extends_a_finished_run(synth_dir, tmp_path):
    wd = tmp_path / "ext"
    short = train_and_evaluate(tiny(synth_dir, max_steps=20), wd, log=lambda *a: None, progress=False)
    logs = []
    longer = train_and_evaluate(tiny(synth_dir, max_steps=40), wd, log=logs.append, progress=False)
    assert any("extending the run" in str(m) for m in logs) and any("resuming from step 20" in str(m) for m in logs)
    assert short["train_steps"] == 20 and longer["train_steps"] == 40
    saved = json.loads((wd / "config.json").read_text())
    assert saved["config"]["train"]["max_steps"] == 40
    assert saved["extended"][0]["from"]["max_steps"] == 20 and saved["extended"][0]["to"]["max_steps"] == 40
    assert json.loads((wd / saved["extended"][0]["previous_results"]).read_text()) == short
    steps = [json.loads(x)["step"] for x in (wd / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(steps) and steps[-1] == 40
    with pytest.raises(ConfigMismatchError, match="a larger --max-steps or --epochs extends it"):
        train_and_evaluate(tiny(synth_dir, max_steps=10), wd, log=lambda *a: None, progress=False)


@pytest.mark.slow
def test_divergence_stops_with_a_clear_message(synth_dir, tmp_path):
    wd = tmp_path / "nan"
    cfg = tiny(synth_dir, lr=1e12, eval_every=1, max_steps=60)
    with pytest.raises(TrainingDivergedError, match="NaN|nan|inf|Inf") as e:
        train_and_evaluate(cfg, wd, log=lambda *a: None, progress=False)
    assert "last good checkpoint" in str(e.value)
    # every checkpoint left behind restores to finite parameters
    from gisnet_jax.models import create_model
    from gisnet_jax.training import restore_variables

    model = create_model(cfg.model)
    import jax

    variables, meta = restore_variables(wd, model, cfg, small_batch(_prep(synth_dir), 16), "latest")
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(variables["params"]))


def _prep(synth_dir):
    from gisnet_jax.training import load_data

    return load_data(tiny(synth_dir), log=lambda *a: None)[0]


def test_predictor_matches_training_forward_pass_and_checks_input(run_a, synth_dir):
    wd, _ = run_a
    pred = load_predictor(wd)
    prep = _prep(synth_dir)
    d = np.load(wd / "predictions_test.npz")
    with_nbrs = np.flatnonzero(prep.nbr_counts()[d["sample_index"]] > 1)
    rows = np.r_[with_nbrs[:3], 0, 1]
    ids = d["sample_index"][rows]
    from gisnet_jax.data.batching import BatchSpec, make_batch

    b = make_batch(prep, ids, BatchSpec(5, 200))
    n = int(b.nbr_mask.sum())
    out = pred.predict(b.hist, b.nbr_hist[:n], b.nbr_cell[:n], b.nbr_scene[:n])
    np.testing.assert_allclose(out, d["pred"][rows], rtol=1e-5, atol=1e-3)
    sel = b.nbr_scene[:n] == 0
    one = pred.predict_scene(b.hist[0], b.nbr_hist[:n][sel], b.nbr_cell[:n][sel])
    np.testing.assert_allclose(one, d["pred"][rows[0]], rtol=1e-5, atol=1e-3)
    assert sel.sum() > 1
    # batch sizes inside one bucket share a compilation
    pred.predict(b.hist[:3])
    pred.predict(b.hist[:5])
    assert pred._fn._cache_size() <= 3
    h, nh, nc = b.hist[0], b.nbr_hist[:n][sel], b.nbr_cell[:n][sel]
    bad = [
        (dict(hist=h[:10]), "hist: shape"),
        (dict(hist=np.where(np.arange(16)[:, None] == 3, np.nan, h)), "NaN"),
        (dict(hist=h + 5.0), r"last point must be \(0, 0\)"),
        (dict(hist=h, nbr_hist=nh, nbr_cell=nc + 40), r"expected 0..39 \(39: ahead of the grid\)"),
        (dict(hist=h, nbr_hist=nh[:, :, :1], nbr_cell=nc), "nbr_hist: shape"),
        (dict(hist=h.astype(str), nbr_hist=None, nbr_cell=None), "dtype"),
    ]
    for kw, msg in bad:
        with pytest.raises(PredictorInputError, match=msg):
            pred.predict_scene(**kw)

    side = np.zeros((4, 16, 2), np.float32)
    side[:, :, 0] = 3.6  # metres: a lane to the side is 3.6 m, not 12 ft
    with pytest.raises(PredictorInputError, match="metres"):
        pred.predict_scene(h, side, np.array([2, 5, 30, 33]))


def test_plots_of_a_run(run_a, monkeypatch, tmp_path):
    from gisnet_jax.data.errors import GisnetError
    from gisnet_jax.plots import plot_workdir

    wd, res = run_a
    lines = []
    written = plot_workdir(wd, log=lines.append)
    names = sorted(p.name for p in written)
    assert names == ["learning_curves.png", "rmse_vs_horizon.png", "trajectories.png"]
    assert all(p.stat().st_size > 10_000 for p in written)
    assert any(f"best checkpoint at step {res['best_step']} (results.json)" in x for x in lines), lines
    # the step marked is the run's own record, not one recomputed from the rounded curve
    other = tmp_path / "copy"
    shutil.copytree(wd, other)
    steps = [json.loads(x)["step"] for x in (wd / "metrics.jsonl").read_text().splitlines() if "val_rmse_m" in x]
    record = json.loads((other / "results.json").read_text())
    record["best_step"] = next(s for s in steps if s != res["best_step"])
    (other / "results.json").write_text(json.dumps(record))
    lines = []
    plot_workdir(other, log=lines.append)
    assert any(f"best checkpoint at step {record['best_step']} (results.json)" in x for x in lines), lines
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(GisnetError, match=r"pip install -e '\.\[plot\]'"):
        plot_workdir(wd)


@pytest.mark.slow
def test_ablation_sweep_writes_tables(synth_dir, tmp_path):
    """The sweep in two parts (as two jobs of an array would run it), merged; then the
    unsharded sweep over the same folder reuses every finished run and writes the same tables."""
    from gisnet_jax.ablation import merge_ablation, run_ablation
    from gisnet_jax.errors import GisnetError

    given = {"data.data_dir": str(synth_dir), "train.batch_size": 16, "train.max_steps": 10, "train.eval_every": 10,
             "train.eval_batches": 1, "train.eval_batch_size": 256, "train.patience": 100}
    sweep = dict(variants=["cv", "gisnet-no_info"], seeds=(0, 1), given=given)
    assert run_ablation(tmp_path, **sweep, log=lambda *a: None, progress=False, shard=(0, 2)) is None
    with pytest.raises(GisnetError, match="no finished run for cv-seed1, gisnet-no_info-seed1"):
        merge_ablation(tmp_path, **sweep)
    run_ablation(tmp_path, **sweep, log=lambda *a: None, progress=False, shard=(1, 2))
    merged = merge_ablation(tmp_path, **sweep)
    merged_json = json.loads((tmp_path / "ablation.json").read_text())
    logs = []
    res = run_ablation(tmp_path, **sweep, log=logs.append, progress=False)
    assert sum("reusing" in str(m) for m in logs) == 4, logs  # nothing trained again
    assert json.loads((tmp_path / "ablation.json").read_text()) == merged_json
    assert merged == res
    v = res["variants"]
    assert set(v) == {"cv", "gisnet-no_info"}
    for s in v.values():
        assert len(s["rmse_m_per_seed"]) == 2 and len(s["mean_rmse_m"]) == 5
    np.testing.assert_allclose(v["cv"]["std_rmse_m"], 0.0)  # no training: seeds agree
    ours, cv = np.array(v["gisnet-no_info"]["mean_rmse_m"]), np.array(v["cv"]["mean_rmse_m"])
    np.testing.assert_allclose(v["gisnet-no_info"]["improvement_vs_cv_pct"], (100 * (cv - ours) / cv).round(2),
                               atol=0.02)
    assert v["cv"]["improvement_vs_cv_pct"] == [0.0] * 5
    np.testing.assert_allclose(np.mean(v["gisnet-no_info"]["rmse_m_per_seed"], 0), ours, atol=1e-4)
    assert np.std(v["gisnet-no_info"]["rmse_m_per_seed"], 0).max() > 0  # two seeds, two trained models
    md = (tmp_path / "ablation.md").read_text()
    assert "| gisnet-no_info |" in md and "±" in md
    ctx = v["gisnet-no_info"]["context"]["3+ neighbours"]  # the seeds' mean, in the table at 1 s / 5 s
    runs = [json.loads((tmp_path / f"gisnet-no_info-seed{k}" / "results.json").read_text()) for k in (0, 1)]
    np.testing.assert_allclose(ctx["mean_rmse_m"], np.mean([r["rmse_m_by_context"]["3+ neighbours"]["rmse_m"]
                                                            for r in runs], 0), atol=1e-4)
    assert f"| {ctx['mean_rmse_m'][0]:.2f} / {ctx['mean_rmse_m'][-1]:.2f} |" in md
    assert "3+ neighbours" in (tmp_path / "gisnet-no_info-seed0" / "rmse_table.md").read_text()
    along = v["gisnet-no_info"]["components"]["along"]["mean_rmse_m"]  # the seeds' mean of the along-road part
    np.testing.assert_allclose(along, np.mean([r["rmse_m_components"]["along"] for r in runs], 0), atol=1e-4)
    assert " ".join(f"{x:.2f}" for x in along) + " |" in md
    from experiments.ablation import _shard

    assert _shard("1/2") == (1, 2)
    with pytest.raises(Exception, match="0 <= I < N"):
        _shard("2/2")


def _start_cli(args, cwd=None):
    """The CLI as a user's shell starts it. Without the tests' compilation cache: the interrupt
    must land while the step compiles. With SIGINT's default action: a test worker may be
    ignoring SIGINT (seen when this was a worker's last test), and an ignored signal stays
    ignored in a child, while a handled one is reset to the default."""
    import signal

    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return subprocess.Popen([sys.executable, "-m", "experiments.train_ngsim", *args], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=cwd, env=env)
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_ctrl_c_that_something_swallowed_still_stops_the_run(monkeypatch):
    """A SIGINT whose KeyboardInterrupt lands in a garbage-collection callback is printed as
    "Exception ignored" and lost; the recording handler keeps it for the loop's next step."""
    import os
    import signal

    from gisnet_jax import interrupts

    monkeypatch.setattr(interrupts, "_pending", False)
    before = signal.getsignal(signal.SIGINT)
    try:
        interrupts.install()
        interrupts.raise_if_interrupted()  # nothing pending: no exception
        try:
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # the handler runs between bytecodes
                pass
        except KeyboardInterrupt:
            pass  # swallowed, as a gc callback would
        with pytest.raises(KeyboardInterrupt):
            interrupts.raise_if_interrupted()
    finally:
        signal.signal(signal.SIGINT, before)


@pytest.mark.slow
def test_ctrl_c_exits_cleanly_and_the_same_command_resumes(synth_dir, tmp_path):
    import signal
    import time

    wd = tmp_path / "run"
    args = ["--data-dir", str(synth_dir), "--workdir", str(wd), "--batch-size", "16", "--max-steps", "150",
            "--eval-every", "50", "--eval-batches", "1", "--train.eval_batch_size", "256", "--train.bn_batches", "1",
            "--no-progress"]
    # 1. during the first compile: the model line is printed right before the train step compiles
    p = _start_cli(args)
    line = ""
    while not line.startswith("model "):
        line = p.stdout.readline()
        assert line or p.poll() is None, p.stderr.read()
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, (p.returncode, err, out[-1000:])
    assert f"--workdir {wd}" in err, err
    if "nothing saved" in err:  # before the loop: the new workdir is gone
        assert "the same command starts again" in err and not wd.exists(), err
    else:  # in the first step's compile: that step finishes and is saved
        step = int(re.search(r"interrupted: step (\d+) is saved", err).group(1))
        assert "the same command resumes from it" in err and (wd / "checkpoints" / "latest" / str(step)).is_dir()
    # 2. after a checkpoint of this second process (the first may have left one of step 1)
    before = {d.name for d in (wd / "checkpoints" / "latest").glob("*")}
    p = _start_cli(args)
    deadline = time.time() + 300
    while not any(d.name.isdigit() and d.name not in before for d in (wd / "checkpoints" / "latest").glob("*")):
        assert time.time() < deadline and p.poll() is None, p.communicate()
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, (p.returncode, err)
    step = int(re.search(r"interrupted: step (\d+) is saved", err).group(1))
    assert not (wd / "results.json").exists()
    # the same command resumes from the step it named and finishes
    r = subprocess.run([sys.executable, "-m", "experiments.train_ngsim", *args], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"resuming from step {step} " in r.stdout and (wd / "results.json").exists()


@pytest.mark.slow
def test_bench_writes_bench_json_by_default_and_says_the_reference_was_skipped(tmp_path):
    r = subprocess.run([sys.executable, "-m", "experiments.bench", "--steps", "2", "--prepare-files", "0", "--devices", "1",
                        "--batch", "16", "--nbrs", "4",
                        "--also-train"],  # the fewest figures: each one starts its own process
                       capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    skipped = [line for line in r.stdout.splitlines() if "reference skipped" in line]
    assert len(skipped) == 1 and "no --torch-python given" in skipped[0], r.stdout
    assert "wrote bench.json" in r.stdout
    figures = json.loads((tmp_path / "bench.json").read_text())
    assert figures["train_samples_per_s"] > 0 and figures["train_first_step_s"] > 0
    assert figures["infer_latency_ms_p50"] > 0 and "torch_reference" not in figures and figures["peak_rss_mb"] > 0
    assert figures["infer_samples_per_s_b1024"] > 0 and figures["infer_devices_b1024"] == 1  # --devices 1


@needs_reference
def test_bench_says_why_the_reference_could_not_run(tmp_path, capsys):
    import argparse

    from experiments.bench import run_reference

    a = argparse.Namespace(torch_python=str(tmp_path / "no-such-python"), model="gisnet", batch=8, nbrs=2, steps=1)
    assert run_reference(a) is None
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("reference skipped: ") and "could not run it" in out[0], out


@needs_reference
def test_bench_runs_the_reference_eager_and_compiled_and_divides_by_each(tmp_path):
    import argparse

    from experiments.bench import run_reference, speedups

    fake = tmp_path / "python"  # stands in for a torch venv's python: prints the reference's line
    fake.write_text("#!/bin/sh\ncase \"$*\" in *--compile*) t=400;; *) t=800;; esac\n"
                    "echo '{\"train_samples_per_s\": '$t', \"infer_latency_ms_p50\": 2.0, "
                    "\"infer_samples_per_s_b1024\": 1000.0}'\n")
    fake.chmod(0o755)
    a = argparse.Namespace(torch_python=str(fake), model="gisnet", batch=8, nbrs=2, steps=1)
    eager, compiled = run_reference(a), run_reference(a, compile=True)
    assert eager["train_samples_per_s"] == 800 and compiled["train_samples_per_s"] == 400
    ours = {"infer_latency_ms_p50": 0.5, "infer_samples_per_s_b1024": 3000.0}
    assert speedups(ours, eager, {"1": 2.0, "2": 3.0}, 2) == {
        "train_samples_per_s": 2.0, "train_samples_per_s_2_devices": 3.0, "infer_latency_ms_p50": 4.0,
        "infer_samples_per_s_b1024": 3.0}
    assert speedups(ours, compiled, {"1": 4.0}, 1)["train_samples_per_s"] == 4.0


def test_bench_training_ratios_pair_each_round_with_its_own_reference():
    """Each round's ratio is taken within the round (both sides seconds apart), the ratio is
    their median: a round in a slow moment of the machine slows both of its sides alike."""
    from experiments.bench import median_figures, train_ratios

    ours = [{"1": 1000.0, "2": 1200.0}, {"1": 2000.0, "2": 2600.0}, {"1": 1500.0, "2": 1650.0}]
    ref = [500.0, 1000.0, 1000.0]
    assert train_ratios(ours, ref) == {"1": 2.0, "2": 2.4}  # ratios 2, 2, 1.5 and 2.4, 2.6, 1.65
    assert median_figures(ours) == {"1": 1500.0, "2": 1650.0}  # each figure's own median
    assert median_figures([{"a": 1, "impl": "x"}, {"a": 3, "impl": "y"}, {"a": 2, "impl": "z"}]) == {"a": 2,
                                                                                                   "impl": "x"}


@pytest.mark.slow
@needs_reference
def test_bench_times_both_sides_in_turns_from_resident_processes(tmp_path):
    """paired_train keeps one process per side up and times one window of each per round;
    a reference that stops is skipped with one line, the rest still timed."""
    import argparse

    from experiments.bench import paired_train

    fake = tmp_path / "python"  # a torch venv's python serving the reference: eager 800, compiled it stops
    fake.write_text(f"#!{sys.executable}\nimport json, sys\ncompiled = json.loads(sys.argv[3])[4]\n"
                    "print('a library line', flush=True)\n"
                    "sys.exit(1) if compiled else print(json.dumps({'ready': 0.1}), flush=True)\n"
                    "for line in sys.stdin:\n    print(800.0, flush=True)\n")
    fake.chmod(0o755)
    said = []
    a = argparse.Namespace(torch_python=str(fake), model="gisnet", batch=8, nbrs=2, steps=2, rounds=3, devices=1,
                           no_torch_compile=False)
    ours, refs, first_s, peak = paired_train(a, "gisnet", said.append)
    assert len(ours) == 3 and all(set(o) == {"1"} and o["1"] > 0 for o in ours)
    assert refs == [{"": 800.0}] * 3 and first_s > 0 and peak > 0
    assert len(said) == 1 and "the reference (compiled) stopped" in said[0], said


@pytest.mark.slow
def test_bench_prepares_the_combined_csv_and_the_raw_files_of_the_same_traffic(tmp_path, monkeypatch, capsys):
    """Both preparation figures, on a small input: the same rows and samples either way, and
    the combined file's other sites left out."""
    from experiments.bench import bench_prepare

    monkeypatch.setenv("GISNET_CACHE", str(tmp_path))
    raw, combined = bench_prepare(2, 0.3, "raw"), bench_prepare(2, 0.3, "combined")
    said = capsys.readouterr().out
    assert "generating the combined input of the preparation figure (2 synthetic period(s) of 0.3 min" in said
    assert f"into {tmp_path / 'bench-combined-2x0.3min'}; it is kept" in said, said
    assert raw["prepare_samples"] == combined["prepare_combined_samples"] > 0
    assert combined["prepare_combined_rows"] > raw["prepare_rows"]  # it read the other sites' rows too
    assert (tmp_path / "bench-combined-2x0.3min").is_dir() and (tmp_path / "bench-raw-2x0.3min").is_dir()


def test_rmse_by_scene_context_partitions_the_samples(prepared):
    """rmse_m_by_context: the neighbour groups split the samples, so do leader / no leader and
    the target's speed, each group's RMSE is that of its samples' predictions, and the groups
    follow the grid cells and the history's last second."""
    from gisnet_jax.evaluate import CONTEXT_GROUPS, evaluate_split, make_eval_step, rmse_from_predictions
    from gisnet_jax.models import create_model
    from gisnet_jax.training import batch_spec

    prep, _ = prepared
    idx = prep.split_indices("val")
    res = evaluate_split(make_eval_step(create_model("cv")), {}, prep, idx, batch_spec(prep, 64), collect=True)
    by = res["rmse_m_by_context"]
    assert list(by) == list(CONTEXT_GROUPS)
    ids = res["sample_index"]
    cnt = prep.nbr_ptr[ids + 1] - prep.nbr_ptr[ids]
    lead = np.array([np.any((c // 13 == 1) & (c % 13 > 6))
                     for c in (prep.nbr_cell[prep.nbr_ptr[i]:prep.nbr_ptr[i + 1]] for i in ids)])
    rows = prep.s_row[ids].astype(np.int64)  # the target's row at t; rows are 0.1 s frames, so t - 1 s is 10 back
    speed = (prep.y[rows] - prep.y[rows - 10]) * 0.3048  # m over the last second
    members = {"no neighbours": cnt == 0, "1-2 neighbours": (cnt >= 1) & (cnt <= 2), "3+ neighbours": cnt >= 3,
               "leader in grid": lead, "no leader in grid": ~lead, "target < 5 m/s": speed < 5,
               "target 5-15 m/s": (speed >= 5) & (speed < 15), "target >= 15 m/s": speed >= 15}
    assert sum(by[g]["n"] for g in CONTEXT_GROUPS[:3]) == res["n"] == by["leader in grid"]["n"] + \
        by["no leader in grid"]["n"] == sum(by[g]["n"] for g in CONTEXT_GROUPS[5:])
    for group, sel in members.items():
        assert sel.any(), group  # the small synthetic set has scenes of every kind
        assert by[group]["n"] == sel.sum(), group
        want = rmse_from_predictions(res["pred"][sel], res["fut"][sel], res["mask"][sel])[[4, 9, 14, 19, 24]]
        np.testing.assert_allclose(by[group]["rmse_m"], want, rtol=1e-5, err_msg=group)


def test_rmse_components_split_the_error_across_and_along_the_road(prepared):
    """rmse_m_components: the across-road (x) and along-road (y) parts are the per-axis RMSEs of
    the predictions, their squares add up to the RMSE's, and results.json and the table carry them."""
    from gisnet_jax.evaluate import evaluate_split, make_eval_step, rmse_table_md
    from gisnet_jax.models import create_model
    from gisnet_jax.training import batch_spec

    prep, _ = prepared
    res = evaluate_split(make_eval_step(create_model("cv")), {}, prep, prep.split_indices("val"), batch_spec(prep, 64),
                         collect=True)
    comp = res["rmse_m_components"]
    steps = [4, 9, 14, 19, 24]
    for part, axis in (("across", 0), ("along", 1)):
        err = np.where(res["mask"], (res["pred"][..., axis].astype(np.float64) - res["fut"][..., axis]) ** 2, 0.0)
        want = np.sqrt(err.sum(0) / res["mask"].sum(0)) * 0.3048
        np.testing.assert_allclose(comp[part], want[steps], rtol=1e-5, err_msg=part)
    np.testing.assert_allclose(np.hypot(comp["across"], comp["along"]), res["rmse_m"], rtol=1e-5)
    assert np.all(comp["along"] > comp["across"])  # CV on a highway errs along the road more than across it
    row = {"model": "cv", "split": "val", "n_test": res["n"], "rmse_m": res["rmse_m"], "rmse_m_components": comp}
    table = rmse_table_md([row], "synthetic", {})
    assert "| CV | along | " + " | ".join(f"{v:.2f}" for v in comp["along"]) + " |" in table


@pytest.mark.slow
def test_graph_ahead_runs_end_to_end_and_its_predictor_takes_those_vehicles(synth_dir, tmp_path):
    """--graph-ahead (default 200 ft for a model with x_info): prepared, trained and scored with
    the vehicles ahead of the grid, and the workdir's predictor takes them (cell 39, frame checks
    on) and gives the scored predictions."""
    from gisnet_jax.data.batching import BatchSpec, make_batch
    from gisnet_jax.data.protocol import AHEAD_CELL
    from gisnet_jax.errors import GisnetError
    from gisnet_jax.training import load_data

    with pytest.raises(GisnetError, match="more than the grid's 90 ft"):
        tiny(synth_dir, graph_ahead_ft=60.0)
    with pytest.raises(GisnetError, match="no cell for --model.gcn_cell_embed"):
        tiny(synth_dir, graph_ahead_ft=200.0, gcn_cell_embed=True)
    cfg = tiny(synth_dir, nbr_fuse_init="lecun")  # the default reach, 200 ft
    assert cfg.protocol().graph_ahead_ft == 200.0
    assert tiny(synth_dir, graph_ahead_ft=0.0).protocol().graph_ahead_ft is None
    assert cfg.run_name() != tiny(synth_dir, nbr_fuse_init="lecun", graph_ahead_ft=0.0).run_name()
    for model in ("cs_lstm", "v_lstm", "cv"):  # no graph branch: the grid's vehicles, and the name they had
        assert tiny(synth_dir, model=model).protocol().graph_ahead_ft is None
        assert tiny(synth_dir, model=model).run_name() == tiny(synth_dir, model=model, graph_ahead_ft=0.0).run_name()
    assert tiny(synth_dir, use_info=False).protocol().graph_ahead_ft is None
    train_and_evaluate(cfg, tmp_path, log=lambda *a: None, progress=False)
    prep = load_data(cfg, log=lambda *a: None)[0]
    pred = load_predictor(tmp_path)
    assert pred.graph_ahead_ft == 200.0
    d = np.load(tmp_path / "predictions_test.npz")
    counts = prep.nbr_counts()[d["sample_index"]]
    owner = np.repeat(np.arange(prep.n_samples), prep.nbr_counts())
    has_ahead = np.bincount(owner[prep.nbr_cell == AHEAD_CELL], minlength=prep.n_samples)[d["sample_index"]] > 0
    rows = np.flatnonzero(has_ahead & (counts > 1))[:4]
    b = make_batch(prep, d["sample_index"][rows], BatchSpec(4, int(counts[rows].sum())))
    assert (b.nbr_cell == AHEAD_CELL).sum() >= 4
    out = pred.predict(b.hist, b.nbr_hist, b.nbr_cell, b.nbr_scene)
    np.testing.assert_allclose(out, d["pred"][rows], rtol=1e-5, atol=1e-3)


@pytest.mark.slow
@pytest.mark.skipif(not SHARED_NGSIM.exists(), reason="the real US-101 slice (../shared/ngsim) is not here")
def test_predictions_of_the_real_slices_test_split_are_the_predictors(tmp_path):
    """A short run on the real slice, then experiments.predict on its test split: every test
    sample has its 25 rows, and those of a few samples equal Predictor.predict on the same
    samples."""
    import subprocess
    import sys

    import pandas as pd

    from gisnet_jax.data.batching import BatchSpec, make_batch
    from gisnet_jax.training import load_data, load_run_config

    wd, out = tmp_path / "run", tmp_path / "predictions.csv"
    run = lambda *args: subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=900)
    r = run("experiments.train_ngsim", "--data-dir", str(SHARED_NGSIM.parent), "--model", "cs_lstm", "--max-steps", "4",
            "--batch-size", "16", "--eval-every", "2", "--eval-batches", "1", "--train.eval_batch_size", "256",
            "--train.bn_batches", "1", "--no-progress", "--workdir", str(wd))
    assert r.returncode == 0, r.stderr
    r = run("experiments.predict", "--workdir", str(wd), "--split", "test", "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    frame = pd.read_csv(out)
    prep = load_data(load_run_config(wd), log=lambda *a: None)[0]
    idx = prep.split_indices("test")
    assert len(frame) == 25 * len(idx)
    pick = idx[[0, len(idx) // 2, len(idx) - 1]]
    b = make_batch(prep, pick, BatchSpec(3, int(prep.nbr_counts()[pick].sum()) + 1))
    n = int(b.nbr_mask.sum())
    want = load_predictor(wd).predict(b.hist[:3], b.nbr_hist[:n], b.nbr_cell[:n], b.nbr_scene[:n])
    for i, row in enumerate(prep.s_row[pick]):
        got = frame[(frame["dataset"] == prep.row_ds[row]) & (frame["vehicle_id"] == prep.row_vid[row])
                    & (frame["frame"] == prep.row_frame[row])].sort_values("t_s")
        np.testing.assert_allclose(got[["dx_ft", "dy_ft"]].to_numpy(), want[i], atol=1e-3)  # the CSV's 4 decimals

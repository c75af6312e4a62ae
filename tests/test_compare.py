"""The paired bootstrap over test vehicles (gisnet_jax/compare.py, experiments/compare.py)."""

import json
import shutil

import numpy as np
import pytest

from gisnet_jax.compare import paired_bootstrap
from gisnet_jax.training import TrainConfig


def _vehicles(rng, v, seeds=3):
    counts = rng.integers(5, 50, size=(v, 5)).astype(float)
    sse = counts * rng.gamma(2.0, 1.0, size=(seeds, v, 5)) * np.arange(1, 6) ** 2
    return sse, counts


def test_a_model_against_itself_differs_by_nothing_on_every_draw():
    sse, counts = _vehicles(np.random.default_rng(0), 40)
    res = paired_bootstrap(sse, sse, counts, draws=200)
    assert res["diff_pct"] == [0.0] * 5 and res["ci95_pct"] == [[0.0] * 5, [0.0] * 5]
    assert res["per_seed_diff_pct"] == [[0.0] * 5] * 3 and res["vehicles"] == 40


def test_errors_larger_by_a_tenth_on_every_vehicle_are_ten_percent_worse_on_every_draw():
    sse, counts = _vehicles(np.random.default_rng(1), 40)
    res = paired_bootstrap(1.21 * sse, sse, counts, draws=200)
    np.testing.assert_allclose(res["diff_pct"], 10.0, atol=1e-9)
    np.testing.assert_allclose(res["ci95_pct"], 10.0, atol=1e-9)
    np.testing.assert_allclose(res["per_seed_diff_pct"], 10.0, atol=1e-9)


def test_the_interval_holds_the_difference_and_narrows_as_the_root_of_the_vehicle_count():
    """Models that differ vehicle by vehicle: the interval brackets the difference, and with
    four times the vehicles (each drawn from the same spread) it is about half as wide."""
    rng = np.random.default_rng(2)
    widths = []
    for v in (200, 800):
        sse_b, counts = _vehicles(rng, v)
        sse_a = sse_b * rng.lognormal(0.0, 0.3, size=(1, v, 1))  # one vehicle-level factor for every seed
        res = paired_bootstrap(sse_a, sse_b, counts, draws=1000)
        lo, hi = np.array(res["ci95_pct"])
        assert np.all(lo < np.array(res["diff_pct"])) and np.all(np.array(res["diff_pct"]) < hi)
        widths.append(hi - lo)
    ratio = widths[0] / widths[1]
    assert np.all((ratio > 1.5) & (ratio < 2.7)), ratio


def test_compare_reads_two_sweeps_and_refuses_other_test_samples(synth_dir, tmp_path, capsys):
    """End to end on two sweeps of `cv`: the second's predictions are moved 10% further from
    the truth, so it is 10% worse at every horizon on every draw, and its RMSE are those of
    its results.json. A run scored on other samples is refused with one line."""
    from experiments.compare import main
    from gisnet_jax.ablation import run_ablation
    from gisnet_jax.cli import run_cli
    from gisnet_jax.compare import compare_sweeps

    base = TrainConfig(model="cv", data_dir=str(synth_dir), eval_batch_size=256)
    run_ablation(base, tmp_path / "a", ["cv"], (0, 1), log=lambda *a: None, progress=False)
    for s in (0, 1):
        src, dst = tmp_path / "a" / f"cv-seed{s}", tmp_path / "b" / f"cv-seed{s}"
        shutil.copytree(src, dst)
        with np.load(dst / "predictions_test.npz") as z:
            p = {k: z[k] for k in z.files}
        p["pred"] = p["fut"] + 1.1 * (p["pred"] - p["fut"])
        np.savez(dst / "predictions_test.npz", **p)
    res = compare_sweeps(tmp_path / "b", "cv", tmp_path / "a", "cv", draws=200)
    assert res["seeds"] == [0, 1]
    np.testing.assert_allclose(res["diff_pct"], 10.0, atol=1e-4)  # float32 predictions
    np.testing.assert_allclose(res["ci95_pct"], 10.0, atol=1e-4)
    own = json.loads((tmp_path / "a" / "cv-seed0" / "results.json").read_text())["rmse_m"]
    np.testing.assert_allclose(res["rmse_m_b"], own, atol=2e-4)

    assert run_cli(main, ["--workdir", str(tmp_path / "b"), "--models", "cv", "cv", "--against", str(tmp_path / "a"),
                          "--draws", "200", "--json", str(tmp_path / "c.json"), "--plot", str(tmp_path / "c.png")]) == 0
    out = capsys.readouterr().out
    assert "| 1 s |" in out and "+10.00%" in out and "| b better |" in out
    assert json.loads((tmp_path / "c.json").read_text())["vehicles"] == res["vehicles"]
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    with np.load(tmp_path / "b" / "cv-seed1" / "predictions_test.npz") as z:
        p = {k: z[k] for k in z.files}
    np.savez(tmp_path / "b" / "cv-seed1" / "predictions_test.npz", **{k: v[1:] for k, v in p.items()})
    assert run_cli(main, ["--workdir", str(tmp_path / "b"), "--models", "cv", "cv", "--against", str(tmp_path / "a"),
                          "--draws", "200"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cv-seed1: its test samples are not those of" in err[0]
    assert run_cli(main, ["--workdir", str(tmp_path / "a"), "--models", "cv", "gisnet"]) == 2
    assert "no seed has finished runs of both" in capsys.readouterr().err

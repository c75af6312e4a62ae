"""The paired bootstrap over test vehicles (gisnet_jax/compare.py, experiments/compare.py)."""

import json
import shutil

import numpy as np
import pytest

from gisnet_jax.compare import paired_bootstrap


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

    given = {"data.data_dir": str(synth_dir), "train.eval_batch_size": 256}
    run_ablation(tmp_path / "a", ["cv"], (0, 1), given=given, log=lambda *a: None, progress=False)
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


def _nearest_ahead_gap(prep, rows, lo=90.0, hi=300.0):
    """Literal: the gap to the nearest vehicle lo up to hi ft ahead in the row's lane at its frame (0 if none)."""
    import pandas as pd

    df = pd.DataFrame({"ds": prep.row_ds, "frame": prep.row_frame, "lane": prep.row_lane, "y": prep.y})
    groups = {k: np.sort(g.y.to_numpy()) for k, g in df.groupby(["ds", "frame", "lane"])}
    out = np.zeros(len(rows))
    for i, r in enumerate(rows):
        ys = groups[(prep.row_ds[r], prep.row_frame[r], prep.row_lane[r])] - prep.y[r]
        ahead = ys[(ys >= lo) & (ys < hi)]
        out[i] = ahead.min() if len(ahead) else 0.0
    return out


def test_the_probe_finds_a_planted_dependence_on_the_traffic_ahead_and_none_in_noise(prepared):
    """Errors made of the gap to the nearest vehicle 90-300 ft ahead (computed literally here):
    the lane-ahead features explain them, the grid's do not; errors of pure noise: nothing does."""
    from gisnet_jax.probe import PROBE_SETS, probe_residuals, probe_table_md

    prep = prepared[0]
    idx = prep.split_indices("test")[::3][:3000]
    rows = prep.s_row[idx].astype(np.int64)
    gap = _nearest_ahead_gap(prep, rows)
    assert (gap > 0).mean() > 0.3  # the planted signal varies
    noise = np.random.default_rng(0).normal(size=len(idx))
    fut = np.zeros((len(idx), 25, 2), np.float32)
    mask = np.ones((len(idx), 25), bool)
    pred = np.zeros_like(fut)
    pred[..., 1] = -(gap[:, None] + 0.1 * noise[:, None])  # error = truth - prediction = gap + noise
    res = probe_residuals(prep, pred, fut, mask, idx)
    for i in range(5):
        assert res["r2"]["+ lane ahead"][i] > 0.9 and res["r2"]["+ side lanes ahead"][i] > 0.9
        assert res["r2"]["grid"][i] < 0.3
    pred[..., 1] = -noise[:, None]
    null = probe_residuals(prep, pred, fut, mask, idx)
    assert all(abs(null["r2"][k][i]) < 0.05 for k in PROBE_SETS for i in range(5))
    assert "| 1 s | 3,000 |" in probe_table_md(res)

"""The generated documents are what their command writes: docs/results.md and README's results
table from results/*.json, every figure read from the sweeps' JSON."""

import json
from pathlib import Path

from experiments.write_docs import (BENCH_END, BENCH_START, README_END, README_START, TESTS_END, TESTS_START,
                                    bench_table, load_bench, load_sweeps, load_tests, readme_with_table, results_doc,
                                    results_table, tiers_line)

ROOT = Path(__file__).resolve().parents[1]


def test_results_md_and_the_readme_table_are_what_the_command_writes():
    sweeps = load_sweeps()
    assert (ROOT / "docs" / "results.md").read_text() == results_doc(sweeps), "run: python -m experiments.write_docs"
    readme = (ROOT / "README.md").read_text()
    assert readme_with_table(readme, sweeps, load_bench(), load_tests()) == readme, \
        "run: python -m experiments.write_docs"
    assert readme.count(TESTS_START) == 1 and readme.count(TESTS_END) == 1
    assert readme.count(README_START) == 1 and readme.count(README_END) == 1
    assert readme.count(BENCH_START) == 1 and readme.count(BENCH_END) == 1


def test_the_benchmark_block_shows_bench_json_as_it_is():
    b = {"date": "2026-12-21", "machine": "x86_64, 2 cores", "jax": "0.0", "backend": "cpu", "model": "gisnet",
         "batch": 128, "nbrs_per_scene": 12, "train_samples_per_s": 1234.0, "train_samples_per_s_devices":
         {"1": 1234.0, "2": 2000.0}, "infer_latency_ms_p50": 0.9, "infer_latency_ms_p99": 1.5,
         "infer_samples_per_s_b1024": 40000.0, "infer_devices_b1024": 2, "prepare_seconds": 30.5, "prepare_input_gb": 0.9,
         "prepare_rows": 8003078, "prepare_peak_rss_mb": 1800, "command": "python -m experiments.bench",
         "speedup_vs_torch": {"train_samples_per_s": 2.1, "train_samples_per_s_2_devices": 2.5},
         "speedup_vs_torch_compile": {"train_samples_per_s": 1.9},
         "train_vs_torch": {"cs_lstm": {"train_samples_per_s_devices": {"1": 1500.0, "2": 2500.0},
                                        "torch_train_samples_per_s": 1000.0, "speedup_vs_torch": {"1": 1.5, "2": 2.5}}}}
    table = bench_table(b)
    assert "2026-12-21, x86_64, 2 cores" in table and "| 1,234 samples/s |" in table
    assert "| the same on 2 CPU devices | 2,000 samples/s |" in table and "| 0.9 / 1.5 ms |" in table
    assert "| batches of 1,024 scenes, on 2 CPU devices | 40,000 scenes/s |" in table
    assert "| preparing the six raw files (0.9 GB, 8,003,078 rows) | 30.5 s, peak 1,800 MB |" in table
    assert "combined" not in table  # a figure that was not measured is not shown
    assert "| against the PyTorch eager reference: training / training on 2 devices | ×2.1 / ×2.5 |" in table
    assert "| against the PyTorch torch.compile'd reference: training | ×1.9 |" in table
    assert ("| training, cs_lstm, on 1 / 2 device(s), against the PyTorch reference's cs_lstm | 1,500 / 2,500 "
            "samples/s (×1.5 / ×2.5 eager) |") in table  # no compiled reference in this file: not shown


def test_the_table_shows_each_variant_as_its_json_has_it():
    sweep = {"variants": {"cv": {"mean_rmse_m": [1.0, 2.0, 3.0, 4.0, 8.0], "std_rmse_m": [0.0] * 5, "n_test": 1234},
                          "gisnet-paper": {"mean_rmse_m": [0.25, 0.5, 1.0, 2.0, 2.5],
                                           "std_rmse_m": [0.001, 0.002, 0.003, 0.004, 0.005], "n_test": 1234}},
             "seeds": [0, 1, 2], "budget": {"max_steps": 2500, "batch_size": 128}, "date": "2026-12-21",
             "git_commit": "abcdef0123", "command": "python -m experiments.ablation --workdir W"}
    table = results_table({"synthetic": sweep})
    assert "| gisnet-paper | 0.250 ± 0.001 | 0.500 ± 0.002 | 1.000 ± 0.003 | 2.000 ± 0.004 | 2.500 ± 0.005 | 0.312 |" in table
    assert "| cv | 1.000 ± 0.000 |" in table and "1,234 test samples" in table and "merged at commit abcdef0" in table
    assert "seeds [0, 1, 2]" in table and "`python -m experiments.ablation --workdir W`" in table


def test_every_results_file_is_a_sweep_of_3_seeds_or_more():
    for name, sweep in load_sweeps().items():
        assert len(sweep["seeds"]) >= 3 and "cv" in sweep["variants"], name
        assert sweep.get("command") and sweep.get("date"), name
        for v in sweep["variants"].values():
            assert len(v["rmse_m_per_seed"]) == len(sweep["seeds"])
    for path in (ROOT / "results").glob("*.json"):
        json.loads(path.read_text())


def test_a_comparison_is_shown_under_its_sweeps_table():
    from experiments.write_docs import results_table

    sweep = {"variants": {"cv": {"mean_rmse_m": [1.0] * 5, "std_rmse_m": [0.0] * 5, "n_test": 10}},
             "seeds": [0], "budget": {"max_steps": 10, "batch_size": 8}, "date": "2026-12-21", "git_commit": "abc"}
    cmp = {"a": "gisnet", "b": "mats", "seeds": [0, 1, 2], "data": "d", "samples": 100, "vehicles": 9, "draws": 2000,
           "rmse_m_a": [0.2] * 5, "rmse_m_b": [0.3] * 5, "diff_pct": [-33.3] * 5,
           "ci95_pct": [[-40.0] * 5, [-20.0] * 5], "per_seed_diff_pct": [[-30.0] * 5] * 3,
           "command": "python -m experiments.compare --workdir w --models gisnet mats"}
    table = results_table({"us101": sweep}, {"us101": [cmp]})
    assert "`gisnet` against `mats`" in table and "| 1 s | 0.2000 | 0.3000 | -33.30% | [-40.00%, -20.00%] | a better" in table
    assert "Command: `python -m experiments.compare --workdir w --models gisnet mats`" in table
    assert "against" not in results_table({"us101": sweep}, {})
    line = results_table({"us101": sweep}, {"us101": [cmp]}, full=False)
    assert "`gisnet` against `mats`, paired over 9 test vehicles" in line and "1 s -33.3% [-40.0, -20.0]" in line


def _sweep(variants: dict, command: str, **kw) -> dict:
    per = lambda r: {"rmse_m_per_seed": [r] * 3, "mean_rmse_m": r, "std_rmse_m": [0.0] * 5, "n_test": 10}
    return {"variants": {v: per(r) for v, r in variants.items()}, "seeds": [0, 1, 2], "data": "d", "preset": "default",
            "budget": {"max_steps": 10, "batch_size": 8}, "options": {}, "date": "2026-12-21", "git_commit": "abc1234",
            "command": command, **kw}


def test_a_sweep_of_the_same_data_and_budget_adds_its_variants_with_its_command():
    import pytest

    from experiments.write_docs import add_sweep
    from gisnet_jax.errors import GisnetError

    cv, a, b = [1.0, 2.0, 3.0, 4.0, 5.0], [0.5] * 5, [0.7] * 5
    base = _sweep({"cv": cv, "gisnet": a}, "first")
    merged = add_sweep(base, _sweep({"cv": cv, "bc_gru": b, "v_lstm": a}, "second", date="2026-12-22",
                                    git_commit="def5678"))
    assert list(merged["variants"]) == ["cv", "v_lstm", "gisnet", "bc_gru"] and merged["date"] == "2026-12-22"
    assert [p["variants"] for p in merged["parts"]] == [["cv", "gisnet"], ["bc_gru", "v_lstm"]]
    table = results_table({"us101": merged}, {})
    assert "| bc_gru | 0.700 ± 0.000 |" in table and "merged at commit" not in table
    assert "`first` (cv, gisnet; 2026-12-21, commit abc1234); `second` (bc_gru, v_lstm; 2026-12-22, commit def5678)" in table
    with pytest.raises(GisnetError, match="budget"):  # another budget: not one table
        add_sweep(base, _sweep({"cv": cv, "bc_gru": b}, "x", budget={"max_steps": 20, "batch_size": 8}))
    with pytest.raises(GisnetError, match="cv's figures differ"):  # cv on other samples
        add_sweep(base, _sweep({"cv": [1.1] * 5, "bc_gru": b}, "x"))
    with pytest.raises(GisnetError, match="no variant"):
        add_sweep(base, _sweep({"cv": cv}, "x"))


def test_the_test_tiers_line_shows_what_time_tests_measured():
    from experiments.time_tests import counts

    assert counts("317 passed, 4 skipped, 2 warnings in 811.20s (0:13:31)") == {"passed": 317, "skipped": 4}
    t = {"date": "2026-12-22", "machine": "x86_64, 2 cores",
         "full": {"command": "python -m pytest -n 2", "seconds": 811.2, "passed": 313, "skipped": 4},
         "not_slow": {"command": "python -m pytest -n 2 -m not slow", "seconds": 264.4, "passed": 262, "skipped": 4}}
    line = tiers_line(t)
    assert "(under 25 minutes, 317 tests in 13 min 31 s; 2026-12-22, x86_64, 2 cores)" in line
    assert "(under 5 minutes, 266 tests in 4 min 24 s)" in line
    t["full"].update(seconds=1560.0, compilation_cache="empty")
    t["not_slow"].update(seconds=290.0, compilation_cache="warm")
    line = tiers_line(t)  # a target missed is not claimed; the cache each tier ran with is said
    assert "(317 tests in 26 min 0 s, from an empty compilation cache, as on a fresh machine;" in line
    assert "(under 5 minutes, 266 tests in 4 min 50 s, with the compilation cache the full suite left)" in line

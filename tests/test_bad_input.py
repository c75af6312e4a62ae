"""Damaged input never trains quietly: every case gives one line naming the file, the line or
field and what was expected (exit 2 from a script, nothing cached, no workdir), or, with
--lenient, the rows it could read and a count of those it skipped.

The reader's older structural cases (wrong column counts, non-numeric values, metres, lanes)
are in tests/test_reader.py."""

import gzip
import json
import random
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from gisnet_jax.data.errors import NGSIMFormatError
from gisnet_jax.data.reader import read_ngsim
from gisnet_jax.data.synthetic import SimConfig, simulate, write_raw
from gisnet_jax.errors import EmptySplitError


@pytest.fixture(scope="module")
def tracks():
    return simulate(SimConfig(minutes=0.3, seed=5), period=0)


@pytest.fixture(scope="module")
def files(tracks, tmp_path_factory):
    """The same traffic as raw text, as a headered CSV in the portal's layout (Location last),
    and as a gzipped raw file."""
    d = tmp_path_factory.mktemp("good")
    raw = write_raw(tracks, d / "trajectories-0750am-0805am.txt")
    csv = d / "tracks.csv"
    tracks.assign(Location="us-101").to_csv(csv, index=False, float_format="%.3f")
    gz = d / "us101-0750-0805.txt.gz"
    gz.write_bytes(gzip.compress(raw.read_bytes()))
    return {"raw": raw, "csv": csv, "gz": gz}


def _rows(path):
    datasets, report = read_ngsim(path)
    return sum(d.rows for d in datasets), report


def _one_line_error(path, match=None):
    with pytest.raises(NGSIMFormatError) as e:
        read_ngsim(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg, msg
    if match:
        assert match in msg, msg
    return msg


@pytest.mark.parametrize("kind", ["raw", "csv", "gz"])
def test_a_file_cut_anywhere_is_one_error_never_a_smaller_result(kind, files, tmp_path):
    """32 cuts at random byte offsets each give one error; none reads as fewer rows. (A cut
    exactly after a line break leaves a valid shorter file, which no reader can tell from a
    complete one; such offsets are moved one byte on.)"""
    data = files[kind].read_bytes()
    full, _ = _rows(files[kind])
    rng = random.Random(kind)
    offsets = sorted(rng.sample(range(1, len(data) - 1), 32))
    if kind != "gz":
        offsets = [o + 1 if data[o - 1:o] in (b"\n", b"\r") else o for o in offsets]
    cut = tmp_path / files[kind].name
    for off in offsets:
        cut.write_bytes(data[:off])
        try:
            n, _ = _rows(cut)
        except NGSIMFormatError as e:
            msg = str(e)
            assert "\n" not in msg and str(cut) in msg, (off, msg)
            assert any(w in msg for w in ("cut off", "line break", "fields", "empty file")), (off, msg)
            continue
        assert n == full, f"a cut at byte {off} of {len(data)} read {n} of {full} rows without an error"


def test_a_cut_csv_names_its_last_line(files, tmp_path):
    data = files["csv"].read_bytes()
    cut = tmp_path / "tracks.csv"
    cut.write_bytes(data[: len(data) - 7])  # inside the last row's Location
    lines = data[: len(data) - 7].count(b"\n") + 1
    _one_line_error(cut, f"line {lines}: the last line ends without a line break")


def test_a_cut_or_damaged_archive_is_one_error(files, tmp_path):
    gz = files["gz"].read_bytes()
    cut = tmp_path / "us101-0750-0805.txt.gz"
    cut.write_bytes(gz[: len(gz) // 2])
    _one_line_error(cut, "damaged or cut-off compressed data")
    zp = tmp_path / "us101-0750-0805.zip"
    with zipfile.ZipFile(zp, "w", zipfile.ZIP_DEFLATED) as z:
        z.write(files["raw"], "us101-0750-0805.txt")
    data = bytearray(zp.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte in the compressed data
    zp.write_bytes(bytes(data))
    _one_line_error(zp)
    zp.write_bytes(bytes(data[: len(data) // 2]))  # and cut off: no central directory
    _one_line_error(zp, "cannot be")


@pytest.mark.parametrize("value, match", [("inf", "non-finite value inf"), ("nan", "missing value")])
def test_non_finite_numbers_are_refused(value, match, files, tmp_path):
    lines = files["raw"].read_text().splitlines()
    parts = lines[3].split()
    parts[4] = value  # Local_X
    lines[3] = " ".join(parts)
    bad = tmp_path / "trajectories-0750am-0805am.txt"
    bad.write_text("\n".join(lines) + "\n")
    _one_line_error(bad, f"line 4, column Local_X: {match}")


def test_a_row_missing_its_location_is_refused(files, tmp_path):
    lines = files["csv"].read_text().splitlines()
    lines[5] = lines[5].rsplit(",", 1)[0]  # Location (the last field) gone
    bad = tmp_path / "tracks.csv"
    bad.write_text("\n".join(lines) + "\n")
    _one_line_error(bad, "line 6: too few fields (no Location)")


def test_an_empty_csv_is_called_empty(tmp_path):
    empty = tmp_path / "tracks.csv"
    empty.write_text("")
    msg = _one_line_error(empty, "empty file")
    assert "CSV header" in msg


def test_lenient_skips_malformed_rows_and_says_how_many_and_where(files, tmp_path):
    lines = files["csv"].read_text().splitlines()
    lines[5] += ",9"  # too many fields
    lines[10] = lines[10].replace(lines[10].split(",")[4], "abc", 1)  # non-numeric Local_X
    lines[20] = ",".join(lines[20].split(",")[:5])  # too few fields
    text = "\n".join(lines) + "\n"
    bad = tmp_path / "tracks.csv"
    bad.write_text(text[:-9])  # and the last line cut off
    with pytest.raises(NGSIMFormatError):
        read_ngsim(bad)
    datasets, report = read_ngsim(bad, lenient=True)
    full, _ = _rows(files["csv"])
    assert report.rows_dropped["malformed_row"] == 3 and report.rows_dropped["cut_off_last_row"] == 1
    assert sum(d.rows for d in datasets) <= full - 4
    notes = " ".join(report.notes)
    assert "skipped 3 malformed rows (--lenient), first at line(s) 6, 11, 21" in notes, notes
    assert f"dropped its last line ({len(lines) + 1 - 1:,})" in notes, notes


def _few_vehicles(tracks, keep_split):
    """The traffic with every vehicle of the validation id range removed."""
    vid = tracks["Vehicle_ID"]
    top = vid.max()
    val = (vid > round(0.7 * top)) & (vid <= round(0.8 * top))
    return tracks[~val] if keep_split else tracks


def test_an_empty_split_stops_preparation_and_caches_nothing(tracks, tmp_path):
    from gisnet_jax.data.cache import prepare

    src = tmp_path / "in"
    src.mkdir()
    write_raw(_few_vehicles(tracks, True), src / "trajectories-0750am-0805am.txt")
    cache = tmp_path / "cache"
    with pytest.raises(EmptySplitError) as e:
        prepare(src, cache, log=lambda *a: None)
    msg = str(e.value)
    assert "\n" not in msg and "the val split holds 0 samples" in msg and "dataset 1 (us-101 07:50-08:05)" in msg
    assert "vehicle id" in msg
    assert not cache.exists() or not any(cache.iterdir())
    prep, _ = prepare(src, cache, log=lambda *a: None, min_split=0)  # a caller that scores one split asks for less
    assert (prep.s_split == 1).sum() == 0


def test_an_empty_context_group_prints_a_dash():
    from gisnet_jax.evaluate import CONTEXT_GROUPS, rmse_table_md

    ctx = {g: {"n": 0 if g == "no neighbours" else 5, "rmse_m": [0.0, 0.0, 0.0, 0.0, 0.0] if g == "no neighbours"
               else [0.1, 0.2, 0.3, 0.4, 0.5]} for g in CONTEXT_GROUPS}
    row = {"model": "gisnet", "split": "test", "n_test": 5, "rmse_m": [0.1, 0.2, 0.3, 0.4, 0.5],
           "rmse_m_by_context": ctx}
    table = rmse_table_md([row], "synthetic", {})
    assert "| GISNet | no neighbours | 0 | — | — | — | — | — |" in table
    assert "| GISNet | 1-2 neighbours | 5 | 0.10 |" in table


def _script(module, *args, cwd=None):
    return subprocess.run([sys.executable, "-m", f"experiments.{module}", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


def _refused(r, *words):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    err = r.stderr.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    for w in words:
        assert w in err, err


@pytest.mark.slow
def test_the_scripts_refuse_damaged_input_and_leave_nothing(files, tracks, tmp_path):
    """prepare_ngsim on a CSV cut mid-line, train_ngsim on a cut .gz and on data with an empty
    validation split: exit 2, one line, no cache and no workdir."""
    cut = tmp_path / "cut" / "tracks.csv"
    cut.parent.mkdir()
    data = files["csv"].read_bytes()
    cut.write_bytes(data[: len(data) - 20])
    out = tmp_path / "cache"
    _refused(_script("prepare_ngsim", "--data-dir", cut.parent, "--out", out), str(cut), "line break")
    assert not out.exists() or not any(out.iterdir())
    gz = tmp_path / "gz" / "us101-0750-0805.txt.gz"
    gz.parent.mkdir()
    gz.write_bytes(files["gz"].read_bytes()[:5000])
    wd = tmp_path / "run"
    _refused(_script("train_ngsim", "--data-dir", gz.parent, "--workdir", wd, "--no-progress"), str(gz), "cut-off")
    assert not wd.exists()
    few = tmp_path / "few"
    few.mkdir()
    write_raw(_few_vehicles(tracks, True), few / "trajectories-0750am-0805am.txt")
    _refused(_script("train_ngsim", "--data-dir", few, "--workdir", wd, "--no-progress"), "the val split holds 0")
    assert not wd.exists()


@pytest.mark.slow
def test_training_uses_the_cache_that_prepare_ngsim_wrote(synth_dir, tmp_path):
    """README's two commands: prepare_ngsim --data-dir D, then train_ngsim --data-dir D, which
    prepares nothing."""
    r = _script("prepare_ngsim", "--data-dir", synth_dir, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    summary = r.stdout[r.stdout.index("{\n"): r.stdout.rindex("\n}") + 2]  # after the log lines
    assert "train_ngsim --data-dir" in r.stdout and json.loads(summary)["samples"]["train"] > 0
    r = _script("train_ngsim", "--data-dir", synth_dir, "--max-steps", "2", "--batch-size", "16", "--eval-every", "2",
                "--eval-batches", "1", "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "reusing prepared data" in r.stdout and "rows from" not in r.stdout, r.stdout


@pytest.mark.slow
def test_sigint_at_step_45_saves_it_and_the_same_run_resumes_from_45(synth_dir, tmp_path):
    """A real SIGINT at step 45 of an --eval-every 50 run: the loop finishes the step, saves
    it and raises Interrupted(45); the same run resumes from step 45, and ends where an
    uninterrupted run ends."""
    import signal

    from gisnet_jax import interrupts
    from gisnet_jax.config import make_config
    from gisnet_jax.interrupts import Interrupted
    from gisnet_jax.training import train_and_evaluate

    cfg = make_config("smoke", data_dir=str(synth_dir), max_steps=60, eval_every=50, batch_size=8,
                      eval_batches=1, **{"train.eval_batch_size": 256, "train.bn_batches": 1})
    wd = tmp_path / "run"

    def at_45(step, _):
        if step == 45:
            assert signal.getsignal(signal.SIGINT) is interrupts._on_sigint_deferred  # never the default handler
            signal.raise_signal(signal.SIGINT)

    with pytest.raises(Interrupted) as e:
        train_and_evaluate(cfg, wd, log=lambda *a: None, progress=False, on_step=at_45)
    assert e.value.saved_step == 45 and e.value.workdir == wd
    assert not (wd / "results.json").exists() and not interrupts.pending()
    lines = []
    res = train_and_evaluate(cfg, wd, log=lines.append, progress=False)
    assert "resuming from step 45 (epoch" in " ".join(map(str, lines)), lines
    again = train_and_evaluate(cfg, tmp_path / "straight", log=lambda *a: None, progress=False)
    np.testing.assert_array_equal(res["rmse_m"], again["rmse_m"])


@pytest.mark.slow
def test_ctrl_c_before_the_first_checkpoint_removes_the_workdir_it_made(synth_dir, tmp_path):
    from gisnet_jax.cli import interrupted_message
    from gisnet_jax.config import make_config
    from gisnet_jax.interrupts import Interrupted
    from gisnet_jax.training import train_and_evaluate

    cfg = make_config("smoke", data_dir=str(synth_dir), max_steps=20, eval_every=10, batch_size=8)
    wd = tmp_path / "run"

    def stop(step, _):
        raise KeyboardInterrupt  # a second Ctrl-C: at once, nothing saved

    with pytest.raises(Interrupted) as e:
        train_and_evaluate(cfg, wd, log=lambda *a: None, progress=False, on_step=stop)
    assert e.value.saved_step is None and e.value.removed and not wd.exists()
    msg = interrupted_message(e.value, "python -m experiments.train_ngsim")
    assert msg.startswith("interrupted before the first checkpoint: nothing saved") and "resum" not in msg


def test_library_logs_and_warnings_print_above_the_progress_bar_not_into_it():
    import io
    import logging
    import warnings

    from tqdm import tqdm

    from gisnet_jax.training.loop import logs_above

    stream = io.StringIO()
    bar = tqdm(total=10, file=stream, ncols=60, bar_format="{n_fmt}/{total_fmt} {bar}")
    before = logging.getLogger().handlers[:]
    with logs_above(bar):
        bar.update(3)
        logging.getLogger("absl").warning("Waiting for previous save to complete")
        warnings.warn("a library warning")
        bar.update(3)
    bar.close()
    assert logging.getLogger().handlers == before
    pieces = [p.strip() for line in stream.getvalue().split("\n") for p in line.split("\r")]
    assert "WARNING absl: Waiting for previous save to complete" in pieces, pieces
    assert any(p.startswith("WARNING py.warnings:") and "a library warning" in p for p in pieces), pieces


def test_the_terminal_tables_fit_100_columns():
    from gisnet_jax.ablation import ablation_summary
    from gisnet_jax.evaluate import rmse_summary

    row = {"model": "gisnet", "variant": "gisnet@paper+model.gcn_norm=mean+train.lr=0.002", "split": "test",
           "n_test": 1_234_567, "rmse_m": [0.123, 1.234, 2.345, 3.456, 14.567]}
    text = rmse_summary([row])
    assert max(map(len, text.splitlines())) <= 100 and "GISNet, published (Table I)" in text and "14.57" in text
    sweep = {"seeds": [0, 1, 2], "variants": {"gisnet-paper_with_a_very_long_variant_name": {
        "mean_rmse_m": [0.1, 0.2, 0.3, 0.4, 10.5], "std_rmse_m": [0.01] * 5}}}
    text = ablation_summary(sweep)
    assert max(map(len, text.splitlines())) <= 100 and "10.500±0.010" in text

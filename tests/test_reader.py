"""Accepted formats, folder scanning, anomalies and every structural error."""

import gzip
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pandas as pd
import pytest

from gisnet_jax.data.errors import DataAnomalyError, NGSIMFormatError
from gisnet_jax.data.reader import RAW_COLUMN_NAMES, read_ngsim
from gisnet_jax.data.synthetic import SimConfig, simulate, write_raw


@pytest.fixture(scope="module")
def raw_df():
    return simulate(SimConfig(minutes=0.5, seed=7), period=0)


@pytest.fixture
def raw_file(raw_df, tmp_path):
    return write_raw(raw_df, tmp_path / "trajectories-0750am-0805am.txt")


def _same(a, b):
    assert [(d.id, d.location, d.rows) for d in a] == [(d.id, d.location, d.rows) for d in b]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.vid, y.vid)
        np.testing.assert_allclose(x.y, y.y)


def test_raw_text_plain_gz_zip(raw_file, tmp_path):
    plain, rep = read_ngsim(raw_file)
    assert len(plain) == 1 and plain[0].id == 1 and plain[0].location == "us-101"
    assert rep.rows_read == plain[0].rows and not rep.rows_dropped
    gz = tmp_path / "us101-0805-0820.txt.gz"
    with open(raw_file, "rb") as f, gzip.open(gz, "wb") as g:
        shutil.copyfileobj(f, g)
    zp = tmp_path / "i80-1700-1715.zip"
    with zipfile.ZipFile(zp, "w") as z:
        z.write(raw_file, "i80-1700-1715.txt")
    (g_ds,), _ = read_ngsim(gz)
    (z_ds,), _ = read_ngsim(zp)
    assert (g_ds.id, g_ds.location, z_ds.id, z_ds.location) == (2, "us-101", 5, "i-80")
    np.testing.assert_array_equal(g_ds.vid, plain[0].vid)
    np.testing.assert_allclose(z_ds.x, plain[0].x)


def _combined_csv(raw_df, path):
    """Two periods of each location in the combined-CSV layout, overlapping in time, with duplicates."""
    parts = []
    starts = {("us-101", 0): 1118847000000, ("us-101", 1): 1118847900000, ("i-80", 0): 1113433200000,
              ("i-80", 1): 1113436800000}
    for (loc, k), t0 in starts.items():
        d = raw_df.copy()
        d["Global_Time"] = t0 + (d["Frame_ID"] - d["Frame_ID"].min()) * 100 - k * 60_000  # overlap a minute
        d["Frame_ID"] = d["Frame_ID"] + 7 * k
        d["Global_Time"] += 7 * k * 100 * 0
        d["Location"] = loc
        parts.append(d)
    df = pd.concat(parts + [parts[0].iloc[:25]])  # 25 exact duplicate rows
    df = df.rename(columns={"v_Length": "v_length"})
    df.insert(14, "O_Zone", 0)
    df.to_csv(path, index=False)
    return df


def test_combined_csv_separates_periods_and_counts_duplicates(raw_df, tmp_path):
    path = tmp_path / "Next_Generation_Simulation__NGSIM__Vehicle_Trajectories.csv"
    _combined_csv(raw_df, path)
    datasets, rep = read_ngsim(path)
    assert [(d.id, d.location) for d in datasets] == [(1, "us-101"), (2, "us-101"), (4, "i-80"), (5, "i-80")]
    assert all(d.rows == len(raw_df) for d in datasets)
    assert rep.rows_dropped == {"duplicate_row": 25}
    with pytest.raises(DataAnomalyError, match="duplicate"):
        read_ngsim(path, strict=True)


def test_headered_csv_with_the_used_columns(raw_df, tmp_path):
    path = tmp_path / "my_tracks.csv"
    raw_df[["Vehicle_ID", "Frame_ID", "Local_X", "Local_Y", "Lane_ID"]].to_csv(path, index=False)
    (d,), _ = read_ngsim(path)
    assert d.rows == len(raw_df) and d.id == 7 and d.location == "unknown"


def test_folder_scan_skips_other_files(raw_file, tmp_path):
    (tmp_path / "README.md").write_text("# notes\n")
    (tmp_path / "notes.txt").write_text("These files are NGSIM.\n")
    datasets, rep = read_ngsim(tmp_path)
    assert len(datasets) == 1
    assert any("README.md" in n for n in rep.notes) and any("notes.txt" in n for n in rep.notes)


def test_anomalies_dropped_and_counted(raw_df, tmp_path):
    d = raw_df.copy()
    conflict = d.iloc[[100]].copy()
    conflict["Local_Y"] += 5.0
    v = d["Vehicle_ID"].iloc[0]
    track = d.index[d["Vehicle_ID"] == v]
    gap = d.drop(index=track[len(track) // 2])  # a hole in the middle of one track
    df = pd.concat([gap.iloc[:200], conflict, gap.iloc[200:]])
    path = write_raw(df, tmp_path / "trajectories-0750am-0805am.txt")
    (ds,), rep = read_ngsim(path)
    assert rep.rows_dropped["conflicting_row"] == 1
    shorter = min(len(track) // 2, len(track) - len(track) // 2 - 1)
    assert rep.rows_dropped["track_gap"] == shorter
    with pytest.raises(DataAnomalyError):
        read_ngsim(path, strict=True)


def _lines(path):
    return path.read_text().splitlines()


@pytest.mark.parametrize("case, match", [
    ("missing", "no such file"),
    ("empty_folder", "no NGSIM data file"),
    ("empty_file", "empty file"),
    ("columns_first", "line 1.*17 columns.*expected 18"),
    ("columns_later", "line 6.*19 fields"),
    ("too_few_later", "line 6.*too few fields"),
    ("non_numeric", "line 4, column Local_Y: non-numeric value 'abc'"),
    ("missing_columns", "missing required columns: Local_Y, Lane_ID"),
    ("metres", "column Local_X: Local_X looks like metres"),
    ("lane", "line 3, column Lane_ID: lane 12 out of range"),
])
def test_bad_inputs(case, match, raw_file, raw_df, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    target = bad / "trajectories-0805am-0820am.txt"
    lines = _lines(raw_file)
    if case == "missing":
        target = bad / "nope"
    elif case == "empty_folder":
        (bad / "README").write_text("nothing here\n")
        target = bad
    elif case == "empty_file":
        target.write_text("")
    elif case == "columns_first":
        target.write_text("\n".join([" ".join(lines[0].split()[:17])] + lines[1:]) + "\n")
    elif case == "columns_later":
        lines[5] += " 1.0"
        target.write_text("\n".join(lines) + "\n")
    elif case == "too_few_later":
        lines[5] = " ".join(lines[5].split()[:15])
        target.write_text("\n".join(lines) + "\n")
    elif case == "non_numeric":
        target = bad / "tracks.csv"
        df = raw_df[["Vehicle_ID", "Frame_ID", "Local_X", "Local_Y", "Lane_ID"]].head(50).astype(object)
        df.iloc[2, 3] = "abc"
        df.to_csv(target, index=False)
    elif case == "missing_columns":
        target = bad / "tracks.csv"
        raw_df[["Vehicle_ID", "Frame_ID", "Local_X"]].to_csv(target, index=False)
    elif case == "metres":
        d = raw_df.copy()
        for c in ("Local_X", "Local_Y"):
            d[c] = d[c] * 0.3048
        write_raw(d, target)
    elif case == "lane":
        parts = lines[2].split()
        parts[13] = "12"
        lines[2] = " ".join(parts)
        target.write_text("\n".join(lines) + "\n")
    with pytest.raises(NGSIMFormatError, match=match) as e:
        read_ngsim(target)
    assert isinstance(e.value, ValueError)
    if case not in ("missing", "empty_folder"):
        assert str(target) in str(e.value)


def test_run_script_reports_one_line_and_leaves_nothing(tmp_path, raw_file):
    lines = _lines(raw_file)
    lines[5] += " 1.0"
    bad = tmp_path / "in" / "trajectories-0750am-0805am.txt"
    bad.parent.mkdir()
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "cache"
    r = subprocess.run([sys.executable, "-m", "experiments.prepare_ngsim", "--data-dir", str(bad.parent),
                        "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr
    assert "line 6" in r.stderr and str(bad) in r.stderr
    assert not out.exists() or not any(out.iterdir())


def test_raw_columns_constant():
    assert len(RAW_COLUMN_NAMES) == 18

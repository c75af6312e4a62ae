"""Synthetic traffic, the prepared-data cache and fixed-shape batches."""

import json
import os

import numpy as np
import pytest

from conftest import small_batch
from gisnet_jax.data import cache as cache_mod
from gisnet_jax.data.batching import BatchSpec, epoch_order, iterate_batches, nbr_budget, plan_batches
from gisnet_jax.data.cache import prepare
from gisnet_jax.data.protocol import ProtocolOptions
from gisnet_jax.data.synthetic import SimConfig, simulate


@pytest.fixture(scope="module")
def sim():
    return simulate(SimConfig(minutes=2.0, seed=11), period=0)


def test_synthetic_is_deterministic_and_ngsim_like(sim):
    again = simulate(SimConfig(minutes=2.0, seed=11), period=0)
    assert sim.equals(again)
    assert not sim.equals(simulate(SimConfig(minutes=2.0, seed=12), period=0))
    assert list(sim.columns)[:2] == ["Vehicle_ID", "Frame_ID"] and sim.shape[1] == 18
    assert sim["Lane_ID"].between(1, 6).all() and sim["Local_Y"].between(-1, 2101).all()
    lane_changes = (sim.groupby("Vehicle_ID")["Lane_ID"].nunique() > 1).sum()
    assert lane_changes >= 20
    v = sim["v_Vel"].to_numpy()
    assert (v < 5).mean() > 0.02 and (v > 50).mean() > 0.2  # stopped traffic and free flow both occur
    per_frame = sim.groupby("Frame_ID").size().mean()
    assert 80 < per_frame < 200  # US-101 holds about 140 vehicles in its study area


def test_write_raw_writes_what_pandas_writes(sim, tmp_path):
    """The row-format writer gives pandas' to_csv text byte for byte, and a missing value is
    an empty field, as pandas writes it."""
    from gisnet_jax.data.synthetic import write_raw

    part = sim.iloc[:2000].copy()
    part.loc[part.index[3], "Local_X"] = -0.0005  # rounds to -0.001 or -0.000: as %.3f does
    for df in (part, part.assign(v_Acc=part["v_Acc"].where(part.index != part.index[7]))):
        want = df.to_csv(sep=" ", header=False, index=False, float_format="%.3f", lineterminator="\n")
        assert write_raw(df, tmp_path / "t.txt").read_text() == want


def test_leader_braking_precedes_follower(sim):
    """Cross-correlation of leader and follower accelerations peaks at a positive lag."""
    acc = sim.set_index(["Vehicle_ID", "Frame_ID"])["v_Acc"]
    pairs = sim[sim["Preceding"] > 0][["Vehicle_ID", "Frame_ID", "Preceding"]]
    lags = range(-20, 31, 2)
    corr = []
    for lag in lags:
        lead = acc.reindex(list(zip(pairs["Preceding"], pairs["Frame_ID"]))).to_numpy()
        foll = acc.reindex(list(zip(pairs["Vehicle_ID"], pairs["Frame_ID"] + lag))).to_numpy()
        ok = np.isfinite(lead) & np.isfinite(foll)
        corr.append(np.corrcoef(lead[ok], foll[ok])[0, 1])
    best = list(lags)[int(np.argmax(corr))]
    assert 0 < best <= 30, dict(zip(lags, np.round(corr, 3)))
    assert max(corr) > corr[list(lags).index(0)] + 0.02


def test_cache_reuse_rebuild_and_atomicity(synth_dir, tmp_path, monkeypatch):
    out = tmp_path / "cache"
    logs = []
    prep1, m1 = prepare(synth_dir, out, log=logs.append)
    summary = json.loads((out / "summary.json").read_text())
    for k in ("rows_read", "rows_dropped", "datasets", "vehicles", "samples", "mean_neighbours",
              "padding_fraction", "seconds"):
        assert k in summary
    assert set(summary["samples"]) == {"train", "val", "test"}
    _, m2 = prepare(synth_dir, out, log=logs.append)
    assert "reusing" in logs[-1] and m2["key"] == m1["key"]
    _, m3 = prepare(synth_dir, out, ProtocolOptions(neighbours="all"), log=logs.append)
    assert m3["key"] != m1["key"] and "preparing" in logs[-2]
    # the first options' folder stays: going back to them reuses it, and the arrays are those
    prep1b, m1b = prepare(synth_dir, out, log=logs.append)
    assert "reusing" in logs[-1] and m1b["key"] == m1["key"] and len(list(out.glob("data-*"))) == 2
    assert json.loads((out / "manifest.json").read_text())["key"] == m1["key"]
    np.testing.assert_array_equal(prep1b.nbr_row, prep1.nbr_row)
    _, m3b = prepare(synth_dir, out, ProtocolOptions(neighbours="all"), log=logs.append)
    assert "reusing" in logs[-1] and m3b["key"] == m3["key"]
    # an input that changes invalidates the cache
    f = sorted(synth_dir.iterdir())[0]
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    _, m4 = prepare(synth_dir, out, ProtocolOptions(neighbours="all"), log=logs.append)
    assert m4["key"] != m3["key"]
    assert [p.name for p in out.glob("data-*")] == [m4["data"]]  # the old sources' folders are gone
    # an interrupted write leaves the previous cache trusted and nothing half-written
    real_save = np.save
    calls = {"n": 0}

    def failing_save(path, arr):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        real_save(path, arr)

    monkeypatch.setattr(cache_mod.np, "save", failing_save)
    with pytest.raises(KeyboardInterrupt):
        prepare(synth_dir, out, ProtocolOptions(), log=logs.append)
    monkeypatch.setattr(cache_mod.np, "save", real_save)
    assert json.loads((out / "manifest.json").read_text())["key"] == m4["key"]
    assert not list(out.glob(".tmp-*"))
    prep5, _ = cache_mod.load_prepared(out)
    assert prep5.n_samples == prep1.n_samples


def test_batches_have_static_shapes_and_cover_every_sample(prepared):
    prep, _ = prepared
    counts = prep.nbr_counts()
    spec = BatchSpec(64, nbr_budget(counts, 64))
    idx = prep.split_indices("train")
    seen = []
    shapes = set()
    for b in iterate_batches(prep, idx, spec, seed=5, epoch=0):
        shapes.add(tuple(x.shape for x in b))
        k = int(b.sample_mask.sum())
        seen.append(b.sample_index[:k])
        assert (b.sample_index[k:] == -1).all()
        assert int(b.nbr_mask.sum()) == int(counts[b.sample_index[:k]].sum())
        assert (b.nbr_scene[~b.nbr_mask] == spec.batch_size).all()
        assert (b.nbr_scene[b.nbr_mask] < k).all()
    assert len(shapes) == 1
    seen = np.concatenate(seen)
    assert len(seen) == len(idx) and set(seen.tolist()) == set(idx.tolist())


def test_shuffle_is_deterministic_by_seed(prepared):
    prep, _ = prepared
    idx = prep.split_indices("train")
    a, b, c = epoch_order(idx, 1, 0, True), epoch_order(idx, 1, 0, True), epoch_order(idx, 2, 0, True)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c) and not np.array_equal(a, epoch_order(idx, 1, 1, True))


def test_budget_and_padding_fraction(prepared):
    prep, manifest = prepared
    counts = prep.nbr_counts()
    spec = BatchSpec(128, nbr_budget(counts, 128))
    assert spec.nbr_budget < 128 * 39 / 2  # budgeted, far below the worst case
    plan = plan_batches(counts, epoch_order(prep.split_indices("train"), 0, 0, True), spec)
    real = sum(int(counts[p].sum()) for p in plan)
    assert manifest["summary"]["padding_fraction"] == pytest.approx(1 - real / (len(plan) * spec.nbr_budget),
                                                                    abs=1e-4)
    assert 0 <= manifest["summary"]["padding_fraction"] < 0.5


def test_small_batch_helper(prepared):
    b = small_batch(prepared[0], 8)
    assert b.hist.shape == (8, 16, 2) and b.nbr_mask.sum() > 0
    np.testing.assert_allclose(b.hist[:, -1], 0.0)


def test_a_cache_of_another_format_is_prepared_again(synth_dir, tmp_path):
    """A cache written under an older FORMAT_VERSION (other arrays) is not reused, not even by
    a reader that takes any strict/lenient reading of the same sources."""
    out = tmp_path / "c"
    prepare(synth_dir, out, log=lambda *a: None)
    mpath = out / "manifest.json"
    manifest = json.loads(mpath.read_text())
    old = out / "data-an-older-key"
    os.replace(out / manifest["data"], old)
    (old / "row_length.npy").unlink()  # as a format-1 cache: no vehicle sizes
    manifest.update(format_version=cache_mod.FORMAT_VERSION - 1, key="an-older-key", data=old.name)
    mpath.write_text(json.dumps(manifest))
    (old / "manifest.json").write_text(json.dumps(manifest))
    logs = []
    prep, _ = prepare(synth_dir, out, log=logs.append, any_reading=True)
    assert any("preparing" in line for line in logs)
    assert prep.row_length.shape == prep.x.shape

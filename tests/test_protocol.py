"""The prepared samples against a slow, literal implementation of the protocol."""

import math

import numpy as np
import pandas as pd
import pytest

from conftest import SHARED_NGSIM
from gisnet_jax.data.batching import BatchSpec, make_batch
from gisnet_jax.data.cache import _key
from gisnet_jax.data.protocol import AHEAD_CELL, NEIGHBOURS, ProtocolOptions, build_samples
from gisnet_jax.data.reader import read_ngsim


def _round(v):  # MATLAB round, half away from zero
    return int(math.floor(abs(v) + 0.5)) * (1 if v >= 0 else -1)


class Reference:
    """The protocol of docs/ngsim_protocol.md, written out row by row."""

    def __init__(self, ds, options):
        lane = ds.lane.copy()
        if options.merge_us101_lanes and ds.location == "us-101":
            lane = np.minimum(lane, 6)
        self.df = pd.DataFrame({"vid": ds.vid, "frame": ds.frame, "x": ds.x, "y": ds.y, "lane": lane})
        self.tracks = {v: g.sort_values("frame").reset_index(drop=True) for v, g in self.df.groupby("vid")}
        self.by_frame = {f: g.sort_values("vid") for f, g in self.df.groupby("frame")}
        max_id = self.df.vid.max()
        self.split = {v: 0 if v <= _round(0.7 * max_id) else (1 if v <= _round(0.8 * max_id) else 2)
                      for v in self.tracks}
        self.options = options

    def at(self, v, f):
        tr = self.tracks[v]
        k = f - tr.frame.iloc[0]
        return tr.iloc[k] if 0 <= k < len(tr) else None

    def is_sample(self, v, t):
        tr = self.tracks[v]
        return len(tr) >= 31 and tr.frame.iloc[30] <= t and tr.frame.iloc[-1] > t + 1

    def labels(self, v, t):
        tr = self.tracks[v]
        k = t - tr.frame.iloc[0]
        n = len(tr)
        lane = tr.lane.to_numpy()
        y = tr.y.to_numpy()
        ub, lb = min(n - 1, k + 40), max(0, k - 40)
        if lane[ub] > lane[k] or lane[k] > lane[lb]:
            lat = 3
        elif lane[ub] < lane[k] or lane[k] < lane[lb]:
            lat = 2
        else:
            lat = 1
        ub, lb = min(n - 1, k + 50), max(0, k - 30)
        if ub == k or lb == k:
            lon = 1
        else:
            v_fut = (y[ub] - y[k]) / (ub - k)
            v_hist = (y[k] - y[lb]) / (k - lb)
            with np.errstate(divide="ignore", invalid="ignore"):
                lon = 2 if np.float64(v_fut) / np.float64(v_hist) < 0.8 else 1
        return lat, lon

    def sample(self, v, t):
        me = self.at(v, t)
        ref = np.array([me.x, me.y])
        hist = np.array([[r.x, r.y] for r in (self.at(v, t - 30 + 2 * i) for i in range(16))]) - ref
        fut, mask = np.zeros((25, 2)), np.zeros(25, bool)
        for j in range(25):
            r = self.at(v, t + 2 * (j + 1))
            if r is not None:
                fut[j], mask[j] = np.array([r.x, r.y]) - ref, True
        grid, ahead = {}, []
        reach = self.options.graph_ahead_ft
        for _, o in self.by_frame[t].iterrows():  # listing order: ascending vehicle id
            dy = o.y - me.y
            col = {-1: 0, 0: 1, 1: 2}.get(int(o.lane - me.lane))
            if col is None or (col == 1 and dy == 0):
                continue
            if abs(dy) < 90:
                grid[13 * col + _round((dy + 90) / 15)] = int(o.vid)  # a later vehicle overwrites
            elif reach is not None and 90 <= dy < reach:
                ahead.append(int(o.vid))  # ahead of the grid: every vehicle
        nbrs, nbrs_ahead = {}, {}
        for cell, nv in [*grid.items(), *((AHEAD_CELL, nv) for nv in ahead)]:
            rule = self.options.neighbours
            if (rule == "split" and self.split[nv] != self.split[v]) or \
                    (rule == "leak_free" and self.split[nv] > self.split[v]):
                continue
            rows = [self.at(nv, t - 30 + 2 * i) for i in range(16)]
            if any(r is None for r in rows):
                continue
            h = np.array([[r.x, r.y] for r in rows]) - ref
            if cell == AHEAD_CELL:
                nbrs_ahead[nv] = h
            else:
                nbrs[cell] = (nv, h)
        return hist, fut, mask, nbrs, nbrs_ahead


def _check(datasets, options, n_check, seed=0):
    prep = build_samples(datasets, options)
    rng = np.random.default_rng(seed)
    counts = prep.nbr_counts()
    with_n = np.flatnonzero(counts > 0)
    pick = np.unique(np.concatenate([rng.choice(prep.n_samples, n_check // 2, replace=False),
                                     rng.choice(with_n, min(n_check // 2, len(with_n)), replace=False)]))
    refs = {d.id: Reference(d, options) for d in datasets}
    spec = BatchSpec(len(pick), int(counts[pick].sum()))
    b = make_batch(prep, pick, spec)
    checked_nbrs = 0
    for k, s in enumerate(pick):
        row = prep.s_row[s]
        ds, v, t = int(prep.row_ds[row]), int(prep.row_vid[row]), int(prep.row_frame[row])
        ref = refs[ds]
        assert ref.is_sample(v, t)
        assert prep.s_split[s] == ref.split[v]
        assert (int(prep.s_lat[s]), int(prep.s_lon[s])) == ref.labels(v, t)
        hist, fut, mask, nbrs, nbrs_ahead = ref.sample(v, t)
        np.testing.assert_allclose(b.hist[k], hist, atol=2e-3)
        np.testing.assert_array_equal(b.fut_mask[k], mask)
        np.testing.assert_allclose(b.fut[k][mask], fut[mask], atol=2e-3)
        sel = b.nbr_scene == k
        listed = list(zip(b.nbr_cell[sel], prep.nbr_row[prep.nbr_ptr[s]:prep.nbr_ptr[s + 1]], b.nbr_hist[sel]))
        got = {int(c): (int(prep.row_vid[r]), h) for c, r, h in listed if c != AHEAD_CELL}
        got_ahead = {int(prep.row_vid[r]): h for c, r, h in listed if c == AHEAD_CELL}
        assert sorted(got) == sorted(nbrs), (ds, v, t)
        for c in nbrs:
            assert got[c][0] == nbrs[c][0]
            np.testing.assert_allclose(got[c][1], nbrs[c][1], atol=2e-3)
        assert sorted(got_ahead) == sorted(nbrs_ahead), (ds, v, t)
        for nv in nbrs_ahead:
            np.testing.assert_allclose(got_ahead[nv], nbrs_ahead[nv], atol=2e-3)
        cells = [int(c) for c, _, _ in listed]
        assert cells == sorted(cells, key=lambda c: c == AHEAD_CELL)  # the grid's first, then those ahead
        checked_nbrs += len(nbrs) + len(nbrs_ahead)
    return prep, pick, checked_nbrs


def _all_samples_count(datasets, options):
    total = {0: 0, 1: 0, 2: 0}
    for d in datasets:
        ref = Reference(d, options)
        for v, tr in ref.tracks.items():
            n = sum(ref.is_sample(v, t) for t in tr.frame)
            total[ref.split[v]] += n
    return total


@pytest.mark.parametrize("options", [ProtocolOptions(neighbours=n) for n in NEIGHBOURS])
def test_samples_match_reference(synth_dir, options):
    datasets, _ = read_ngsim(synth_dir)
    prep, pick, n_nbrs = _check(datasets, options, 300)
    assert len(pick) >= 250 and n_nbrs >= 300  # the check saw real neighbours


@pytest.mark.parametrize("rule", ["leak_free", "split"])
def test_graph_ahead_matches_reference(synth_dir, rule):
    """--graph-ahead: the grid's neighbours unchanged, then every vehicle 90 ft up to the reach
    ahead in the three lanes, under the same neighbour rule and with a full history."""
    datasets, _ = read_ngsim(synth_dir)
    options = ProtocolOptions(neighbours=rule, graph_ahead_ft=200.0)
    prep, pick, n_nbrs = _check(datasets, options, 300)
    ahead = prep.nbr_cell == AHEAD_CELL
    assert ahead.sum() > 1000 and len(pick) >= 250 and n_nbrs >= 300
    grid_only = build_samples(datasets, ProtocolOptions(neighbours=rule))
    np.testing.assert_array_equal(prep.s_row, grid_only.s_row)
    np.testing.assert_array_equal(prep.nbr_row[~ahead], grid_only.nbr_row)
    np.testing.assert_array_equal(prep.nbr_cell[~ahead], grid_only.nbr_cell)
    dy = prep.y[prep.nbr_row[ahead]] - prep.y[prep.s_row[np.repeat(np.arange(prep.n_samples), prep.nbr_counts())[ahead]]]
    assert dy.min() >= 90.0 and dy.max() < 200.0


def test_graph_ahead_option_leaves_cache_keys(tmp_path):
    """The option added later: data prepared without it keep their cache key; with it, another."""
    sources = [{"path": "a.txt", "size": 1, "mtime": 0.0}]
    assert ProtocolOptions().to_dict() == {"neighbours": "split", "merge_us101_lanes": True}
    assert _key(sources, ProtocolOptions(), True) != _key(sources, ProtocolOptions(graph_ahead_ft=200.0), True)
    with pytest.raises(ValueError, match="more than the grid's 90 ft"):
        ProtocolOptions(graph_ahead_ft=90.0)


def test_sample_membership_matches_reference(synth_dir):
    datasets, _ = read_ngsim(synth_dir)
    prep = build_samples(datasets, ProtocolOptions())
    want = _all_samples_count(datasets, ProtocolOptions())
    assert {i: int((prep.s_split == i).sum()) for i in range(3)} == want


def test_all_splits_option_only_adds_neighbours(synth_dir):
    datasets, _ = read_ngsim(synth_dir)
    quirk = build_samples(datasets, ProtocolOptions())
    alt = build_samples(datasets, ProtocolOptions(neighbours="all"))
    np.testing.assert_array_equal(quirk.s_row, alt.s_row)
    assert (alt.nbr_counts() >= quirk.nbr_counts()).all() and alt.nbr_counts().sum() > quirk.nbr_counts().sum()


def test_leak_free_neighbours_keep_later_splits_out_of_training(synth_dir):
    datasets, _ = read_ngsim(synth_dir)
    quirk = build_samples(datasets, ProtocolOptions())
    free = build_samples(datasets, ProtocolOptions(neighbours="leak_free"))
    np.testing.assert_array_equal(quirk.s_row, free.s_row)
    key = lambda rows: list(zip(free.row_ds[rows].tolist(), free.row_vid[rows].tolist()))  # ids repeat across files
    vid_split = dict(zip(key(free.s_row), free.s_split.tolist()))  # every neighbour is also a target somewhere
    nbr_split = np.array([vid_split[k] for k in key(free.nbr_row)])
    owner_split = np.repeat(free.s_split, free.nbr_counts())
    assert (nbr_split <= owner_split).all()  # never a neighbour from a later split
    train = free.s_split == 0
    np.testing.assert_array_equal(free.nbr_counts()[train], quirk.nbr_counts()[train])  # training as the reference
    later = ~train
    assert (free.nbr_counts()[later] >= quirk.nbr_counts()[later]).all()
    assert free.nbr_counts()[free.s_split == 2].sum() > quirk.nbr_counts()[quirk.s_split == 2].sum()


def test_us101_lane_merge_option(synth_dir):
    datasets, _ = read_ngsim(synth_dir)
    d = datasets[0]
    d.lane = np.where(d.lane == 6, 7, d.lane)  # pretend the auxiliary lane is a ramp, lane 7
    merged = build_samples([d], ProtocolOptions())
    kept = build_samples([d], ProtocolOptions(merge_us101_lanes=False))
    assert merged.row_lane.max() == 6 and kept.row_lane.max() == 7
    assert merged.nbr_counts().sum() > kept.nbr_counts().sum()  # lanes 5 and 7 are no longer adjacent


@pytest.mark.skipif(not SHARED_NGSIM.exists(), reason=f"real NGSIM subset not found at {SHARED_NGSIM}")
def test_real_us101_subset():
    datasets, report = read_ngsim(SHARED_NGSIM)
    assert report.rows_read == 214_267
    assert [(d.id, d.location, d.rows) for d in datasets] == [(1, "us-101", 155_604), (2, "us-101", 47_852),
                                                              (3, "us-101", 10_811)]
    assert sum(len(np.unique(d.vid)) for d in datasets) == 370
    prep, pick, _ = _check(datasets, ProtocolOptions(), 200)
    assert [int((prep.s_split == i).sum()) for i in range(3)] == [133_361, 24_920, 44_146]
    assert 0.3 < prep.nbr_counts().mean() < 1.0  # "fewer than one usable neighbour" on average

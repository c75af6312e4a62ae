"""Synthetic highway traffic in the raw NGSIM format.

A vectorised multi-lane microsimulation: IDM car following, MOBIL lane changes,
heterogeneous drivers and vehicle lengths, and an auxiliary lane that starts at an
on-ramp and drops before the end of the study area, so that merges, lane changes and
stop-and-go waves really occur. Everything is in feet and seconds at 10 Hz, like NGSIM.

The output files have the 18 whitespace-separated columns of the US DOT raw files
(Vehicle_ID ... Time_Headway) and a period name such as
``trajectories-0750am-0805am.txt``, so the reader treats them like real ones; or, with
``format="combined"``, all periods in one CSV of the portal's 25 columns with rows of other
sites mixed in.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pandas as pd

from gisnet_jax.io import write_atomic, write_atomic_text

__all__ = ["SimConfig", "simulate", "write_raw", "write_combined", "make_synthetic", "PERIOD_FILES", "COMBINED_FILE"]

DT = 0.1  # s, NGSIM frame period
LANE_WIDTH = 12.0  # ft

# Period names of the six NGSIM files, as the US DOT distribution names them.
PERIOD_FILES = (
    "trajectories-0750am-0805am.txt",
    "trajectories-0805am-0820am.txt",
    "trajectories-0820am-0835am.txt",
    "trajectories-0400-0415.txt",
    "trajectories-0500-0515.txt",
    "trajectories-0515-0530.txt",
)
# Epoch milliseconds of each period's start (local time 07:50, 08:05, 08:20 on
# 2005-06-15 and 16:00, 17:00, 17:15 on 2005-04-13, PDT = UTC-7).
_PERIOD_START_MS = (
    1118847000000,
    1118847900000,
    1118848800000,
    1113433200000,
    1113436800000,
    1113437700000,
)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Options of the microsimulation. Defaults mimic one US-101 period."""

    minutes: float = 15.0
    seed: int = 0
    length_ft: float = 2100.0  # study area
    main_lanes: int = 5
    aux_lane: bool = True  # lane main_lanes+1: on-ramp at y=0, off-ramp after aux_end_ft
    aux_end_ft: float = 1500.0  # through traffic must have left the auxiliary lane here
    inflow_veh_h_lane: float = 1500.0  # demand per main lane
    ramp_inflow_veh_h: float = 250.0
    exit_share: float = 0.08  # main-lane vehicles heading for the off-ramp
    ramp_exit_share: float = 0.5  # on-ramp vehicles that leave again at the off-ramp
    warmup_s: float = 150.0
    truck_share: float = 0.05
    position_noise_ft: float = 0.1
    lane_change_eval_prob: float = 0.1  # share of vehicles that consider a lane change each step


def _idm(v, v0, T, s0, a, b, gap, dv):
    s_star = s0 + np.maximum(0.0, v * T + v * dv / (2.0 * np.sqrt(a * b)))
    return a * (1.0 - (v / v0) ** 4 - (s_star / np.maximum(gap, 0.5)) ** 2)


class _Road:
    """Vehicle state as parallel arrays; one `step` advances every vehicle by DT."""

    def __init__(self, cfg: SimConfig, rng: np.random.Generator):
        self.cfg, self.rng = cfg, rng
        self.n_lanes = cfg.main_lanes + int(cfg.aux_lane)
        self.next_id = 1
        z = np.zeros(0)
        self.s = {k: z.copy() for k in ("y", "x", "v", "a", "v0", "T", "s0", "amax", "b", "pol", "len", "wid", "noise",
                                        "cool", "exit")}
        self.s["lane"] = np.zeros(0, dtype=np.int64)
        self.s["id"] = np.zeros(0, dtype=np.int64)
        self.s["cls"] = np.zeros(0, dtype=np.int64)
        rates = [cfg.inflow_veh_h_lane / 3600.0] * cfg.main_lanes
        if cfg.aux_lane:
            rates.append(cfg.ramp_inflow_veh_h / 3600.0)
        self.rates = np.asarray(rates)
        self.pending = np.zeros(self.n_lanes)

    # -- helpers -----------------------------------------------------------------
    def _sorted(self):
        s = self.s
        key = s["lane"] * 1e6 + s["y"]
        order = np.argsort(key, kind="stable")
        return key[order], order

    def _leaders(self, key_sorted, order):
        """Index of each vehicle's leader in its lane, or -1."""
        n = len(order)
        lead = np.full(n, -1)
        if n > 1:
            same = (key_sorted[1:] // 1e6) == (key_sorted[:-1] // 1e6)
            lead[order[:-1][same]] = order[1:][same]
        return lead

    def _gap_dv(self, i, j):
        """Gap and speed difference of vehicles i to leaders j (-1: free road)."""
        s = self.s
        has = j >= 0
        jj = np.where(has, j, 0)
        gap = np.where(has, s["y"][jj] - s["y"][i] - s["len"][jj], 1e4) if len(s["y"]) else np.zeros(0)
        dv = np.where(has, s["v"][i] - s["v"][jj], 0.0) if len(s["y"]) else np.zeros(0)
        return gap, dv

    def _acc(self, i, gap, dv, lane):
        s, cfg = self.s, self.cfg
        if cfg.aux_lane:  # for through traffic the end of the auxiliary lane is a standing obstacle
            end_gap = cfg.aux_end_ft - s["y"][i]
            on_aux = (lane == self.n_lanes) & (s["exit"][i] == 0) & (end_gap < gap) & (end_gap > -50)
            gap = np.where(on_aux, np.maximum(end_gap, 0.5), gap)
            dv = np.where(on_aux, s["v"][i], dv)
        return _idm(s["v"][i], s["v0"][i], s["T"][i], s["s0"][i], s["amax"][i], s["b"][i], gap, dv)

    # -- dynamics ----------------------------------------------------------------
    def insert(self):
        cfg, rng, s = self.cfg, self.rng, self.s
        self.pending += rng.poisson(self.rates * DT)
        for lane in np.nonzero(self.pending >= 1)[0] + 1:
            in_lane = s["lane"] == lane
            if in_lane.any():
                k = np.argmin(np.where(in_lane, s["y"], np.inf))
                back = s["y"][k] - s["len"][k]
                v_ins = min(s["v"][k], 95.0)
                if back < 20.0 + 1.2 * v_ins:
                    continue
            else:
                v_ins = 90.0
            truck = rng.random() < cfg.truck_share
            new = {
                "y": 0.0,
                "x": (lane - 0.5) * LANE_WIDTH,
                "v": v_ins,
                "a": 0.0,
                "v0": rng.normal(70.0, 6.0) if truck else rng.normal(95.0, 12.0),
                "T": rng.uniform(1.0, 1.8) * (1.3 if truck else 1.0),
                "s0": rng.uniform(5.0, 9.0),
                "amax": rng.uniform(1.8, 2.8) if truck else rng.uniform(3.0, 5.5),
                "b": rng.uniform(4.0, 6.5),
                "pol": rng.uniform(0.0, 0.5),
                "len": rng.uniform(35.0, 65.0) if truck else rng.uniform(13.0, 19.0),
                "wid": rng.uniform(8.0, 8.5) if truck else rng.uniform(5.5, 7.0),
                "noise": 0.0,
                "cool": 2.0,
                "exit": float(rng.random() < (cfg.ramp_exit_share if lane > cfg.main_lanes else cfg.exit_share)),
                "lane": lane,
                "id": self.next_id,
                "cls": 3 if truck else 2,
            }
            new["v0"] = max(new["v0"], 50.0)
            self.next_id += 1
            for k, val in new.items():
                s[k] = np.append(s[k], val)
            self.pending[lane - 1] -= 1
        self.pending = np.minimum(self.pending, 5.0)  # demand that cannot enter is lost

    def lane_changes(self, key_sorted, order, acc_now):
        s, cfg, rng = self.s, self.cfg, self.rng
        n = len(order)
        cand = np.nonzero((rng.random(n) < cfg.lane_change_eval_prob) & (s["cool"] <= 0))[0]
        if len(cand) == 0:
            return
        best_gain = np.full(len(cand), 0.2)  # threshold (ft/s^2)
        best_lane = s["lane"][cand].copy()
        for d in (-1, 1):
            tl = s["lane"][cand] + d
            y = s["y"][cand]
            ok = (tl >= 1) & (tl <= self.n_lanes)
            if cfg.aux_lane:
                ok &= ~((tl == self.n_lanes) & (y > cfg.aux_end_ft - 400.0))
            pos = np.searchsorted(key_sorted, tl * 1e6 + y)
            nl = np.where((pos < n) & (key_sorted[np.minimum(pos, n - 1)] // 1e6 == tl), order[np.minimum(pos, n - 1)], -1)
            fpos = pos - 1
            nf = np.where((fpos >= 0) & (key_sorted[np.maximum(fpos, 0)] // 1e6 == tl), order[np.maximum(fpos, 0)], -1)
            gap, dv = self._gap_dv(cand, nl)
            a_c_new = self._acc(cand, gap, dv, tl)
            # the new follower, before and after the change
            has_f = nf >= 0
            f = np.where(has_f, nf, 0)
            f_gap_new = s["y"][cand] - s["len"][cand] - s["y"][f]
            a_f_new = np.where(has_f, _idm(s["v"][f], s["v0"][f], s["T"][f], s["s0"][f], s["amax"][f], s["b"][f],
                                           f_gap_new, s["v"][f] - s["v"][cand]), 0.0)
            a_f_old = np.where(has_f, acc_now[f], 0.0)
            gain = a_c_new - acc_now[cand] + s["pol"][cand] * (a_f_new - a_f_old)
            b_safe = np.full(len(cand), 12.0)
            if cfg.aux_lane:
                # mandatory lane changes: through traffic leaves the auxiliary lane, exiting
                # traffic heads for it; both grow more urgent (and accept harder braking
                # behind them) as the end of the weaving section nears
                on_aux = s["lane"][cand] == self.n_lanes
                exiting = s["exit"][cand] > 0
                urgency = np.clip((y - (cfg.aux_end_ft - 1200.0)) / 300.0, 0.0, 4.0)
                must = np.where(on_aux, ~exiting & (d == -1), exiting & (d == 1) & (y < cfg.aux_end_ft))
                gain = gain + np.where(must, urgency + 0.3, 0.0)
                gain = gain - np.where((tl == self.n_lanes) & ~exiting, 1.0, 0.0)
                gain = gain - np.where(on_aux & exiting, 10.0, 0.0)
                b_safe = np.where(must, 12.0 + 4.0 * urgency, b_safe)
            safe = (gap > 3.0) & (~has_f | ((f_gap_new > 3.0) & (a_f_new > -b_safe)))
            better = ok & safe & (gain > best_gain)
            best_gain = np.where(better, gain, best_gain)
            best_lane = np.where(better, tl, best_lane)
        moved = best_lane != s["lane"][cand]
        idx = cand[moved]
        s["lane"][idx] = best_lane[moved]
        s["cool"][idx] = rng.uniform(4.0, 8.0, size=len(idx))

    def _yield_to_mergers(self, key_sorted, order, gap, dv):
        """Courteous drivers in the rightmost main lane make room for through traffic that
        must leave the auxiliary lane: they follow the nearest such merger ahead of them."""
        s, cfg, n = self.s, self.cfg, len(order)
        right = np.nonzero((s["lane"] == cfg.main_lanes) & (s["pol"] > 0.15))[0]
        if len(right) == 0 or n == 0:
            return gap, dv
        pos = np.minimum(np.searchsorted(key_sorted, self.n_lanes * 1e6 + s["y"][right]), n - 1)
        m = order[pos]
        ok = ((key_sorted[pos] // 1e6) == self.n_lanes) & (s["exit"][m] == 0) & \
             (s["y"][m] > cfg.aux_end_ft - 500.0) & (s["y"][m] <= cfg.aux_end_ft)
        g = s["y"][m] - s["len"][m] - s["y"][right]
        use = ok & (g > 0) & (g < gap[right])
        gap, dv = gap.copy(), dv.copy()
        gap[right[use]] = g[use]
        dv[right[use]] = s["v"][right[use]] - s["v"][m[use]]
        return gap, dv

    def step(self):
        s, cfg, rng = self.s, self.cfg, self.rng
        self.insert()
        key_sorted, order = self._sorted()
        n = len(order)
        idx = np.arange(n)
        lead = self._leaders(key_sorted, order)
        gap, dv = self._gap_dv(idx, lead)
        acc = self._acc(idx, gap, dv, s["lane"])
        self.lane_changes(key_sorted, order, acc)
        key_sorted, order = self._sorted()
        lead = self._leaders(key_sorted, order)
        gap, dv = self._gap_dv(idx, lead)
        if cfg.aux_lane:
            gap, dv = self._yield_to_mergers(key_sorted, order, gap, dv)
        # driver noise: an Ornstein-Uhlenbeck acceleration term seeds the waves
        s["noise"] += -s["noise"] * DT / 2.0 + 0.9 * np.sqrt(DT) * rng.standard_normal(n)
        acc = np.clip(self._acc(idx, gap, dv, s["lane"]) + s["noise"], -30.0, 10.0)
        v_new = np.maximum(s["v"] + acc * DT, 0.0)
        acc = (v_new - s["v"]) / DT
        s["y"] = s["y"] + 0.5 * (s["v"] + v_new) * DT
        s["v"], s["a"] = v_new, acc
        # lateral motion toward the centre of the lane being followed, at most 3 ft/s
        centre = (s["lane"] - 0.5) * LANE_WIDTH
        s["x"] = s["x"] + np.clip(centre - s["x"], -0.3, 0.3)
        s["cool"] -= DT
        keep = s["y"] < cfg.length_ft + 300.0
        if not keep.all():
            for k in s:
                s[k] = s[k][keep]


def simulate(cfg: SimConfig, period: int = 0) -> pd.DataFrame:
    """Runs the simulation; returns the raw NGSIM columns, one row per vehicle and frame."""
    rng = np.random.default_rng([cfg.seed, period])
    road = _Road(cfg, rng)
    n_warm = int(round(cfg.warmup_s / DT))
    n_rec = int(round(cfg.minutes * 60.0 / DT))
    for _ in range(n_warm):
        road.step()
    chunks = []
    first_frame = 10 + int(rng.integers(0, 20))
    for f in range(n_rec):
        road.step()
        s = road.s
        key_sorted, order = road._sorted()
        lead = road._leaders(key_sorted, order)
        follow = np.full(len(lead), -1)
        follow[lead[lead >= 0]] = np.nonzero(lead >= 0)[0]
        rec = (s["y"] >= 0) & (s["y"] <= cfg.length_ft)
        i = np.nonzero(rec)[0]
        li, fi = lead[i], follow[i]
        space = np.where(li >= 0, s["y"][np.maximum(li, 0)] - s["y"][i], 0.0)
        chunks.append(np.stack([
            s["id"][i], np.full(len(i), first_frame + f), s["x"][i], s["y"][i], s["len"][i], s["wid"][i], s["cls"][i],
            s["v"][i], s["a"][i],
            np.where(li >= 0, s["id"][np.maximum(li, 0)], 0), np.where(fi >= 0, s["id"][np.maximum(fi, 0)], 0),
            space, np.where((li >= 0) & (s["v"][i] > 0.1), np.minimum(space / np.maximum(s["v"][i], 1e-3), 9999.99), 9999.99),
        ], axis=1))
    a = np.concatenate(chunks)
    cols = ["Vehicle_ID", "Frame_ID", "Local_X", "Local_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc",
            "Preceding", "Following", "Space_Headway", "Time_Headway"]
    df = pd.DataFrame(a, columns=cols)
    for c in ("Vehicle_ID", "Frame_ID", "v_Class", "Preceding", "Following"):
        df[c] = df[c].astype(np.int64)
    df = df.sort_values(["Vehicle_ID", "Frame_ID"], kind="stable").reset_index(drop=True)
    if cfg.position_noise_ft > 0:
        df["Local_X"] += rng.normal(0.0, cfg.position_noise_ft, len(df))
        df["Local_Y"] += rng.normal(0.0, cfg.position_noise_ft, len(df))
    # Lane_ID from the lateral position, as NGSIM assigns it; lane changes show as changes.
    n_lanes = cfg.main_lanes + int(cfg.aux_lane)
    df["Lane_ID"] = np.clip(np.floor(df["Local_X"] / LANE_WIDTH).astype(np.int64) + 1, 1, n_lanes)
    df["Total_Frames"] = df.groupby("Vehicle_ID")["Frame_ID"].transform("size").astype(np.int64)
    start_ms = _PERIOD_START_MS[period % len(_PERIOD_START_MS)]
    df["Global_Time"] = start_ms + (df["Frame_ID"] - first_frame) * 100
    df["Global_X"] = 6451000.0 + 0.5 * df["Local_X"] - 0.866 * df["Local_Y"]
    df["Global_Y"] = 1873000.0 + 0.866 * df["Local_X"] + 0.5 * df["Local_Y"]
    return df[RAW_COLUMNS]


RAW_COLUMNS = ["Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X", "Global_Y",
               "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding", "Following",
               "Space_Headway", "Time_Headway"]


def write_raw(df: pd.DataFrame, path: str | os.PathLike) -> Path:
    """Writes `df` as a raw NGSIM text file (18 columns, no header), atomically: the text of
    pandas' `to_csv(sep=" ", float_format="%.3f")`, one %-format per row, about 5x faster
    (its per-value formatting was two thirds of generating the embedded default)."""
    if df.isna().to_numpy().any():  # pandas writes a missing value as an empty field
        text = df.to_csv(sep=" ", header=False, index=False, float_format="%.3f", lineterminator="\n")
    else:
        fmt = " ".join("%d" if np.issubdtype(t, np.integer) else "%.3f" for t in df.dtypes) + "\n"
        text = "".join([fmt % row for row in zip(*(df[c].tolist() for c in df.columns))])
    return write_atomic_text(Path(path), text)


# The combined CSV of the US DOT portal: 25 columns with a header, every site in one file.
COMBINED_COLUMNS = ["Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X",
                    "Global_Y", "v_length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "O_Zone", "D_Zone",
                    "Int_ID", "Section_ID", "Direction", "Movement", "Preceding", "Following", "Space_Headway",
                    "Time_Headway", "Location"]
COMBINED_FILE = "Next_Generation_Simulation__NGSIM__Vehicle_Trajectories_and_Supporting_Data.csv"
_OTHER_SITES = ("peachtree", "lankershim")  # arterials the reader must leave out


def write_combined(periods: list[pd.DataFrame], path: str | os.PathLike, other_sites: float = 0.33) -> Path:
    """Writes simulated periods (`simulate`'s frames, period i = PERIOD_FILES[i]) as one
    combined portal CSV: the 25 columns, a header, the Location of each period's site, and
    about `other_sites` times as many rows again of two arterial sites, with lanes and
    zones of their own. Rows are interleaved by time, as the portal's export orders them."""
    parts = []
    for i, df in enumerate(periods):
        d = df.rename(columns={"v_Length": "v_length"}).copy()
        d["Location"] = "us-101" if i < 3 else "i-80"
        parts.append(d)
    n_other = int(other_sites * sum(len(d) for d in parts))
    if n_other:
        src = parts[0]
        for k, site in enumerate(_OTHER_SITES):
            o = src.iloc[: n_other // len(_OTHER_SITES)].copy()
            o["Location"] = site
            o["Lane_ID"] = o["Lane_ID"] + 10 * (k + 1)  # lanes the freeways do not have
            o["Int_ID"], o["Section_ID"], o["Direction"], o["Movement"] = k + 1, 2, 2, 1
            o["O_Zone"], o["D_Zone"] = 101, 202
            o["Global_Time"] = o["Global_Time"] + (k + 1) * 86_400_000 * 30  # other days
            parts.append(o)
    df = pd.concat(parts, ignore_index=True).sort_values("Global_Time", kind="stable")
    for c in COMBINED_COLUMNS:
        if c not in df:
            df[c] = np.nan  # the freeways' zone, intersection and movement fields are empty
    return write_atomic(Path(path), lambda tmp: df[COMBINED_COLUMNS].to_csv(
        tmp, index=False, float_format="%.3f", lineterminator="\n", chunksize=500_000))


HIGHD_RATE = 25  # highD's frames per second
HIGHD_MEDIAN_Y_M = 20.0  # the lower lanes' median-side marking; the upper lanes' lies 2 m above it
M_PER_FT = 0.3048


def _highd_track(f: np.ndarray, v: np.ndarray, ratio: float = HIGHD_RATE / 10.0):
    """25 Hz frames and values of one 10 Hz track (frames f, consecutive; values v [T, C]), such
    that linear interpolation at every 10 Hz point (what the highD reader does) gives the 10 Hz
    values back: a frame that lands on a 10 Hz point takes its value; the two frames 0.02 s
    either side of a point between frames (odd 10 Hz points at 25 Hz) take the value there
    -/+ 0.02 s of the central slope, whose mean is the value; every other frame lies on the
    polyline through the points."""
    j = np.arange(int(np.floor(f[0] * ratio)), int(np.ceil(f[-1] * ratio)) + 1)
    t = j / ratio  # in 10 Hz frames
    out = np.stack([np.interp(t, f, v[:, c], left=np.nan, right=np.nan) for c in range(v.shape[1])], -1)
    slope = np.gradient(v, axis=0) if len(f) > 1 else np.zeros_like(v)
    # the ends, up to 0.2 of a 10 Hz frame outside the track: along the end's slope
    for edge, i in ((t < f[0], 0), (t > f[-1], -1)):
        out[edge] = v[i] + (t[edge] - f[i])[:, None] * slope[i]
    near = np.rint(t).astype(np.int64)
    off = t - near
    pair = np.abs(np.abs(off) - 1.0 / (2 * ratio)) < 1e-9  # 0.2 of a frame either side of a point
    idx = np.clip(near[pair] - f[0], 0, len(f) - 1)
    out[pair] = v[idx] + off[pair][:, None] * slope[idx]
    return j, out


def write_highd(df: pd.DataFrame, out_dir: str | os.PathLike, recording: int, n_lanes: int) -> list[Path]:
    """Writes the simulated traffic `df` (raw NGSIM columns, 10 Hz, feet) as highD recording
    `recording`: XX_tracks.csv, XX_tracksMeta.csv and XX_recordingMeta.csv, at 25 Hz in metres,
    with the traffic in both driving directions: as simulated in the lower lanes (direction 2,
    towards +x), and mirrored in the upper lanes (direction 1, towards -x; vehicle ids after
    the lower lanes' largest). Each file is written whole or not at all."""
    out_dir = Path(out_dir)
    lane_m = LANE_WIDTH * M_PER_FT
    lower = HIGHD_MEDIAN_Y_M + lane_m * np.arange(n_lanes + 1)
    upper = HIGHD_MEDIAN_Y_M - 2.0 - lane_m * np.arange(n_lanes, -1, -1)
    base = int(df["Frame_ID"].min()) // 2 * 2  # an even 10 Hz frame: 25 Hz frame 0
    offset = int(df["Vehicle_ID"].max())
    rows, meta = [], []
    for vid, g in df.groupby("Vehicle_ID", sort=True):
        f = g["Frame_ID"].to_numpy(np.int64) - base
        length, width = float(g["v_Length"].iloc[0]) * M_PER_FT, float(g["v_Width"].iloc[0]) * M_PER_FT
        v = np.stack([g["Local_Y"].to_numpy() * M_PER_FT, g["Local_X"].to_numpy() * M_PER_FT], -1)
        j, c = _highd_track(f, v)
        for d, vid_d in ((2, int(vid)), (1, int(vid) + offset)):
            cx, cy = (c[:, 0], HIGHD_MEDIAN_Y_M + c[:, 1]) if d == 2 else (-c[:, 0], upper[-1] - c[:, 1])
            marks = lower if d == 2 else upper
            lane = np.clip(np.searchsorted(marks, cy, side="right"), 1, len(marks) - 1) + (0 if d == 1 else n_lanes + 1)
            rows.append(pd.DataFrame({"frame": j + 1, "id": vid_d, "x": cx - length / 2, "y": cy - width / 2,
                                      "width": length, "height": width, "laneId": lane}))
            meta.append({"id": vid_d, "width": length, "height": width, "initialFrame": int(j[0] + 1),
                         "finalFrame": int(j[-1] + 1), "numFrames": len(j), "class": "Car", "drivingDirection": d})
    tracks = pd.concat(rows, ignore_index=True).sort_values(["id", "frame"], kind="stable")
    for c in ("xVelocity", "yVelocity", "xAcceleration", "yAcceleration", "frontSightDistance", "backSightDistance",
              "dhw", "thw", "ttc", "precedingXVelocity"):
        tracks[c] = 0.0
    for c in ("precedingId", "followingId", "leftPrecedingId", "leftAlongsideId", "leftFollowingId",
              "rightPrecedingId", "rightAlongsideId", "rightFollowingId"):
        tracks[c] = 0
    order = ["frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration", "yAcceleration",
             "frontSightDistance", "backSightDistance", "dhw", "thw", "ttc", "precedingXVelocity", "precedingId",
             "followingId", "leftPrecedingId", "leftAlongsideId", "leftFollowingId", "rightPrecedingId",
             "rightAlongsideId", "rightFollowingId", "laneId"]
    rec = pd.DataFrame([{"id": recording, "frameRate": HIGHD_RATE, "locationId": 1, "speedLimit": -1, "month": "01.2017",
                         "weekDay": "Mon", "startTime": "08:00", "duration": round(len(tracks["frame"].unique()) / 25, 2),
                         "totalDrivenDistance": 0.0, "totalDrivenTime": 0.0, "numVehicles": len(meta),
                         "numCars": len(meta), "numTrucks": 0,
                         "upperLaneMarkings": ";".join(f"{m:.6f}" for m in upper),
                         "lowerLaneMarkings": ";".join(f"{m:.6f}" for m in lower)}])
    stem = f"{recording:02d}"
    files = [(f"{stem}_tracks.csv", tracks[order]), (f"{stem}_tracksMeta.csv", pd.DataFrame(meta)),
             (f"{stem}_recordingMeta.csv", rec)]
    return [write_atomic_text(out_dir / name, t.to_csv(index=False, float_format="%.6f", lineterminator="\n"))
            for name, t in files]


def make_synthetic(out_dir: str | os.PathLike, minutes: float = 15.0, seed: int = 0, files: int = 1,
                   format: str = "raw", **overrides) -> list[Path]:
    """Simulates `files` periods (at most 6) and writes them to `out_dir`: as raw text files
    under NGSIM period names (`format="raw"`), as one combined portal CSV with rows of other
    sites (`format="combined"`, `COMBINED_FILE`), or as highD recordings 01, 02, ... with the
    traffic in both directions (`format="highd"`, `write_highd`)."""
    if not 1 <= files <= len(PERIOD_FILES):
        raise ValueError(f"files must be 1..{len(PERIOD_FILES)}, got {files}")
    if format not in ("raw", "combined", "highd"):
        raise ValueError(f"format must be raw, combined or highd, got {format!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = SimConfig(minutes=minutes, seed=seed, **overrides)
    if format == "combined":
        return [write_combined([simulate(cfg, period=p) for p in range(files)], out / COMBINED_FILE)]
    if format == "highd":
        n_lanes = cfg.main_lanes + int(cfg.aux_lane)
        return [f for p in range(files) for f in write_highd(simulate(cfg, period=p), out, p + 1, n_lanes)]
    paths = []
    for p in range(files):
        paths.append(write_raw(simulate(cfg, period=p), out / PERIOD_FILES[p]))
    return paths

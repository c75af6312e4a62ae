"""What a trained run's errors still owe to the traffic ahead: a linear probe.

For every scored test sample, the run's error along the road (truth minus prediction, y) at
1-5 s is regressed by least squares on features of the traffic at the sample's time t, fitted
on half of the test vehicles and scored on the other half (the samples of one vehicle are not
independent, so the vehicles are what is split). The features of a region are the nearest
vehicle's gap and its speed relative to the target (over the last second), the number of
vehicles there, their squares, and a flag for an empty region:

* ``grid``: the target's speed and the region ahead in its lane within the grid (0-90 ft);
* ``+ lane ahead``: also 90 ft up to `reach_ft` ahead in the target's lane;
* ``+ side lanes ahead``: also 90 ft up to `reach_ft` ahead in each lane beside it.

The held-out R^2 is the share of the error's variance that a linear function of the features
explains. A model that has learned what its grid shows leaves little for the first; what the
other two add is what the traffic beyond the grid, which no branch of the paper's model sees,
could still explain.
"""

from __future__ import annotations

import numpy as np

from gisnet_jax.data.protocol import REACH_FT, Prepared
from gisnet_jax.evaluate import FT_TO_M, HORIZON_STEPS, HORIZONS_S

__all__ = ["PROBE_SETS", "probe_residuals", "probe_table_md"]

PROBE_SETS = ("grid", "+ lane ahead", "+ side lanes ahead")
_SPEED_FRAMES = 10  # 1 s at 10 Hz


class _Traffic:
    """The vehicles of each (dataset, frame, lane), sorted along the road."""

    def __init__(self, prep: Prepared, reach_ft: float):
        self.y = np.asarray(prep.y, np.float64)
        vid, ds = np.asarray(prep.row_vid), np.asarray(prep.row_ds).astype(np.int64)
        frame, lane = np.asarray(prep.row_frame).astype(np.int64), np.asarray(prep.row_lane).astype(np.int64)
        self.lanes_k = int(lane.max()) + 3
        self.key = ((ds * (int(frame.max()) + 1) + frame) * self.lanes_k + lane + 1).astype(np.float64)
        y0 = self.y - self.y.min()
        self.span = float(np.ceil(y0.max() + 2 * reach_ft + 10))  # lanes' keys never overlap within reach
        self.y0 = y0
        self.order = np.argsort(self.key * self.span + y0, kind="stable")
        self.comp = (self.key * self.span + y0)[self.order]
        n = len(vid)
        self.has_speed = np.zeros(n, bool)
        self.has_speed[_SPEED_FRAMES:] = vid[_SPEED_FRAMES:] == vid[:-_SPEED_FRAMES]

    def speed(self, rows):
        """ft/s over the last second; NaN where the track is shorter."""
        prev = np.maximum(rows - _SPEED_FRAMES, 0)
        return np.where(self.has_speed[rows], (self.y[rows] - self.y[prev]) / (_SPEED_FRAMES * 0.1), np.nan)

    def region(self, rows, lane_offset: int, lo_ft: float, hi_ft: float):
        """The vehicles from lo_ft up to hi_ft ahead of `rows` in lane + lane_offset, at their frame:
        [gap, relative speed, count] of the nearest, NaN gap and speed where the region is empty."""
        base = (self.key[rows] + lane_offset) * self.span + self.y0[rows]
        a = np.searchsorted(self.comp, base + lo_ft, side="left")
        b = np.searchsorted(self.comp, base + hi_ft, side="left")
        count = (b - a).astype(np.float64)
        nb = self.order[np.minimum(a, len(self.order) - 1)]
        has = b > a
        gap = np.where(has, self.y[nb] - self.y[rows], np.nan)
        rel = np.where(has, self.speed(nb) - self.speed(rows), np.nan)
        return [gap, rel, count]


def _design(columns) -> np.ndarray:
    out = [np.ones(len(columns[0]))]
    for c in columns:
        missing = np.isnan(c)
        v = np.where(missing, 0.0, c)
        s = float(np.std(v)) or 1.0
        out += [v / s, (v / s) ** 2, missing.astype(np.float64)]
    return np.stack(out, 1)


def probe_residuals(prep: Prepared, pred: np.ndarray, fut: np.ndarray, mask: np.ndarray, sample_index: np.ndarray,
                    reach_ft: float = 300.0) -> dict:
    """{"horizons_s", "error_rms_m", "r2": {set: [per horizon]}, "n"} of a run's test predictions
    (predictions_test.npz's arrays, feet, relative to the target at t)."""
    traffic = _Traffic(prep, reach_ft)
    rows = np.asarray(prep.s_row)[sample_index].astype(np.int64)
    grid = [traffic.speed(rows)] + traffic.region(rows, 0, 1e-3, REACH_FT)
    lane = traffic.region(rows, 0, REACH_FT, reach_ft)
    side = traffic.region(rows, -1, REACH_FT, reach_ft) + traffic.region(rows, 1, REACH_FT, reach_ft)
    designs = {"grid": _design(grid), "+ lane ahead": _design(grid + lane),
               "+ side lanes ahead": _design(grid + lane + side)}
    vid = np.asarray(prep.row_vid)[rows].astype(np.int64) * 7 + np.asarray(prep.row_ds)[rows]
    fit = (vid * 2654435761 % 2**32) % 2 == 0  # half of the vehicles, by a hash of their id
    out = {"horizons_s": list(HORIZONS_S), "reach_ft": reach_ft, "error_rms_m": [], "n": [],
           "r2": {k: [] for k in designs}}
    for k in HORIZON_STEPS:
        ok = mask[:, k]
        err = (fut[:, k, 1] - pred[:, k, 1]).astype(np.float64)
        out["error_rms_m"].append(float(np.sqrt(np.mean(err[ok] ** 2))) * FT_TO_M)
        out["n"].append(int(ok.sum()))
        tr, te = ok & fit, ok & ~fit
        for name, x in designs.items():
            beta, *_ = np.linalg.lstsq(x[tr], err[tr], rcond=None)
            resid = err[te] - x[te] @ beta
            out["r2"][name].append(float(1.0 - resid.var() / err[te].var()))
    return out


def probe_table_md(res: dict, title: str = "") -> str:
    head = f"{title}\n\n" if title else ""
    lines = [f"{head}Error along the road, and the share of its variance (held-out R^2) that the traffic "
             f"at t explains linearly (ahead: 90 up to {res['reach_ft']:g} ft):", "",
             "| horizon | samples | error RMS (m) | " + " | ".join(PROBE_SETS) + " |",
             "| --- | --- | --- | " + " | ".join("---" for _ in PROBE_SETS) + " |"]
    for i, h in enumerate(res["horizons_s"]):
        r2 = " | ".join(f"{res['r2'][k][i]:.4f}" for k in PROBE_SETS)
        lines.append(f"| {h} s | {res['n'][i]:,} | {res['error_rms_m'][i]:.3f} | {r2} |")
    return "\n".join(lines) + "\n"

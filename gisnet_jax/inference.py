"""A jitted CPU predictor for trained models.

    from gisnet_jax.inference import load_predictor
    predictor = load_predictor("runs/gisnet-e4c92856")
    future = predictor.predict_scene(hist, nbr_hist, nbr_cell)    # [25, 2] feet
    future_m = predictor.predict_scene(hist_m, nbr_m, nbr_cell, units="m")  # metres in, metres out
    both = predictor.predict_scene(hist, nbr_hist, nbr_cell, all_agents=True)  # mats: every vehicle
    both["target"], both["neighbours"]                                          # [25, 2], [k, 25, 2]
    drive = predictor.predict_scene(hist, nbr_hist, nbr_cell, nbr_fut=nbr_fut)  # bc_gru, gail_gru: a rollout

Inputs follow the protocol's frame: feet, relative to the target's position at t (the last
history point is (0, 0)), x lateral (positive to the right, towards higher lane ids), y
longitudinal; 16 points at 5 Hz. Neighbours come with their grid cell 0..38
(13 * column + row; columns left, own, right lane; rows of 15 ft from -90 ft). A model
trained with `--graph-ahead FT` also takes vehicles from 90 up to FT ft ahead, in the target's
lane or the two beside it, with cell 39 (`AHEAD_CELL`): its graph branch sees them, its grid
does not.

Batches are padded up to fixed buckets of scenes and neighbour slots, so a new batch size
compiles only when it opens a new bucket.
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gisnet_jax.data.batching import Batch
from gisnet_jax.errors import GisnetError
from gisnet_jax.data.protocol import AHEAD_CELL, N_CELLS, REACH_FT, T_FUT, T_HIST
from gisnet_jax.evaluate import FT_TO_M, per_device

__all__ = ["Predictor", "load_predictor", "PredictorInputError", "frame_problems", "frame_terms"]

SCENE_BUCKETS = (1, 8, 32, 128, 512, 1024)
# from this many scenes on, `Predictor.predict` splits a call across this process's CPU devices
SHARD_MIN_SCENES = 256


class PredictorInputError(GisnetError):
    """Input to `Predictor.predict` that does not match the expected shapes, dtype or units."""


def _bucket(n: int, buckets) -> int:
    for b in buckets:
        if n <= b:
            return b
    top = buckets[-1]
    return int(np.ceil(n / top) * top)


def _nbr_bucket(n: int) -> int:
    """Neighbour slots: at least 8, then four sizes per doubling (8, 10, 12, 14, 16, 20, ...),
    so padding costs at most a quarter more work (a power of two padded the 12,288
    neighbours of 1,024 scenes to 16,384) while few shapes compile."""
    if n <= 8:
        return 8
    step = 1 << (int(np.ceil(np.log2(n))) - 3)  # an eighth of the next power of two
    return int(np.ceil(n / step) * step)


# XLA:CPU options of the predictor's executables, the one place where the project sets any.
# JAX 0.10's XLA:CPU hands dots to YNNPACK fusions by default. For the predictor's small
# per-step matmuls XLA's own dot emitter measured faster here (2026-12-16, gisnet, calls of
# both kinds interleaved in one process: batch 1,024 7,807 against 6,995 samples/s, one scene
# 0.785 against 0.823 ms p50; README, Benchmark). Training and evaluation keep JAX's
# defaults, so that their numbers do not move by rounding.
INFERENCE_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.lru_cache(maxsize=None)
def inference_compiler_options() -> dict:
    """INFERENCE_COMPILER_OPTIONS as jit's keyword arguments, or none where this XLA lacks the
    options (older versions, without YNNPACK fusions, already use their own dots)."""
    kw = {"compiler_options": INFERENCE_COMPILER_OPTIONS}
    try:
        jax.jit(lambda x: x + 1, **kw).lower(np.zeros(1, np.float32)).compile()
    except Exception:  # no such jit argument or compile option in this version
        return {}
    return kw


class Predictor:
    """Wraps a model and its variables; `predict` runs a jitted function on the CPU."""

    def __init__(self, model, variables, model_config=None, graph_ahead_ft: float | None = None,
                 lean: bool = True):
        """`graph_ahead_ft`: the run's --graph-ahead (None: neighbours in the grid's cells only);
        `lean`: `predict_scene` takes the lean path where the model has one (`self.lean`, a
        `gisnet_jax.lean.LeanScene`, else None)."""
        self.model, self.model_config, self.graph_ahead_ft = model, model_config, graph_ahead_ft
        self.device = jax.devices("cpu")[0]
        self.variables = jax.device_put(variables, self.device)
        self._fn = jax.jit(functools.partial(_apply, model), **inference_compiler_options())
        self._policy_fn = jax.jit(functools.partial(_apply_policy, model), **inference_compiler_options())
        self.compiled_shapes: set = set()
        self.cpu_devices = jax.devices("cpu")
        self._sharded = None  # (the function over every CPU device, the variables placed on each)
        self.lean = None
        cfg = model_config if model_config is not None else getattr(model, "config", None)
        if lean:
            from gisnet_jax.lean import LeanScene, lean_unsupported

            if lean_unsupported(cfg) is None:
                self.lean = LeanScene(cfg, self.variables, graph_ahead_ft)

    # -- validation ---------------------------------------------------------------------
    @staticmethod
    def _array(name, a, shape_tail, ndim):
        a = np.asarray(a)
        if a.dtype.kind not in "fiu":
            raise PredictorInputError(f"{name}: dtype {a.dtype}, expected a float array")
        if a.ndim != ndim or tuple(a.shape[1:]) != shape_tail:
            raise PredictorInputError(f"{name}: shape {a.shape}, expected [n, {', '.join(map(str, shape_tail))}]")
        if not np.all(np.isfinite(a)):
            raise PredictorInputError(f"{name}: NaN or Inf values")
        return a.astype(np.float32)

    def _validate(self, hist, nbr_hist, nbr_cell, nbr_scene, scale: float, check: bool):
        """Shapes, dtypes and finiteness always; with `check` also the frame (see `frame_problems`)."""
        hist = self._array("hist", hist, (T_HIST, 2), 3) * np.float32(scale)
        n = 0 if nbr_hist is None else len(nbr_hist)
        if n == 0:
            nbr = (np.zeros((0, T_HIST, 2), np.float32), np.zeros(0, np.int32), np.zeros(0, np.int32))
        else:
            nbr_hist = self._array("nbr_hist", nbr_hist, (T_HIST, 2), 3) * np.float32(scale)
            if nbr_cell is None:
                raise PredictorInputError(f"nbr_cell is missing: {n} neighbours given, each needs its grid cell "
                                          f"([{n}] integers, 13 * lane + row)")
            nbr_cell = np.asarray(nbr_cell)
            if nbr_cell.shape != (n,) or nbr_cell.dtype.kind not in "iu":
                raise PredictorInputError(f"nbr_cell: shape {nbr_cell.shape} dtype {nbr_cell.dtype}, expected [{n}] "
                                          "integers")
            top = AHEAD_CELL if self.graph_ahead_ft is not None else N_CELLS - 1
            if nbr_cell.min() < 0 or nbr_cell.max() > top:
                ahead = (f" ({AHEAD_CELL}: ahead of the grid)" if self.graph_ahead_ft is not None
                         else f"; {AHEAD_CELL} (ahead of the grid) only for a model trained with --graph-ahead")
                raise PredictorInputError(f"nbr_cell: values {nbr_cell.min()}..{nbr_cell.max()}, expected "
                                          f"0..{top}{ahead}")
            nbr_scene = np.zeros(n, np.int64) if nbr_scene is None else np.asarray(nbr_scene)
            if nbr_scene.shape != (n,) or nbr_scene.dtype.kind not in "iu" or nbr_scene.min() < 0 \
                    or nbr_scene.max() >= len(hist):
                raise PredictorInputError(f"nbr_scene: expected [{n}] integers in 0..{len(hist) - 1}")
            grid = nbr_cell < N_CELLS  # a cell of the grid holds one vehicle; ahead of it, any number
            key = nbr_scene[grid].astype(np.int64) * N_CELLS + nbr_cell[grid]
            if len(np.unique(key)) != len(key):
                raise PredictorInputError("nbr_cell: two neighbours of one scene in the same cell")
            nbr = (nbr_hist, nbr_cell.astype(np.int32), nbr_scene.astype(np.int32))
        if check:
            problems = frame_problems(hist, *nbr, graph_ahead_ft=self.graph_ahead_ft)
            if problems:
                raise PredictorInputError("; ".join(problems) + " (inputs are feet, or metres with units='m', "
                                          "relative to the target at t, x lateral, y along the road, oldest point "
                                          "first; check=False skips these checks)")
        return (hist, *nbr)

    # -- prediction ---------------------------------------------------------------------
    def predict(self, hist, nbr_hist=None, nbr_cell=None, nbr_scene=None, *, units: str = "ft",
                check: bool = True, return_distribution: bool = False, all_agents: bool = False, road=None,
                nbr_fut=None, dims=None, nbr_dims=None, markings=None):
        """hist [B, 16, 2]; nbr_hist [N, 16, 2], nbr_cell [N], nbr_scene [N] (scene of each
        neighbour, default 0) -> predicted future [B, 25, 2] in `units` (the means, for a model
        with a Gaussian head).

        units: "ft" (the protocol's, default) or "m"; inputs and outputs are in these units.
        check: the frame checks of `frame_problems` (shapes, dtypes and NaN are always checked).
        return_distribution: a dict {"mean" [B, 25, 2], "sigma" [B, 25, 2], "rho" [B, 25]}
        instead (models with `--head gaussian` only); with maneuvers "mean", "sigma" and "rho"
        are the most likely mode's, and the dict also holds every mode, "mode_mean"
        [B, 6, 25, 2], "mode_sigma" [B, 6, 25, 2], "mode_rho" [B, 6, 25], and "mode_prob"
        [B, 6]. Mode m is lateral maneuver m % 3 (keep, left, right) and longitudinal
        m // 3 (normal, braking).
        all_agents: for a model that predicts every vehicle (mats, mats-gan), a dict
        {"target": [B, 25, 2], "neighbours": [N, 25, 2]}: every given neighbour's future too, in
        the same frame and units (relative to its scene's target at t). mats-gan's are the mean
        of its ten samples, as in evaluation; its draws are keyed by the neighbour's cell, not
        by where the scene sits in the call.
        road: for mats, [B, 3, 2]: per lane (left of the target's, its own, right), whether the
        road has it and whether it is the road's highest lane (auxiliary lane, on-ramp); the
        default takes three lanes, none the highest.
        nbr_fut, dims, nbr_dims, markings: for a driving policy (bc_gru, gail_gru), whose
        prediction is the mean of its ten rollouts in the replay of the scene: nbr_fut [N, 25, 2]
        the neighbours' futures in the same frame and units (default: each holds the velocity of
        its last history step, constant velocity); dims [B, 2] and nbr_dims [N, 2] the vehicles'
        length and width (default 15 x 6 ft); markings [B, 10] the x of the road's lane
        boundaries relative to the target, ascending, the right edge repeated to fill (default
        an open road of 12 ft lanes, the target at the centre of the fifth of nine). The
        rollouts' draws are the same for every scene of a call.
        """
        joint = bool(getattr(self.model_config, "joint", False))
        policy = bool(getattr(self.model_config, "policy", False))
        if not policy and any(v is not None for v in (nbr_fut, dims, nbr_dims, markings)):
            raise PredictorInputError("nbr_fut, dims, nbr_dims and markings are for a driving policy (--model bc_gru or "
                                      "gail_gru)")
        if (all_agents or road is not None) and not joint:
            raise PredictorInputError("all_agents and road are for a model that predicts every vehicle (--model mats "
                                      "or mats-gan)")
        if return_distribution and getattr(self.model_config, "head", "deterministic") != "gaussian":
            raise PredictorInputError("return_distribution=True needs a model trained with --head gaussian")
        if units not in UNITS:
            raise PredictorInputError(f"units={units!r}; expected one of {', '.join(UNITS)}")
        scale = UNITS[units]
        hist, nbr_hist, nbr_cell, nbr_scene = self._validate(hist, nbr_hist, nbr_cell, nbr_scene, scale, check)
        b, n = len(hist), len(nbr_hist)
        if b >= SHARD_MIN_SCENES and len(self.cpu_devices) > 1 and not (joint or policy):
            raw = self._predict_sharded(hist, nbr_hist, nbr_cell, nbr_scene)
            return self._outputs(raw, b, n, scale, all_agents, return_distribution)
        B, N = _bucket(b, SCENE_BUCKETS), _nbr_bucket(n)
        # padded host arrays go straight into the jitted call: an explicit device_put of the
        # batch cost more than the whole rest of this function (about 0.2 ms for one scene)
        self.compiled_shapes.add((B, N))
        args = (self.variables, *_padded(hist, nbr_hist, nbr_cell, nbr_scene, B, N))
        if policy:
            raw = self._policy_fn(*args, *_replay_inputs(nbr_fut, dims, nbr_dims, markings, nbr_hist, b, n, B, N, scale))
        else:
            raw = self._fn(*args, _road(road, b, B)) if joint else self._fn(*args)
        return self._outputs(raw, b, n, scale, all_agents, return_distribution)

    @staticmethod
    def _outputs(raw, b: int, n: int, scale: float, all_agents: bool, return_distribution: bool):
        """What `predict` returns, from the model's padded output `raw`."""
        out = np.asarray(raw["pred"] if isinstance(raw, dict) else raw)[:b]
        mean = out[..., :2] / np.float32(scale)
        if all_agents:
            return {"target": mean, "neighbours": np.asarray(raw["nbr_pred"])[:n, :, :2] / np.float32(scale)}
        if not return_distribution:
            return mean
        dist = {"mean": mean, "sigma": out[..., 2:4] / np.float32(scale), "rho": out[..., 4]}
        if isinstance(raw, dict):
            modes = np.asarray(raw["modes"])[:b]
            dist.update(mode_mean=modes[..., :2] / np.float32(scale), mode_sigma=modes[..., 2:4] / np.float32(scale),
                        mode_rho=modes[..., 4], mode_prob=np.exp(np.asarray(raw["mode_logp"])[:b]))
        return dist

    def _predict_sharded(self, hist, nbr_hist, nbr_cell, nbr_scene):
        """The model's output for `hist`'s scenes, split into one contiguous part per CPU device
        (each with its own neighbours, all padded to one shape) and run side by side; the
        parts' outputs concatenated in order, as one call's would be."""
        d = len(self.cpu_devices)
        if self._sharded is None:
            from jax.sharding import NamedSharding, PartitionSpec as P

            mesh, fn = per_device(lambda v, *a: _apply(self.model, v, *a), tuple(self.cpu_devices), 5,
                                  **inference_compiler_options())
            self._sharded = fn, jax.device_put(self.variables, NamedSharding(mesh, P()))
        fn, variables = self._sharded
        b = len(hist)
        edges = np.linspace(0, b, d + 1).round().astype(int)
        parts = [np.flatnonzero((nbr_scene >= lo) & (nbr_scene < hi)) for lo, hi in zip(edges[:-1], edges[1:])]
        B, N = _bucket(int(np.diff(edges).max()), SCENE_BUCKETS), _nbr_bucket(max(len(p) for p in parts))
        padded = [_padded(hist[lo:hi], nbr_hist[sel], nbr_cell[sel], nbr_scene[sel] - lo, B, N)
                  for lo, hi, sel in zip(edges[:-1], edges[1:], parts)]
        self.compiled_shapes.add((d, B, N))
        raw = jax.tree.map(np.asarray, fn(variables, *(np.stack(x) for x in zip(*padded))))
        return jax.tree.map(lambda x: np.concatenate([x[j, :hi - lo] for j, (lo, hi) in
                                                      enumerate(zip(edges[:-1], edges[1:]))]), raw)

    def predict_scene(self, hist, nbr_hist=None, nbr_cell=None, *, units: str = "ft",
                      check: bool = True, return_distribution: bool = False, all_agents: bool = False, road=None,
                      nbr_fut=None, dims=None, nbr_dims=None, markings=None):
        """One scene: hist [16, 2], nbr_hist [k, 16, 2], nbr_cell [k] -> [25, 2] in `units`
        (with `return_distribution`, `predict`'s dict for this one scene; with `all_agents`,
        {"target": [25, 2], "neighbours": [k, 25, 2]}; `road` [3, 2]; for a driving policy
        nbr_fut [k, 25, 2], dims [2], nbr_dims [k, 2], markings [10]: see `predict`).

        A plain call (a future in `units`) of a model that has one takes the lean path
        (`gisnet_jax.lean`): the same prediction and the same checks, in a fraction of the time;
        input that it finds wrong goes through `predict`, which says what is wrong."""
        hist = np.asarray(hist)
        if hist.shape != (T_HIST, 2):
            raise PredictorInputError(f"hist: shape {hist.shape}, expected [{T_HIST}, 2]")
        plain = not (return_distribution or all_agents) and all(
            a is None for a in (road, nbr_fut, dims, nbr_dims, markings))
        if plain and units in UNITS and self.lean is not None:
            out = self.lean(hist, None if nbr_hist is None else np.asarray(nbr_hist),
                            None if nbr_cell is None else np.asarray(nbr_cell), UNITS[units], check)
            if out is not None:
                return out / np.float32(UNITS[units])
        out = self.predict(hist[None], nbr_hist, nbr_cell, None, units=units, check=check,
                           return_distribution=return_distribution, all_agents=all_agents,
                           road=None if road is None else np.asarray(road)[None], nbr_fut=nbr_fut,
                           dims=None if dims is None else np.asarray(dims)[None], nbr_dims=nbr_dims,
                           markings=None if markings is None else np.asarray(markings)[None])
        if all_agents:
            return {"target": out["target"][0], "neighbours": out["neighbours"]}
        return {k: v[0] for k, v in out.items()} if return_distribution else out[0]


def _padded(hist, nbr_hist, nbr_cell, nbr_scene, B: int, N: int) -> tuple:
    """(hist [B, 16, 2], nbr_hist [N, 16, 2], nbr_cell [N], nbr_scene [N], counts [2]): the
    inputs zero-padded to B scenes and N neighbour slots, and how many of each are real."""
    b, n = len(hist), len(nbr_hist)
    hist_p = np.zeros((B, T_HIST, 2), np.float32)
    hist_p[:b] = hist
    nbr_p = np.zeros((N, T_HIST, 2), np.float32)
    nbr_p[:n] = nbr_hist
    cell_p = np.zeros(N, np.int32)
    cell_p[:n] = nbr_cell
    scene_p = np.zeros(N, np.int32)
    scene_p[:n] = nbr_scene
    return hist_p, nbr_p, cell_p, scene_p, np.array([b, n], np.int32)


def _road(road, b: int, B: int) -> np.ndarray:
    """mats's road channels [B, 3, 2] for `b` scenes: `road` [b, 3, 2] (checked), or three lanes
    of the road, none its highest."""
    out = np.zeros((B, 3, 2), np.float32)
    if road is None:
        out[:, :, 0] = 1.0
        return out
    road = np.asarray(road)
    if road.shape != (b, 3, 2) or not np.isin(road, (0, 1)).all():
        raise PredictorInputError(f"road: shape {road.shape}, expected [{b}, 3, 2] of 0 and 1 (per lane left, own, "
                                  "right: a lane of the road, the road's highest lane)")
    out[:b] = road
    return out


DEFAULT_MARKINGS_FT = (np.arange(10) - 4.5) * 12.0  # nine lanes of 12 ft, the target at the fifth's centre


def _replay_inputs(nbr_fut, dims, nbr_dims, markings, nbr_hist, b: int, n: int, B: int, N: int, scale: float):
    """(nbr_fut [N, 25, 2], dims [B, 2], nbr_dims [N, 2], markings [B, 10]) in feet, padded and
    checked, with `Predictor.predict`'s defaults where None."""
    def given(name, a, shape):
        a = np.asarray(a)
        if a.shape != shape or a.dtype.kind not in "fiu" or not np.all(np.isfinite(a)):
            raise PredictorInputError(f"{name}: shape {a.shape} dtype {a.dtype}, expected finite numbers of shape "
                                      f"[{', '.join(map(str, shape))}]")
        return a.astype(np.float32)

    fut = np.zeros((N, T_FUT, 2), np.float32)
    if nbr_fut is None:  # constant velocity from the last history step
        step = nbr_hist[:, -1] - nbr_hist[:, -2]
        fut[:n] = nbr_hist[:, -1, None] + step[:, None] * np.arange(1, T_FUT + 1, dtype=np.float32)[None, :, None]
    else:
        fut[:n] = given("nbr_fut", nbr_fut, (n, T_FUT, 2)) * np.float32(scale)
    size = lambda a, name, k, K: np.concatenate([np.full((k, 2), (15.0, 6.0), np.float32) if a is None
                                                 else given(name, a, (k, 2)) * np.float32(scale),
                                                 np.ones((K - k, 2), np.float32)])
    marks = np.broadcast_to(DEFAULT_MARKINGS_FT.astype(np.float32), (B, 10)).copy()
    if markings is not None:
        m = given("markings", markings, (b, 10)) * np.float32(scale)
        if np.any(np.diff(m, axis=1) < 0):
            raise PredictorInputError("markings: each scene's boundaries must be ascending (repeat the right edge to "
                                      "fill its 10)")
        marks[:b] = m
    return fut, size(dims, "dims", b, B), size(nbr_dims, "nbr_dims", n, N), marks


def _apply_policy(model, variables, hist, nbr_hist, nbr_cell, nbr_scene, counts, nbr_fut, dims, nbr_dims, markings):
    """A driving policy's rollouts on padded inputs (see `_apply`)."""
    B, N = hist.shape[0], nbr_hist.shape[0]
    nbr_mask = jnp.arange(N) < counts[1]
    batch = Batch(hist=hist, fut=jnp.zeros((B, T_FUT, 2), hist.dtype), fut_mask=jnp.ones((B, T_FUT), bool),
                  sample_mask=jnp.arange(B) < counts[0], nbr_hist=nbr_hist, nbr_cell=nbr_cell,
                  nbr_scene=jnp.where(nbr_mask, nbr_scene, B), nbr_mask=nbr_mask,
                  sample_index=jnp.zeros(B, jnp.int32), maneuver=jnp.zeros(B, jnp.int32), nbr_fut=nbr_fut,
                  nbr_fut_mask=jnp.broadcast_to(nbr_mask[:, None], (N, T_FUT)), dims=dims, nbr_dims=nbr_dims,
                  markings=markings)
    return model.apply(variables, batch, train=False)


def _apply(model, variables, hist, nbr_hist, nbr_cell, nbr_scene, counts, road=None):
    """The model on padded inputs: `counts` = (scenes, neighbours) in use. Few arguments, so
    the call costs little; the rest of the batch is built inside the compiled function.
    `road`: mats's road channels [B, 3, 2]."""
    B, N = hist.shape[0], nbr_hist.shape[0]
    nbr_mask = jnp.arange(N) < counts[1]
    batch = Batch(hist=hist, fut=jnp.zeros((B, T_FUT, 2), hist.dtype), fut_mask=jnp.zeros((B, T_FUT), bool),
                  sample_mask=jnp.arange(B) < counts[0], nbr_hist=nbr_hist, nbr_cell=nbr_cell,
                  nbr_scene=jnp.where(nbr_mask, nbr_scene, B), nbr_mask=nbr_mask,
                  sample_index=jnp.zeros(B, jnp.int32), maneuver=jnp.zeros(B, jnp.int32), road=road)
    return model.apply(variables, batch, train=False)


UNITS = {"ft": 1.0, "m": 1.0 / FT_TO_M}  # factor to feet
DT_S = 0.2
MAX_SPEED_FT_S = 200.0  # about 136 mph
MAX_LATERAL_FT_3S = 40.0  # more than three lanes sideways in 3 s
LANE_FT = 12.0  # NGSIM lane width
MIN_SIDE_LANE_FT = 5.0  # centres closer than about a car's width to the side ...
MIN_GAP_FT = 15.0  # ... and about a car's length along the road: two cars in one place


# the masks of `frame_terms` that are checks: of the targets, and of the neighbours
TARGET_CHECKS = ("off_origin", "too_fast", "swapped", "backwards")
NEIGHBOUR_CHECKS = ("off_ahead", "far", "off_row", "off_lane", "overlap", "narrow_sides")


def frame_terms(xp, hist, nbr_hist, nbr_cell, nbr_valid=None, graph_ahead_ft: float | None = None) -> dict:
    """The quantities and masks that `frame_problems` reports on, computed with `xp` (numpy,
    or jax.numpy inside the lean one-scene program, so that both check the same conditions).
    `nbr_valid` [N]: the neighbour rows in use (None: all). Each mask of TARGET_CHECKS and
    NEIGHBOUR_CHECKS is True where that check fires."""
    t = {"end": xp.abs(hist[:, -1]).max(-1)}
    d = hist[:, 1:] - hist[:, :-1]
    t["speed"] = xp.sqrt((d * d).sum(-1)).max(-1) / DT_S
    t["dx"], t["dy"] = -hist[:, 0, 0], -hist[:, 0, 1]  # displacement over the 3 s of history
    t["off_origin"] = t["end"] > 1e-3
    t["too_fast"] = t["speed"] > MAX_SPEED_FT_S
    t["swapped"] = (xp.abs(t["dx"]) > MAX_LATERAL_FT_3S) & (xp.abs(t["dx"]) > xp.abs(t["dy"]))
    t["backwards"] = t["dy"] < -15.0
    if nbr_hist.shape[0] == 0:
        return t
    valid = xp.ones(nbr_cell.shape, bool) if nbr_valid is None else nbr_valid
    x, y = nbr_hist[:, -1, 0], nbr_hist[:, -1, 1]
    col, row = nbr_cell // 13, nbr_cell % 13
    beyond = nbr_cell == AHEAD_CELL
    reach = REACH_FT if graph_ahead_ft is None else graph_ahead_ft
    t.update(x=x, y=y, col=col, row=row)
    t["off_ahead"] = valid & beyond & ((y < REACH_FT - 1.0) | (y >= reach + 1.0))
    t["far"] = valid & ~beyond & (xp.abs(y) >= 90.0 + 1.0)
    t["off_row"] = valid & ~t["far"] & ~beyond & (xp.abs(y - (row * 15.0 - 90.0)) > 7.5 + 1.0)
    # the side, and the lane: a cell's lane lies within a lane width (12 ft) of where the
    # target's lane offset puts it (own lane |x| < 12 ft, side lanes 0 < |x| < 24 ft)
    wrong_side = ((col == 0) & (x > 2.0)) | ((col == 2) & (x < -2.0))
    too_far = ~beyond & (((col == 1) & (xp.abs(x) >= LANE_FT)) | ((col != 1) & (xp.abs(x) >= 2 * LANE_FT)))
    t["off_lane"] = valid & (wrong_side | too_far)
    # Metres read as feet shrink every offset 3.3 times. Real data hold side-lane vehicles
    # a few feet to the side only when they are far enough ahead or behind to pass.
    side = valid & ((col == 0) | (col == 2))
    t["overlap"] = side & (xp.abs(x) < MIN_SIDE_LANE_FT) & (xp.abs(y) < MIN_GAP_FT)
    n_side = side.sum()
    ordered = xp.sort(xp.where(side, xp.abs(x), xp.inf))
    mid = lambda i: ordered[xp.clip(i, 0, ordered.shape[0] - 1)]
    t["side_median"] = (mid((n_side - 1) // 2) + mid(n_side // 2)) / 2
    t["narrow_sides"] = ~t["overlap"].any() & (n_side >= 3) & (t["side_median"] < 7.0)
    return t


def frame_problems(hist, nbr_hist, nbr_cell, nbr_scene, graph_ahead_ft: float | None = None) -> list[str]:
    """What looks wrong with inputs in feet (vectorised over scenes and neighbours).

    Checked: the history ends at (0, 0); no absurd speed; not more sideways motion than a
    lane change (axes swapped); not driving backwards (time reversed); neighbours within the
    grid's 90 ft, in the row and on the side that their cell says, and no side-lane neighbour
    overlapping the target (metres given as feet put side lanes about 3.7 "ft" away), and
    each neighbour within a lane width of its cell's lane (own lane |x| < 12 ft, side lanes
    < 24 ft). None of these fired on 20,000 samples each of the synthetic default and the real
    US-101 slice; every grid neighbour of both (47,284 own-lane ones on the slice, 280,695 on
    the synthetic default) lies within those lane bounds (measured 2026-12-21).
    Vehicles ahead of the grid (cell AHEAD_CELL) must lie from 90 up to `graph_ahead_ft` ahead.
    The conditions are `frame_terms`'.
    """
    t = frame_terms(np, hist, nbr_hist, nbr_cell, graph_ahead_ft=graph_ahead_ft)
    out = []
    scenes = lambda m: ", ".join(map(str, np.flatnonzero(m)[:5]))
    first = lambda m: np.flatnonzero(m)[0]
    if np.any(t["off_origin"]):
        out.append(f"hist of scene(s) {scenes(t['off_origin'])}: the last point must be (0, 0), the target's "
                   "position at t")
    if np.any(t["too_fast"]):
        out.append(f"hist of scene(s) {scenes(t['too_fast'])}: a speed of {t['speed'].max():.0f} ft/s "
                   f"(over {MAX_SPEED_FT_S:.0f} ft/s)")
    if np.any(t["swapped"]):
        out.append(f"hist of scene(s) {scenes(t['swapped'])}: {np.abs(t['dx']).max():.0f} ft sideways in 3 s, more "
                   "than a lane change; are x (lateral) and y (along the road) swapped?")
    if np.any(t["backwards"]):
        out.append(f"hist of scene(s) {scenes(t['backwards'])}: the target drives backwards ({t['dy'].min():.0f} ft "
                   "in 3 s); is time reversed? The oldest point comes first")
    if not len(nbr_hist):
        return out
    x, y, col, row = t["x"], t["y"], t["col"], t["row"]
    if np.any(t["off_ahead"]):
        i = first(t["off_ahead"])
        reach = REACH_FT if graph_ahead_ft is None else graph_ahead_ft
        out.append(f"nbr_cell: neighbour {i} is {y[i]:.0f} ft ahead at t but its cell {AHEAD_CELL} holds vehicles "
                   f"from {REACH_FT:g} up to {reach:g} ft ahead")
    if np.any(t["far"]):
        out.append(f"nbr_hist: neighbour(s) {scenes(t['far'])} lie {np.abs(y[t['far']]).max():.0f} ft ahead or "
                   "behind at t; grid neighbours are within 90 ft")
    if np.any(t["off_row"]):
        i = first(t["off_row"])
        out.append(f"nbr_cell: neighbour {i} is {y[i]:.0f} ft ahead at t but its cell {nbr_cell[i]} is row "
                   f"{row[i]} ({row[i] * 15 - 90} ft ± 7.5)")
    if np.any(t["off_lane"]):
        i = first(t["off_lane"])
        out.append(f"nbr_cell: neighbour {i} is {x[i]:.1f} ft to the side at t but its cell {nbr_cell[i]} is in "
                   f"the {('left', 'own', 'right')[col[i]]} lane (x grows to the right; lanes are about "
                   f"{LANE_FT:g} ft wide; cell = 13 * lane + row, lane 0 left, 1 own, 2 right)")
    if np.any(t["overlap"]):
        i = first(t["overlap"])
        out.append(f"nbr_hist: side-lane neighbour {i} is {abs(x[i]):.1f} ft to the side and {abs(y[i]):.1f} ft "
                   "ahead or behind at t, overlapping the target: metres given as feet? (units='m' takes metres)")
    elif t["narrow_sides"]:
        out.append(f"nbr_hist: side-lane neighbours lie {t['side_median']:.1f} ft to the side (median), where lanes "
                   "are about 12 ft wide: metres given as feet? (units='m' takes metres)")
    return out


def load_predictor(workdir_or_checkpoint: str | Path) -> Predictor:
    """A predictor with the best checkpoint of a workdir (or the given checkpoint step folder)."""
    from gisnet_jax.training import eval_variables, load_run, open_checkpoint
    from gisnet_jax.training.checkpoints import find_workdir
    from gisnet_jax.training.workdir import load_run_config, state_like

    path = Path(workdir_or_checkpoint).expanduser().absolute()
    if not path.exists():
        raise GisnetError(f"{path}: no such workdir or checkpoint")
    workdir = find_workdir(path)
    if path == workdir:
        config, model, variables, _ = load_run(workdir)
    else:  # one checkpoint of the run
        from gisnet_jax.models.factory import create_model

        config = load_run_config(workdir)
        model = create_model(config.model)
        variables = eval_variables(open_checkpoint(path, state_like(model, config))) if config.model.trainable else {}
    return Predictor(model, variables, config.model, config.graph_ahead())

"""RMSE exactly as the protocol defines it, and the Table I layout.

RMSE_j = sqrt( sum_samples mask * ((x^ - x)^2 + (y^ - y)^2) / sum_samples mask ) * 0.3048,
per future step j; horizons 1..5 s are steps 5, 10, 15, 20, 25. It is the root of the mean
over samples, not a mean of per-sample roots.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from gisnet_jax.data.batching import BatchSpec, iterate_batches, make_batch, nbr_budget
from gisnet_jax.data.protocol import N_CELLS, Prepared
from gisnet_jax.models.gisnet import N_LAT, N_LON, maneuver_classes
from gisnet_jax.models.social import GRID_ROWS

__all__ = ["FT_TO_M", "HORIZON_STEPS", "PUBLISHED", "rmse_from_sums", "rmse_from_predictions", "gaussian_terms",
           "nll_ft_to_m", "CONTEXT_GROUPS", "context_groups", "make_eval_step", "evaluate_split", "per_device", "maneuver_accuracy",
           "rmse_table_md", "rmse_summary"]

FT_TO_M = 0.3048
HORIZONS_S = (1, 2, 3, 4, 5)
LAT_CLASSES = ("keep", "left", "right")
LON_CLASSES = ("normal", "braking")
HORIZON_STEPS = (4, 9, 14, 19, 24)  # 0-based indices of steps 5, 10, 15, 20, 25

# The paper's Table I (RMSE in metres), published numbers on NGSIM US-101 + I-80.
PUBLISHED = {
    "CV": (0.73, 1.78, 3.13, 4.78, 6.68),
    "GAIL-GRU": (0.69, 1.51, 2.55, 3.65, 4.71),
    "V-LSTM": (0.68, 1.65, 2.91, 4.46, 6.27),
    "S-LSTM": (0.65, 1.31, 2.16, 3.25, 4.55),
    "CS-LSTM": (0.61, 1.27, 2.09, 3.10, 4.37),
    "NLS-LSTM": (0.56, 1.22, 2.02, 3.03, 4.30),
    "MATS": (0.66, 1.34, 2.08, 2.97, 4.13),
    "GISNet": (0.33, 0.83, 1.42, 2.14, 3.23),
}
# the scene contexts of `rmse_m_by_context`: how many neighbours stand in the sample's grid,
# whether one of them is a leader (ahead of the target in its own lane), and the traffic state:
# the target's speed along the road over the last second of its history (queue, transition,
# free flow), in m/s
SPEED_EDGES_MPS = (5.0, 15.0)
CONTEXT_GROUPS = ("no neighbours", "1-2 neighbours", "3+ neighbours", "leader in grid", "no leader in grid",
                  "target < 5 m/s", "target 5-15 m/s", "target >= 15 m/s")

DISPLAY = {"cv": "CV", "v_lstm": "V-LSTM", "s_lstm": "S-LSTM", "cs_lstm": "CS-LSTM", "nls_lstm": "NLS-LSTM",
           "gisnet": "GISNet", "mats": "MATS", "mats-gan": "MATS", "gail_gru": "GAIL-GRU"}


def rmse_from_sums(sq_sum: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Per-step RMSE in metres from summed squared errors (ft^2) and counts."""
    return np.sqrt(np.asarray(sq_sum, np.float64) / np.maximum(np.asarray(count, np.float64), 1)) * FT_TO_M


def rmse_from_predictions(pred: np.ndarray, fut: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per-step RMSE in metres of predictions [S, 25, 2] against the future, masked."""
    err = ((pred.astype(np.float64) - fut) ** 2).sum(-1)
    return rmse_from_sums(np.where(mask, err, 0.0).sum(0), mask.sum(0))


def gaussian_terms(pred, fut):
    """For bivariate normals pred [..., 5] = (mu_x, mu_y, sigma_x, sigma_y, rho) and truths
    fut [..., 2]: (negative log-likelihood, squared Mahalanobis distance), elementwise.

    NLL = log(2 pi sigma_x sigma_y sqrt(1 - rho^2)) + d2 / 2, with
    d2 = (zx^2 + zy^2 - 2 rho zx zy) / (1 - rho^2) and z = (truth - mu) / sigma. The units of
    the density are those of the positions (feet in the models; `nll_ft_to_m` converts)."""
    zx = (fut[..., 0] - pred[..., 0]) / pred[..., 2]
    zy = (fut[..., 1] - pred[..., 1]) / pred[..., 3]
    rho = pred[..., 4]
    one_m_r2 = 1.0 - rho * rho
    d2 = (zx * zx + zy * zy - 2.0 * rho * zx * zy) / one_m_r2
    nll = jnp.log(2.0 * jnp.pi * pred[..., 2] * pred[..., 3]) + 0.5 * jnp.log(one_m_r2) + 0.5 * d2
    return nll, d2


def nll_ft_to_m(nll_ft):
    """The NLL of positions in metres from that of the same positions in feet: the density
    per square metre is the density per square foot / 0.3048^2."""
    return nll_ft + 2.0 * np.log(FT_TO_M)


def context_groups(batch) -> jax.Array:
    """[B, 8] booleans: which of CONTEXT_GROUPS each scene of the batch belongs to (the
    neighbours that the batch gives the model; padding scenes belong to none)."""
    b = batch.hist.shape[0]
    scene = jnp.where(batch.nbr_mask, batch.nbr_scene, b)
    per_scene = lambda x: jax.ops.segment_sum(x.astype(jnp.int32), scene, num_segments=b + 1)[:b]
    in_grid = batch.nbr_mask & (batch.nbr_cell < N_CELLS)  # not the vehicles ahead of it (AHEAD_CELL)
    n = per_scene(in_grid)
    # cell = 13 * column + row; column 1 is the target's lane, rows above the middle lie ahead
    ahead = in_grid & (batch.nbr_cell // GRID_ROWS == 1) & (batch.nbr_cell % GRID_ROWS > GRID_ROWS // 2)
    lead = per_scene(ahead) > 0
    # history points are 0.2 s apart and the last one is at t, so 5 points span the last second
    speed = (batch.hist[:, -1, 1] - batch.hist[:, -6, 1]) * FT_TO_M
    slow, fast = SPEED_EDGES_MPS
    groups = jnp.stack([n == 0, (n >= 1) & (n <= 2), n >= 3, lead, ~lead,
                        speed < slow, (speed >= slow) & (speed < fast), speed >= fast], -1)
    return groups & batch.sample_mask[:, None]


@functools.lru_cache(maxsize=16)  # equal models share one step: the test split reuses validation's compiled one
def make_eval_step(model):
    """eval_step(variables, batch) -> (pred, sums): per-step squared error and count, summed
    minimum average and final displacement errors over the modes; for a Gaussian head also
    the NLL sum and the counts inside the 1- and 2-sigma ellipses; with maneuvers also the
    squared error of the probability-weighted mean and the maneuver confusion counts.

    With maneuvers, `pred` (and the RMSE and ellipses) is the most likely mode's, and the NLL
    that of the six-mode mixture (CS-LSTM(M)'s test likelihood)."""

    @jax.jit
    def eval_step(variables, batch):
        out = model.apply(variables, batch, train=False)
        pred = out["pred"] if isinstance(out, dict) else out
        mask = batch.fut_mask & batch.sample_mask[:, None]
        err = jnp.sum((pred[..., :2] - batch.fut) ** 2, -1)
        per_step = lambda x: jnp.sum(jnp.where(mask, x, 0.0), 0)
        sums = {"sq": per_step(err), "count": jnp.sum(mask, 0)}
        # x runs across the road (Local_X), y along it (Local_Y)
        sums["sq_across"] = per_step((pred[..., 0] - batch.fut[..., 0]) ** 2)
        groups = context_groups(batch).astype(err.dtype)  # [B, G]
        sums["sq_context"] = jnp.einsum("bg,bt->gt", groups, jnp.where(mask, err, 0.0))
        sums["count_context"] = jnp.einsum("bg,bt->gt", groups, mask.astype(err.dtype))
        out = out if isinstance(out, dict) else {"pred": pred}
        modes = out.get("modes", pred[:, None])  # the six maneuver modes, mats-gan's samples, or the one prediction
        sums.update(_displacement_sums(modes[..., :2], batch))
        maneuvers = "mode_logp" in out
        if pred.shape[-1] == 5:
            nll, d2 = gaussian_terms(pred, batch.fut)
            if maneuvers:  # the mixture: -log sum_m p_m N_m(truth)
                nll_modes = gaussian_terms(modes, batch.fut[:, None])[0]  # [B, 6, 25]
                nll = -jax.nn.logsumexp(out["mode_logp"][:, :, None] - nll_modes, axis=1)
            sums.update(nll=per_step(nll), in_1sigma=per_step(d2 <= 1.0), in_2sigma=per_step(d2 <= 4.0))
        if "pred_one" in out:  # mats-gan: one sample alone, beside the mean of the samples
            sums["sq_one"] = per_step(jnp.sum((out["pred_one"] - batch.fut) ** 2, -1))
        if "nbr_pred" in out and batch.nbr_fut is not None:
            # every vehicle of the scene: the neighbours of the grid with a full 5 s future
            full = batch.nbr_mask & (batch.nbr_cell < N_CELLS) & jnp.all(batch.nbr_fut_mask, -1)
            nbr_err = jnp.sum((out["nbr_pred"][..., :2] - batch.nbr_fut) ** 2, -1)
            sums["nbr_sq"] = jnp.sum(jnp.where(full[:, None], nbr_err, 0.0), 0)
            sums["nbr_count"] = jnp.sum(full)
        if maneuvers:
            p = jnp.exp(out["mode_logp"])[:, :, None, None]
            sums["sq_weighted"] = per_step(jnp.sum((jnp.sum(p * modes[..., :2], 1) - batch.fut) ** 2, -1))
            # the labelled maneuver's mode (mode m = lateral m % 3, longitudinal m // 3, as the
            # labels): the RMSE the modes would give if the maneuver head were always right
            labelled = jnp.take_along_axis(modes[..., :2], batch.maneuver[:, None, None, None], 1)[:, 0]
            sums["sq_labelled"] = per_step(jnp.sum((labelled - batch.fut) ** 2, -1))
            real = batch.sample_mask.astype(jnp.int32)
            for name, k, true in zip(("lat", "lon"), (N_LAT, N_LON), maneuver_classes(batch.maneuver)):
                guess = jnp.argmax(out[f"{name}_logp"], -1)
                sums[f"confusion_{name}"] = jnp.zeros((k, k), jnp.int32).at[true, guess].add(real)
        return pred, sums

    return eval_step


def _displacement_sums(modes, batch):
    """Summed over real scenes: the smallest average displacement error over the modes
    (modes [B, K, 25, 2]) and the smallest final one (at each scene's last valid step), ft."""
    mask = batch.fut_mask & batch.sample_mask[:, None]
    dist = jnp.sqrt(jnp.sum((modes - batch.fut[:, None]) ** 2, -1) + 1e-12)  # [B, K, 25]
    n = jnp.sum(mask, -1)
    ade = jnp.sum(jnp.where(mask[:, None], dist, 0.0), -1) / jnp.maximum(n, 1)[:, None]
    last = jnp.maximum(n - 1, 0)  # futures are valid from the first step up to the track's end
    fde = jnp.take_along_axis(dist, jnp.broadcast_to(last[:, None, None], dist.shape[:2] + (1,)), -1)[..., 0]
    real = (n > 0).astype(dist.dtype)
    return {"ade": jnp.sum(jnp.min(ade, 1) * real), "fde": jnp.sum(jnp.min(fde, 1) * real), "scenes": jnp.sum(real)}


def evaluate_split(eval_step, variables, prep: Prepared, indices: np.ndarray, spec: BatchSpec, *,
                   collect: bool = False, max_batches: int | None = None, progress: bool = False,
                   desc: str = "eval", devices=None) -> dict:
    """RMSE over `indices` (in order). With collect=True also returns every prediction.

    `devices` (several local devices; default one) share each batch: spec.batch_size /
    len(devices) scenes on each, with their own neighbour budget, side by side. The sums
    are those of other batches, so the figures agree with one device's to float rounding."""
    totals = {}
    preds, futs, masks, ids = [], [], [], []
    for i, (sums, scored) in enumerate(_scored_batches(eval_step, variables, prep, indices, spec, devices,
                                                       progress, desc)):
        if max_batches is not None and i >= max_batches:
            break
        for k, v in sums.items():
            totals[k] = totals.get(k, 0.0) + v
        if collect:
            for batch, pred in scored:
                k = int(batch.sample_mask.sum())
                preds.append(np.asarray(pred)[:k])
                futs.append(batch.fut[:k])
                masks.append(batch.fut_mask[:k])
                ids.append(batch.sample_index[:k])
    cnt = totals.get("count", np.zeros(25))
    out = {"rmse_m_per_step": rmse_from_sums(totals.get("sq", np.zeros(25)), cnt), "n": int(cnt[0])}
    out["rmse_m"] = out["rmse_m_per_step"][list(HORIZON_STEPS)]
    per = lambda k: totals[k] / np.maximum(cnt, 1)
    if "sq_across" in totals:  # the error's parts across and along the road: across^2 + along^2 = rmse^2
        sq_along = np.maximum(totals["sq"] - totals["sq_across"], 0.0)
        out["rmse_m_components"] = {"across": rmse_from_sums(totals["sq_across"], cnt)[list(HORIZON_STEPS)],
                                    "along": rmse_from_sums(sq_along, cnt)[list(HORIZON_STEPS)]}
    if "sq_context" in totals:
        out["rmse_m_by_context"] = {
            name: {"n": int(totals["count_context"][g, 0]),
                   "rmse_m": rmse_from_sums(totals["sq_context"][g], totals["count_context"][g])[list(HORIZON_STEPS)]}
            for g, name in enumerate(CONTEXT_GROUPS)}
    scenes = max(float(totals.get("scenes", 0.0)), 1.0)
    out["minade_m"] = float(totals.get("ade", 0.0)) / scenes * FT_TO_M
    out["minfde_m"] = float(totals.get("fde", 0.0)) / scenes * FT_TO_M
    if "sq_one" in totals:
        out["rmse_one_sample_m"] = rmse_from_sums(totals["sq_one"], cnt)[list(HORIZON_STEPS)]
    if "nbr_sq" in totals:
        n_nbr = np.full(len(totals["nbr_sq"]), totals["nbr_count"])
        out["nbr_rmse_m"] = rmse_from_sums(totals["nbr_sq"], n_nbr)[list(HORIZON_STEPS)]
        out["n_nbr"] = int(totals["nbr_count"])
    if "sq_weighted" in totals:
        out["rmse_weighted_m"] = rmse_from_sums(totals["sq_weighted"], cnt)[list(HORIZON_STEPS)]
        out["rmse_labelled_m"] = rmse_from_sums(totals["sq_labelled"], cnt)[list(HORIZON_STEPS)]
        out["maneuver_accuracy"] = maneuver_accuracy(totals["confusion_lat"], totals["confusion_lon"])
    if "nll" in totals:
        out["nll_per_step"] = nll_ft_to_m(per("nll"))
        out["nll"] = out["nll_per_step"][list(HORIZON_STEPS)]
        out["coverage_1sigma"] = per("in_1sigma")[list(HORIZON_STEPS)]
        out["coverage_2sigma"] = per("in_2sigma")[list(HORIZON_STEPS)]
    if collect:
        cat = lambda xs, shape, dt: np.concatenate(xs) if xs else np.zeros(shape, dt)
        out["pred"] = cat(preds, (0, 25, 2), np.float32)[..., :2]  # the means
        out["fut"] = cat(futs, (0, 25, 2), np.float32)
        out["mask"] = cat(masks, (0, 25), bool)
        out["sample_index"] = cat(ids, (0,), np.int32)
    return out


def _scored_batches(eval_step, variables, prep, indices, spec, devices, progress, desc):
    """Per batch of `spec`: its sums (float64, over every device's part) and the (batch,
    prediction) of each part: one, or one per device of `devices`."""
    d = len(devices) if devices is not None else 1
    if d == 1 or spec.batch_size % d:
        for batch in iterate_batches(prep, indices, spec, shuffle=False, progress=progress, desc=desc):
            pred, sums = eval_step(variables, batch)
            yield {k: np.asarray(v, np.float64) for k, v in sums.items()}, [(batch, pred)]
        return
    sub = BatchSpec(spec.batch_size // d, nbr_budget(prep.nbr_counts(), spec.batch_size // d))
    mesh, step = _sharded_eval_step(eval_step, tuple(devices))
    from jax.sharding import NamedSharding, PartitionSpec

    variables = jax.device_put(variables, NamedSharding(mesh, PartitionSpec()))
    empty = make_batch(prep, np.zeros(0, np.int64), sub)

    def scored(group):
        group = group + [empty] * (d - len(group))
        pred, sums = step(variables, jax.tree.map(lambda *xs: np.stack(xs), *group))
        pred = np.asarray(pred)
        return {k: np.asarray(v, np.float64).sum(0) for k, v in sums.items()}, list(zip(group, pred))

    group = []
    for batch in iterate_batches(prep, indices, sub, shuffle=False, progress=progress, desc=desc):
        group.append(batch)
        if len(group) == d:
            yield scored(group)
            group = []
    if group:
        yield scored(group)


@functools.lru_cache(maxsize=16)
def _sharded_eval_step(eval_step, devices: tuple):
    """(mesh, step): `eval_step` on each device's part of a batch stacked [devices, ...]."""
    return per_device(eval_step, devices)


def per_device(fn, devices, stacked: int = 1, **jit_options):
    """(mesh, f): f(shared, *parts) runs fn(shared, *part_j) on device j, side by side, where
    each of the `stacked` arguments holds one part per device stacked [devices, ...] and so
    does f's output; `shared` (the variables) is the same on every device."""
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.array(devices), ("scenes",))
    local = lambda v, *a: jax.tree.map(lambda x: x[None], fn(v, *jax.tree.map(lambda x: x[0], a)))
    parts = PartitionSpec("scenes")
    return mesh, jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(PartitionSpec(),) + (parts,) * stacked,
                                       out_specs=parts, check_vma=False), **jit_options)


def maneuver_accuracy(confusion_lat, confusion_lon) -> dict:
    """Accuracies and confusion tables (rows: true class, columns: predicted) of the maneuver head."""
    lat, lon = np.asarray(confusion_lat, np.int64), np.asarray(confusion_lon, np.int64)
    acc = lambda c: float(np.trace(c) / max(c.sum(), 1))
    return {"lateral": acc(lat), "longitudinal": acc(lon),
            "lateral_classes": list(LAT_CLASSES), "longitudinal_classes": list(LON_CLASSES),
            "confusion_lateral": lat.tolist(), "confusion_longitudinal": lon.tolist()}


def rmse_summary(rows: list[dict], width: int = 100) -> str:
    """The terminal's table (at most `width` columns): each run's RMSE at 1-5 s beside the
    paper's row for its model; the full tables are in rmse_table.md."""
    lines = [f"{'RMSE (m)':<44}" + "".join(f"{h:>8}" for h in ("1 s", "2 s", "3 s", "4 s", "5 s"))]
    for r in rows:
        name = DISPLAY.get(r["model"], r["model"])
        if name in PUBLISHED:
            lines.append(f"{name + ', published (Table I)':<44.44}" + "".join(f"{v:8.2f}" for v in PUBLISHED[name]))
        label = f"this run ({r['split']}, n = {r['n_test']:,}): {r.get('variant') or name}"
        lines.append(f"{label:<44.44}" + "".join(f"{v:8.2f}" for v in r["rmse_m"]))
    return "\n".join(line[:width] for line in lines)


def rmse_table_md(rows: list[dict], data_desc: str, options: dict) -> str:
    """Table I layout: published rows, then this run's rows, clearly labelled."""
    head = "| model | source | 1 s | 2 s | 3 s | 4 s | 5 s |\n| --- | --- | --- | --- | --- | --- | --- |\n"
    lines = [f"| {m} | published (paper's Table I, NGSIM US-101 + I-80) | " + " | ".join(f"{v:.2f}" for v in vals)
             + " |" for m, vals in PUBLISHED.items()]
    for r in rows:
        name = DISPLAY.get(r["model"], r["model"])
        if r.get("variant") and r["variant"] != r["model"]:
            name = f"{name} ({r['variant']})"
        lines.append(f"| **{name}** | this run, {r['split']} split, n = {r['n_test']:,} | "
                     + " | ".join(f"{v:.2f}" for v in r["rmse_m"]) + " |")
    opts = ", ".join(f"{k}={v}" for k, v in sorted(options.items()))
    prob = [r for r in rows if "nll" in r]
    extra = ""
    if prob:  # the Gaussian head's likelihood and calibration
        extra = ("\nNegative log-likelihood of the truth (positions in m; lower is better) and the share of truths "
                 "inside the 1- and 2-sigma ellipses (nominal 39% and 86%):\n\n"
                 "| model | | 1 s | 2 s | 3 s | 4 s | 5 s |\n| --- | --- | --- | --- | --- | --- | --- |\n")
        for r in prob:
            name = DISPLAY.get(r["model"], r["model"])
            for key, label, fmt in (("nll", "NLL", "{:.2f}"), ("coverage_1sigma", "in 1 sigma", "{:.0%}"),
                                    ("coverage_2sigma", "in 2 sigma", "{:.0%}")):
                extra += f"| {name} | {label} | " + " | ".join(fmt.format(v) for v in r[key]) + " |\n"
    comp = [r for r in rows if "rmse_m_components" in r]
    if comp:  # where the error lies: across the road (lane changes) or along it (speed changes)
        extra += ("\nThe RMSE's parts (m) across the road (x) and along it (y); across^2 + along^2 = RMSE^2:\n\n"
                  "| model | part | 1 s | 2 s | 3 s | 4 s | 5 s |\n| --- | --- | --- | --- | --- | --- | --- |\n")
        for r in comp:
            name = DISPLAY.get(r["model"], r["model"])
            for part, vals in r["rmse_m_components"].items():
                extra += f"| {name} | {part} | " + " | ".join(f"{v:.2f}" for v in vals) + " |\n"
    ctx = [r for r in rows if "rmse_m_by_context" in r]
    if ctx:  # where the neighbour branches have something to see
        extra += ("\nRMSE (m) by scene context: the number of neighbours in the sample's grid, whether one of "
                  "them is a leader (ahead in the target's own lane), and the target's speed over the last second "
                  "of its history:\n\n"
                  "| model | context | samples | 1 s | 2 s | 3 s | 4 s | 5 s |\n"
                  "| --- | --- | --- | --- | --- | --- | --- | --- |\n")
        for r in ctx:
            name = DISPLAY.get(r["model"], r["model"])
            for group, g in r["rmse_m_by_context"].items():
                cells = [f"{v:.2f}" if g["n"] else "—" for v in g["rmse_m"]]  # "—": no sample in the group
                extra += f"| {name} | {group} | {g['n']:,} | " + " | ".join(cells) + " |\n"
    for r in rows:
        if "maneuver_accuracy" not in r:
            continue
        name, acc = DISPLAY.get(r["model"], r["model"]), r["maneuver_accuracy"]
        extra += (f"\n{name} (M): the RMSE above is the most likely mode's; the probability-weighted mean of the six "
                  "modes gives " + " ".join(f"{v:.2f}" for v in r["rmse_weighted_m"]) + " m at 1-5 s"
                  + ("" if "rmse_labelled_m" not in r else ", the labelled maneuver's mode (as if the maneuver head "
                     "were always right) " + " ".join(f"{v:.2f}" for v in r["rmse_labelled_m"]) + " m")
                  + ". The NLL is "
                  f"the six-mode mixture's; the ellipses the most likely mode's. minADE {r['minade_m']:.2f} m, minFDE "
                  f"{r['minfde_m']:.2f} m over the six modes. Maneuver accuracy: lateral {acc['lateral']:.1%}, "
                  f"longitudinal {acc['longitudinal']:.1%}; confusion (rows true, columns predicted):\n\n")
        for kind in ("lateral", "longitudinal"):
            classes, conf = acc[f"{kind}_classes"], acc[f"confusion_{kind}"]
            extra += f"| {kind} | " + " | ".join(classes) + " |\n|" + " --- |" * (len(classes) + 1) + "\n"
            extra += "".join(f"| {c} | " + " | ".join(f"{x:,}" for x in row) + " |\n" for c, row in zip(classes, conf))
            extra += "\n"
    return ("# RMSE (m) at 1-5 s\n\n" + head + "\n".join(lines) + "\n" + extra + "\n"
            f"This run: data {data_desc}; options: {opts}.\n\n"
            "Published rows are the paper's numbers on real NGSIM and are not comparable with runs on other data.\n")

"""Benchmark: training and inference speed, data preparation rate, peak memory.

    python -m experiments.bench                      # writes bench.json
    python -m experiments.bench --torch-python /path/to/torch-venv/bin/python

Measures, on this machine:
  train_samples_per_s        gisnet train steps, batch 128, 12 neighbours per scene, one device
  train_first_step_s         the first train step: tracing and compiling it
  train_samples_per_s_devices  the same batch split across 1 and --devices CPU devices (the
                             data-parallel step of train_ngsim --devices), side by side
  train_samples_per_s_models  the same for --also-train's models (gail_gru: its GAIL phase)
  sim_vehicle_s_per_s        the replay simulator: simulated seconds of driven vehicles per
                             second (gail_gru's policy, 1,024 scenes, 5 s closed loop)
  infer_latency_ms_p50/p99   one scene (12 neighbours) through the jitted CPU predictor (its lean
                             path; ..._general: the general path, timed in turn with it)
  infer_samples_per_s_b1024  batches of 1,024 scenes through the predictor, split across
                             --devices CPU devices as experiments.predict splits them
  prepare_rows_per_s         reading + protocol + cache of synthetic NGSIM-size input
                             (6 raw files of 15 simulated minutes, about 0.9 GB; generated
                             once into the cache root, then reused)
  prepare_peak_rss_mb        peak memory of that preparation (a child process)
  default_run                with --default-runs: each model's `train_ngsim --model M` on the
                             embedded default, wall time end to end (data already prepared)
  prepare_combined_*         the same for the same traffic as one combined portal CSV with
                             other sites' rows (about 1.5 GB; --prepare-format)
  peak_rss_mb                the largest peak memory of the timing processes
Each figure is timed in a fresh child process that runs only it, as a user's run would.
With --torch-python it also runs the PyTorch reference in that interpreter, under the same
conditions, both eager and under torch.compile (--no-torch-compile: eager only), and reports
the ratios to each (speedup_vs_torch, speedup_vs_torch_compile); and, for --compare-train's
models (cs_lstm), their training on 1 and --devices devices against the reference's same model
(train_vs_torch).

The training figures come from resident processes, one for each of this project's device
counts and each form of the reference, timed in --rounds rounds of one window (--steps steps)
each in turn, the order reversed every round: a figure is its median over the rounds, a
training ratio the median of the rounds' own ratios (train_rounds has every round). The
machine's speed moves by up to half within minutes; a ratio of two figures taken minutes
apart, each in a process of its own, moved with it (1.66 to 2.24 in one run).
"""

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from gisnet_jax.cli import run_cli
from gisnet_jax.errors import GisnetError
from gisnet_jax.io import write_atomic_text

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT.parent / "shared" / "bench" / "torch_reference.py"


def peak_mb() -> float:
    """This process's peak memory (MB): the high-water mark of its own address space (VmHWM)
    where Linux gives it. ru_maxrss also counts the parent's resident memory at the fork
    (Linux carries it across exec): a preparation child started after the benchmark had
    generated 1.5 GB of input reported 7,464 MB, against 1,940 MB alone."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) / 1024 for line in f if line.startswith("VmHWM"))
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def synthetic_batch(batch: int, nbrs: int, seed: int = 0):
    """Random tensors of the protocol's shapes, as the PyTorch reference makes them."""
    from gisnet_jax.data.batching import Batch

    rng = np.random.default_rng(seed)
    n = batch * nbrs
    cells = np.concatenate([np.sort(rng.permutation(39)[:nbrs]) for _ in range(batch)]).astype(np.int32)
    return Batch(rng.normal(size=(batch, 16, 2)).astype(np.float32), rng.normal(size=(batch, 25, 2)).astype(np.float32),
                 np.ones((batch, 25), bool), np.ones(batch, bool), rng.normal(size=(n, 16, 2)).astype(np.float32),
                 cells, np.repeat(np.arange(batch), nbrs).astype(np.int32), np.ones(n, bool),
                 np.arange(batch, dtype=np.int32), np.zeros(batch, np.int32),
                 # the neighbours' futures and the road, which mats trains on
                 rng.normal(size=(n, 25, 2)).astype(np.float32), np.ones((n, 25), bool),
                 np.ones((batch, 3, 2), np.float32),
                 # sizes and lane boundaries, which the replay of bc_gru and gail_gru needs
                 np.tile(np.float32([15.0, 6.0]), (batch, 1)), np.tile(np.float32([15.0, 6.0]), (n, 1)),
                 np.tile(((np.arange(10) - 4.5) * 12.0).astype(np.float32), (batch, 1)))


def train_setup(model_name: str, batch: int, nbrs: int, devices: int = 1):
    """(train step, state, batch placed) of the default recipe (its schedule and parameter
    average): on one device, or with each batch split across `devices` CPU devices (one
    sub-batch of batch / devices scenes each, as `train_ngsim --devices` packs them)."""
    import jax

    from gisnet_jax.config import TrainConfig
    from gisnet_jax.models.factory import create_model, model_config
    from gisnet_jax.training import init_state, make_optimizer, make_train_step

    mcfg = model_config(model_name)
    cfg = TrainConfig()
    tx = make_optimizer(cfg, cfg.max_steps)
    if devices == 1:
        b = synthetic_batch(batch, nbrs)
        model = create_model(mcfg)
        return make_train_step(model, tx, cfg.ema), init_state(model, tx, b, 0, cfg.ema), jax.device_put(b)
    from jax.sharding import NamedSharding, PartitionSpec as P

    from gisnet_jax.training.sharding import AXIS, make_mesh, replicate

    mesh = make_mesh()
    parts = [synthetic_batch(batch // devices, nbrs, seed=i) for i in range(devices)]
    b = jax.device_put(jax.tree.map(lambda *x: np.stack(x), *parts), NamedSharding(mesh, P(AXIS)))
    state = replicate(init_state(create_model(mcfg), tx, parts[0], 0, cfg.ema), mesh)
    return make_train_step(create_model(mcfg, AXIS), tx, cfg.ema, mesh=mesh), state, b


def bench_train(model_name: str, batch: int, nbrs: int, steps: int) -> tuple[float, float]:
    """(training samples/s, seconds of the first step: tracing and compiling it)."""
    return _time_steps(*train_setup(model_name, batch, nbrs), batch, steps)


def _warm(step, state, b):
    """(state, seconds of the first step) after 5 untimed steps."""
    import jax

    t = time.perf_counter()
    state, m = step(state, b)
    jax.block_until_ready(m)
    first_s = time.perf_counter() - t
    for _ in range(4):
        state, m = step(state, b)
    jax.block_until_ready(m)
    return state, first_s


def _window(step, state, b, steps: int):
    """(state, seconds of `steps` steps)."""
    import jax

    t = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, b)
    jax.block_until_ready(m)
    return state, time.perf_counter() - t


def _time_steps(step, state, b, batch: int, steps: int) -> tuple[float, float]:
    """(samples/s over `steps` steps after 5 untimed ones, seconds of the first step)."""
    state, first_s = _warm(step, state, b)
    return steps * batch / _window(step, state, b, steps)[1], first_s


def serve_train(model_name: str, batch: int, nbrs: int, devices: int) -> None:
    """A resident timing process of `paired_train`: after 5 untimed steps it prints {"ready":
    seconds of the first step}, then answers each line n of stdin with the samples/s of n
    train steps, and at the end of its input prints {"peak_mb": ...}."""
    step, state, b = train_setup(model_name, batch, nbrs, devices)
    state, first_s = _warm(step, state, b)
    print(json.dumps({"ready": first_s}), flush=True)
    for line in sys.stdin:
        state, seconds = _window(step, state, b, int(line))
        print(json.dumps(int(line) * batch / seconds), flush=True)
    print(json.dumps({"peak_mb": peak_mb()}), flush=True)


# The PyTorch reference's training step (torch_reference.py's main: Adam, the MSE, gradient
# clipping at 10 in the timed steps) as a resident timing process that answers as
# `serve_train` does, run by the reference's interpreter with [path, model, batch, nbrs, compile].
SERVE_REFERENCE = """
import importlib.util, json, sys, time
import torch, torch.nn as nn
path, model, batch, nbrs, compiled = json.loads(sys.argv[1])
spec = importlib.util.spec_from_file_location("torch_reference", path)
ref = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ref)
torch.manual_seed(0)
g = torch.Generator().manual_seed(0)
m = ref.CSLSTM(gcn=model == "gisnet")
opt = torch.optim.Adam(m.parameters(), lr=1e-3)
if compiled:
    m = torch.compile(m)
hist, nb, mask, scene, fut = ref.make_batch(batch, nbrs, g)
def step(clip):
    opt.zero_grad(); loss = ((m(hist, nb, mask, scene) - fut) ** 2).mean(); loss.backward()
    if clip:
        nn.utils.clip_grad_norm_(m.parameters(), 10)
    opt.step()
t = time.perf_counter()
step(False)
first = time.perf_counter() - t
for _ in range(4):
    step(False)
print(json.dumps({"ready": first}), flush=True)
for line in sys.stdin:
    t = time.perf_counter()
    for _ in range(int(line)):
        step(True)
    print(json.dumps(int(line) * batch / (time.perf_counter() - t)), flush=True)
print(json.dumps({"peak_mb": 0}), flush=True)
"""


class Resident:
    """A timing process that stays up between its windows (`serve_train`, SERVE_REFERENCE):
    one JSON value a line on its stdout."""

    def __init__(self, name: str, argv: list[str]):
        self.name = name
        self.p = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, cwd=ROOT)

    def read(self):
        for line in self.p.stdout:
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                continue  # a library's own line
        self.p.kill()
        last = (self.p.stderr.read().strip().splitlines() or ["no output"])[-1]
        raise GisnetError(f"{self.name} stopped (exit status {self.p.wait()}): {last}")

    def window(self, steps: int) -> float:
        self.p.stdin.write(f"{steps}\n")
        self.p.stdin.flush()
        return self.read()

    def close(self) -> dict:
        try:
            self.p.stdin.close()
            return self.read()
        except (GisnetError, OSError):
            return {}
        finally:
            self.p.kill()
            self.p.wait()


def paired_train(a, model: str, say) -> tuple[list, list, float, float]:
    """Training samples/s of this project (1 and --devices devices) and of the reference (eager
    and torch.compile'd), each in a resident process, timed in --rounds rounds of one window
    each (--steps steps) in turn, so that each round's figures are seconds apart; the order
    reverses every round. ([{"N": samples/s} a round], [{"" or "_compile": samples/s} a
    round], the first step's seconds on one device, the largest peak memory in MB)."""
    ours, refs, first = {}, {}, {}
    for n in (1, a.devices) if a.devices > 1 else (1,):  # one at a time: each first step has the machine
        ours[str(n)] = Resident(f"the benchmark's train step on {n} device(s)", [
            sys.executable, "-c", "import json,sys,jax;"
            f"jax.config.update('jax_num_cpu_devices',{n});"
            "from gisnet_jax.memory import keep_freed_memory;keep_freed_memory();"
            "import experiments.bench as b;b.serve_train(*json.loads(sys.argv[1]))",
            json.dumps([model, a.batch, a.nbrs, n])])
        first[str(n)] = ours[str(n)].read()["ready"]
    for compiled in ((False,) if a.no_torch_compile else (False, True)) if a.torch_python and REFERENCE.exists() else ():
        which = f"the reference{' ' + model if model != a.model else ''}{' (compiled)' if compiled else ''}"
        try:
            r = Resident(which, [a.torch_python, "-c", SERVE_REFERENCE,
                                 json.dumps([str(REFERENCE), model, a.batch, a.nbrs, compiled])])
            r.read()
            refs["_compile" if compiled else ""] = r
        except OSError as e:
            say(f"{which} skipped in the paired rounds: {a.torch_python} could not run it ({e})")
        except GisnetError as e:
            say(f"{e} (skipped in the paired rounds)")
    procs = [("ours", k, r) for k, r in ours.items()] + [("ref", k, r) for k, r in refs.items()]
    rounds_ours, rounds_ref = [], []
    try:
        for i in range(max(a.rounds, 1)):
            got = {"ours": {}, "ref": {}}
            for side, k, r in procs if i % 2 == 0 else procs[::-1]:
                try:
                    got[side][k] = round(r.window(a.steps), 1)
                except GisnetError as e:
                    if side == "ours":
                        raise
                    say(f"{e} (skipped in the paired rounds)")  # and from the rounds before
                    procs.remove((side, k, r))
                    for done in rounds_ref:
                        done.pop(k, None)
            rounds_ours.append(dict(sorted(got["ours"].items(), key=lambda kv: int(kv[0]))))
            rounds_ref.append(got["ref"])
    finally:
        peaks = [r.close().get("peak_mb", 0) for _, _, r in procs]
    return rounds_ours, rounds_ref, first["1"], max(peaks)


def bench_replay(batch: int, nbrs: int, repeats: int = 5) -> float:
    """Simulated vehicle-seconds per second of the replay simulator: gail_gru's policy driving
    `batch` scenes (plausible ones, `nbrs` replayed neighbours each) 5 s in closed loop, one
    sampled rollout per scene, observations, beams and kinematics included."""
    import jax

    from gisnet_jax.data.protocol import T_FUT
    from gisnet_jax.models.factory import create_model, model_config
    from gisnet_jax.models.policy import drive
    from gisnet_jax.sim.replay import DT

    hist, nbr, cells, scene = plausible_scenes(batch, nbrs)
    b = synthetic_batch(batch, nbrs)
    t = np.arange(1, T_FUT + 1, dtype=np.float32)[None, :, None]
    fut = hist[:, -1:] + (hist[:, -1:] - hist[:, -2:-1]) * t
    nbr_fut = nbr[:, -1:] + (nbr[:, -1:] - nbr[:, -2:-1]) * t
    b = b._replace(hist=hist, fut=fut, nbr_hist=nbr, nbr_cell=cells, nbr_scene=scene, nbr_fut=nbr_fut)
    model = create_model(model_config("gail_gru"))
    p = model.init(jax.random.PRNGKey(0), b)["params"]["policy"]

    run = jax.jit(lambda p, b: drive(p, b, jax.random.PRNGKey(1))["pos"])
    b = jax.device_put(b)
    jax.block_until_ready(run(p, b))
    t0 = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(run(p, b))
    return repeats * batch * T_FUT * DT / (time.perf_counter() - t0)


def plausible_scenes(batch: int, nbrs: int, seed: int = 0):
    """Scenes that pass the predictor's frame checks: targets at 40-90 ft/s with some sideways
    drift, each neighbour at the position its grid cell says, moving at its own speed."""
    rng = np.random.default_rng(seed)
    t = np.arange(-15, 1, dtype=np.float32) * 0.2
    v = rng.uniform(40, 90, (batch, 1, 1)) * np.array([0.0, 1.0]) + rng.normal(0, 1.0, (batch, 1, 2)) * [1, 0]
    hist = (v * t[None, :, None]).astype(np.float32)
    free = np.delete(np.arange(39), 13 + 6)  # the target's own cell holds no neighbour
    cells = np.concatenate([np.sort(rng.permutation(free)[:nbrs]) for _ in range(batch)]).astype(np.int32)
    col, row = cells // 13, cells % 13
    dy = np.clip(row * 15.0 - 90 + rng.uniform(-5, 5, len(cells)), -89, 89)
    at_t = np.stack([(col - 1) * 12.0 + rng.uniform(-2, 2, len(cells)), dy], -1)
    nv = rng.uniform(30, 90, (len(cells), 1, 1)) * np.array([0.0, 1.0])
    nbr = (at_t[:, None, :] + (nv - np.repeat(v, nbrs, 0)) * t[None, :, None]).astype(np.float32)
    return hist, nbr, cells, np.repeat(np.arange(batch), nbrs).astype(np.int32)


def _predictors(model_name: str, nbrs: int, *leans: bool) -> list:
    """A predictor of one freshly initialised model for each of `leans` (its lean path or not)."""
    import jax

    from gisnet_jax.inference import Predictor
    from gisnet_jax.models.factory import create_model, model_config

    model = create_model(model_config(model_name))
    variables = model.init({"params": jax.random.PRNGKey(0)}, synthetic_batch(1, nbrs, seed=1), train=False)
    return [Predictor(model, variables, lean=lean) for lean in leans]


def bench_infer(model_name: str, nbrs: int) -> dict:
    """One-scene latency through `Predictor.predict_scene`, its input checks included: the lean
    path where the model has one, and beside it, interleaved, the general path."""
    pred, general = _predictors(model_name, nbrs, True, False)
    hist1, nbr1, cell1, _ = plausible_scenes(1, nbrs, seed=1)
    lat = {pred: [], general: []}
    for _ in range(20):
        for p in lat:
            p.predict_scene(hist1[0], nbr1, cell1)
    for _ in range(4):  # rounds of each in turn, so that both see the machine's same moments
        for p, times in lat.items():
            for _ in range(100):
                t = time.perf_counter()
                p.predict_scene(hist1[0], nbr1, cell1)
                times.append(time.perf_counter() - t)
    pct = lambda times, q: round(sorted(times)[int(len(times) * q)] * 1e3, 3)
    out = {"infer_latency_ms_p50": pct(lat[pred], 0.5), "infer_latency_ms_p99": pct(lat[pred], 0.99)}
    if pred.lean is not None:
        out.update(infer_latency_ms_p50_general=pct(lat[general], 0.5), infer_latency_ms_p99_general=pct(lat[general], 0.99))
    return out


def bench_infer_batch(model_name: str, nbrs: int) -> dict:
    """Batch-1,024 throughput through `Predictor.predict`, which splits such a call across the
    process's CPU devices (as `experiments.predict` has one per core)."""
    import jax

    pred, = _predictors(model_name, nbrs, True)
    hist, nbr, cell, scene = plausible_scenes(1024, nbrs, seed=2)
    pred.predict(hist, nbr, cell, scene)
    t = time.perf_counter()
    for _ in range(5):
        pred.predict(hist, nbr, cell, scene)
    return {"infer_samples_per_s_b1024": round(5 * 1024 / (time.perf_counter() - t), 1),
            "infer_devices_b1024": len(jax.devices("cpu"))}


def bench_prepare(files: int, minutes: float, fmt: str = "raw") -> dict:
    """Preparation (reading, the protocol, the cache) of synthetic NGSIM-size input in a child
    process: the raw text files of `files` periods, or the same traffic as one combined portal
    CSV with other sites' rows (`fmt="combined"`). The input is generated once into the cache
    root and reused."""
    from gisnet_jax.data.synthetic import COMBINED_FILE, PERIOD_FILES, make_synthetic
    from gisnet_jax.training import default_cache_root

    src = default_cache_root() / f"bench-{fmt}-{files}x{minutes:g}min"
    names = [COMBINED_FILE] if fmt == "combined" else PERIOD_FILES[:files]
    if not all((src / n).exists() for n in names):
        print(f"generating the {fmt} input of the preparation figure ({files} synthetic period(s) of {minutes:g} min, "
              f"about {0.15 * files * minutes / 15 * (1.7 if fmt == 'combined' else 1):.1f} GB) into {src}; it is kept "
              "for later runs (delete the folder to free the space)", flush=True)
        make_synthetic(src, minutes=minutes, seed=0, files=files, format=fmt)
    else:
        print(f"preparing the {fmt} input in {src} ({sum((src / n).stat().st_size for n in names) / 1e9:.2f} GB, "
              "generated by an earlier run)", flush=True)
    with tempfile.TemporaryDirectory() as out:
        code = ("import json,time,sys;from gisnet_jax.data.cache import prepare;from experiments.bench import peak_mb;"
                "t=time.perf_counter();"
                f"_,m=prepare({str(src)!r},{out!r},log=lambda *a:None);"
                "print(json.dumps({'rows':m['summary']['rows_read'],'seconds':time.perf_counter()-t,"
                "'samples':sum(m['summary']['samples'].values()),"
                "'peak_mb':peak_mb()}))")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    d = json.loads(r.stdout.strip().splitlines()[-1])
    key = "prepare" if fmt == "raw" else f"prepare_{fmt}"
    return {f"{key}_rows": d["rows"], f"{key}_samples": d["samples"], f"{key}_seconds": round(d["seconds"], 2),
            f"{key}_rows_per_s": round(d["rows"] / d["seconds"]), f"{key}_peak_rss_mb": round(d["peak_mb"]),
            f"{key}_input_gb": round(sum((src / n).stat().st_size for n in names) / 1e9, 2)}


def bench_default_run(model: str) -> dict:
    """The wall time of `python -m experiments.train_ngsim --model MODEL` on the embedded
    default, end to end (data prepared before: generation and preparation are timed by the
    prepare figures), in a child process with a fresh workdir; and its test RMSE."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "experiments.train_ngsim", "--model", model]
        subprocess.run(cmd + ["--max-steps", "1", "--workdir", str(Path(tmp) / "warm")], check=True,
                       capture_output=True)  # the synthetic default generated and prepared once
        t = time.perf_counter()
        subprocess.run(cmd + ["--workdir", str(Path(tmp) / "run")], check=True, capture_output=True)
        seconds = time.perf_counter() - t
        res = json.loads((Path(tmp) / "run" / "results.json").read_text())
    return {"seconds": round(seconds, 1), "test_rmse_m": res["rmse_m"], "train_steps": res["train_steps"]}


def in_child(devices: int, fn: str, *args):
    """`fn(*args)` of this module in a fresh child process with `devices` CPU devices, and the
    child's peak memory in MB: each figure is that of a process which runs only it, as a
    user's run does (figures measured late in one process that had trained other models came
    out up to 1.7x slower; docs/history.md, 2026-12-22)."""
    code = ("import json,sys,jax;"
            f"jax.config.update('jax_num_cpu_devices',{devices});"
            "from gisnet_jax.memory import keep_freed_memory;keep_freed_memory();"
            "import experiments.bench as b;"
            f"r=b.{fn}(*json.loads(sys.argv[1]));"
            "print(json.dumps([r,b.peak_mb()]))")
    r = subprocess.run([sys.executable, "-c", code, json.dumps(args)], capture_output=True, text=True,
                       cwd=ROOT)
    if r.returncode != 0:
        raise GisnetError(f"the benchmark's {fn}{tuple(args)} failed in its child process (exit status "
                          f"{r.returncode}):\n{r.stderr.strip()}")
    return tuple(json.loads(r.stdout.strip().splitlines()[-1]))


def run_reference(a, compile: bool = False, model: str | None = None) -> dict | None:
    """The PyTorch reference's figures (eager, or torch.compile'd), or None (with one line saying
    why) when it cannot run; the figures measured here are written either way."""
    if not REFERENCE.exists():
        print(f"reference skipped: {REFERENCE} is not there (it lives beside the project, in shared/bench)")
        return None
    model = model or a.model
    which = f"reference{'' if model == a.model else ' ' + model}{' (compiled)' if compile else ''}"
    try:
        r = subprocess.run([a.torch_python, str(REFERENCE), "--model", model, "--batch", str(a.batch),
                            "--nbrs", str(a.nbrs), "--steps", str(a.steps), *(["--compile"] if compile else [])],
                           capture_output=True, text=True, timeout=1800)
    except (OSError, subprocess.TimeoutExpired) as e:
        print(f"{which} skipped: {a.torch_python} could not run it ({e})")
        return None
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no output"])[-1]
        print(f"{which} skipped: it exited with status {r.returncode} ({last})")
        return None
    return json.loads(r.stdout.strip().splitlines()[-1])


def median_figures(rounds: list[dict]) -> dict:
    """Each numeric figure's median over the rounds; the rest as the first round has it."""
    return {k: round(float(np.median([r[k] for r in rounds])), 3)
            if isinstance(v, (int, float)) and not isinstance(v, bool) else v for k, v in rounds[0].items()}


def train_ratios(ours: list[dict], ref: list[float]) -> dict:
    """{"N": the median over rounds of N devices' samples/s over the reference's of the same
    round}: each round's two figures seconds apart, so that a slow moment of the machine
    slows both."""
    return {n: round(float(np.median([o[n] / r for o, r in zip(ours, ref)])), 2) for n in ours[0]}


def speedups(out: dict, ref: dict, train: dict, devices: int) -> dict:
    """This implementation's figures over the reference's (>1: faster here): training from
    `train` (`train_ratios`), inference against the reference's own run `ref`."""
    return {"train_samples_per_s": train["1"],
            **({f"train_samples_per_s_{devices}_devices": train[str(devices)]} if devices > 1 else {}),
            "infer_latency_ms_p50": round(ref["infer_latency_ms_p50"] / out["infer_latency_ms_p50"], 2),
            "infer_samples_per_s_b1024": round(out["infer_samples_per_s_b1024"] / ref["infer_samples_per_s_b1024"], 2)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default="bench.json", help="write the figures to this file (default bench.json)")
    p.add_argument("--model", default="gisnet", choices=["gisnet", "cs_lstm", "mats"], help="model to time (default "
                                                                                        "gisnet)")
    p.add_argument("--also-train", nargs="*", default=["mats", "bc_gru", "gail_gru"],
                   choices=["gisnet", "cs_lstm", "mats", "mats-gan", "bc_gru", "gail_gru"],
                   help="models whose training speed is timed beside --model's in the same run, one device "
                        "(default mats bc_gru gail_gru; gail_gru's steps are those of its GAIL phase)")
    p.add_argument("--batch", type=int, default=128, help="training batch, scenes (default 128)")
    p.add_argument("--nbrs", type=int, default=12, help="neighbours per scene (default 12)")
    p.add_argument("--steps", type=int, default=30, help="timed training steps (default 30)")
    p.add_argument("--prepare-files", type=int, default=6,
                   help="synthetic files for the preparation figure, 0 skips it (default 6: about 8 M rows, "
                        "generated once into the cache, about 0.9 GB)")
    p.add_argument("--prepare-minutes", type=float, default=15.0, help="simulated minutes per file (default 15)")
    p.add_argument("--prepare-format", default="both", choices=["raw", "combined", "both"],
                   help="input of the preparation figure: the raw text files, the same traffic as one combined "
                        "portal CSV with other sites' rows (about 1.5 GB), or both (default)")
    p.add_argument("--default-runs", nargs="*", default=[], choices=["gisnet", "cs_lstm", "mats", "bc_gru", "gail_gru"],
                   help="also time the embedded default run of these models end to end (minutes each; default none)")
    p.add_argument("--compare-train", nargs="*", default=["cs_lstm"], choices=["gisnet", "cs_lstm"],
                   help="with --torch-python, also time these models' training on 1 and --devices devices against "
                        "the reference's same model (default cs_lstm; the reference has gisnet and cs_lstm)")
    p.add_argument("--torch-python", help="python of a venv with torch, to run the PyTorch reference side by side")
    p.add_argument("--no-torch-compile", action="store_true", help="run the reference eager only, not also under "
                                                                   "torch.compile")
    p.add_argument("--devices", type=int, default=2, help="CPU devices for the data-parallel figure (default 2; "
                                                          "1 skips it)")
    p.add_argument("--rounds", type=int, default=9, help="rounds of the training figures: in each, one window of "
                                                         "--steps steps of every process in turn, this project's and "
                                                         "the reference's (default 9; the figures are the medians)")
    a = p.parse_args(argv)
    import jax

    out = {"date": time.strftime("%Y-%m-%d"), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
           "jax": jax.__version__, "backend": jax.default_backend(), "model": a.model, "batch": a.batch,
           "nbrs_per_scene": a.nbrs,
           "command": " ".join(["python -m experiments.bench", *(sys.argv[1:] if argv is None else argv)])}
    peaks = []

    def child(devices, fn, *args):
        result, peak = in_child(devices, fn, *args)
        peaks.append(peak)
        return result

    def references(model):  # (key suffix, figures) of the reference eager, then torch.compile'd, that ran
        for compiled in ((False,) if a.no_torch_compile else (False, True)) if a.torch_python else ():
            ref = run_reference(a, compile=compiled, model=model)
            if ref is not None:
                yield "_compile" if compiled else "", ref

    def train_rounds(model):  # paired_train's rounds, said round by round
        ours, refs, first_s, peak = paired_train(a, model, print)
        peaks.append(peak)
        for i, (o, r) in enumerate(zip(ours, refs)):
            print(f"train {model}, round {i + 1}: {' / '.join(f'{v:,.0f}' for v in o.values())} samples/s on "
                  f"{' / '.join(o)} device(s)" + "".join(f"; reference{k.replace('_', ' ')} {v:,.0f}"
                                                         for k, v in sorted(r.items())), flush=True)
        return ours, refs, first_s

    def against(ours, refs, suffix, ref):  # (the reference's figures with its paired training, training ratios)
        paired = [r[suffix] for r in refs if suffix in r]
        if len(paired) != len(ours):  # it ran on its own but not resident: its own run's one training figure
            return ref, train_ratios(ours, [ref["train_samples_per_s"]] * len(ours))
        return ({**ref, "train_samples_per_s": round(float(np.median(paired)), 1), "train_rounds": paired},
                train_ratios(ours, paired))

    ours_rounds, ref_rounds, first_s = train_rounds(a.model)
    out["train_samples_per_s_devices"] = median_figures(ours_rounds)
    out["train_samples_per_s"] = out["train_samples_per_s_devices"]["1"]
    out["train_first_step_s"] = round(first_s, 2)
    out["train_rounds"] = ours_rounds
    print(f"train: {out['train_samples_per_s']} samples/s (first step, with its compile: {first_s:.1f} s)",
          flush=True)
    out["train_samples_per_s_models"] = {a.model: out["train_samples_per_s"]}
    for other in (m for m in a.also_train if m != a.model):
        out["train_samples_per_s_models"][other] = round(child(1, "bench_train", other, a.batch, a.nbrs, a.steps)[0], 1)
        print(f"train {other}: {out['train_samples_per_s_models'][other]} samples/s", flush=True)
    out["sim_vehicle_s_per_s"] = round(child(1, "bench_replay", 1024, a.nbrs))
    print(f"replay simulator: {out['sim_vehicle_s_per_s']:,} simulated vehicle-seconds per second (gail_gru driving "
          f"1,024 scenes, {a.nbrs} replayed neighbours each)", flush=True)
    if a.devices > 1:
        print(f"train on {a.devices} CPU devices: {out['train_samples_per_s_devices'][str(a.devices)]} samples/s",
              flush=True)
    out.update(child(1, "bench_infer", a.model, a.nbrs))  # a user's own process: one device
    out.update(child(a.devices, "bench_infer_batch", a.model, a.nbrs))  # experiments.predict: one per core
    print(f"infer: p50 {out['infer_latency_ms_p50']} ms, p99 {out['infer_latency_ms_p99']} ms, "
          f"b1024 {out['infer_samples_per_s_b1024']} samples/s", flush=True)
    for fmt in (("raw", "combined") if a.prepare_format == "both" else (a.prepare_format,)) if a.prepare_files else ():
        out.update(bench_prepare(a.prepare_files, a.prepare_minutes, fmt))
        k = "prepare" if fmt == "raw" else f"prepare_{fmt}"
        print(f"prepare ({fmt}, {out[k + '_input_gb']} GB): {out[k + '_rows']:,} rows in {out[k + '_seconds']} s "
              f"({out[k + '_rows_per_s']:,} rows/s), peak {out[k + '_peak_rss_mb']} MB", flush=True)
    for m in a.default_runs:
        out.setdefault("default_run", {})[m] = bench_default_run(m)
        r = out["default_run"][m]
        print(f"train_ngsim --model {m}: {r['seconds'] / 60:.1f} min end to end, test RMSE "
              f"{' '.join(f'{x:.2f}' for x in r['test_rmse_m'])} m", flush=True)
    out["peak_rss_mb"] = round(max(peaks))
    if not a.torch_python:
        print("reference skipped: no --torch-python given (the python of a venv with torch runs "
              f"{REFERENCE.name} beside these figures)")
    for suffix, ref in references(a.model):
        out[f"torch_reference{suffix}"], train = against(ours_rounds, ref_rounds, suffix, ref)
        out[f"speedup_vs_torch{suffix}"] = speedups(out, ref, train, a.devices)
    for m in (m for m in a.compare_train if m != a.model) if a.torch_python else ():
        ours_m, refs_m, _ = train_rounds(m)
        c = {"train_samples_per_s_devices": median_figures(ours_m), "train_rounds": ours_m}
        for suffix, ref in references(m):
            ref, c[f"speedup_vs_torch{suffix}"] = against(ours_m, refs_m, suffix, ref)
            c[f"torch{suffix}_train_samples_per_s"] = ref["train_samples_per_s"]
            if "train_rounds" in ref:
                c[f"torch{suffix}_train_rounds"] = ref["train_rounds"]
        out.setdefault("train_vs_torch", {})[m] = c
    print(json.dumps(out, indent=2))
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    write_atomic_text(Path(a.json), json.dumps(out, indent=2) + "\n")
    print(f"wrote {a.json}")


if __name__ == "__main__":
    sys.exit(run_cli(main))

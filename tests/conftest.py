import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

# Tests compile many shapes: partly unrolled scans compile faster and compute the same
# (tests/test_models.py checks that full unrolling gives the same outputs).
os.environ.setdefault("GISNET_LSTM_UNROLL", "1")
# and the backward loops one step per iteration, as training's default now is (it was two):
# the train step's compile took 4.5-5.0 against 5.5-6.2 s (gisnet, batch 16, empty cache)
os.environ.setdefault("GISNET_LSTM_BWD_UNROLL", "1")
# Many tests, and the scripts they start, compile the same small models: XLA's persistent
# compilation cache shares those compilations across tests, processes and runs. Entries are
# keyed by the compiled program, the JAX version and the flags, so a stale entry is never used.
# Every program is kept, the small ones too: the eager ops of a script or an eager-mode test
# each compile in a tenth of a second, and a test run compiles thousands of them.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path(tempfile.gettempdir()) / f"gisnet-jax-tests-xla-cache-{os.getuid()}"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# Most of a test's time is XLA compiling small programs that then run a few steps: LLVM's
# optimisation level 1 instead of the default 2 compiles them faster (tests/test_models.py from
# an empty cache: 286 against 328 s) the same operations, whose float rounding may differ from
# a default run's. The scripts the tests start inherit it; a level already in XLA_FLAGS is kept.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=1").strip()

import jax  # noqa: E402

# Two CPU devices for the data-parallel tests (tests/test_sharding.py); single-device code
# runs on the first, as it would alone.
jax.config.update("jax_num_cpu_devices", 2)

SHARED_NGSIM = Path(__file__).resolve().parents[1].parent / "shared" / "ngsim" / "us101_subset.csv.gz"


@pytest.fixture(scope="session")
def synth_dir(tmp_path_factory):
    """Two short synthetic periods in the raw NGSIM format (US-101 07:50 and 08:05)."""
    from gisnet_jax.data.synthetic import make_synthetic

    d = tmp_path_factory.mktemp("synth")
    make_synthetic(d, minutes=0.6, seed=3, files=2)
    return d


@pytest.fixture(scope="session")
def prepared(synth_dir, tmp_path_factory):
    from gisnet_jax.data.cache import prepare

    prep, manifest = prepare(synth_dir, tmp_path_factory.mktemp("cache"), log=lambda *a: None)
    return prep, manifest


@pytest.fixture(autouse=True)
def _cache_root(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("GISNET_CACHE", str(tmp_path_factory.getbasetemp() / "gisnet_cache"))


def jit_init(model, rngs, *args, **kwargs):
    """`model.init(rngs, *args, **kwargs)` as one compiled program: an eager init runs, and
    from an empty compilation cache compiles, each of the forward pass's operations (12-17 s
    for a model, against 2-5 s)."""
    return jax.jit(lambda r, *a: model.init(r, *a, **kwargs))(rngs, *args)


def small_batch(prep, n=8, budget=None, split="train", offset=0, moving=False):
    from gisnet_jax.data.batching import BatchSpec, make_batch

    idx = prep.split_indices(split)
    if moving:  # scenes whose target covered at least 60 ft in its 3 s of history
        rows = prep.s_row[idx].astype(np.int64)
        idx = idx[prep.y[rows] - prep.y[rows - 30] > 60.0]
    counts = prep.nbr_counts()[idx]
    # scenes with neighbours first, so that the social and graph branches see data
    idx = np.concatenate([idx[counts > 0], idx[counts == 0]])[offset:offset + n]
    budget = budget or int(max(prep.nbr_counts()[idx].sum(), 1)) + 5
    return make_batch(prep, idx, BatchSpec(n, budget))


def same_budget_batches(prep, k: int, n: int = 8) -> list:
    """k consecutive small batches of n scenes, all with the largest one's neighbour budget
    (one shape, so one compiled step)."""
    budget = max(small_batch(prep, n, offset=n * i).nbr_mask.shape[0] for i in range(k))
    return [small_batch(prep, n, budget=budget, offset=n * i) for i in range(k)]


def straight_and_resumed(step, fresh, batches, tmp_path, at: int):
    """(the state after every batch straight, the state after `at` batches, a checkpoint, a
    restore into `fresh()` and the rest): the two must be bit-identical."""
    from gisnet_jax.training.checkpoints import CheckpointStore

    a = fresh()
    for x in batches:
        a, _ = step(a, x)
    b = fresh()
    for x in batches[:at]:
        b, _ = step(b, x)
    with CheckpointStore(tmp_path) as store:
        store.save(at, b, {"epoch": 0})
    with CheckpointStore(tmp_path) as store:
        b, _ = store.restore_or_init(fresh())
    assert int(b.step) == at
    for x in batches[at:]:
        b, _ = step(b, x)
    return a, b


def predicted_distribution(workdir, synth_dir, cache_dir, n_scenes=4):
    """(predictor, test batch, its neighbour count, predict(..., return_distribution=True)) of
    a trained workdir with a Gaussian head, on `n_scenes` test scenes of the synthetic data."""
    from gisnet_jax.data.cache import prepare
    from gisnet_jax.inference import load_predictor

    pred = load_predictor(workdir)
    bt = small_batch(prepare(synth_dir, cache_dir, log=lambda *a: None)[0], n_scenes, split="test")
    n = int(bt.nbr_mask.sum())
    dist = pred.predict(bt.hist[:n_scenes], bt.nbr_hist[:n], bt.nbr_cell[:n], bt.nbr_scene[:n],
                        return_distribution=True, check=False)
    return pred, bt, n, dist

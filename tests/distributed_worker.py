"""One process of the two-process test in tests/test_sharding.py (not a test itself).

    python tests/distributed_worker.py PORT PROCESS_ID DATA_DIR OUT_DIR

Runs `STEPS` sharded steps of the default recipe (gisnet, Adam on its schedule) (one device per process) on the global batches of
`global_batches`, and process 0 writes the final parameters and the per-step metrics.
"""

import sys

import jax
import numpy as np
from gisnet_jax.data.batching import epoch_order, make_batch
from gisnet_jax.data.cache import prepare
from gisnet_jax.models import create_model, model_config
from gisnet_jax.config import TrainConfig
from gisnet_jax.training import init_state, make_optimizer
from gisnet_jax.training.sharding import (AXIS, GlobalBatches, local_copy, make_mesh, plan_global_batches, replicate,
                                          sub_spec)
from gisnet_jax.training.step import make_train_step

STEPS, BATCH, CLIP = 20, 32, 0.5
MODEL: dict = {}  # the default recipe's model


def global_batches(prep):
    sub = sub_spec(prep, BATCH, 2)
    order = epoch_order(prep.split_indices("train"), 0, 0, True)
    return sub, plan_global_batches(prep.nbr_counts(), order, sub, 2)[:STEPS]


def optimizer():
    return make_optimizer(TrainConfig(batch_size=BATCH, clip_norm=CLIP), STEPS)


def main(port, pid, data_dir, out):
    jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=pid, initialization_timeout=60,
                               heartbeat_timeout_seconds=20, shutdown_timeout_seconds=20)
    prep, _ = prepare(data_dir, f"{out}/cache{pid}", log=lambda *a: None)
    sub, plan = global_batches(prep)
    mesh = make_mesh()
    assert mesh.size == 2 and jax.local_device_count() == 1
    to_devices = GlobalBatches(prep, sub, mesh)
    mcfg = model_config("gisnet", **MODEL)
    tx = optimizer()
    state = replicate(init_state(create_model(mcfg), tx, make_batch(prep, plan[0][0], sub), 0, 0.995), mesh)
    step = make_train_step(create_model(mcfg, AXIS), tx, 0.995, mesh=mesh)
    losses = []
    for subs in plan:
        state, m = step(state, to_devices(subs))
        losses.append([float(local_copy(m["loss"])), float(local_copy(m["grad_norm"]))])
    if pid == 0:
        flat = {jax.tree_util.keystr(p): np.asarray(x) for p, x in
                jax.tree_util.tree_leaves_with_path(local_copy(state.params))}
        np.savez(f"{out}/params.npz", losses=np.array(losses), **flat)
    print(f"process {pid}: done", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4])

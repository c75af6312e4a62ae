"""Data parallelism over devices and processes: the mesh, per-device packing, start-up.

A global batch is `batch_shards` sub-batches, each planned like a single-device batch of
batch_size / batch_shards scenes with its own neighbour budget (so segment sums and the grid
scatter stay on one device). On D devices each device gets batch_shards / D whole
sub-batches (D <= batch_shards) or a 1 / (D / batch_shards) slice of one (D > batch_shards);
either way the global batch is the same on any device count that divides or is divided by
batch_shards, and so is every number of the step, to float rounding (XLA orders a
reduction by how it fuses it, which differs between the programs; tests/test_sharding.py
holds the two to 1e-4 over 20 steps). A run can therefore resume on another device count
and continue as it would have. `batch_shards` is the run's (a config field, 2 by default),
not the device count's, and `--devices auto` takes as many devices as can share it
(`fitting_devices`).

Processes: each builds only the device parts of its own devices
(`jax.make_array_from_process_local_data`); parameters and optimiser state are replicated.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from gisnet_jax.data.batching import Batch, BatchSpec, make_batch, nbr_budget, plan_batches
from gisnet_jax.errors import GisnetError

__all__ = ["AXIS", "usable_cores", "parse_devices", "fitting_devices", "configure_local_devices",
           "start_distributed", "make_mesh", "sub_spec", "plan_global_batches",
           "device_spec", "device_parts", "concat_batches", "split_batch", "replicate", "local_copy", "GlobalBatches"]

AXIS = "data"
# the batch's fields along the neighbour slots; the others run along the scene slots
NEIGHBOUR_FIELDS = ("nbr_hist", "nbr_cell", "nbr_scene", "nbr_mask", "nbr_fut", "nbr_fut_mask", "nbr_dims")


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, as a batch scheduler sets it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def parse_devices(text: str) -> int | str:
    """A --devices value: "auto" or a count of 1 or more."""
    if text == "auto":
        return text
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        import argparse

        raise argparse.ArgumentTypeError(f"expected auto or a device count of 1 or more, got {text!r}")
    return n


def fitting_devices(available: int, shards: int, sub_size: int) -> int:
    """The most devices, up to `available`, that can share batches of `shards` sub-batches of
    `sub_size` scenes (see `device_spec`)."""
    return next((n for n in range(available, 1, -1) if _shares(n, shards, sub_size)), 1)


def _shares(devices: int, shards: int, sub_size: int) -> bool:
    """Whether `devices` can share `shards` sub-batches of `sub_size` scenes: whole sub-batches
    each, or equal slices of one."""
    return shards % devices == 0 or (devices % shards == 0 and sub_size % (devices // shards) == 0)


def configure_local_devices(devices: int | str, coordinator: str | None = None) -> None:
    """Makes `devices` CPU devices in this process ("auto": one per usable core, or one when
    the process joins others: `coordinator` given, or under SLURM); call before anything
    touches a JAX backend. With GPUs, the GPUs are the devices and this changes nothing."""
    n = (1 if _joins_others(coordinator) else usable_cores()) if devices == "auto" else devices
    if n > 1:
        jax.config.update("jax_num_cpu_devices", n)


def start_distributed(coordinator: str | None, num_processes: int | None, process_id: int | None,
                      timeout_s: int = 120) -> bool:
    """Joins a multi-process run: explicit (coordinator, num_processes, process_id), or
    detected under SLURM (more than one task) with no arguments. Returns True when joined.

    The timeouts bound how long a process waits for a missing or dead peer."""
    if not _joins_others(coordinator):
        return False
    kw = dict(initialization_timeout=timeout_s, heartbeat_timeout_seconds=max(10, timeout_s // 4),
              shutdown_timeout_seconds=30)
    if coordinator is not None:
        if num_processes is None or process_id is None:
            raise GisnetError("--coordinator needs --num-processes and --process-id")
        jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id, **kw)
    else:
        jax.distributed.initialize(**kw)
    return True


def _joins_others(coordinator: str | None) -> bool:
    return coordinator is not None or int(os.environ.get("SLURM_NTASKS", "1")) > 1


def make_mesh(n: int | None = None) -> Mesh:
    """A one-axis mesh over the first `n` devices (default: every device of every process)."""
    return Mesh(np.array(jax.devices()[:n]), (AXIS,))


def sub_spec(prep, batch_size: int, shards: int) -> BatchSpec:
    """The spec of one sub-batch: batch_size / shards scenes and their own neighbour budget."""
    if batch_size % shards:
        raise GisnetError(f"--batch-size {batch_size} is not a multiple of --batch-shards {shards}")
    return BatchSpec(batch_size // shards, nbr_budget(prep.nbr_counts(), batch_size // shards))


def plan_global_batches(counts: np.ndarray, order: np.ndarray, sub: BatchSpec, shards: int) -> list[list]:
    """The global batches of one epoch: lists of `shards` sub-batch index arrays (the last
    global batch is filled up with empty sub-batches)."""
    subs = plan_batches(counts, order, sub)
    subs += [np.zeros(0, np.int64)] * (-len(subs) % shards)
    return [subs[i:i + shards] for i in range(0, len(subs), shards)]


def device_spec(sub: BatchSpec, shards: int, devices: int) -> BatchSpec:
    """The batch shape on each device."""
    if not _shares(devices, shards, sub.batch_size):
        raise GisnetError(f"{devices} devices cannot share batches of {shards} shards of {sub.batch_size} scenes: the "
                      "device count must divide the shard count or be a multiple of it that divides the shard size")
    if shards % devices == 0:
        k = shards // devices
        return BatchSpec(sub.batch_size * k, sub.nbr_budget * k)
    return BatchSpec(sub.batch_size // (devices // shards), sub.nbr_budget)


def concat_batches(parts: list[Batch]) -> Batch:
    """One batch of the padded parts in order (scene slots and neighbour slots concatenated)."""
    if len(parts) == 1:
        return parts[0]
    sizes = [len(p.sample_mask) for p in parts]
    total = sum(sizes)
    offsets = np.cumsum([0] + sizes[:-1])
    scene = [np.where(p.nbr_mask, p.nbr_scene + o, total) for p, o in zip(parts, offsets)]
    cat = lambda name: None if getattr(parts[0], name) is None else np.concatenate([getattr(p, name) for p in parts])
    return Batch(**{name: cat(name) for name in Batch._fields})._replace(nbr_scene=np.concatenate(scene).astype(np.int32))


def split_batch(b: Batch, k: int) -> list[Batch]:
    """`b`'s scene slots in k equal slices, each with its scenes' neighbours (same budget)."""
    bsz, n = len(b.sample_mask) // k, len(b.nbr_mask)
    out = []
    for j in range(k):
        lo, hi = j * bsz, (j + 1) * bsz
        sel = b.nbr_mask & (b.nbr_scene >= lo) & (b.nbr_scene < hi)
        m = int(sel.sum())
        pad = lambda x, fill: np.concatenate([x[sel], np.full((n - m,) + x.shape[1:], fill, x.dtype)])
        part = {}
        for name in Batch._fields:
            x = getattr(b, name)
            if x is None:
                part[name] = None
            elif name in NEIGHBOUR_FIELDS:
                part[name] = pad(x, False if x.dtype == bool else 0)
            else:
                part[name] = x[lo:hi]
        part["nbr_scene"] = np.concatenate([b.nbr_scene[sel] - lo, np.full(n - m, bsz, np.int32)]).astype(np.int32)
        out.append(Batch(**part))
    return out


def device_parts(prep, subs: list, sub: BatchSpec, devices: int, which=None) -> list[Batch]:
    """The per-device batches of one global batch (sub-batch index arrays `subs`); `which`:
    only the parts of these device positions (a process builds its own)."""
    shards = len(subs)
    which = range(devices) if which is None else which
    if shards % devices == 0:
        k = shards // devices
        return [concat_batches([make_batch(prep, subs[d * k + i], sub) for i in range(k)]) for d in which]
    k = devices // shards
    made = {}
    out = []
    for d in which:
        s = d // k
        if s not in made:
            made[s] = split_batch(make_batch(prep, subs[s], sub), k)
        out.append(made[s][d % k])
    return out


def replicate(tree, mesh: Mesh | None):
    """`tree` placed on every device of `mesh` (unchanged without a mesh). Every process must
    pass the same values."""
    if mesh is None:
        return tree
    sharding = NamedSharding(mesh, P())
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree)


def local_copy(tree):
    """Fully replicated arrays as single-device arrays on this process's first device (for
    evaluation and host-side reads, which then need no other process)."""
    def one(x):
        if isinstance(x, jax.Array) and len(x.sharding.device_set) > 1:
            return x.addressable_data(0)
        return x

    return jax.tree.map(one, tree)


class GlobalBatches:
    """Turns global batches (lists of sub-batch indices) into sharded device arrays [D, ...]."""

    def __init__(self, prep, sub: BatchSpec, mesh: Mesh):
        self.prep, self.sub, self.mesh = prep, sub, mesh
        self.sharding = NamedSharding(mesh, P(AXIS))
        devices = list(mesh.devices.flat)
        self.n = len(devices)
        self.local = [i for i, d in enumerate(devices) if d.process_index == jax.process_index()]

    def __call__(self, subs: list) -> Batch:
        parts = device_parts(self.prep, subs, self.sub, self.n, self.local)
        local = Batch(*(None if x[0] is None else np.stack(x) for x in zip(*parts)))
        if jax.process_count() == 1:  # one transfer per field: a third less host time a step
            return jax.device_put(local, self.sharding)
        return jax.tree.map(lambda x: jax.make_array_from_process_local_data(self.sharding, x), local)

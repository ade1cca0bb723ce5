"""Data-parallel placement: one Mesh with a ``data`` axis over every device of every host.

Batches are split along their leading axis. Parameters (and everything of
the same shape in the optimizer state) are either replicated or, with
``fsdp``, split along their largest axis that the device count divides;
XLA's SPMD partitioner then inserts the all-gathers and reduce-scatters. The
rule looks at shapes only, so params, EMA and Adam moments of one weight
always share a layout.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"
FSDP_MIN_SIZE = 2**14  # smaller arrays stay replicated: splitting them costs more than it saves


def maybe_initialize_distributed() -> bool:
    """jax.distributed.initialize() when a multi-host launch is visible in the environment.

    Recognized: JAX_COORDINATOR_ADDRESS (+ JAX_NUM_PROCESSES, JAX_PROCESS_ID),
    or the cluster environments JAX detects itself (SLURM, Open MPI, ...) when
    SVA_DISTRIBUTED=1. Returns whether it initialized.
    """
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(os.environ["JAX_NUM_PROCESSES"]) if "JAX_NUM_PROCESSES" in os.environ else None,
            process_id=int(os.environ["JAX_PROCESS_ID"]) if "JAX_PROCESS_ID" in os.environ else None,
        )
        return True
    if os.environ.get("SVA_DISTRIBUTED") == "1":
        jax.distributed.initialize()
        return True
    return False


def sync_hosts(name: str) -> None:
    """Wait until every process reaches this point (no-op with one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def make_mesh(devices: list | None = None) -> Mesh:
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def leaf_spec(shape: tuple[int, ...], n: int, fsdp: bool) -> P:
    """Replicated, or split on the largest axis divisible by ``n`` (FSDP)."""
    if not fsdp or n == 1 or int(np.prod(shape, dtype=np.int64)) < FSDP_MIN_SIZE:
        return P()
    for axis in sorted(range(len(shape)), key=lambda a: -shape[a]):
        if shape[axis] % n == 0:
            spec = [None] * len(shape)
            spec[axis] = DATA_AXIS
            return P(*spec)
    return P()


def state_sharding(tree: Any, mesh: Mesh, fsdp: bool) -> Any:
    n = mesh.devices.size
    return jax.tree.map(lambda x: NamedSharding(mesh, leaf_spec(tuple(jax.numpy.shape(x)), n, fsdp)), tree)


def global_batch(local: dict, mesh: Mesh) -> dict:
    """This process's share of the batch (NumPy) -> global jax.Arrays split over the data axis."""
    sharding = batch_sharding(mesh)
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local.items()}


def bytes_per_device(tree: Any) -> int:
    """Bytes of ``tree`` resident on one device (the largest), for memory reports."""
    per: dict = {}
    for leaf in jax.tree.leaves(tree):
        for shard in getattr(leaf, "addressable_shards", []):
            per[shard.device] = per.get(shard.device, 0) + shard.data.nbytes
    return max(per.values()) if per else 0

"""Device meshes and shardings: data-parallel over all local devices (and hosts), optional FSDP-style
parameter sharding for large presets, environment batches sharded like data."""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"
FSDP_AXIS = "fsdp"


def make_mesh(fsdp: int = 1, devices: list | None = None) -> Mesh:
    """A (data, fsdp) mesh over all devices of all processes. fsdp=1 is plain data parallelism."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if n % fsdp:
        raise ValueError(f"fsdp={fsdp} does not divide the {n} devices; choose a divisor of {n}")
    arr = np.asarray(devices).reshape(n // fsdp, fsdp)
    return Mesh(arr, (DATA_AXIS, FSDP_AXIS))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over every device of the mesh."""
    return NamedSharding(mesh, P((DATA_AXIS, FSDP_AXIS)))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def param_shardings(params: Any, mesh: Mesh, min_size: int = 2**20) -> Any:
    """Replicate small leaves; shard large ones along their largest axis divisible by the fsdp size."""
    fsdp = mesh.shape[FSDP_AXIS]

    def rule(x):
        shape = np.shape(x)
        if fsdp == 1 or np.prod(shape, dtype=np.int64) < min_size:
            return replicated(mesh)
        for ax in np.argsort(shape)[::-1]:
            if shape[ax] % fsdp == 0:
                spec = [None] * len(shape)
                spec[ax] = FSDP_AXIS
                return NamedSharding(mesh, P(*spec))
        return replicated(mesh)

    return jax.tree_util.tree_map(rule, params)


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Place a host or device batch with its leading axis split over the mesh (global batch must divide)."""
    n = mesh.devices.size
    sharding = batch_sharding(mesh)

    def put(x):
        if np.shape(x)[0] % n:
            raise ValueError(f"batch axis {np.shape(x)[0]} is not divisible by the {n} devices of the mesh")
        return jax.device_put(x, sharding)

    return jax.tree_util.tree_map(put, batch)


def place_train_state(state: Any, mesh: Mesh, min_size: int = 2**20) -> Any:
    """Params / optimiser state / EMA sharded by `param_shardings` (replicated at fsdp=1); scalars replicated."""
    shardings = param_shardings(state, mesh, min_size)
    return jax.device_put(state, shardings)


def replicate(tree: Any, mesh: Mesh) -> Any:
    return jax.device_put(tree, replicated(mesh))

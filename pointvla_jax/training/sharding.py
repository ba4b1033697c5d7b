"""Device meshes and shardings: data parallelism over a `data` axis, parameters sharded over `fsdp`.

The mesh is (data, fsdp); a global batch is split over both axes together (every
device sees its own rows), and each parameter or optimizer leaf larger than
`min_shard_bytes` is split along its largest dimension divisible by the fsdp
size (replicated otherwise). One CPU, one GPU, a GPU host or a TPU pod slice all
run the same step: only the mesh changes.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS, FSDP_AXIS = "data", "fsdp"
BATCH_AXES = (DATA_AXIS, FSDP_AXIS)


def check_fsdp(fsdp: int, num_devices: int) -> None:
    """The fsdp axis must divide the devices (the rest is the data axis); the setting is `parallel.fsdp`."""
    if isinstance(fsdp, bool) or not isinstance(fsdp, int) or fsdp < 1 or num_devices % fsdp:
        raise ValueError(f"config.parallel.fsdp={fsdp!r} does not divide the {num_devices} devices; "
                         f"pick a divisor of {num_devices}")


def check_batch_split(batch_size: int, num_devices: int, fsdp: int, grad_accum_steps: int = 1) -> None:
    """A global batch splits into `grad_accum_steps` micro-batches, each over every device of the mesh."""
    split = num_devices * grad_accum_steps
    if batch_size % split:
        raise ValueError(
            f"config.batch_size={batch_size} is not divisible by the {num_devices} devices (data x fsdp={fsdp}) "
            f"x config.parallel.grad_accum_steps={grad_accum_steps} = {split}; use a multiple of {split}")


def make_mesh(fsdp: int = 1, devices=None) -> Mesh:
    """A (data, fsdp) mesh over `devices` (default: all); data = number of devices / fsdp."""
    devices = list(jax.devices() if devices is None else devices)
    check_fsdp(fsdp, len(devices))
    return Mesh(np.asarray(devices).reshape(len(devices) // fsdp, fsdp), BATCH_AXES)


def leaf_spec(shape: tuple[int, ...], fsdp_size: int, itemsize: int = 4,
              min_shard_bytes: int = 1 << 20) -> PartitionSpec:
    """Shard the largest dimension that the fsdp size divides; replicate small or indivisible leaves."""
    if fsdp_size == 1 or int(np.prod(shape, dtype=np.int64)) * itemsize < min_shard_bytes:
        return PartitionSpec()
    for axis in sorted(range(len(shape)), key=lambda a: -shape[a]):
        if shape[axis] % fsdp_size == 0:
            spec = [None] * len(shape)
            spec[axis] = FSDP_AXIS
            return PartitionSpec(*spec)
    return PartitionSpec()


def state_shardings(tree, mesh: Mesh, min_shard_bytes: int = 1 << 20):
    """A NamedSharding per leaf of a params / optimizer-state tree (arrays or ShapeDtypeStructs)."""
    fsdp_size = mesh.shape[FSDP_AXIS]

    def sharding(leaf):
        shape = tuple(getattr(leaf, "shape", ()))
        itemsize = np.dtype(getattr(leaf, "dtype", np.float32)).itemsize
        return NamedSharding(mesh, leaf_spec(shape, fsdp_size, itemsize, min_shard_bytes))

    return jax.tree_util.tree_map(sharding, tree)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over every device of the mesh."""
    return NamedSharding(mesh, PartitionSpec(BATCH_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def shard_batch(batch, mesh: Mesh):
    """Host-local numpy batch (this process's rows) → global jax.Arrays split over the mesh.

    Every leaf's leading axis must divide evenly by the local devices: the data
    pipeline of each process produces `global_batch / process_count` rows.
    """
    sharding = batch_sharding(mesh)
    local_devices = mesh.local_mesh.size if jax.process_count() > 1 else mesh.size

    def put(leaf):
        leaf = np.asarray(leaf)
        if leaf.ndim == 0 or leaf.shape[0] % local_devices:
            raise ValueError(f"batch leaf of shape {leaf.shape} does not split over {local_devices} devices")
        return jax.make_array_from_process_local_data(sharding, leaf)

    return jax.tree_util.tree_map(put, batch)


def check_global_batch(global_batch: int, mesh: Mesh, grad_accum_steps: int = 1) -> int:
    """The per-process batch size, after checking the global batch splits over the mesh's devices (and so
    over the processes, which hold equally many) in every micro-batch (`check_batch_split`)."""
    check_batch_split(global_batch, mesh.size, mesh.shape[FSDP_AXIS], grad_accum_steps)
    return global_batch // jax.process_count()

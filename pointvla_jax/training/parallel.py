"""The one place where jit and pmap differ: how state and batches meet the devices, and how steps compile.

The training loop talks to a `Placement` only:

    placement = make_placement(config.parallel.mode, mesh, abstract_state)   # jax.eval_shape of the init
    state = placement.create_state(init_fn)   # or: checkpointer.restore(placement.abstract_state(abstract_state))
    step = placement.train_step(loss_fn, optimizer, labels, schedule, grad_accum_steps)
    state, metrics = step(state, placement.put_batch(host_batch))
    placement.fetch(metrics)                  # {name: float}
    placement.first_replica(state)            # the state as one copy, for checkpoints and export

`JitPlacement` compiles the step over a (data, fsdp) mesh with a sharding per
leaf; `PmapPlacement` replicates the state on every local device and splits
the batch on a new leading axis, adding gradients and loss sums with `psum`. Both
run the same `make_train_step`, so their losses agree (`tests/test_parallel.py`).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from pointvla_jax.training import sharding
from pointvla_jax.training.train_step import LossFn, make_eval_step, make_train_step

PMAP_AXIS = "devices"
MODES = ("jit", "pmap")


class JitPlacement:
    """The state sharded over a (data, fsdp) mesh by `sharding.state_shardings`; batches split over all devices."""

    mode = "jit"

    def __init__(self, mesh: Mesh, state_template, min_shard_bytes: int = 1 << 20):
        self.mesh = mesh
        self.state_shardings = sharding.state_shardings(state_template, mesh, min_shard_bytes)

    def put_state(self, state):
        return jax.device_put(state, self.state_shardings)

    def create_state(self, init_fn, *args):
        """`init_fn(*args)` (the train state) computed in its shardings: each device builds only its shards.

        `args` (host arrays, e.g. loaded params) enter already split as the state's params are.
        """
        params = self.state_shardings.params
        return jax.jit(init_fn, in_shardings=tuple(params for _ in args), out_shardings=self.state_shardings)(*args)

    def abstract_state(self, template):
        """ShapeDtypeStructs of `template` with the state shardings: a checkpoint restores straight into them."""
        return jax.tree_util.tree_map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), template,
                                      self.state_shardings)

    def first_replica(self, tree):
        return tree

    def put_batch(self, batch: dict) -> dict:
        """Host numpy rows of this process (B_local, ...) → global arrays split over the mesh."""
        return sharding.shard_batch(batch, self.mesh)

    def train_step(self, loss_fn: LossFn, optimizer, labels, learning_rate, grad_accum_steps: int = 1):
        step = make_train_step(loss_fn, optimizer, labels, learning_rate, grad_accum_steps)
        return jax.jit(step, in_shardings=(self.state_shardings, sharding.batch_sharding(self.mesh)),
                       out_shardings=(self.state_shardings, sharding.replicated(self.mesh)), donate_argnums=0)

    def eval_step(self, loss_fn: LossFn):
        """`eval_step(params, batch, rng) -> {name: LossTerm}`: sums and counts over the global batch."""
        return jax.jit(make_eval_step(loss_fn), in_shardings=(self.state_shardings.params,
                                                              sharding.batch_sharding(self.mesh),
                                                              sharding.replicated(self.mesh)))

    def fetch(self, metrics: dict) -> dict[str, float]:
        return {k: float(v) for k, v in jax.device_get(metrics).items()}


class PmapPlacement:
    """One copy of the state per local device (leading axis); batches (B, ...) → (devices, B / devices, ...)."""

    mode = "pmap"

    def __init__(self, devices=None):
        if jax.process_count() > 1:
            # pmap over one process's devices would average gradients within each process only.
            raise ValueError(f"config.parallel.mode='pmap' runs on one process, this job has {jax.process_count()}: "
                             "use --config.parallel.mode=jit (one program over the devices of every process)")
        self.devices = list(jax.local_devices() if devices is None else devices)

    def put_state(self, state):
        return replicate_for_pmap(state, self.devices)

    def create_state(self, init_fn, *args):
        """`init_fn(*args)` computed on every device at once (one copy each, as `put_state` leaves it)."""
        copies = np.arange(len(self.devices))
        return jax.pmap(lambda _, *a: init_fn(*a), in_axes=(0, *(None for _ in args)), devices=self.devices)(
            copies, *args)

    def abstract_state(self, template):
        """ShapeDtypeStructs of `template` on the first device: a checkpoint restores there, `put_state` copies it."""
        first = jax.sharding.SingleDeviceSharding(self.devices[0])
        return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=first), template)

    def first_replica(self, tree):
        return jax.tree_util.tree_map(lambda x: x[0], tree)

    def put_batch(self, batch: dict) -> dict:
        return split_for_pmap(batch, len(self.devices))

    def train_step(self, loss_fn: LossFn, optimizer, labels, learning_rate, grad_accum_steps: int = 1):
        step = make_train_step(loss_fn, optimizer, labels, learning_rate, grad_accum_steps, axis_name=PMAP_AXIS)
        return jax.pmap(step, axis_name=PMAP_AXIS, donate_argnums=0, devices=self.devices)

    def eval_step(self, loss_fn: LossFn):
        """`eval_step(params, batch, rng) -> {name: LossTerm}` summed over the devices, which share the rng."""
        return jax.pmap(make_eval_step(loss_fn, PMAP_AXIS), axis_name=PMAP_AXIS, in_axes=(0, 0, None),
                        devices=self.devices)

    def fetch(self, metrics: dict) -> dict[str, float]:
        return {k: float(v) for k, v in jax.device_get(self.first_replica(metrics)).items()}


Placement = JitPlacement | PmapPlacement


def make_placement(mode: str, mesh: Mesh, state_template) -> Placement:
    """The placement of `config.parallel.mode`: "jit" over `mesh`, or "pmap" over the local devices."""
    if mode == "jit":
        return JitPlacement(mesh, state_template)
    if mode == "pmap":
        return PmapPlacement()
    raise ValueError(f"config.parallel.mode must be one of {MODES}, got {mode!r}")


def replicate_for_pmap(tree, devices) -> Any:
    """One copy of every leaf per device, stacked on a new leading axis, as `pmap` takes a replicated state."""
    mesh = Mesh(np.asarray(devices), (PMAP_AXIS,))
    stacked = NamedSharding(mesh, PartitionSpec(PMAP_AXIS))
    return jax.tree_util.tree_map(
        lambda x: jax.device_put(np.broadcast_to(np.asarray(x), (len(devices), *np.shape(x))), stacked), tree)


def split_for_pmap(batch: dict, num_devices: int) -> dict:
    """(B, ...) host arrays → (devices, B / devices, ...)."""
    def split(x):
        x = np.asarray(x)
        if x.shape[0] % num_devices:
            raise ValueError(f"batch of {x.shape[0]} rows does not split over {num_devices} devices")
        return x.reshape(num_devices, x.shape[0] // num_devices, *x.shape[1:])
    return jax.tree_util.tree_map(split, batch)

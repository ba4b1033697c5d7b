"""One process of tests/test_distributed.py's exact check: the real jit step over a mesh spanning processes.

    JAX_COORDINATOR_ADDRESS=127.0.0.1:PORT JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=i \
        python tests/distributed_worker.py PROCESSOR_DIR OUT.json

Every process builds the same tiny policy, initial state and global batch (rows of different
reasoning lengths) from fixed seeds, feeds only its own rows to `sharding.shard_batch`, and
runs STEPS steps of the FSDP (fsdp=2) step over all global devices. Process 0 then runs the
same steps on one of its local devices with the whole global batch and writes both loss and
grad-norm sequences to OUT.json.
"""

import json
import sys

from pointvla_jax.training import distributed

distributed.initialize_from_environment()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from configs import tiny  # noqa: E402
from pointvla_jax.core.diffusion import dexvla_scheduler  # noqa: E402
from pointvla_jax.models.pointvla import init_pointvla, pointvla_loss_terms  # noqa: E402
from pointvla_jax.policy.batches import flatten_images, policy_batch  # noqa: E402
from pointvla_jax.training import sharding  # noqa: E402
from pointvla_jax.training.optimizer import make_optimizer  # noqa: E402
from pointvla_jax.training.parallel import JitPlacement  # noqa: E402
from pointvla_jax.training.policy_setup import make_freeze_labels, make_processor, policy_config  # noqa: E402
from pointvla_jax.training.train_step import init_train_state  # noqa: E402

STEPS, BATCH = 3, 8
REASONINGS = [b"", b"grasp", b"grasp the red box", b"", b"lift it up now", b"box", b"", b"grasp the box and lift it"]


def global_batch(processor, config, index: int) -> dict:
    rng = np.random.default_rng(index)
    expert = config.model.expert
    raw = dict(images={camera: rng.integers(0, 255, (BATCH, *size, 3), np.uint8)
                       for camera, size in config.processor.camera_sizes.items()},
               language_instruction=np.array([b"lift the red box"] * BATCH), reasoning=np.array(REASONINGS),
               state=rng.normal(size=(BATCH, expert.state_dim)).astype(np.float32),
               actions=rng.normal(size=(BATCH, expert.horizon, expert.action_dim)).astype(np.float32),
               is_pad=np.arange(expert.horizon)[None] >= rng.integers(4, expert.horizon + 1, (BATCH, 1)))
    return policy_batch(raw, processor, train=True, use_points=False)


def run(mesh, rows: slice, step_args: tuple, state, processor, config) -> tuple[list[float], list[float]]:
    placement = JitPlacement(mesh, state)
    step = placement.train_step(*step_args)
    state = placement.put_state(state)
    losses, norms = [], []
    for index in range(STEPS):
        batch = {k: np.asarray(v)[rows] for k, v in global_batch(processor, config, index).items()}
        state, metrics = step(state, placement.put_batch(batch))
        losses.append(float(metrics["loss"]))
        norms.append(float(metrics["grad_norm"]))
    return losses, norms


def main(processor_dir: str, out_path: str) -> None:
    config = tiny.get_config()
    # One LM layer and a 2-block expert: the check is of the step's layout over processes, which depth does not
    # change, and both processes compile two steps (multi-process and one device).
    config.model.vlm.text.num_hidden_layers = 1
    config.model.expert.depth, config.model.expert.inject_blocks = 2, ()
    processor = make_processor(config, processor_dir)
    policy = policy_config(config, processor)
    from pointvla_jax.models.pointvla import PointVLA

    model = PointVLA(policy)
    params = jax.device_get(jax.jit(init_pointvla, static_argnums=0)(policy, jax.random.PRNGKey(0)))
    labels = make_freeze_labels(config, params)
    optimizer = make_optimizer(labels, 1e-3)
    scheduler = dexvla_scheduler()
    loss_fn = lambda p, batch, keys: pointvla_loss_terms(model, p, flatten_images(batch), keys, scheduler)
    state = jax.device_get(init_train_state(params, optimizer, 0))
    step_args = (loss_fn, optimizer, labels, 1e-3)

    mesh = sharding.make_mesh(fsdp=2)
    local_rows = BATCH // jax.process_count()
    own = slice(jax.process_index() * local_rows, (jax.process_index() + 1) * local_rows)
    multi = run(mesh, own, step_args, state, processor, config)
    if jax.process_index() == 0:  # the reference involves no other process: process 1 would repeat its numbers
        one = sharding.make_mesh(devices=jax.local_devices()[:1])
        single = run(one, slice(None), step_args, state, processor, config)
        with open(out_path, "w") as handle:
            json.dump(dict(devices=jax.device_count(), processes=jax.process_count(), multi=multi, single=single),
                      handle)


if __name__ == "__main__":
    main(*sys.argv[1:])

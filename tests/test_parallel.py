"""The same train step on 1 device, 8-device data parallel, FSDP, pmap and with gradient accumulation."""

import jax
import numpy as np
import pytest
from policy_helpers import random_policy

from configs.tiny import get_config
from pointvla_jax.data import synthetic
from pointvla_jax.diffusion import dexvla_scheduler
from pointvla_jax.models.pointvla import pointvla_loss
from pointvla_jax.training import sharding
from pointvla_jax.training.batches import flatten_images, policy_batch
from pointvla_jax.training.optimizer import freeze_labels, make_optimizer
from pointvla_jax.training.parallel import JitPlacement, PmapPlacement, make_placement
from pointvla_jax.training.train_step import diffusion_inputs, init_train_state

BATCH = 8


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    config = get_config()
    processor_dir = str(tmp_path_factory.mktemp("processor"))
    config.processor.path = processor_dir
    processor, model, params = random_policy(config, processor_dir)
    horizon = model.config.expert.horizon
    episodes = list(synthetic.synthetic_episodes(BATCH, steps=horizon, num_points=64, seed=1))
    raw = dict(images={cam: np.stack([e["images"][cam][0] for e in episodes]) for cam in synthetic.CAMERAS},
               language_instruction=np.array([synthetic.INSTRUCTION] * BATCH, object),
               reasoning=np.array([synthetic.REASONING] * BATCH, object),
               state=np.stack([e["state"][0] for e in episodes]), actions=np.stack([e["action"] for e in episodes]),
               is_pad=np.zeros((BATCH, horizon), bool), point_cloud=np.stack([e["point_cloud"][0] for e in episodes]),
               point_mask=np.ones((BATCH, 64), bool))
    raw["is_pad"][:, horizon - 3:] = True
    batches = []
    for step in range(2):
        batch = policy_batch(raw, processor, train=True, use_points=True)
        batch.update(jax.device_get(diffusion_inputs(jax.random.PRNGKey(7), step, BATCH, horizon, 14, 100)))
        batches.append(batch)
    labels = freeze_labels(params)
    optimizer = make_optimizer(labels, learning_rate=1e-3, clip_grad_norm=1.0)
    scheduler = dexvla_scheduler()
    loss_fn = lambda p, b: pointvla_loss(model, p, None, flatten_images(b), scheduler)
    return dict(model=model, params=params, labels=labels, optimizer=optimizer, loss_fn=loss_fn, batches=batches)


def fresh_state(setup):
    """A train state owning its buffers (the compiled steps donate theirs)."""
    params = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), setup["params"])
    return init_train_state(params, setup["optimizer"], seed=0)


def run(setup, placement, grad_accum_steps=1):
    """Two steps through `placement` as the training loop drives it: (losses, params of one replica)."""
    state = placement.put_state(fresh_state(setup))
    step = placement.train_step(setup["loss_fn"], setup["optimizer"], setup["labels"], 1e-3, grad_accum_steps)
    losses = []
    for batch in setup["batches"]:
        state, metrics = step(state, placement.put_batch(batch))
        losses.append(placement.fetch(metrics)["loss"])
    return losses, jax.tree_util.tree_map(np.asarray, jax.device_get(placement.first_replica(state).params))


def run_jit(setup, mesh, grad_accum_steps=1, min_shard_bytes=1 << 20):
    return run(setup, JitPlacement(mesh, fresh_state(setup), min_shard_bytes), grad_accum_steps)


@pytest.fixture(scope="module")
def single_device(setup):
    return run_jit(setup, sharding.make_mesh(devices=jax.devices()[:1]))


def assert_same_run(run, reference):
    np.testing.assert_allclose(run[0], reference[0], rtol=1e-5, atol=1e-6)
    # Adam divides by sqrt(v): a gradient near zero turns float-rounding differences into
    # update differences up to ~lr; 1e-4 is a tenth of one step at lr 1e-3.
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-4), run[1], reference[1])


def test_data_parallel_matches_single_device(setup, single_device):
    assert_same_run(run_jit(setup, sharding.make_mesh()), single_device)


def test_fsdp_matches_single_device(setup, single_device):
    mesh = sharding.make_mesh(fsdp=4)
    run = run_jit(setup, mesh, min_shard_bytes=1024)
    assert_same_run(run, single_device)


def test_pmap_matches_single_device(setup, single_device):
    assert_same_run(run(setup, PmapPlacement(jax.local_devices())), single_device)


def test_unknown_parallel_mode_is_an_error(setup):
    with pytest.raises(ValueError, match="parallel.mode must be one of"):
        make_placement("shard_map", sharding.make_mesh(), fresh_state(setup))


def test_gradient_accumulation_matches_one_big_batch(setup, single_device):
    assert_same_run(run_jit(setup, sharding.make_mesh(devices=jax.devices()[:1]), grad_accum_steps=2),
                    single_device)


def test_losses_decrease_over_steps(single_device):
    assert single_device[0][1] < single_device[0][0]

"""The same train step on 1 device, 8-device data parallel, FSDP, pmap with gradient accumulation and jit with it.

The rows differ in reasoning length (so in labelled tokens) and in `is_pad`: every layout must give
the loss and gradient norm of the global-batch means, which a mean of per-device or per-micro-batch
means would not (`test_loss_is_the_global_mean`).
"""

import jax
import numpy as np
import pytest
from policy_helpers import random_policy, shallow_tiny_config, synthetic_raw_batch

from pointvla_jax.core.diffusion import dexvla_scheduler, training_draws
from pointvla_jax.models.pointvla import pointvla_loss, pointvla_loss_terms
from pointvla_jax.policy.batches import flatten_images, policy_batch
from pointvla_jax.training import sharding
from pointvla_jax.training.optimizer import freeze_labels, make_optimizer
from pointvla_jax.training.parallel import JitPlacement, PmapPlacement, make_placement
from pointvla_jax.training.train_step import init_train_state, row_keys

BATCH = 8
# Reasoning of 0 to 7 words: rows of one device or micro-batch count other numbers of labelled tokens.
REASONINGS = ["", "The red box is on the table.", "The", "The red box", "", "The red box is on the", "red",
              "The red box is"]
VALID_STEPS = [10, 7, 10, 3, 9, 10, 5, 8]  # the chunk's unpadded steps per row


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    config = shallow_tiny_config()
    processor_dir = str(tmp_path_factory.mktemp("processor"))
    config.processor.path = processor_dir
    processor, model, params = random_policy(config, processor_dir)
    horizon = model.config.expert.horizon
    is_pad = np.arange(horizon)[None] >= np.minimum(VALID_STEPS, horizon)[:, None]
    raw = synthetic_raw_batch(BATCH, horizon, REASONINGS, is_pad)
    batches = [policy_batch(raw, processor, train=True, use_points=True) for _ in range(2)]
    labels = freeze_labels(params)
    optimizer = make_optimizer(labels, learning_rate=1e-3, clip_grad_norm=1.0)
    scheduler = dexvla_scheduler()
    loss_fn = lambda p, b, keys: pointvla_loss_terms(model, p, flatten_images(b), keys, scheduler)
    return dict(params=params, labels=labels, optimizer=optimizer, loss_fn=loss_fn, batches=batches, model=model,
                scheduler=scheduler)


def fresh_state(setup):
    """A train state owning its buffers (the compiled steps donate theirs)."""
    params = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), setup["params"])
    return init_train_state(params, setup["optimizer"], seed=0)


def run(setup, placement, grad_accum_steps=1):
    """Two steps through `placement` as the training loop drives it: (metrics of each step, params of one replica)."""
    state = placement.put_state(fresh_state(setup))
    step = placement.train_step(setup["loss_fn"], setup["optimizer"], setup["labels"], 1e-3, grad_accum_steps)
    metrics = []
    for batch in setup["batches"]:
        state, step_metrics = step(state, placement.put_batch(batch))
        metrics.append(placement.fetch(step_metrics))
    return metrics, jax.tree_util.tree_map(np.asarray, jax.device_get(placement.first_replica(state).params))


def run_jit(setup, mesh, grad_accum_steps=1, min_shard_bytes=1 << 20):
    return run(setup, JitPlacement(mesh, fresh_state(setup), min_shard_bytes), grad_accum_steps)


@pytest.fixture(scope="module")
def single_device(setup):
    return run_jit(setup, sharding.make_mesh(devices=jax.devices()[:1]))


def assert_same_run(run, reference):
    for key in ("loss", "action_loss", "llm_loss", "grad_norm"):
        np.testing.assert_allclose([m[key] for m in run[0]], [m[key] for m in reference[0]], rtol=1e-5, atol=1e-6,
                                   err_msg=key)
    # Adam divides by sqrt(v): a gradient near zero turns float-rounding differences into
    # update differences up to ~lr; 1e-4 is a tenth of one step at lr 1e-3.
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-4), run[1], reference[1])


def test_loss_is_the_global_mean(setup, single_device):
    """The step's first losses are the means over every labelled token and chunk element of the batch, which the
    mean of per-row means (what one row per device or micro-batch averaged before) is not."""
    model, batch, scheduler = setup["model"], flatten_images(setup["batches"][0]), setup["scheduler"]
    keys = row_keys(jax.random.fold_in(jax.random.PRNGKey(0), 0), BATCH)
    noise, timesteps = training_draws(keys, *batch["actions"].shape[1:], scheduler.num_train_timesteps)
    whole = dict(batch, noise=noise, timesteps=timesteps)

    @jax.jit
    def reference(params, b):
        noisy = scheduler.add_noise(b["actions"], b["noise"], b["timesteps"])
        _, logits = model.apply({"params": params}, b["input_ids"], b["attention_mask"], b["pixel_values"],
                                b["image_grid_thw"], b["labels"], noisy, b["timesteps"], b["state"], b["points"],
                                b["points_mask"])
        return pointvla_loss(model, params, None, b, scheduler)[1], jax.nn.log_softmax(logits[:, :-1], axis=-1)

    metrics, log_probs = jax.device_get(reference(setup["params"], whole))
    for key in ("loss", "action_loss", "llm_loss"):
        np.testing.assert_allclose(single_device[0][0][key], metrics[key], rtol=1e-5, err_msg=key)
    targets = np.asarray(batch["labels"])[:, 1:]
    labelled = targets != -100
    token_losses = -np.take_along_axis(log_probs, np.where(labelled, targets, 0)[..., None], -1)[..., 0] * labelled
    np.testing.assert_allclose(token_losses.sum() / labelled.sum(), metrics["llm_loss"], rtol=1e-5)
    assert len(set(labelled.sum(axis=1))) > 4  # rows count different numbers of tokens ...
    mean_of_row_means = np.mean(token_losses.sum(axis=1) / labelled.sum(axis=1))
    assert abs(mean_of_row_means - metrics["llm_loss"]) > 1e-3 * metrics["llm_loss"]  # ... so the means differ


def test_data_parallel_matches_single_device(setup, single_device):
    assert_same_run(run_jit(setup, sharding.make_mesh()), single_device)


def test_fsdp_matches_single_device(setup, single_device):
    mesh = sharding.make_mesh(fsdp=4)
    run = run_jit(setup, mesh, min_shard_bytes=1024)
    assert_same_run(run, single_device)


def test_pmap_with_accumulation_matches_single_device(setup, single_device):
    """4 devices x 2 micro-batches of one row each: the counts of eight parts added before dividing. (pmap without
    accumulation: test_training's two-device run of train.py.)"""
    assert_same_run(run(setup, PmapPlacement(jax.local_devices()[:4]), grad_accum_steps=2), single_device)


def test_unknown_parallel_mode_is_an_error(setup):
    with pytest.raises(ValueError, match="parallel.mode must be one of"):
        make_placement("shard_map", sharding.make_mesh(), fresh_state(setup))


def test_gradient_accumulation_matches_one_big_batch(setup, single_device):
    assert_same_run(run_jit(setup, sharding.make_mesh(devices=jax.devices()[:1]), grad_accum_steps=2),
                    single_device)


def test_losses_decrease_over_steps(single_device):
    assert single_device[0][1]["loss"] < single_device[0][0]["loss"]


def test_state_is_created_in_its_shardings(setup):
    """The random init and the Adam moments computed sharded (each device its own shards), with the values of the
    unsharded init."""
    from pointvla_jax.training.initial_state import random_params, training_setup

    model = setup["model"]
    built = training_setup(shallow_tiny_config(), model, random_params(model.config, jax.random.PRNGKey(0)))
    placement = JitPlacement(sharding.make_mesh(fsdp=4), built.abstract_state, min_shard_bytes=1024)
    state = placement.create_state(built.init_state)
    leaves, shardings = jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(placement.state_shardings)
    assert all(leaf.sharding == want for leaf, want in zip(leaves, shardings))
    split = [leaf for leaf in leaves if leaf.addressable_shards[0].data.shape != leaf.shape]
    assert len(split) > len(leaves) // 4  # the large leaves exist only in shards
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(np.asarray(a), b, rtol=1e-6, atol=1e-7),
                           state.params, setup["params"])

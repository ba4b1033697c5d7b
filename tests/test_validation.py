"""Validation losses are one mean over all validation batches, weighted by their counted elements."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from pointvla_jax.core.losses import LossTerm
from pointvla_jax.training import sharding
from pointvla_jax.training.loop import validation_metrics
from pointvla_jax.training.parallel import JitPlacement, PmapPlacement
from pointvla_jax.training.train_step import init_train_state

ROWS, TOKENS, FEATURES = 8, 6, 3
AUX_WEIGHT = 0.5


def loss_fn(params, batch, keys):
    """mse: masked mean over tokens; aux: mean over rows, plus a little of each row's key-drawn noise."""
    prediction = batch["x"] @ params["w"]  # (B, T)
    mask = batch["mask"].astype(jnp.float32)
    noise = jax.vmap(lambda key: jax.random.normal(key, ()))(keys)
    return {"mse": LossTerm(jnp.sum(mask * prediction ** 2), jnp.sum(mask)),
            "aux": LossTerm(jnp.sum(prediction[:, 0] + 0.01 * noise), jnp.float32(prediction.shape[0]), AUX_WEIGHT)}


@pytest.fixture(scope="module")
def params():
    return {"w": jnp.asarray([0.5, -1.0, 2.0], jnp.float32)}


@pytest.fixture(scope="module")
def batches():
    """Two batches whose token counts differ a lot: 41 labelled tokens, then 9."""
    rng = np.random.default_rng(0)
    lengths = ([6, 6, 5, 6, 4, 6, 2, 6], [1, 2, 1, 1, 1, 1, 1, 1])
    made = []
    for row_lengths in lengths:
        mask = np.arange(TOKENS)[None, :] < np.asarray(row_lengths)[:, None]
        made.append({"x": rng.normal(size=(ROWS, TOKENS, FEATURES)).astype(np.float32), "mask": mask})
    return made


def pooled_mse(params, batches):
    squares = [((b["x"] @ np.asarray(params["w"])) ** 2)[b["mask"]] for b in batches]
    return float(np.concatenate(squares).mean()), float(np.mean([s.mean() for s in squares]))


def state_template(params):
    return jax.eval_shape(lambda: init_train_state(params, optax.sgd(0.1), 0))


@pytest.mark.parametrize("layout", ["jit", "pmap"])
def test_validation_is_the_pooled_mean_not_the_mean_of_batch_means(layout, params, batches):
    if layout == "jit":
        placement = JitPlacement(sharding.make_mesh(), state_template(params))
        device_params = jax.device_put(params, placement.state_shardings.params)
    else:
        placement = PmapPlacement(jax.devices()[:2])
        device_params = placement.put_state(params)
    eval_fn = placement.eval_step(loss_fn)
    metrics = validation_metrics(eval_fn, device_params, (placement.put_batch(b) for b in batches), placement, 1)

    pooled, mean_of_means = pooled_mse(params, batches)
    assert abs(pooled - mean_of_means) > 0.1 * pooled  # the two batches really weigh differently
    np.testing.assert_allclose(metrics["mse"], pooled, rtol=1e-5)
    rows = [(b["x"][:, 0] @ np.asarray(params["w"])) for b in batches]
    np.testing.assert_allclose(metrics["aux"], np.concatenate(rows).mean(), atol=0.01 * 3)
    np.testing.assert_allclose(metrics["loss"], metrics["mse"] + AUX_WEIGHT * metrics["aux"], rtol=1e-6)


def test_same_keys_at_every_evaluation_and_nothing_for_no_batches(params, batches):
    placement = JitPlacement(sharding.make_mesh(), state_template(params))
    device_params = jax.device_put(params, placement.state_shardings.params)
    eval_fn = placement.eval_step(loss_fn)
    first, again = (validation_metrics(eval_fn, device_params, (placement.put_batch(b) for b in batches),
                                       placement, 7) for _ in range(2))
    assert first == again
    assert validation_metrics(eval_fn, device_params, iter(()), placement, 7) == {}

"""PointVLA's freeze: frozen leaves never move, the point branch and final layer learn."""


import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from pointvla_jax.core.diffusion import dexvla_scheduler, masked_epsilon_mse
from pointvla_jax.models.scaledp import ScaleDP
from pointvla_jax.training.optimizer import (
    FROZEN,
    TRAINABLE,
    count_parameters,
    freeze_labels,
    learning_rate_schedule,
    make_optimizer,
    param_paths,
    pointvla_freeze_labels,
    stop_gradient_frozen,
)


@pytest.fixture(scope="module")
def overfit_run(tiny_point_config, tiny_point_params):
    model, scheduler = ScaleDP(tiny_point_config), dexvla_scheduler()
    labels = pointvla_freeze_labels(tiny_point_params)
    optimizer = make_optimizer(labels, learning_rate=3e-3, clip_grad_norm=1.0)
    rng = np.random.default_rng(0)
    batch = dict(actions=np.tanh(rng.normal(size=(4, 10, 14))).astype(np.float32),
                 cond=rng.normal(size=(4, 48)).astype(np.float32), state=rng.normal(size=(4, 14)).astype(np.float32),
                 points=rng.uniform(-1, 1, size=(4, 64, 3)).astype(np.float32),
                 noise=rng.normal(size=(4, 10, 14)).astype(np.float32),
                 t=np.array([5, 30, 60, 90], np.int32), is_pad=np.zeros((4, 10), bool))
    batch["is_pad"][0, 7:] = True

    def loss_fn(params):
        params = stop_gradient_frozen(params, labels)
        noisy = scheduler.add_noise(batch["actions"], batch["noise"], batch["t"])
        eps = model.apply({"params": params}, noisy, batch["t"], batch["cond"], batch["state"], batch["points"])
        return masked_epsilon_mse(eps, batch["noise"], batch["is_pad"])

    @jax.jit
    def train_step(params, opt_state):
        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, grads

    params, opt_state = tiny_point_params, optimizer.init(tiny_point_params)
    initial_state = opt_state
    losses, first_grads = [], None
    for _ in range(40):
        params, opt_state, loss, grads = train_step(params, opt_state)
        first_grads = grads if first_grads is None else first_grads
        losses.append(float(loss))
    return dict(labels=labels, params=params, losses=losses, grads=first_grads, opt_state=initial_state)


def test_frozen_leaves_unchanged_bit_for_bit(overfit_run, tiny_point_params):
    flat_labels = jax.tree_util.tree_leaves(overfit_run["labels"])
    before = jax.tree_util.tree_leaves(tiny_point_params)
    after = jax.tree_util.tree_leaves(overfit_run["params"])
    paths = jax.tree_util.tree_leaves(param_paths(tiny_point_params))
    for path, label, old, new in zip(paths, flat_labels, before, after):
        if label == FROZEN:
            np.testing.assert_array_equal(np.asarray(old), np.asarray(new), err_msg=path)


def test_point_branch_and_final_layer_learn(overfit_run, tiny_point_params):
    changed = lambda tree_a, tree_b: any(not np.array_equal(a, b) for a, b in zip(
        jax.tree_util.tree_leaves(tree_a), jax.tree_util.tree_leaves(tree_b)))
    new = overfit_run["params"]
    for name in ("point_encoder", "point_proj", "blocks_1", "blocks_2"):
        assert changed(new["injector"][name], tiny_point_params["injector"][name]), name
    assert changed(new["final_layer"], tiny_point_params["final_layer"])
    assert overfit_run["losses"][-1] < 0.7 * overfit_run["losses"][0], overfit_run["losses"]


def test_stop_gradient_zeroes_frozen_gradients(overfit_run):
    for grad, label in zip(jax.tree_util.tree_leaves(overfit_run["grads"]),
                           jax.tree_util.tree_leaves(overfit_run["labels"])):
        if label == FROZEN:
            assert not np.any(np.asarray(grad))


def test_optimizer_state_holds_moments_only_for_trainable_leaves(overfit_run, tiny_point_params):
    counts = count_parameters(tiny_point_params, overfit_run["labels"])
    state_sizes = sum(np.size(x) for x in jax.tree_util.tree_leaves(overfit_run["opt_state"]) if np.ndim(x) > 0)
    assert state_sizes == 2 * counts[TRAINABLE]  # Adam's mu and nu
    assert counts[FROZEN] > counts[TRAINABLE] > 0


def test_labels_from_patterns(tiny_point_params):
    labels = pointvla_freeze_labels(tiny_point_params)
    assert labels["blocks_0"]["attn"]["qkv"]["kernel"] == FROZEN
    assert labels["pos_embed"] == FROZEN
    assert labels["final_layer"]["linear"]["kernel"] == TRAINABLE
    assert labels["injector"]["point_encoder"]["conv_in"]["bias"] == TRAINABLE
    nested = {"vlm": {"w": np.zeros(2)}, "expert": tiny_point_params}
    nested_labels = pointvla_freeze_labels(nested, expert_prefix="expert")
    assert nested_labels["vlm"]["w"] == TRAINABLE
    assert nested_labels["expert"]["blocks_3"]["mlp"]["fc1"]["bias"] == FROZEN
    assert nested_labels["expert"]["injector"]["point_proj"]["kernel"] == TRAINABLE
    with pytest.raises(ValueError, match="matches no parameter"):
        freeze_labels(tiny_point_params, frozen=["block_*"])


def test_weight_decay_only_on_kernels():
    params = {"dense": {"kernel": jnp.ones((2, 2)), "bias": jnp.ones((2,))}, "pos_embed": jnp.ones((1, 2))}
    labels = freeze_labels(params)
    optimizer = make_optimizer(labels, learning_rate=1.0, weight_decay=0.5)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    updates, _ = optimizer.update(zeros, optimizer.init(params), params)
    np.testing.assert_allclose(updates["dense"]["kernel"], -0.5)
    np.testing.assert_array_equal(updates["dense"]["bias"], 0.0)
    np.testing.assert_array_equal(updates["pos_embed"], 0.0)


def test_learning_rate_schedule():
    schedule = learning_rate_schedule(1e-3, total_steps=110, warmup_steps=10, decay="cosine")
    np.testing.assert_allclose([schedule(0), schedule(10), schedule(110)], [0.0, 1e-3, 0.0], atol=1e-9)
    assert float(learning_rate_schedule(2e-5, 100, decay="constant")(57)) == pytest.approx(2e-5)
    with pytest.raises(ValueError, match="learning-rate decay"):
        learning_rate_schedule(1e-3, 10, decay="step")

"""The point injector: exact 2D behaviour at init, per-sample masking, input validation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jitted_expert

from pointvla_jax.action_sampling import sample_action_chunk
from pointvla_jax.models.scaledp import ScaleDP, ScaleDPConfig


def batch_inputs(batch=3, num_points=64, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(batch, 10, 14)).astype(np.float32), rng.integers(0, 100, batch).astype(np.int32),
            rng.normal(size=(batch, 48)).astype(np.float32), rng.normal(size=(batch, 14)).astype(np.float32),
            rng.uniform(-1, 1, size=(batch, num_points, 3)).astype(np.float32))


def vanilla_part(params):
    return {k: v for k, v in params.items() if k != "injector"}


def perturbed(params, seed=0):
    """The injector with non-zero adapter outputs, as after some training."""
    out = dict(params)
    key = jax.random.PRNGKey(seed)
    out["injector"] = jax.tree_util.tree_map(
        lambda x: x + 0.1 * jax.random.normal(key, x.shape, x.dtype), params["injector"])
    return out


def test_parameter_tree_is_vanilla_plus_injector(tiny_point_params, tiny_config):
    from pointvla_jax.models.scaledp import init_scaledp

    vanilla = init_scaledp(tiny_config, jax.random.PRNGKey(0))
    assert jax.tree_util.tree_structure(vanilla) == jax.tree_util.tree_structure(vanilla_part(tiny_point_params))
    assert set(tiny_point_params["injector"]) == {"point_encoder", "point_proj", "blocks_1", "blocks_2"}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pointvla_at_init_equals_vanilla_bit_for_bit(tiny_point_params, tiny_point_config, tiny_config, seed):
    noisy, t, cond, state, points = batch_inputs(seed=seed)
    points = points * 10 ** seed  # any points, any scale
    with_points = jitted_expert(tiny_point_config)(tiny_point_params, noisy, t, cond, state, points)
    without = jitted_expert(tiny_config)(vanilla_part(tiny_point_params), noisy, t, cond, state)
    np.testing.assert_array_equal(np.asarray(with_points), np.asarray(without))


def test_sampled_chunks_at_init_equal_vanilla_bit_for_bit(tiny_point_params, tiny_point_config, tiny_config):
    _, _, cond, state, points = batch_inputs(batch=2)
    key = jax.random.PRNGKey(3)
    ours = sample_action_chunk(tiny_point_config, tiny_point_params, key, cond, state, points)
    vanilla = sample_action_chunk(tiny_config, vanilla_part(tiny_point_params), key, cond, state)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(vanilla))


def test_trained_injector_changes_output_only_where_points_exist(tiny_point_params, tiny_point_config, tiny_config):
    noisy, t, cond, state, points = batch_inputs()
    params = perturbed(tiny_point_params)
    mask = np.ones(points.shape[:2], bool)
    mask[1] = False  # sample 1 is a 2D-only sample
    out = jitted_expert(tiny_point_config)(params, noisy, t, cond, state, points, mask)
    vanilla = jitted_expert(tiny_config)(vanilla_part(params), noisy, t, cond, state)
    np.testing.assert_array_equal(np.asarray(out[1]), np.asarray(vanilla[1]))
    assert float(jnp.abs(out[0] - vanilla[0]).max()) > 1e-4
    moved = np.asarray(points).copy()
    moved[0, :, 2] += 0.5  # raise the scene: the action prediction must see it
    out_moved = jitted_expert(tiny_point_config)(params, noisy, t, cond, state, moved, mask)
    assert float(jnp.abs(out_moved[0] - out[0]).max()) > 1e-5


def test_constant_point_input_keeps_the_injector_but_reads_no_scene(tiny_point_params, tiny_point_config,
                                                                     tiny_config):
    """point_input="constant", the equal-capacity control: the same parameters add to the same blocks, but
    every cloud reads as one point at the origin (and a sample without valid points still gets nothing)."""
    constant = dataclasses.replace(tiny_point_config, point_input="constant")
    noisy, t, cond, state, points = batch_inputs()
    params = perturbed(tiny_point_params)
    mask = np.ones(points.shape[:2], bool)
    mask[1] = False
    out = jitted_expert(constant)(params, noisy, t, cond, state, points, mask)
    moved = points.copy()
    moved[:, :, 2] += 0.5
    np.testing.assert_array_equal(np.asarray(jitted_expert(constant)(params, noisy, t, cond, state, moved, mask)),
                                  np.asarray(out))
    origin = np.zeros((3, 1, 3), np.float32)
    at_origin = jitted_expert(tiny_point_config)(params, noisy, t, cond, state, origin, None)
    np.testing.assert_allclose(np.asarray(out)[[0, 2]], np.asarray(at_origin)[[0, 2]], rtol=0, atol=1e-6)
    vanilla = jitted_expert(tiny_config)(vanilla_part(params), noisy, t, cond, state)
    np.testing.assert_array_equal(np.asarray(out[1]), np.asarray(vanilla[1]))
    assert float(jnp.abs(out[0] - vanilla[0]).max()) > 1e-4


def test_bad_inputs_raise_clear_errors(tiny_point_params, tiny_point_config, tiny_config):
    noisy, t, cond, state, points = batch_inputs()
    model = ScaleDP(tiny_point_config)
    variables = {"params": tiny_point_params}
    with pytest.raises(ValueError, match="pass `points`"):
        model.apply(variables, noisy, t, cond, state)
    with pytest.raises(ValueError, match="no point branch"):
        ScaleDP(tiny_config).apply({"params": vanilla_part(tiny_point_params)}, noisy, t, cond, state, points)
    with pytest.raises(ValueError, match="noisy_actions has shape"):
        model.apply(variables, noisy[:, :5], t, cond, state, points)
    with pytest.raises(ValueError, match="state has shape"):
        model.apply(variables, noisy, t, cond, state[:, :7], points)
    with pytest.raises(ValueError, match="timesteps must be integers"):
        model.apply(variables, noisy, t.astype(np.float32), cond, state, points)
    with pytest.raises(ValueError, match="6 channels"):
        model.apply(variables, noisy, t, cond, state, np.zeros((3, 8, 6), np.float32))
    bad = points.copy()
    bad[2, 5] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        model.apply(variables, noisy, t, cond, state, bad)
    with pytest.raises(ValueError, match="non-finite"):
        sample_action_chunk(tiny_point_config, tiny_point_params, jax.random.PRNGKey(0), cond, state, bad)
    for name, value in (("cond", cond), ("state", state)):
        nan = np.array(value, copy=True)
        nan[1, 0] = np.nan
        inputs = dict(cond=cond, state=state) | {name: nan}
        with pytest.raises(ValueError, match=rf"{name} is non-finite \(NaN or inf\) in rows \[1\]"):
            sample_action_chunk(tiny_point_config, tiny_point_params, jax.random.PRNGKey(0), inputs["cond"],
                                inputs["state"], points)
    with pytest.raises(ValueError, match="empty point cloud"):
        model.apply(variables, noisy, t, cond, state, np.zeros((3, 0, 3), np.float32))
    with pytest.raises(ValueError, match=r"points: expected a batch of clouds \(B, N, C\), got shape \(64, 3\)"):
        sample_action_chunk(tiny_point_config, tiny_point_params, jax.random.PRNGKey(0), cond, state, points[0])
    with pytest.raises(ValueError, match=r"disagree on the batch size: cond \(3, 48\), state \(3, 14\), points \(1,"):
        sample_action_chunk(tiny_point_config, tiny_point_params, jax.random.PRNGKey(0), cond, state, points[:1])


def test_config_errors():
    with pytest.raises(ValueError, match="both injected and skipped"):
        ScaleDPConfig(depth=4, width=64, num_heads=4, inject_blocks=(1,), skip_blocks=(1,))
    with pytest.raises(ValueError, match="outside the expert's blocks"):
        ScaleDPConfig(depth=4, width=64, num_heads=4, inject_blocks=(4,))
    with pytest.raises(ValueError, match="lists a block twice"):
        ScaleDPConfig(depth=4, width=64, num_heads=4, inject_blocks=(1, 1))
    with pytest.raises(ValueError, match="not divisible"):
        ScaleDPConfig(depth=4, width=60, num_heads=8)
    with pytest.raises(ValueError, match="point_dim"):
        ScaleDPConfig(depth=4, width=64, num_heads=4, point_dim=4)
    with pytest.raises(ValueError, match=r"point_input must be one of \('cloud', 'constant'\), got 'zeros'"):
        ScaleDPConfig(depth=4, width=64, num_heads=4, point_input="zeros")


def test_injector_is_small_next_to_scaledp_h():
    """Five injected blocks add a few percent of ScaleDP_H's parameters (shapes only; nothing allocated)."""
    from pointvla_jax.models.scaledp import init_scaledp
    from pointvla_jax.training.optimizer import count_parameters

    config = ScaleDPConfig.named("ScaleDP_H", inject_blocks=(11, 12, 13, 14, 15))
    shapes = jax.eval_shape(lambda: init_scaledp(config, jax.random.PRNGKey(0)))
    injector = count_parameters(shapes["injector"])["total"]
    vanilla = count_parameters(vanilla_part(shapes))["total"]
    assert 0.9e9 < vanilla < 1.1e9
    assert injector / vanilla < 0.05

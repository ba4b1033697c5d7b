"""The expert's from-scratch initialisation is DexVLA's `ScaleDP.initialize_weights` (DiT's adaLN-Zero)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jitted_expert

from pointvla_jax.models.scaledp import ScaleDP, ScaleDPBlock, init_scaledp


@pytest.fixture(scope="module")
def params(tiny_point_config):
    return init_scaledp(tiny_point_config, jax.random.PRNGKey(3))


def test_modulations_and_final_layer_start_at_zero(params, tiny_point_config):
    for index in range(tiny_point_config.depth):
        modulation = params[f"blocks_{index}"]["adaLN_modulation"]
        assert not np.any(modulation["kernel"]) and not np.any(modulation["bias"]), index
    final = params["final_layer"]
    for layer in ("adaLN_modulation", "linear"):
        assert not np.any(final[layer]["kernel"]) and not np.any(final[layer]["bias"]), layer


def test_every_block_is_the_identity_at_init(params, tiny_point_config):
    width = tiny_point_config.width
    block = ScaleDPBlock(width, tiny_point_config.num_heads, tiny_point_config.mlp_ratio)
    x = jax.random.normal(jax.random.PRNGKey(0), (2, tiny_point_config.horizon, width))
    c = jax.random.normal(jax.random.PRNGKey(1), (2, width))
    for index in range(tiny_point_config.depth):
        variables = {"params": params[f"blocks_{index}"]}
        modulation = block.apply(variables, c, method=ScaleDPBlock.modulation)
        np.testing.assert_array_equal(block.apply(variables, x, modulation), x)


def test_untrained_expert_predicts_zero_noise_but_its_output_layer_learns(params, tiny_point_config):
    cfg = tiny_point_config
    keys = jax.random.split(jax.random.PRNGKey(2), 5)
    inputs = (jax.random.normal(keys[0], (2, cfg.horizon, cfg.action_dim)), jnp.array([3, 70], jnp.int32),
              jax.random.normal(keys[1], (2, cfg.cond_dim)), jax.random.normal(keys[2], (2, cfg.state_dim)),
              jax.random.normal(keys[3], (2, 16, cfg.point_dim)))
    model = ScaleDP(cfg)
    np.testing.assert_array_equal(jitted_expert(cfg)(params, *inputs), 0.0)
    noise = jax.random.normal(keys[4], (2, cfg.horizon, cfg.action_dim))
    # Under jit: one compile instead of one per operation (eager, the test took 23 s on the 2 shared cores).
    grads = jax.jit(jax.grad(lambda p: jnp.mean((model.apply({"params": p}, *inputs) - noise) ** 2)))(params)
    # adaLN-Zero: only the zero output layer gets a gradient on the first step; it then opens the rest.
    assert np.abs(grads["final_layer"]["linear"]["kernel"]).max() > 1e-3
    assert not np.any(grads["blocks_0"]["attn"]["qkv"]["kernel"])


def test_weights_follow_dit(params, tiny_point_config):
    def xavier_limit(kernel):
        fan_in, fan_out = kernel.shape
        return np.sqrt(6.0 / (fan_in + fan_out))

    xavier = [params["x_embedder"]["kernel"], params["blocks_0"]["attn"]["qkv"]["kernel"],
              params["blocks_1"]["attn"]["proj"]["kernel"], params["blocks_2"]["mlp"]["fc1"]["kernel"],
              params["blocks_3"]["mlp"]["fc2"]["kernel"], params["combine"]["fc_0"]["kernel"],
              params["combine"]["fc_2"]["kernel"]]
    for kernel in xavier:
        kernel = np.asarray(kernel)
        limit = xavier_limit(kernel)
        assert np.abs(kernel).max() <= limit
        np.testing.assert_allclose(kernel.std(), limit / np.sqrt(3.0), rtol=0.1)  # uniform(-l, l) has std l/√3
    for normal in (params["pos_embed"], params["cond_obs_emb"]["kernel"], params["t_embedder"]["fc_0"]["kernel"],
                   params["t_embedder"]["fc_1"]["kernel"]):
        np.testing.assert_allclose(np.std(normal), 0.02, rtol=0.1)
    expert_biases = [leaf for path, leaf in jax.tree_util.tree_leaves_with_path(params)
                     if path[-1].key == "bias" and path[0].key != "injector"]
    assert expert_biases and not any(np.any(bias) for bias in expert_biases)
    # The injector keeps its own zero-initialised adapter output (an untrained injector changes nothing).
    for index in tiny_point_config.inject_blocks:
        block = params["injector"][f"blocks_{index}"]
        assert not np.any(block["adapter_out"]["kernel"]) and not np.any(block["adapter_out"]["bias"])

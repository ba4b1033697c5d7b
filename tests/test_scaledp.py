"""ScaleDP against a PyTorch module with DexVLA's parameter layout, through the converter."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from conftest import TINY_EXPERT, jitted_expert
from diffusers import DDIMScheduler as TorchDDIM
from torch_scaledp import TorchScaleDP, dexvla_timestep_embedding, randomize_

from pointvla_jax.action_sampling import InferenceParams, prepare_inference_params, sample_action_chunk
from pointvla_jax.convert import scaledp_params_from_torch
from pointvla_jax.core.diffusion import dexvla_scheduler
from pointvla_jax.models.inference_layout import flax_params
from pointvla_jax.models.scaledp import ScaleDPConfig, timestep_frequencies

TORCH_SIZES = dict(depth=TINY_EXPERT["depth"], width=TINY_EXPERT["width"], num_heads=TINY_EXPERT["num_heads"],
                   action_dim=14, state_dim=14, cond_dim=48, horizon=10, combine_hidden=96)


@pytest.fixture(scope="module")
def torch_expert():
    torch.manual_seed(0)
    return randomize_(TorchScaleDP(**TORCH_SIZES), seed=1).eval()


@pytest.fixture(scope="module")
def converted(torch_expert, tiny_config):
    state_dict = {f"policy_head.{k}": v for k, v in torch_expert.state_dict().items()}
    return scaledp_params_from_torch(state_dict, tiny_config)


def inputs(batch, seed):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(batch, 10, 14)).astype(np.float32), rng.integers(0, 100, size=batch).astype(np.int32),
            rng.normal(size=(batch, 48)).astype(np.float32), rng.normal(size=(batch, 14)).astype(np.float32))


def test_bf16_timestep_frequencies_match_pytorch_bit_for_bit():
    t = torch.arange(100)
    embedding = dexvla_timestep_embedding(t).float().numpy()
    freqs = timestep_frequencies(128, bf16_like_dexvla=True)
    args = np.arange(100, dtype=np.float32)[:, None] * freqs
    ours = np.concatenate([np.cos(args), np.sin(args)], -1)
    torch_freqs = torch.exp(-np.log(10000) * torch.arange(128, dtype=torch.bfloat16) / 128).float().numpy()
    np.testing.assert_array_equal(freqs, torch_freqs)
    bf16_round = lambda x: torch.from_numpy(x).to(torch.bfloat16).float().numpy()
    np.testing.assert_array_equal(bf16_round(ours), embedding)


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("seed", [0, 1])
def test_forward_matches_dexvla_module(torch_expert, converted, tiny_config, batch, seed):
    noisy, t, cond, state = inputs(batch, seed)
    with torch.no_grad():
        expected = torch_expert.model_forward(*map(torch.from_numpy, (noisy, t.astype(np.int64), cond, state)))
    ours = jitted_expert(tiny_config)(converted, noisy, t, cond, state)
    np.testing.assert_allclose(np.asarray(ours), expected.numpy(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("timestep", [0, 1, 50, 99])
def test_forward_matches_at_edge_timesteps(torch_expert, converted, tiny_config, timestep):
    noisy, _, cond, state = inputs(2, 7)
    t = np.full((2,), timestep, np.int32)
    with torch.no_grad():
        expected = torch_expert.model_forward(*map(torch.from_numpy, (noisy, t.astype(np.int64), cond, state)))
    ours = jitted_expert(tiny_config)(converted, noisy, t, cond, state)
    np.testing.assert_allclose(np.asarray(ours), expected.numpy(), rtol=1e-5, atol=1e-5)


def test_skipping_blocks_matches_dexvla_module_without_them(torch_expert, converted, tiny_config):
    noisy, t, cond, state = inputs(2, 3)
    skipping = dataclasses.replace(tiny_config, skip_blocks=(1, 2))
    with torch.no_grad():
        expected = torch_expert.model_forward(*map(torch.from_numpy, (noisy, t.astype(np.int64), cond, state)),
                                              skip_blocks=(1, 2))
    ours = jitted_expert(skipping)(converted, noisy, t, cond, state)
    np.testing.assert_allclose(np.asarray(ours), expected.numpy(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("layout", ["plain", "inference"])
def test_sampled_chunk_matches_dexvla_inference_loop(torch_expert, converted, tiny_config, layout):
    """DexVLA's loop (diffusers DDIM, 10 steps) and our one compiled scan, from the same noise, on the plain
    params and on the same params in the inference layout (kernels stored transposed)."""
    params = converted if layout == "plain" else prepare_inference_params(converted)
    _, _, cond, state = inputs(2, 4)
    noise = np.random.default_rng(5).normal(size=(2, 10, 14)).astype(np.float32)
    scheduler = TorchDDIM(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                          set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")
    expected = torch_expert.sample(scheduler, torch.from_numpy(noise), torch.from_numpy(cond),
                                   torch.from_numpy(state)).numpy()
    ours = sample_action_chunk(tiny_config, params, jax.random.PRNGKey(0), cond, state,
                               scheduler=dexvla_scheduler(), initial_noise=noise)
    np.testing.assert_allclose(np.asarray(ours), expected, rtol=1e-5, atol=2e-5)


def test_inference_params_round_trip_exactly(converted):
    """The inference layout transposes every 2-D kernel and nothing else; its Flax view is the tree back."""
    prepared = prepare_inference_params(converted)
    assert isinstance(prepared, InferenceParams) and prepare_inference_params(prepared) is prepared
    assert prepared.transposed["blocks_0"]["mlp"]["fc1"]["kernel"].shape == \
        converted["blocks_0"]["mlp"]["fc1"]["kernel"].shape[::-1]
    assert prepared.transposed["pos_embed"].shape == converted["pos_embed"].shape
    jax.tree_util.tree_map(np.testing.assert_array_equal, jax.jit(flax_params)(prepared), converted)


@pytest.mark.parametrize("prediction_type", ["sample", "v_prediction"])
def test_sampler_reads_the_output_as_the_experts_prediction_type(torch_expert, converted, tiny_config,
                                                                 prediction_type):
    """An expert trained to predict the clean chunk (or v) samples as diffusers' DDIM of that prediction_type."""
    _, _, cond, state = inputs(2, 4)
    noise = np.random.default_rng(6).normal(size=(2, 10, 14)).astype(np.float32)
    scheduler = TorchDDIM(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                          set_alpha_to_one=True, steps_offset=0, prediction_type=prediction_type)
    expected = torch_expert.sample(scheduler, torch.from_numpy(noise), torch.from_numpy(cond),
                                   torch.from_numpy(state)).numpy()
    config = dataclasses.replace(tiny_config, prediction_type=prediction_type)
    ours = sample_action_chunk(config, converted, jax.random.PRNGKey(0), cond, state, initial_noise=noise)
    np.testing.assert_allclose(np.asarray(ours), expected, rtol=1e-5, atol=2e-5)
    with pytest.raises(ValueError, match="differs from the expert's"):
        sample_action_chunk(config, converted, jax.random.PRNGKey(0), cond, state, scheduler=dexvla_scheduler())
    with pytest.raises(ValueError, match="prediction_type must be one of"):
        dataclasses.replace(tiny_config, prediction_type="noise")


def test_bfloat16_checkpoint_converts_exactly(torch_expert, tiny_config):
    bf16_state = {f"policy_head.{k}": v.to(torch.bfloat16) for k, v in torch_expert.state_dict().items()}
    params = scaledp_params_from_torch(bf16_state, tiny_config)
    expected = bf16_state["policy_head.blocks.2.attn.qkv.weight"].float().numpy().T
    np.testing.assert_array_equal(params["blocks_2"]["attn"]["qkv"]["kernel"], expected)
    assert params["blocks_2"]["attn"]["qkv"]["kernel"].dtype == np.float32


def test_bfloat16_compute_stays_close_to_float32(converted, tiny_config):
    noisy, t, cond, state = inputs(2, 6)
    full = jitted_expert(tiny_config)(converted, noisy, t, cond, state)
    half = jitted_expert(dataclasses.replace(tiny_config, dtype="bfloat16"))(converted, noisy, t, cond, state)
    assert half.dtype == jnp.float32
    scale = float(jnp.abs(full).max())
    assert float(jnp.abs(full - half).max()) < 0.05 * scale


def test_named_sizes():
    h = ScaleDPConfig.named("ScaleDP_H", inject_blocks=(11, 12, 13, 14, 15))
    assert (h.depth, h.width, h.num_heads, h.inject_blocks) == (32, 1280, 16, (11, 12, 13, 14, 15))
    assert ScaleDPConfig.named("ScaleDP_L").depth == 24
    with pytest.raises(ValueError, match="unknown ScaleDP size"):
        ScaleDPConfig.named("ScaleDP_XXL")

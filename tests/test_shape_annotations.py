"""The jaxtyping annotations of the model boundary hold: ScaleDP and Qwen2-VL forwards run under a runtime
checker (jaxtyping.jaxtyped + beartype) on tiny inputs, and a wrong shape is caught there, naming the argument."""

import inspect
import typing

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import qwen_tiny
from beartype import beartype
from conftest import jitted_expert
from jaxtyping import TypeCheckError, jaxtyped

from pointvla_jax.models.qwen2_vl import Qwen2VL
from pointvla_jax.models.qwen2_vl_config import Qwen2VLConfig, Qwen2VLTextConfig, Qwen2VLVisionConfig
from pointvla_jax.models.scaledp import ScaleDP


def checked(method):
    """`method` (a Flax module method) with its annotations checked at every call (jaxtyping + beartype).

    The annotations are resolved in the module that wrote them: Flax's method wrapper lives in flax's
    module, where the strings of `from __future__ import annotations` do not resolve, and jaxtyping
    then checks nothing at all.
    """
    inner = inspect.unwrap(method)

    def call(*args, **kwargs):
        return method(*args, **kwargs)

    call.__signature__ = inspect.signature(inner, eval_str=True)
    call.__annotations__ = typing.get_type_hints(inner)
    return jaxtyped(typechecker=beartype)(call)


SCALEDP_CALL, QWEN2_VL_CALL = checked(ScaleDP.__call__), checked(Qwen2VL.__call__)


def expert_inputs(config, batch=2, num_points=24, state_batch=None):
    rng = np.random.default_rng(0)
    f32 = lambda *shape: jnp.asarray(rng.standard_normal(shape), jnp.float32)
    return dict(noisy_actions=f32(batch, config.horizon, config.action_dim),
                timesteps=jnp.asarray([3, 70][:batch], jnp.int32), cond=f32(batch, config.cond_dim),
                state=f32(state_batch or batch, config.state_dim), points=f32(batch, num_points, config.point_dim),
                points_mask=jnp.ones((batch, num_points), bool))


def test_scaledp_call_matches_its_annotations(tiny_point_config, tiny_point_params):
    model = ScaleDP(tiny_point_config)
    inputs = expert_inputs(tiny_point_config)
    # Under jit the checks run at trace time, on the tracers' shapes and dtypes.
    out = jax.jit(lambda p, x: model.apply({"params": p}, **x, method=SCALEDP_CALL))(tiny_point_params, inputs)
    assert out.shape == inputs["noisy_actions"].shape
    unchecked = jitted_expert(tiny_point_config)(tiny_point_params, *inputs.values())
    np.testing.assert_array_equal(np.asarray(out), np.asarray(unchecked))  # the checker only looks


def test_scaledp_wrong_shape_is_caught(tiny_point_config, tiny_point_params):
    model = ScaleDP(tiny_point_config)
    with pytest.raises(TypeCheckError, match="state"):  # 3 states for 2 action chunks: B disagrees
        model.apply({"params": tiny_point_params}, **expert_inputs(tiny_point_config, state_batch=3),
                    method=SCALEDP_CALL)
    inputs = expert_inputs(tiny_point_config)
    inputs["timesteps"] = inputs["timesteps"].astype(jnp.float32)  # timesteps are integers
    with pytest.raises(TypeCheckError, match="timesteps"):
        model.apply({"params": tiny_point_params}, **inputs, method=SCALEDP_CALL)


@pytest.fixture(scope="module")
def tiny_vlm():
    text = Qwen2VLTextConfig(vocab_size=qwen_tiny.VOCAB, hidden_size=64, intermediate_size=96, num_hidden_layers=1,
                             num_attention_heads=4, num_key_value_heads=2, mrope_section=(2, 3, 3), rope_theta=10000.0,
                             max_position_embeddings=1024)
    vision = Qwen2VLVisionConfig(depth=1, embed_dim=32, hidden_size=64, num_heads=4, mlp_ratio=2.0)
    config = Qwen2VLConfig(text_config=text, vision_config=vision, image_token_id=qwen_tiny.IMAGE,
                           video_token_id=qwen_tiny.VIDEO, vision_start_token_id=qwen_tiny.V_START,
                           vision_end_token_id=qwen_tiny.V_END)
    model = Qwen2VL(config)
    ids, mask, pixels, grid = (jnp.asarray(x) for x in qwen_tiny.batch())
    params = jax.jit(model.init)(jax.random.PRNGKey(0), ids, mask, pixels, grid)["params"]
    return model, params, (ids, mask, pixels, grid)


def test_qwen2_vl_call_matches_its_annotations(tiny_vlm):
    model, params, (ids, mask, pixels, grid) = tiny_vlm
    # The processor's int32 mask and a boolean one are both accepted.
    for attention_mask in (mask.astype(jnp.int32), mask.astype(bool)):
        hidden = jax.jit(lambda p, *x: model.apply({"params": p}, *x, method=QWEN2_VL_CALL))(
            params, ids, attention_mask, pixels, grid)
        assert hidden.shape == (*ids.shape, 64)


def test_qwen2_vl_wrong_shape_is_caught(tiny_vlm):
    model, params, (ids, mask, pixels, grid) = tiny_vlm
    with pytest.raises(TypeCheckError, match="attention_mask"):  # L disagrees with input_ids
        model.apply({"params": params}, ids, mask[:, 1:], pixels, grid, method=QWEN2_VL_CALL)
    with pytest.raises(TypeCheckError, match="image_grid_thw"):  # (t, h, w) per image
        model.apply({"params": params}, ids, mask, pixels, grid[:, :2], method=QWEN2_VL_CALL)

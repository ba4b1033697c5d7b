"""config.model.remat and config.model.attention change costs, not results.

remat: every ViT block, LM layer and expert block is rematerialised with the chosen policy, the parameter tree
is the same, and loss, gradients and a train step are the same as without (float32; recomputation may fuse
differently, so up to rounding). attention: jax.nn.dot_product_attention reaches the ViT, the LM and the
expert, and equals the einsum attention within float32 rounding (causal + padding with GQA, per-image
segments, a decode step, no mask), values and gradients.
"""

import dataclasses
from unittest import mock

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from test_parallel import assert_same_run, setup  # noqa: F401  (the tiny policy, two synthetic batches, the optimizer)

from pointvla_jax.core.diffusion import dexvla_scheduler
from pointvla_jax.core.losses import weighted_means
from pointvla_jax.models.attention import attention, causal_padding_mask, segment_mask
from pointvla_jax.models.pointvla import PointVLA, PointVLAConfig, init_pointvla, pointvla_loss_terms
from pointvla_jax.policy.batches import flatten_images
from pointvla_jax.training.train_step import init_train_state, make_train_step, row_keys

REMAT = {"full": None, "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable}


def _variant(setup, **options):  # noqa: F811
    """(model, loss_fn(params, batch, keys) -> loss terms) of the fixture's policy with other remat / attention
    options, the train step's loss function."""
    model = PointVLA(dataclasses.replace(setup["model"].config, **options))
    scheduler = dexvla_scheduler()
    return model, lambda params, batch, keys: pointvla_loss_terms(model, params, flatten_images(batch), keys, scheduler)


def _mean_loss(loss_fn):
    """(loss, {part: mean}) of a terms loss function with fixed per-row keys (the same noise for every variant)."""
    def mean_loss(params, batch):
        keys = row_keys(jax.random.PRNGKey(0), batch["state"].shape[0])
        return weighted_means(loss_fn(params, batch, keys))
    return mean_loss


def _blocks(config) -> int:
    """Rematerialised / attention-running blocks of a policy: ViT blocks, LM layers, expert blocks."""
    return config.vlm.vision_config.depth + config.vlm.text_config.num_hidden_layers + config.expert.depth


def _equations(jaxpr):
    for eqn in jaxpr.eqns:
        yield eqn
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            yield from _equations(sub)


@pytest.fixture(scope="module")
def steps(setup):  # noqa: F811
    """Per remat policy: the train state and metrics after one compiled train step from the same state and batch."""
    assert (setup["model"].config.remat, setup["model"].config.attention) == ("none", "xla")  # the reference
    results = {}
    for policy in ("none", *REMAT):
        _, loss_fn = _variant(setup, remat=policy)
        step = jax.jit(make_train_step(loss_fn, setup["optimizer"], setup["labels"], 1e-3))
        results[policy] = jax.device_get(step(init_train_state(setup["params"], setup["optimizer"], 0),
                                              setup["batches"][0]))
    return results


def assert_close_per_leaf(actual, desired, rtol: float):
    """Every leaf within rtol x its largest entry (rounding differences scale with the leaf, not the element)."""
    def close(a, b):
        scale = max(float(np.abs(b).max()), 1e-30)
        assert np.abs(a - b).max() <= rtol * scale, (np.abs(a - b).max(), scale)
    jax.tree_util.tree_map(close, actual, desired)


@pytest.mark.parametrize("policy", REMAT)
def test_remat_wraps_every_block_and_keeps_the_parameter_tree(setup, policy):  # noqa: F811
    model, loss_fn = _variant(setup, remat=policy)
    shapes = jax.eval_shape(lambda rng: init_pointvla(model.config, rng), jax.random.PRNGKey(0))
    assert jax.tree_util.tree_structure(shapes) == jax.tree_util.tree_structure(setup["params"])
    jax.tree_util.tree_map(lambda s, p: (s.shape, s.dtype) == (p.shape, p.dtype) or pytest.fail(str(s)),
                           shapes, setup["params"])
    # Traced as under jit (the batch an argument, not a constant), like the train step.
    mean_loss = _mean_loss(loss_fn)
    grad_jaxpr = jax.make_jaxpr(jax.grad(lambda p, b: mean_loss(p, b)[0]))(setup["params"], setup["batches"][0])
    checkpoints = [e for e in _equations(grad_jaxpr.jaxpr) if e.primitive.name in ("checkpoint", "remat2")
                   and e.params["policy"] is not jax.checkpoint_policies.nothing_saveable]  # not the LM loss's chunks
    assert len(checkpoints) == _blocks(model.config)
    assert all(e.params["policy"] is REMAT[policy] for e in checkpoints)


@pytest.mark.parametrize("policy", REMAT)
def test_remat_gives_the_same_loss_gradients_and_step(steps, policy):
    (state, metrics), (reference_state, reference_metrics) = steps[policy], steps["none"]
    for key in ("loss", "action_loss", "llm_loss", "grad_norm"):
        np.testing.assert_allclose(metrics[key], reference_metrics[key], rtol=1e-6, err_msg=key)
    # Adam's first moment after one step is (1 - b1) x the (clipped) gradient: the gradients themselves.
    assert_close_per_leaf(state.opt_state, reference_state.opt_state, rtol=1e-5)
    assert_same_run(([metrics], state.params), ([reference_metrics], reference_state.params))


def test_dot_product_attention_reaches_every_block_with_the_same_loss(setup):  # noqa: F811
    model, loss_fn = _variant(setup, attention="dot_product_attention")
    calls = []
    original = jax.nn.dot_product_attention
    with mock.patch.object(jax.nn, "dot_product_attention", lambda *a, **k: calls.append(1) or original(*a, **k)):
        jax.eval_shape(_mean_loss(loss_fn), setup["params"], setup["batches"][0])
    assert len(calls) == _blocks(model.config)
    losses = jax.jit(_mean_loss(loss_fn))(setup["params"], setup["batches"][0])[1]
    reference = jax.jit(_mean_loss(setup["loss_fn"]))(setup["params"], setup["batches"][0])[1]
    for key, value in reference.items():
        np.testing.assert_allclose(losses[key], value, rtol=1e-5, err_msg=key)


def _qkv(batch, q_len, kv_len, heads, kv_heads, head_dim=16, seed=0):
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    return (jax.random.normal(keys[0], (batch, q_len, heads, head_dim)),
            jax.random.normal(keys[1], (batch, kv_len, kv_heads, head_dim)),
            jax.random.normal(keys[2], (batch, kv_len, kv_heads, head_dim)))


LEFT_PADDED = jnp.arange(12)[None] >= jnp.array([[0], [5]])  # row 1: 5 padding slots
MASKS = {
    "causal_padding_gqa": (_qkv(2, 12, 12, 6, 2), causal_padding_mask(LEFT_PADDED, jnp.arange(12))),
    "image_segments": (_qkv(2, 10, 10, 4, 4), segment_mask(jnp.array([[0] * 4 + [4] * 6, [0] * 6 + [6] * 4]))),
    "decode_step_gqa": (_qkv(2, 1, 12, 6, 3), causal_padding_mask(LEFT_PADDED, jnp.array([7]))),
    "no_mask": (_qkv(2, 7, 7, 4, 4), None),
}


@jax.jit
def _both_implementations(q, k, v, mask, weights):
    """Per implementation: the output, the gradients of a weighted sum of it, and the bfloat16 output."""
    def run(implementation):
        out = attention(q, k, v, mask, implementation)
        grads = jax.grad(lambda *qkv: jnp.sum(weights * attention(*qkv, mask, implementation)), (0, 1, 2))(q, k, v)
        bf16 = attention(*(x.astype(jnp.bfloat16) for x in (q, k, v)), mask, implementation)
        return out, grads, bf16
    return run("dot_product_attention"), run("xla")


@pytest.mark.parametrize("case", MASKS)
def test_dot_product_attention_matches_the_einsum_attention(case):
    (q, k, v), mask = MASKS[case]
    weights = jax.random.normal(jax.random.PRNGKey(1), q.shape)
    (out, grads, bf16), (reference, reference_grads, reference_bf16) = _both_implementations(q, k, v, mask, weights)
    assert out.shape == reference.shape and out.dtype == reference.dtype and bf16.dtype == jnp.bfloat16
    np.testing.assert_allclose(out, reference, rtol=1e-5, atol=1e-6)
    if case == "causal_padding_gqa":
        assert not np.asarray(out[1, :5]).any()  # padding queries attend to nothing: zeros, not a mean of values
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5), grads, reference_grads)
    np.testing.assert_allclose(bf16.astype(jnp.float32), reference_bf16.astype(jnp.float32), atol=2e-2)


def test_unknown_policy_or_implementation_is_named():
    base = dict(vlm=None, expert=None)
    with pytest.raises(ValueError, match=r"PointVLAConfig.remat='checkpoint': unknown rematerialisation policy; "
                                         r"expected one of \('none', 'full', 'dots'\)"):
        PointVLAConfig(**base, remat="checkpoint")
    with pytest.raises(ValueError, match=r"PointVLAConfig.attention='cudnn': unknown attention implementation"):
        PointVLAConfig(**base, attention="cudnn")
    with pytest.raises(ValueError, match=r"attention='flash': unknown attention implementation"):
        attention(*_qkv(1, 2, 2, 2, 2), None, "flash")

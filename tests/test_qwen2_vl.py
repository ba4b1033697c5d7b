"""Qwen2-VL parity with transformers' PyTorch model (tiny random config, float32)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import qwen_tiny as qt
import torch  # the oracle: a missing torch must fail the suite, not skip it
import transformers  # noqa: F401  (the oracle; must be installed)

from pointvla_jax.convert import load_qwen2_vl  # noqa: E402
from pointvla_jax.models.inference_layout import prepare_inference_params  # noqa: E402
from pointvla_jax.models.qwen2_vl import greedy_generate  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """HF model (3 layers, 4 heads / 2 kv heads), its save dir, our loaded model, a batch with two
    non-square image sizes per row and left padding, and transformers' outputs on it."""
    model = qt.hf_model()
    path = tmp_path_factory.mktemp("qwen2vl")
    model.save_pretrained(path)
    ids, mask, pixels, grid = qt.batch()
    out = qt.hf_forward(model, ids, mask, pixels, grid)
    vlm, params = load_qwen2_vl(path)
    inputs = tuple(jnp.asarray(x) for x in (ids, mask, pixels, grid))
    return dict(model=model, path=path, vlm=vlm, params=params, inputs=inputs, np_inputs=(ids, mask, pixels, grid),
                hidden=out.hidden_states[-1].numpy(), logits=out.logits.numpy())


def test_batch_has_left_padding_and_two_image_sizes(tiny):
    ids, mask, _, grid = tiny["np_inputs"]
    assert mask[:, 0].min() == 0 and mask[:, -1].all()
    assert len({tuple(g) for g in grid.tolist()}) == 2 and all(h != w for _, h, w in grid.tolist())


def test_hidden_and_logits_match_transformers(tiny):
    vlm, params = tiny["vlm"], tiny["params"]
    hidden = np.asarray(jax.jit(lambda p, *x: vlm.apply({"params": p}, *x))(params, *tiny["inputs"]))
    logits = np.asarray(jax.jit(lambda p, *x: vlm.apply({"params": p}, *x, method=vlm.logits))(
        params, *tiny["inputs"]))
    valid = tiny["np_inputs"][1].astype(bool)  # padded slots attend to nothing: undefined in both
    hidden_err = np.abs(hidden - tiny["hidden"])[valid].max()
    logits_err = np.abs(logits - tiny["logits"])[valid].max()
    print(f"max |hidden - hf| = {hidden_err:.2e}, max |logits - hf| = {logits_err:.2e}")
    assert hidden.shape == tiny["hidden"].shape and logits.shape == tiny["logits"].shape
    assert hidden_err <= 1e-4 and logits_err <= 1e-4



def test_vision_per_row_matches_transformers(tiny):
    """vision_per_row (the tiny config's setting, so every end-to-end test's) against the oracle as well:
    the batch has the same cameras in every row, the case the option is for."""
    vlm = tiny["vlm"].clone(vision_per_row=True)
    hidden = np.asarray(jax.jit(lambda p, *x: vlm.apply({"params": p}, *x))(tiny["params"], *tiny["inputs"]))
    valid = tiny["np_inputs"][1].astype(bool)
    hidden_err = np.abs(hidden - tiny["hidden"])[valid].max()
    print(f"vision_per_row: max |hidden - hf| = {hidden_err:.2e}")
    assert hidden.shape == tiny["hidden"].shape and hidden_err <= 1e-4


def test_vision_per_image_matches_transformers(tiny):
    """vision_per_image (each image attends alone) on a batch whose images all have one size, as the paper
    config's three 252x336 cameras; a batch of two image sizes is refused."""
    ids, mask, pixels, grid = qt.batch(grids=((1, 4, 6), (1, 4, 6)))
    expected = qt.hf_forward(tiny["model"], ids, mask, pixels, grid).hidden_states[-1].numpy()
    vlm = tiny["vlm"].clone(vision_per_image=True)
    hidden = np.asarray(jax.jit(lambda p, *x: vlm.apply({"params": p}, *x))(
        tiny["params"], *(jnp.asarray(x) for x in (ids, mask, pixels, grid))))
    hidden_err = np.abs(hidden - expected)[mask.astype(bool)].max()
    print(f"vision_per_image: max |hidden - hf| = {hidden_err:.2e}")
    assert hidden.shape == expected.shape and hidden_err <= 1e-4
    with pytest.raises(ValueError, match="vision_per_image needs images of one size"):
        vlm.apply({"params": tiny["params"]}, *tiny["inputs"])

MAX_NEW = 10  # one compiled decoder for every test of this file


def test_remat_and_dot_product_attention_match_transformers(tiny):
    """config.model.remat / attention (one model with both): the oracle's hidden states, the default's greedy tokens
    through the KV cache (an export trained with them decodes with them)."""
    vlm = tiny["vlm"].clone(remat="full", attention="dot_product_attention")
    hidden = np.asarray(jax.jit(lambda p, *x: vlm.apply({"params": p}, *x))(tiny["params"], *tiny["inputs"]))
    valid = tiny["np_inputs"][1].astype(bool)
    assert np.abs(hidden - tiny["hidden"])[valid].max() <= 1e-4
    out, reference = (greedy_generate(model, tiny["params"], *tiny["inputs"], max_new_tokens=MAX_NEW, eos_token_id=-1,
                                      pad_token_id=qt.PAD) for model in (vlm, tiny["vlm"]))
    np.testing.assert_array_equal(np.asarray(out.tokens), np.asarray(reference.tokens))
    np.testing.assert_allclose(np.asarray(out.hidden), np.asarray(reference.hidden), atol=1e-5)


def test_greedy_decoding_matches_generate(tiny):
    max_new = MAX_NEW
    model = tiny["model"]
    ids, mask, pixels, grid = tiny["np_inputs"]
    kwargs = dict(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask), pixel_values=torch.tensor(pixels),
                  image_grid_thw=torch.tensor(grid), mm_token_type_ids=torch.tensor((ids == qt.IMAGE).astype(np.int64)),
                  do_sample=False, max_new_tokens=max_new, pad_token_id=qt.PAD)
    with torch.no_grad():
        free = model.generate(**kwargs, eos_token_id=qt.EOS)[:, ids.shape[1]:].numpy()
    # An eos that row 0 emits early and row 1 later (or never): exercises the stop and the pad fill.
    eos = int(free[0, 2])
    with torch.no_grad():
        ref = model.generate(**kwargs, eos_token_id=eos)[:, ids.shape[1]:].numpy()
    # The params in the inference layout (as the Policy runs them) decode the same tokens.
    for params, (eos_id, expected) in ((tiny["params"], (qt.EOS, free)), (tiny["params"], (eos, ref)),
                                       (prepare_inference_params(tiny["params"]), (eos, ref))):
        out = greedy_generate(tiny["vlm"], params, *tiny["inputs"], max_new_tokens=max_new,
                              eos_token_id=eos_id, pad_token_id=qt.PAD)
        tokens = np.asarray(out.tokens)
        np.testing.assert_array_equal(tokens[:, :expected.shape[1]], expected)
        assert (tokens[:, expected.shape[1]:] == qt.PAD).all()
    stops = [int(np.argmax(r == eos)) + 1 if (r == eos).any() else max_new for r in ref]
    np.testing.assert_array_equal(np.asarray(out.num_tokens), stops)


def test_decoder_hidden_states_are_those_of_a_full_forward(tiny):
    """The cached decoder's hidden state of each fed-back token = the full (uncached) forward's."""
    vlm, params = tiny["vlm"], tiny["params"]
    ids, mask, pixels, grid = tiny["inputs"]
    out = greedy_generate(vlm, params, ids, mask, pixels, grid, max_new_tokens=MAX_NEW, eos_token_id=-1,
                          pad_token_id=qt.PAD)
    full_ids = jnp.concatenate([ids, out.tokens], axis=1)
    full_mask = jnp.concatenate([mask, jnp.ones_like(out.tokens, dtype=mask.dtype)], axis=1)
    hidden = jax.jit(lambda p, *x: vlm.apply({"params": p}, *x))(params, full_ids, full_mask, pixels, grid)
    length = ids.shape[1]
    fed = MAX_NEW - 1  # the last token is never fed back
    np.testing.assert_allclose(np.asarray(out.hidden[:, :fed]), np.asarray(hidden[:, length:length + fed]), atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.prompt_hidden)[np.asarray(mask, bool)],
                               np.asarray(hidden[:, :length])[np.asarray(mask, bool)], atol=1e-4)


def test_greedy_generate_checks_inputs_before_compiling(tiny):
    ids, mask, pixels, grid = tiny["inputs"]
    with pytest.raises(ValueError, match="image tokens"):
        greedy_generate(tiny["vlm"], tiny["params"], ids.at[0, -1].set(qt.IMAGE), mask, pixels, grid,
                        max_new_tokens=MAX_NEW, eos_token_id=qt.EOS, pad_token_id=qt.PAD)


def test_bf16_compute_is_close(tiny):
    vlm, params = load_qwen2_vl(tiny["path"], dtype=jnp.bfloat16)
    hidden = jax.jit(lambda p, *x: vlm.apply({"params": p}, *x))(params, *tiny["inputs"])
    assert hidden.dtype == jnp.bfloat16
    valid = tiny["np_inputs"][1].astype(bool)
    err = np.abs(np.asarray(hidden, np.float32) - tiny["hidden"])[valid]
    assert err.mean() < 0.05 * np.abs(tiny["hidden"]).mean()


@pytest.mark.parametrize("case", ["missing_pixels", "token_count", "patch_count", "grid_not_mergeable", "mask_shape"])
def test_bad_model_inputs_raise(tiny, case):
    vlm, params = tiny["vlm"], tiny["params"]
    ids, mask, pixels, grid = tiny["inputs"]
    args = dict(attention_mask=mask, pixel_values=pixels, image_grid_thw=grid)
    match = {"missing_pixels": "no pixel_values", "token_count": "image tokens", "patch_count": "patches",
             "grid_not_mergeable": "divisible", "mask_shape": "attention_mask shape"}[case]
    if case == "missing_pixels":
        args.update(pixel_values=None, image_grid_thw=None)
    elif case == "token_count":
        ids = ids.at[0, -1].set(qt.IMAGE)
    elif case == "patch_count":
        args.update(pixel_values=pixels[:-4])
    elif case == "grid_not_mergeable":
        args.update(image_grid_thw=grid.at[0, 1].set(3))
    else:
        args.update(attention_mask=mask[:, 1:])
    with pytest.raises(ValueError, match=match):
        vlm.apply({"params": params}, ids, **args)

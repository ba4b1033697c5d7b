"""load_qwen2_vl: both key layouts, sharded files, tied heads, DexVLA extras, and every key error."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
import qwen_tiny as qt
import transformers  # noqa: F401  (the oracle; must be installed)
from safetensors.numpy import save_file  # noqa: E402

from pointvla_jax.convert import (
    load_qwen2_vl,  # noqa: E402
    load_state_dict,  # noqa: E402
)
from pointvla_jax.convert.qwen2_vl import DEXVLA_EXTRA_PREFIXES  # noqa: E402
from pointvla_jax.models.qwen2_vl_config import Qwen2VLConfig  # noqa: E402


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    model = qt.hf_model(seed=1)
    path = tmp_path_factory.mktemp("hf")
    model.save_pretrained(path)
    # transformers' in-memory names are the recent layout; save_pretrained writes DexVLA's older one.
    recent = {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}
    return dict(model=model, path=path, recent=recent, state=load_state_dict(str(path)),
                config=json.loads((path / "config.json").read_text()))


def _write(path, config, state, shards=1):
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(config))
    keys = sorted(state)
    if shards == 1:
        save_file(state, str(path / "model.safetensors"))
        return path
    weight_map = {}
    for i in range(shards):
        name = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
        part = {k: state[k] for k in keys[i::shards]}
        save_file(part, str(path / name))
        weight_map.update({k: name for k in part})
    (path / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    return path


def _assert_same(a, b):
    flat_a, flat_b = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
    assert [p for p, _ in flat_a] == [p for p, _ in flat_b]
    for (_, x), (_, y) in zip(flat_a, flat_b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_recent_layout_sharded_equals_dexvla_layout(saved, tmp_path):
    _, reference = load_qwen2_vl(saved["path"])
    recent = saved["recent"]
    assert any(k.startswith("model.language_model.") for k in recent)
    assert any(k.startswith("model.visual.") for k in recent)
    assert any(k.startswith("visual.") for k in saved["state"])
    _, params = load_qwen2_vl(_write(tmp_path / "recent", saved["config"], recent, shards=3))
    _assert_same(params, reference)
    # Spot check one transposition against the torch weight (Linear weight is (out, in)).
    np.testing.assert_array_equal(np.asarray(params["model"]["layers_1"]["self_attn"]["k_proj"]["kernel"]),
                                  saved["state"]["model.layers.1.self_attn.k_proj.weight"].T)


def test_dexvla_checkpoint_extras_ignored_only_when_asked(saved, tmp_path):
    state = dict(saved["state"])
    rng = np.random.default_rng(0)
    for key, shape in {"policy_head.blocks.0.attn.qkv.weight": (6, 4), "input_action_proj.mlps.0.weight": (64, 64),
                       "reasoning_action_proj.mlps.2.bias": (64,), "reasoning_film.scale_fc.weight": (64, 64)}.items():
        state[key] = rng.standard_normal(shape).astype(np.float32)
    path = _write(tmp_path / "dexvla", saved["config"], state)
    with pytest.raises(ValueError, match="unexpected: policy_head.blocks.0.attn.qkv.weight") as err:
        load_qwen2_vl(path)
    assert "reasoning_film.scale_fc.weight" in str(err.value)
    _, params = load_qwen2_vl(path, ignore_prefixes=DEXVLA_EXTRA_PREFIXES)
    _, reference = load_qwen2_vl(saved["path"])
    _assert_same(params, reference)


def test_wrong_keys_are_listed_together(saved, tmp_path):
    state = dict(saved["state"])
    del state["model.layers.2.mlp.up_proj.weight"]
    state["visual.blocks.0.attn.qkv.weight"] = state["visual.blocks.0.attn.qkv.weight"][:, :-1]
    state["model.layers.9.mlp.up_proj.weight"] = np.zeros((2, 2), np.float32)
    with pytest.raises(ValueError) as err:
        load_qwen2_vl(_write(tmp_path / "bad", saved["config"], state))
    message = str(err.value)
    assert "3 key problem(s)" in message
    assert "missing: model.layers.2.mlp.up_proj.weight" in message
    assert "mis-shaped: visual.blocks.0.attn.qkv.weight: got (96, 31)" in message
    assert "unexpected: model.layers.9.mlp.up_proj.weight" in message


def test_untied_checkpoint_without_lm_head_is_an_error(saved, tmp_path):
    state = {k: v for k, v in saved["state"].items() if k != "lm_head.weight"}
    with pytest.raises(ValueError, match="missing: lm_head.weight"):
        load_qwen2_vl(_write(tmp_path / "nohead", saved["config"], state))


def test_tied_lm_head_matches_transformers(tmp_path):
    model = qt.hf_model(seed=2, tie=True)
    model.save_pretrained(tmp_path)
    ids, mask, pixels, grid = qt.batch(text_lens=((2, 1, 3),))
    ref = qt.hf_forward(model, ids, mask, pixels, grid).logits.numpy()
    vlm, params = load_qwen2_vl(tmp_path)
    assert vlm.config.tie_word_embeddings and "lm_head" not in params
    logits = jax.jit(lambda p, *x: vlm.apply({"params": p}, *x, method=vlm.logits))(params, ids, mask, pixels, grid)
    assert np.abs(np.asarray(logits) - ref).max() <= 1e-4


def test_flat_config_flavour_parses_like_nested(saved):
    nested = saved["config"]
    flat = {k: v for k, v in nested.items() if k != "text_config"}
    text = dict(nested["text_config"])
    rope = text.pop("rope_parameters")
    flat.update(text, rope_theta=rope["rope_theta"],
                rope_scaling={"type": "mrope", "mrope_section": rope["mrope_section"]})
    flat["vision_config"] = {("in_chans" if k == "in_channels" else k): v for k, v in nested["vision_config"].items()
                             if k != "rope_parameters"}
    assert Qwen2VLConfig.from_hf(flat) == Qwen2VLConfig.from_hf(nested)
    cfg = Qwen2VLConfig.from_hf(nested)
    assert cfg.text_config.num_key_value_heads == 2 and cfg.text_config.mrope_section == (2, 3, 3)
    assert cfg.image_token_id == qt.IMAGE


def test_unsupported_config_is_named():
    with pytest.raises(ValueError, match="use_sliding_window"):
        Qwen2VLConfig.from_hf({"text_config": {"use_sliding_window": True}})
    with pytest.raises(ValueError, match="rope type 'yarn'"):
        Qwen2VLConfig.from_hf({"rope_scaling": {"type": "yarn"}})

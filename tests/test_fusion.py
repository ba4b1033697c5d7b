"""DexVLA fusion (ActionProjector, FiLM, prompt/reasoning split) against a PyTorch rendering of DexVLA's graph."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch  # the oracle: a missing torch must fail the suite, not skip it
from dexvla_torch import random_fusion  # noqa: E402

from pointvla_jax.convert.fusion import fusion_params_from_torch  # noqa: E402
from pointvla_jax.models.fusion import DexVLAFusion, FiLM, generation_masks, prompt_reasoning_masks  # noqa: E402

D, PAD_ID = 16, 0


@pytest.fixture(scope="module")
def case():
    ref = random_fusion(D, PAD_ID, seed=0, std=0.5)
    rng = np.random.default_rng(0)
    batch, length = 3, 12
    prompt_lens, answer_lens, pads = [5, 7, 3], [4, 5, 2], []
    ids = np.full((batch, length), PAD_ID, np.int64)
    labels = np.full((batch, length), -100, np.int64)
    for b, (p, a) in enumerate(zip(prompt_lens, answer_lens)):
        pads.append(length - p - a)
        ids[b, length - p - a:] = rng.integers(1, 50, p + a)
        labels[b, length - a:] = ids[b, length - a:]
    hidden = rng.standard_normal((batch, length, D)).astype(np.float32)
    with torch.no_grad():
        expected = ref(torch.tensor(labels), torch.tensor(ids), torch.tensor(hidden)).numpy()
    state = {k: v for k, v in ref.state_dict().items()}
    state["policy_head.x_embedder.weight"] = torch.zeros(3, 3)  # other DexVLA keys are left alone
    return dict(ids=ids, labels=labels, mask=ids != PAD_ID, hidden=hidden, expected=expected, state=state)


def test_fusion_matches_dexvla_graph(case):
    params = fusion_params_from_torch(case["state"], D)
    prompt, reasoning = prompt_reasoning_masks(jnp.asarray(case["labels"]), jnp.asarray(case["mask"]))
    fn = jax.jit(lambda p, h, pm, rm: DexVLAFusion(D).apply({"params": p}, h, pm, rm))
    cond = np.asarray(fn(params, case["hidden"], prompt, reasoning))
    err = np.abs(cond - case["expected"]).max()
    print(f"max |cond - torch| = {err:.2e}")
    assert cond.shape == (3, D) and err <= 1e-5


def test_masks_split_prompt_and_answer(case):
    prompt, reasoning = map(np.asarray, prompt_reasoning_masks(jnp.asarray(case["labels"]), jnp.asarray(case["mask"])))
    np.testing.assert_array_equal(reasoning, case["labels"] != -100)
    np.testing.assert_array_equal(prompt, case["mask"] & (case["labels"] == -100))


def test_generation_masks():
    prompt, reasoning = generation_masks(jnp.array([[0, 1, 1]], bool), jnp.array([3]), 4)
    np.testing.assert_array_equal(np.asarray(prompt), [[0, 1, 1, 0, 0, 0, 0]])
    np.testing.assert_array_equal(np.asarray(reasoning), [[0, 0, 0, 1, 1, 0, 0]])


def test_film_starts_as_identity_and_fusion_converter_checks_keys(case):
    film = FiLM(D)
    x, c = jnp.ones((2, D)), jnp.arange(2 * D, dtype=jnp.float32).reshape(2, D)
    params = film.init(jax.random.key(0), x, c)
    np.testing.assert_array_equal(np.asarray(film.apply(params, x, c)), np.asarray(x))
    state = dict(case["state"])
    del state["reasoning_film.shift_fc.bias"]
    state["reasoning_film.gate.weight"] = torch.zeros(1)
    with pytest.raises(ValueError, match="missing: reasoning_film.shift_fc.bias") as err:
        fusion_params_from_torch(state, D)
    assert "unexpected: reasoning_film.gate.weight" in str(err.value)

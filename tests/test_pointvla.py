"""The whole policy from a DexVLA-layout checkpoint (VLM + fusion + policy head, random weights):
fused condition and predicted noise against PyTorch, loss, sampling, freezing, CLI."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import qwen_tiny as qt
import torch  # the oracle: a missing torch must fail the suite, not skip it
import transformers  # noqa: F401  (the oracle; must be installed)
from dexvla_torch import random_fusion  # noqa: E402
from safetensors.numpy import save_file  # noqa: E402
from torch_scaledp import TorchScaleDP, randomize_  # noqa: E402

from pointvla_jax.convert import load_state_dict  # noqa: E402
from pointvla_jax.convert.__main__ import main as convert_main  # noqa: E402
from pointvla_jax.convert.dexvla import load_dexvla  # noqa: E402
from pointvla_jax.models.pointvla import lm_cross_entropy, pointvla_loss, sample_actions  # noqa: E402
from pointvla_jax.models.qwen2_vl import greedy_generate  # noqa: E402
from pointvla_jax.policy import load_pointvla  # noqa: E402
from pointvla_jax.training.optimizer import count_parameters, pointvla_freeze_labels  # noqa: E402

HEAD = dict(depth=3, width=32, num_heads=4, action_dim=14, state_dim=14, cond_dim=64, horizon=6, combine_hidden=40)
ANSWER = 3


@pytest.fixture(scope="module")
def dexvla(tmp_path_factory):
    root = tmp_path_factory.mktemp("dexvla")
    vlm = qt.hf_model(seed=4)
    vlm.save_pretrained(root / "hf")
    fusion = random_fusion(64, qt.PAD, seed=2, std=0.2)
    head = randomize_(TorchScaleDP(**HEAD), seed=3).eval()
    state = load_state_dict(str(root / "hf"))
    state.update({k: v.numpy() for k, v in fusion.state_dict().items()})
    state.update({f"policy_head.{k}": v.detach().numpy() for k, v in head.state_dict().items()})
    path = root / "ckpt"
    path.mkdir()
    save_file({k: np.ascontiguousarray(v) for k, v in state.items()}, str(path / "model.safetensors"))
    config = json.loads((root / "hf" / "config.json").read_text())
    config.update(using_film=True, llm_loss_weight=0.5,
                  policy_head_config=dict(model_type="scale_dp_policy", num_heads=4, depth=3, n_emb=32))
    (path / "config.json").write_text(json.dumps(config))

    ids, mask, pixels, grid = qt.batch()
    rng = np.random.default_rng(5)
    batch = dict(input_ids=ids, attention_mask=mask, pixel_values=pixels, image_grid_thw=grid,
                 labels=np.where(np.arange(ids.shape[1]) >= ids.shape[1] - ANSWER, ids, -100),
                 state=rng.standard_normal((2, 14)).astype(np.float32),
                 actions=rng.uniform(-1, 1, (2, 6, 14)).astype(np.float32),
                 is_pad=np.array([[False] * 6, [False] * 4 + [True] * 2]))
    return dict(path=path, vlm=vlm, fusion=fusion, head=head, batch=batch)


@pytest.fixture(scope="module")
def policy(dexvla):
    return load_dexvla(dexvla["path"])


def _torch_forward(dexvla, noisy, t):
    b = dexvla["batch"]
    with torch.no_grad():
        out = qt.hf_forward(dexvla["vlm"], b["input_ids"], b["attention_mask"], b["pixel_values"], b["image_grid_thw"])
        cond = dexvla["fusion"](torch.tensor(b["labels"]), torch.tensor(b["input_ids"]), out.hidden_states[-1])
        eps = dexvla["head"].model_forward(torch.tensor(noisy), torch.tensor(t), cond, torch.tensor(b["state"]))
    return cond.numpy(), eps.numpy(), out.logits.numpy()


def _vlm_args(batch):
    return tuple(jnp.asarray(batch[k]) for k in ("input_ids", "attention_mask", "pixel_values", "image_grid_thw",
                                                   "labels"))


def _cond_and_eps(model, params, *args):
    """One compiled graph for both: the fused condition and the expert's ε̂ (what `__call__` composes)."""
    def both(module, ids, mask, pixels, grid, labels, noisy, t, state, points=None):
        cond, _ = module.condition(ids, mask, pixels, grid, labels)
        return cond, module.expert(noisy, t, cond, state, points)

    return jax.jit(lambda p, *a: model.apply({"params": p}, *a, method=both))(params, *args)


def test_condition_and_noise_match_torch(dexvla, policy):
    model, params = policy
    assert model.config.llm_loss_weight == 0.5 and model.config.expert.depth == 3
    noisy = np.random.default_rng(6).standard_normal((2, 6, 14)).astype(np.float32)
    t = np.array([3, 97], np.int64)
    cond_ref, eps_ref, _ = _torch_forward(dexvla, noisy, t)
    args = _vlm_args(dexvla["batch"])
    cond, eps = _cond_and_eps(model, params, *args, noisy, t.astype(np.int32), dexvla["batch"]["state"])
    cond_err, eps_err = np.abs(np.asarray(cond) - cond_ref).max(), np.abs(np.asarray(eps) - eps_ref).max()
    print(f"max |cond - torch| = {cond_err:.2e}, max |eps - torch| = {eps_err:.2e}")
    assert cond_err <= 1e-4 and eps_err <= 1e-4

    # PointVLA: a fresh (zero-output) injector on blocks 1-2 leaves the 2D model's prediction (to float
    # rounding: XLA compiles the two expert graphs differently).
    pmodel, pparams = load_dexvla(dexvla["path"], inject_blocks=(1, 2))
    points = np.random.default_rng(7).standard_normal((2, 32, 3)).astype(np.float32)
    expert = jax.jit(lambda p, *a: pmodel.apply({"params": p}, *a, method=lambda m, *x: m.expert(*x)))
    vanilla = jax.jit(lambda p, *a: model.apply({"params": p}, *a, method=lambda m, *x: m.expert(*x)))
    expert_args = (noisy, t.astype(np.int32), cond, dexvla["batch"]["state"])
    np.testing.assert_allclose(np.asarray(expert(pparams, *expert_args, points)),
                               np.asarray(vanilla(params, *expert_args)), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(vanilla(params, *expert_args)), np.asarray(eps), rtol=0, atol=1e-6)


def test_loss_terms(dexvla, policy):
    model, params = policy
    batch = {k: jnp.asarray(v) for k, v in dexvla["batch"].items()}
    loss_and_grad = jax.jit(jax.value_and_grad(lambda p: pointvla_loss(model, p, jax.random.key(0), batch),
                                               has_aux=True))
    (loss, metrics), grads = loss_and_grad(params)
    _, _, logits = _torch_forward(dexvla, np.zeros((2, 6, 14), np.float32), np.zeros(2, np.int64))
    labels = torch.tensor(dexvla["batch"]["labels"])
    ref_llm = torch.nn.functional.cross_entropy(torch.tensor(logits[:, :-1]).reshape(-1, logits.shape[-1]),
                                                labels[:, 1:].reshape(-1), ignore_index=-100).item()
    assert abs(float(metrics["llm_loss"]) - ref_llm) <= 1e-4
    assert np.isclose(float(loss), float(metrics["action_loss"]) + 0.5 * float(metrics["llm_loss"]), rtol=1e-6)
    assert float(lm_cross_entropy(jnp.zeros((1, 3, 5)), jnp.full((1, 3), -100))) == 0.0
    for part in ("vlm", "fusion", "expert"):
        assert all(np.isfinite(g).all() for g in jax.tree_util.tree_leaves(grads[part]))
    assert np.abs(np.asarray(grads["fusion"]["reasoning_film"]["scale_fc"]["kernel"])).sum() > 0


def test_freeze_labels_keep_vlm_trainable(policy):
    _, pparams = policy
    labels = pointvla_freeze_labels(pparams, expert_prefix="expert")
    counts = {part: count_parameters(pparams[part], labels[part]) for part in ("vlm", "fusion", "expert")}
    assert counts["vlm"]["frozen"] == 0 and counts["fusion"]["frozen"] == 0
    final = count_parameters(pparams["expert"]["final_layer"])["total"]
    assert counts["expert"]["trainable"] == final


def test_sample_actions_with_and_without_reasoning(dexvla, policy):
    model, params = policy
    batch = {k: jnp.asarray(v) for k, v in dexvla["batch"].items() if k not in ("actions", "is_pad")}
    out = sample_actions(model, params, jax.random.key(1), batch, max_new_tokens=10)
    assert out.actions.shape == (2, 6, 14) and np.isfinite(np.asarray(out.actions)).all()
    gen = greedy_generate(model.config.vlm_module, params["vlm"], *_vlm_args(dexvla["batch"])[:4], max_new_tokens=10,
                          eos_token_id=model.config.eos_token_id, pad_token_id=model.config.pad_token_id)
    np.testing.assert_array_equal(np.asarray(out.reasoning), np.asarray(gen.tokens))
    forced = sample_actions(model, params, jax.random.key(1), batch, reasoning=False)
    assert forced.reasoning is None and forced.actions.shape == (2, 6, 14)
    # DDIM with eta=0 is deterministic given the rng: the teacher-forced condition differs from the generated one.
    assert not np.allclose(np.asarray(forced.actions), np.asarray(out.actions))


def test_cli_converts_whole_checkpoint(dexvla, policy, tmp_path, capsys):
    out = tmp_path / "converted"
    assert convert_main(["dexvla", "--checkpoint", str(dexvla["path"]), "--out", str(out)]) == 0
    assert "parameters" in capsys.readouterr().out
    model, params = load_pointvla(out)
    ref_model, ref_params = policy
    assert model.config == ref_model.config
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(ref_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert convert_main(["dexvla", "--checkpoint", str(tmp_path / "nowhere"), "--out", str(out)]) == 2


def _checkpoint_with_head_config(dexvla, tmp_path, **head_config):
    """The fixture's checkpoint with `policy_head_config` entries replaced (weights linked, not copied)."""
    path = tmp_path / "ckpt"
    path.mkdir(parents=True)
    (path / "model.safetensors").symlink_to(dexvla["path"] / "model.safetensors")
    config = json.loads((dexvla["path"] / "config.json").read_text())
    config["policy_head_config"].update(head_config)
    (path / "config.json").write_text(json.dumps(config))
    return path


def test_converter_reads_the_train_timesteps_of_the_checkpoint(dexvla, policy, tmp_path):
    from pointvla_jax.convert.torch_io import CheckpointError
    from pointvla_jax.models.sampling import expert_scheduler

    assert policy[0].config.expert.num_train_timesteps == 100  # absent from the config: DexVLA's default
    model, _ = load_dexvla(_checkpoint_with_head_config(dexvla, tmp_path / "fifty", num_train_timesteps=50))
    assert model.config.expert.num_train_timesteps == 50
    scheduler = expert_scheduler(model.config.expert)
    assert scheduler.num_train_timesteps == 50 and list(scheduler.timesteps()) == list(range(45, -1, -5))
    for refused in (5, 7.5, "100", True):  # shorter than the 10 inference steps, not an integer
        path = _checkpoint_with_head_config(dexvla, tmp_path / f"refused_{refused}", num_train_timesteps=refused)
        with pytest.raises(CheckpointError, match="num_train_timesteps"):
            load_dexvla(path)


def test_reasoning_length_defaults_to_dexvla_evaluate(policy):
    """DexVLA's `evaluate` calls `generate(..., max_new_tokens=256)`; a converted policy decodes as long."""
    import importlib

    assert policy[0].config.max_reasoning_tokens == 256
    paper = importlib.import_module("configs.pointvla").get_config()
    assert paper.model.max_reasoning_tokens == 256

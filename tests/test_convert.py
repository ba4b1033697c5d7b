"""Reading DexVLA checkpoints from disk: formats, sharding, config detection, and every error path."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
import torch
from conftest import jitted_expert
from safetensors.torch import save_file
from torch_scaledp import TorchScaleDP, randomize_

from pointvla_jax.convert import (
    CheckpointError,
    load_params,
    load_state_dict,
    scaledp_config_from_torch,
    scaledp_params_from_torch,
    scaledp_params_to_torch,
)

SIZES = dict(depth=3, width=32, num_heads=4, action_dim=14, state_dim=14, cond_dim=24, horizon=6, combine_hidden=40)


@pytest.fixture(scope="module")
def torch_head():
    torch.manual_seed(0)
    return randomize_(TorchScaleDP(**SIZES), seed=2).eval()


@pytest.fixture(scope="module")
def state_dict(torch_head):
    """A DexVLA-style full checkpoint: the policy head next to (a stand-in for) the VLM."""
    head = {f"policy_head.{k}": v.detach().clone() for k, v in torch_head.state_dict().items()}
    return {**head, "model.embed_tokens.weight": torch.randn(10, 8), "lm_head.weight": torch.randn(10, 8)}


@pytest.fixture(scope="module")
def config(state_dict):
    return scaledp_config_from_torch(state_dict, num_heads=4)


@pytest.fixture(scope="module")
def checkpoint_dirs(tmp_path_factory, state_dict):
    root = tmp_path_factory.mktemp("ckpt")
    single, sharded, binary = root / "single", root / "sharded", root / "bin"
    for d in (single, sharded, binary):
        d.mkdir()
    save_file(state_dict, str(single / "model.safetensors"))
    names = sorted(state_dict)
    shards = {"model-00001-of-00002.safetensors": names[::2], "model-00002-of-00002.safetensors": names[1::2]}
    weight_map = {}
    for shard, shard_names in shards.items():
        save_file({n: state_dict[n] for n in shard_names}, str(sharded / shard))
        weight_map.update({n: shard for n in shard_names})
    (sharded / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    torch.save(state_dict, str(binary / "pytorch_model.bin"))
    return dict(single=single, sharded=sharded, bin=binary)


def test_config_is_detected_from_tensors(config):
    assert (config.depth, config.width, config.horizon, config.action_dim, config.state_dim, config.cond_dim,
            config.combine_hidden_dim, config.mlp_ratio) == (3, 32, 6, 14, 14, 24, 40, 4.0)
    assert config.bf16_timestep_embedding


@pytest.mark.parametrize("layout", ["single", "sharded", "bin"])
def test_every_file_layout_loads_the_same_params(checkpoint_dirs, state_dict, config, layout):
    loaded = load_state_dict(str(checkpoint_dirs[layout]), prefixes=("policy_head.",))
    assert set(loaded) == {n for n in state_dict if n.startswith("policy_head.")}
    params = scaledp_params_from_torch(loaded, config)
    reference = scaledp_params_from_torch(state_dict, config)
    jax.tree_util.tree_map(np.testing.assert_array_equal, params, reference)


def test_round_trip_to_torch_names(state_dict, config):
    back = scaledp_params_to_torch(scaledp_params_from_torch(state_dict, config))
    head = {n: v.numpy() for n, v in state_dict.items() if n.startswith("policy_head.")}
    assert set(back) == set(head)
    for name, value in head.items():
        np.testing.assert_array_equal(back[name], value, err_msg=name)


def test_missing_unexpected_and_misshaped_keys_are_listed(state_dict, config):
    broken = dict(state_dict)
    del broken["policy_head.blocks.1.mlp.fc2.bias"]
    del broken["policy_head.pos_embed"]
    broken["policy_head.blocks.0.attn.q_norm.weight"] = torch.ones(8)
    broken["policy_head.final_layer.linear.weight"] = torch.ones(7, 32)
    with pytest.raises(CheckpointError) as error:
        scaledp_params_from_torch(broken, config)
    message = str(error.value)
    for expected in ("missing 2", "policy_head.blocks.1.mlp.fc2.bias", "policy_head.pos_embed",
                     "unexpected 1", "policy_head.blocks.0.attn.q_norm.weight",
                     "mis-shaped 1", "policy_head.final_layer.linear.weight: (7, 32), expected (14, 32)"):
        assert expected in message, message


def test_config_mismatch_and_wrong_prefix(state_dict, config):
    import dataclasses

    with pytest.raises(CheckpointError, match="depth: checkpoint 3, config 4.*horizon: checkpoint 6, config 50"):
        scaledp_params_from_torch(state_dict, dataclasses.replace(config, depth=4, horizon=50))
    with pytest.raises(CheckpointError, match="no tensor under prefix 'head.'"):
        scaledp_params_from_torch(state_dict, config, prefix="head.")
    with pytest.raises(CheckpointError, match="pass num_heads"):
        scaledp_config_from_torch(state_dict)


def test_truncated_and_corrupt_files_raise(tmp_path, checkpoint_dirs):
    data = (checkpoint_dirs["single"] / "model.safetensors").read_bytes()
    (tmp_path / "model.safetensors").write_bytes(data[: len(data) - 100])
    with pytest.raises(CheckpointError, match="truncated"):
        load_state_dict(str(tmp_path / "model.safetensors"))
    (tmp_path / "junk.safetensors").write_bytes(b"\x05\x00\x00\x00\x00\x00\x00\x00{not")
    with pytest.raises(CheckpointError, match="not a readable safetensors"):
        load_state_dict(str(tmp_path / "junk.safetensors"))
    (tmp_path / "pytorch_model.bin").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="not a readable PyTorch checkpoint"):
        load_state_dict(str(tmp_path / "pytorch_model.bin"))
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        load_state_dict(str(tmp_path / "absent"))
    index = json.loads((checkpoint_dirs["sharded"] / "model.safetensors.index.json").read_text())
    lost = tmp_path / "lost_shard"
    lost.mkdir()
    (lost / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(CheckpointError, match="names shards that are not there"):
        load_state_dict(str(lost))


@pytest.mark.e2e
def test_cli_writes_an_orbax_checkpoint_that_reproduces_torch(tmp_path, checkpoint_dirs, torch_head):
    out = tmp_path / "converted"
    result = subprocess.run(
        [sys.executable, "-m", "pointvla_jax.convert", "scaledp", "--checkpoint", str(checkpoint_dirs["sharded"]),
         "--out", str(out), "--num-heads", "4", "--inject-blocks", "1,2"],
        capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert result.returncode == 0, result.stderr
    assert "wrote" in result.stdout
    params, config, description = load_params(str(out))
    assert config.inject_blocks == (1, 2) and description["prefix"] == "policy_head."
    rng = np.random.default_rng(0)
    noisy, cond, state = (rng.normal(size=s).astype(np.float32) for s in ((2, 6, 14), (2, 24), (2, 14)))
    points = rng.normal(size=(2, 32, 3)).astype(np.float32)
    t = np.array([3, 77], np.int32)
    with torch.no_grad():
        expected = torch_head.model_forward(torch.from_numpy(noisy), torch.from_numpy(t).long(),
                                            torch.from_numpy(cond), torch.from_numpy(state)).numpy()
    ours = jitted_expert(config)(params, noisy, t, cond, state, points)
    np.testing.assert_allclose(np.asarray(ours), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.e2e
def test_cli_reports_checkpoint_errors(tmp_path):
    (tmp_path / "model.safetensors").write_bytes(b"\x00" * 4)
    result = subprocess.run([sys.executable, "-m", "pointvla_jax.convert", "scaledp", "--checkpoint",
                             str(tmp_path), "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert result.returncode == 2 and "not a readable safetensors" in result.stderr


def test_random_bytes_and_lying_headers_are_clear_errors(tmp_path):
    random = tmp_path / "random.safetensors"
    random.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(CheckpointError, match=r"its first 8 bytes give a header of [\d,]+ bytes, the file has 4,096"):
        load_state_dict(str(random))
    header = json.dumps({"w": {"dtype": "F32", "shape": [4, 4], "data_offsets": [0, 16]}}).encode()
    lying = tmp_path / "lying.safetensors"
    lying.write_bytes(len(header).to_bytes(8, "little") + header + b"\0" * 64)
    with pytest.raises(CheckpointError, match=r"tensor w spans bytes 0..16, but F32 \[4, 4\] needs 64"):
        load_state_dict(str(lying))
    listed = tmp_path / "list.safetensors"
    listed.write_bytes((2).to_bytes(8, "little") + b"[]")
    with pytest.raises(CheckpointError, match="not a name → tensor map"):
        load_state_dict(str(listed))


def test_nan_and_inf_weights_are_refused_by_name(state_dict, config):
    from pointvla_jax.convert.state_dict import params_from_state_dict

    damaged = dict(state_dict)
    damaged["policy_head.blocks.1.mlp.fc2.weight"] = state_dict["policy_head.blocks.1.mlp.fc2.weight"].clone()
    damaged["policy_head.blocks.1.mlp.fc2.weight"][0, :3] = float("nan")
    damaged["policy_head.x_embedder.bias"] = state_dict["policy_head.x_embedder.bias"].clone()
    damaged["policy_head.x_embedder.bias"][0] = float("inf")
    with pytest.raises(CheckpointError, match=r"2 tensor\(s\) hold NaN or inf.*policy_head.blocks.1.mlp.fc2.weight "
                                              r"\(3 NaN, 0 inf of \d+\), policy_head.x_embedder.bias \(0 NaN, 1 inf"):
        scaledp_params_from_torch(damaged, config)
    shapes = {"proj": {"kernel": np.zeros((2, 3)), "bias": np.zeros(3)}}
    tensors = {"proj.weight": np.ones((3, 2), np.float32), "proj.bias": np.array([0, np.nan, 0], np.float32)}
    with pytest.raises(CheckpointError, match=r"fusion: 1 tensor\(s\) hold NaN or inf.*proj.bias \(1 NaN"):
        params_from_state_dict(tensors, shapes, what="fusion")


@pytest.mark.e2e
def test_cli_refuses_an_existing_out_unless_overwrite_and_replaces_it_whole(tmp_path, checkpoint_dirs):
    out = tmp_path / "converted"
    args = [sys.executable, "-m", "pointvla_jax.convert", "scaledp", "--checkpoint",
            str(checkpoint_dirs["single"] / "model.safetensors"), "--out", str(out), "--num-heads", "4"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    first = subprocess.run(args, capture_output=True, text=True, env=env)
    assert first.returncode == 0, first.stderr
    again = subprocess.run(args, capture_output=True, text=True, env=env)
    assert again.returncode == 2 and "exists; pass --overwrite to replace it" in again.stderr
    (out / "stale_file").write_text("from the first conversion")
    replaced = subprocess.run(args + ["--overwrite", "--inject-blocks", "1"], capture_output=True, text=True, env=env)
    assert replaced.returncode == 0, replaced.stderr
    _, config, _ = load_params(str(out))
    assert config.inject_blocks == (1,) and not (out / "stale_file").exists()
    assert sorted(os.listdir(tmp_path)) == ["converted"]  # no staging folder left beside it
    elsewhere = tmp_path / "notes"
    elsewhere.mkdir()
    (elsewhere / "mine.txt").write_text("not a checkpoint")
    refused = subprocess.run(args[:-4] + ["--out", str(elsewhere), "--num-heads", "4", "--overwrite"],
                             capture_output=True, text=True, env=env)
    assert refused.returncode == 2 and "is not a converted checkpoint" in refused.stderr
    assert (elsewhere / "mine.txt").exists()


def test_loading_a_directory_that_is_not_a_converted_checkpoint_says_so(tmp_path, checkpoint_dirs):
    with pytest.raises(CheckpointError, match="must be converted first with python -m pointvla_jax.convert"):
        (tmp_path / "hf").mkdir()
        (tmp_path / "hf" / "config.json").write_text(json.dumps({"model_type": "qwen2_vl"}))
        load_params(str(tmp_path / "hf"))
    (tmp_path / "workdir" / "export").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="looks like a training workdir: its export is .*workdir/export"):
        load_params(str(tmp_path / "workdir"))

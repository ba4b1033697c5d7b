"""The state-only reference (configs/sim_state.py, issue 12): object poses in the state, a prompt without
images, and its commands end to end.

MuJoCo work runs in a spawned worker process or in the commands' own processes (TensorFlow, imported by
other tests of the session, and MuJoCo's EGL renderer crash when they share one).
"""

import json
import os

import numpy as np
import pytest
from command_helpers import REPO, command_runner
from spawned_worker import SpawnedWorker

from pointvla_jax.sim.tasks import TASKS, state_names

SMOKE = os.path.join(REPO, "configs", "sim_state.py") + ":smoke"


def record_then_replay_in_closed_loop(seed: int) -> dict:
    """Worker: a TransferCube demo recorded with object state, then its actions replayed through
    `run_episode` (chunk execution); what each query saw next to what the demo recorded."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from pointvla_jax.sim.config import SimConfig
    from pointvla_jax.sim.demos import DemoRecorder
    from pointvla_jax.sim.env import AlohaSimEnv
    from pointvla_jax.sim.execution import ExecutionConfig
    from pointvla_jax.sim.rollout import ReplayPolicy, run_episode

    config = SimConfig(task="transfer_cube", cameras=(), point_cloud_cameras=(), object_state=True)
    episode, attempt = DemoRecorder(config).record(seed)
    assert episode is not None, attempt
    seen = []

    class SeeingReplay(ReplayPolicy):
        def act(self, observation):
            seen.append((observation.step, observation.state.copy()))
            return super().act(observation)

    env = AlohaSimEnv(config)
    result = run_episode(env, SeeingReplay(episode["action"]), seed, ExecutionConfig("chunk", execute_steps=25),
                         stop_on_success=False)
    return {"demo_state": episode["state"], "images": episode["images"], "seen": seen,
            "summary": result.summary(), "initial_poses": env.object_poses(seed),
            "robot_state_after": env.robot_state(), "state_after": env.state()}


@pytest.fixture(scope="module")
def replay():
    worker = SpawnedWorker(timeout_s=300)
    try:
        yield worker(record_then_replay_in_closed_loop, 0)
    finally:
        worker.close()


def test_demo_recording_and_closed_loop_give_the_same_state_vector(replay):
    states = replay["demo_state"]
    names = state_names(TASKS["transfer_cube"], object_state=True)
    assert states.shape == (400, 21) == (400, len(names)) and states.dtype == np.float32
    assert names[14:17] == ("box_x", "box_y", "box_z") and names[-4:] == ("box_qw", "box_qx", "box_qy", "box_qz")
    assert replay["images"] == {}  # no camera rendered
    # The object part is the cube's pose: where it was placed, then lifted by the transfer.
    np.testing.assert_array_equal(states[0, 14:], replay["initial_poses"][0].astype(np.float32))
    assert states[:, 16].max() > 0.1 > states[0, 16]
    np.testing.assert_array_equal(replay["state_after"][:14], replay["robot_state_after"])
    # Closed loop reads the same vector, same order, from the live simulator: bit for bit at every query.
    assert replay["summary"]["success"]
    assert [step for step, _ in replay["seen"]] == list(range(0, 400, 25))
    for step, state in replay["seen"]:
        np.testing.assert_array_equal(state, states[step], err_msg=f"step {step}")


def test_processor_and_vlm_without_cameras(tmp_path):
    import jax
    import jax.numpy as jnp

    from pointvla_jax.data.processor import VLAProcessor
    from pointvla_jax.data.tokenizer import build_tiny_processor_dir
    from pointvla_jax.models.qwen2_vl import Qwen2VL
    from pointvla_jax.models.qwen2_vl_config import Qwen2VLConfig, Qwen2VLTextConfig, Qwen2VLVisionConfig
    from pointvla_jax.models.tokens import VISION_TOKEN_FIELDS

    instruction = TASKS["transfer_cube"].instruction
    build_tiny_processor_dir(str(tmp_path), [instruction], vocab_size=512)
    processor = VLAProcessor(tmp_path, {}, max_length=256)
    batch = processor([{}, {}], [instruction, instruction], train=True)
    assert batch["pixel_values"].shape == (0, processor.patch_dim) and batch["image_grid_thw"].shape == (0, 3)
    assert not (batch["input_ids"] == processor.image_token_id).any() and batch["labels"].max() >= 0
    with pytest.raises(ValueError, match=r"unknown camera\(s\) \['top'\]"):
        processor([{"top": np.zeros((28, 28, 3), np.uint8)}], [instruction])

    # The VLM reads zero patches as no images: the same hidden states as pixel_values=None, also under jit.
    tokenizer = processor.tokenizer
    ids = {name: tokenizer.convert_tokens_to_ids(token) for name, token in VISION_TOKEN_FIELDS.items()}
    config = Qwen2VLConfig(
        text_config=Qwen2VLTextConfig(vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64,
                                      num_hidden_layers=1, num_attention_heads=2, num_key_value_heads=1,
                                      mrope_section=(2, 3, 3), max_position_embeddings=512),
        vision_config=Qwen2VLVisionConfig(depth=1, embed_dim=16, num_heads=2, hidden_size=32), **ids)
    model = Qwen2VL(config)
    inputs = (jnp.asarray(batch["input_ids"]), jnp.asarray(batch["attention_mask"]))
    params = model.init(jax.random.PRNGKey(0), *inputs)["params"]
    without = model.apply({"params": params}, *inputs)
    zero = jax.jit(lambda p, *a: model.apply({"params": p}, *a))(params, *inputs, jnp.asarray(batch["pixel_values"]),
                                                                  jnp.asarray(batch["image_grid_thw"]))
    np.testing.assert_allclose(np.asarray(zero), np.asarray(without), rtol=1e-6, atol=1e-6)


def test_eval_refuses_a_state_width_the_scenes_do_not_give():
    import importlib

    from pointvla_jax.eval.config import camera_map, sim_scenes

    config = importlib.import_module("configs.sim_state").get_config()
    scenes = sim_scenes(config, use_points=False, state_dim=21)
    assert camera_map(config) == {} and [s.name for s in scenes] == ["transfer_cube/standard"]
    assert scenes[0].sim.object_state and scenes[0].sim.cameras == () and not scenes[0].sim.has_point_cloud
    with pytest.raises(ValueError, match="object_state=false"):
        sim_scenes(config, use_points=False, state_dim=14)
    config.eval.sim.object_state = False
    with pytest.raises(ValueError, match="object_state=true"):
        sim_scenes(config, use_points=False, state_dim=21)


def test_make_demos_object_state_needs_one_state_width():
    from pointvla_jax.sim.make_demos import parse_args

    with pytest.raises(SystemExit):
        parse_args(["--tasks", "transfer_cube", "insertion", "--object-state", "--output", "/tmp/unused"])
    assert parse_args(["--tasks", "insertion", "--object-state", "--output", "/tmp/unused"]).object_state


@pytest.mark.e2e
def test_state_only_demos_train_and_one_closed_loop_episode(tmp_path):
    """The reference's three commands on configs/sim_state.py:smoke: 1 demo with object state, 3 training
    steps, one 20-step closed-loop episode without cameras (a smoke test, not a success test)."""
    run = command_runner(tmp_path)
    run("-m", "pointvla_jax.sim.make_demos", "--tasks", "transfer_cube", "--episodes-per-task", "1",
        "--object-state", "--output", str(tmp_path), "--name", "demos", "--cameras", "top", "--image-size", "28", "28",
        "--point-cloud-cameras")
    summary = json.loads((tmp_path / "demos" / "1.0.0" / "demos_summary.json").read_text())
    assert summary["object_state"] and len(summary["state_names"]["transfer_cube"]) == 21
    run("train.py", "--config", SMOKE, f"--config.workdir={tmp_path / 'train'}",
        f"--config.data.datasets.main.path={tmp_path / 'demos' / '1.0.0'}")
    export = tmp_path / "train" / "export"
    spec = json.loads((export / "policy.json").read_text())
    assert spec["cameras"] == {} and spec["point_cloud"] is None
    run("eval.py", "--config", SMOKE, f"--config.checkpoint={export}", f"--config.output_dir={tmp_path / 'eval'}")

    result = json.loads((tmp_path / "eval" / "sim.json").read_text())
    assert result["complete"] and not result["uses_point_cloud"]
    episode, = result["scenes"]["transfer_cube/standard"]["episodes"]
    assert episode["length"] == 20 and episode["num_queries"] == 2  # 20 steps, 10 executed per chunk

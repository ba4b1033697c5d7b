"""CI smoke test of configs/sim_height.py's commands (issue 24): height_range demos (the multimodal post scene) with
the arms' points removed (their per-episode platform height recorded) → train.py from the shipped 2D export (the
paper's recipe, and its control) → one closed-loop episode on a platform.

Checks the commands run end to end at CI size (configs/sim_height.py:smoke) and that the recipe trains what it says,
not that the policy succeeds. Every step runs in its own process, as the commands do.
"""

import json
import os

import pytest
from command_helpers import REPO, command_runner

from configs import sim_height
from pointvla_jax.sim.config import Variant, parse_demo_file_path

CONFIG = os.path.join(REPO, "configs", "sim_height.py")


def test_recipe_and_control_train_the_parts_they_name():
    pointvla, control = sim_height.get_config(), sim_height.get_config("control")
    assert pointvla.model.expert.inject_blocks == (1, 2, 3, 4, 5) and control.model.expert.inject_blocks == ()
    assert tuple(pointvla.freeze.frozen) == tuple(control.freeze.frozen) == ("*",)
    assert tuple(control.freeze.trainable) == ("expert/final_layer/*",)
    assert set(pointvla.freeze.trainable) == {"expert/injector/*", "expert/final_layer/*"}
    for key in ("num_steps", "batch_size", "init_checkpoint", "num_episodes"):  # the equal budget
        assert pointvla[key] == control[key], key
    assert pointvla.optimizer.to_dict() == control.optimizer.to_dict()
    assert pointvla.eval.sim.to_dict() == control.eval.sim.to_dict()
    assert pointvla.eval.sim.variants == ("height_range",) and pointvla.eval.sim.hold_last_point_cloud
    assert pointvla.eval.sim.platform_heights == sim_height.TEST_HEIGHTS
    # The evaluation's scene is the demos' family: its heights drawn per seed, on the same post.
    assert {key: pointvla.eval.sim[key] for key in sim_height.SCENE} == sim_height.SCENE
    assert pointvla.workdir != control.workdir and pointvla.output_dir != control.output_dir


@pytest.mark.parametrize("option, export", [("", "export_height_pointvla"), ("control", "export_height_2d")])
def test_shipped_height_exports_read_what_their_config_feeds_them(option, export):
    """The shipped exports of the range experiment (experiments/sim/README.md) match the config that evaluates
    them: the same camera and, for PointVLA, the config's crop, point count and sampling; the control no cloud."""
    config = sim_height.get_config(option or None)
    with open(os.path.join(REPO, "experiments", "sim", export, "policy.json")) as f:
        metadata = json.load(f)
    assert metadata["cameras"] == {camera: list(size) for camera, size in config.data.cameras.items()}
    points = metadata.get("point_cloud")
    if option == "control":
        assert points is None and config.model.expert.inject_blocks == ()
    else:
        wanted = config.data.point_cloud
        for key in ("num_points", "point_dim", "sampling"):
            assert points[key] == wanted[key], key
        assert (tuple(points["crop_low"]), tuple(points["crop_high"])) == (wanted.crop_low, wanted.crop_high)


def test_constant_points_control_differs_from_the_recipe_by_what_the_encoder_reads_alone():
    recipe, constant = sim_height.get_config(), sim_height.get_config("constant_points")
    assert constant.model.expert.point_input == "constant" and "point_input" not in recipe.model.expert
    assert constant.model.expert.inject_blocks == recipe.model.expert.inject_blocks
    assert constant.freeze.to_dict() == recipe.freeze.to_dict()  # the same trainable parts: equal capacity
    for key in ("num_steps", "batch_size", "init_checkpoint", "num_episodes"):
        assert constant[key] == recipe[key], key
    assert constant.eval.sim.to_dict() == recipe.eval.sim.to_dict()
    assert constant.workdir != recipe.workdir and constant.output_dir != recipe.output_dir
    with pytest.raises(ValueError, match="'constant_points' is a control of its own"):
        sim_height.get_config("constant_points,control")


def test_constant_points_reaches_the_policy_initialised_from_the_2d_export():
    """The init checkpoint's sizes win, but what the encoder reads is the run's (`training.policy_setup`)."""
    import jax

    from pointvla_jax.training.policy_setup import initial_policy

    for option, point_input in (("", "cloud"), ("constant_points", "constant")):
        model, params = initial_policy(sim_height.get_config(option), None, jax.random.PRNGKey(0))
        assert model.config.expert.point_input == point_input
        assert model.config.expert.inject_blocks == sim_height.INJECT_BLOCKS and "injector" in params["expert"]


def test_train_vlm_arm_and_its_control_differ_from_the_recipe_by_the_vlm_alone():
    vlm, vlm_control = sim_height.get_config("train_vlm"), sim_height.get_config("train_vlm,control")
    recipe = sim_height.get_config()
    assert vlm.freeze == vlm_control.freeze == "pointvla"  # the expert frozen but its final layer; the VLM trained
    assert vlm.model.expert.inject_blocks == recipe.model.expert.inject_blocks
    assert not vlm_control.model.expert.inject_blocks
    for key in ("batch_size", "init_checkpoint", "num_episodes"):
        assert vlm[key] == vlm_control[key] == recipe[key], key
    assert vlm.num_steps == vlm_control.num_steps == sim_height.TRAIN_VLM_STEPS  # the pair's equal budget
    assert vlm.eval.sim.to_dict() == vlm_control.eval.sim.to_dict() == recipe.eval.sim.to_dict()
    assert len({c.workdir for c in (vlm, vlm_control, recipe)}) == 3
    assert len({c.output_dir for c in (vlm, vlm_control, recipe)}) == 3


def test_single_height_arms_train_at_one_height_and_test_on_the_papers_52_mm():
    """The paper's Height Adaptability row: the recipe and its control, trained on one-height demos, evaluated at
    the training height and on a 52 mm block of the cube's footprint, the same seeds for both."""
    from pointvla_jax.eval.config import scene_variants

    single, single_control = sim_height.get_config("single_height"), sim_height.get_config("single_height,control")
    recipe = sim_height.get_config()
    assert single.data.datasets.main.path == single_control.data.datasets.main.path == sim_height.SINGLE_HEIGHT_DEMOS
    assert single.freeze.to_dict() == recipe.freeze.to_dict()
    assert single.model.expert.inject_blocks == sim_height.INJECT_BLOCKS
    assert not single_control.model.expert.inject_blocks
    for key in ("num_steps", "batch_size", "init_checkpoint", "num_episodes"):
        assert single[key] == single_control[key], key
    assert single.eval.sim.to_dict() == single_control.eval.sim.to_dict()
    variants = scene_variants(single)
    assert [(v.kind, v.platform_height) for v in variants] == [("standard", 0.0), ("height", 0.052)]
    assert all(v.platform_margin == 0.0 and v.pick_slide == 0.0 for v in variants)
    assert len({c.workdir for c in (single, single_control, recipe)}) == 3
    assert len({c.output_dir for c in (single, single_control, recipe)}) == 3


def test_photo_option_evaluates_the_photo_with_no_points_for_an_empty_crop():
    photo, recipe = sim_height.get_config("photo"), sim_height.get_config()
    assert photo.eval.sim.variants == ("photo",) and photo.eval.sim.empty_point_cloud == "no_points"
    assert recipe.eval.sim.empty_point_cloud == "error" and photo.num_episodes == 50
    assert photo.output_dir != recipe.output_dir and photo.eval.sim.first_seed == recipe.eval.sim.first_seed
    assert sim_height.get_config("control,photo").eval.sim.to_dict() == photo.eval.sim.to_dict()


@pytest.fixture(scope="module")
def height_demos(tmp_path_factory):
    """One height_range demo, arms' points removed, shared by both arms' smoke runs: (dataset path, shared dir)."""
    shared = tmp_path_factory.mktemp("height_demos")
    command_runner(shared)(
        "-m", "pointvla_jax.sim.make_demos", "--tasks", "transfer_cube", "--episodes-per-task", "1",
        "--output", str(shared), "--name", "demos", "--cameras", "top", "--image-size", "48", "64",
        "--num-points", "64", "--sampling", "farthest", "--variant", "height_range",
        "--platform-height-range", "0", "0.2", "--platform-height-modes", "3", "--platform-height-jitter", "0.005",
        "--platform-margin", "-0.01", "--pick-slide", "0.06", "--hold-last-point-cloud",
        "--depth-size", "96", "128")
    return shared / "demos" / "1.0.0", shared


@pytest.mark.e2e  # make_demos in a subprocess (the fixture)
def test_make_demos_records_the_platform_height_per_episode(height_demos):
    dataset, _ = height_demos
    summary = json.loads((dataset / "demos_summary.json").read_text())
    scene = Variant("height_range", **sim_height.SCENE)  # the fixture's make_demos flags
    drawn = scene.platform_height_for(0)
    assert summary["variant"] == scene.name and summary["platform_height_range"] == [0.0, 0.2]
    log = summary["tasks"]["transfer_cube"]
    assert log["attempt_log"][0]["platform_height"] == drawn
    # --hold-last-point-cloud: the count of steps that held an earlier cloud is recorded, per attempt and in all.
    held = log["attempt_log"][0]["held_point_cloud_steps"]
    assert held >= 0 and log["held_point_cloud_steps"] == held and log["episodes_with_held_point_clouds"] == (held > 0)

    import tensorflow_datasets as tfds

    episodes = list(tfds.builder_from_directory(str(dataset)).as_dataset(split="train"))
    recorded = episodes[0]["episode_metadata"]["file_path"].numpy().decode()
    assert parse_demo_file_path(recorded) == {"task": "transfer_cube", "variant": scene.name, "seed": 0,
                                              "platform_height": drawn}
    # Without the arms the workspace box holds only the cube at reset: fewer points than asked, all stored.
    first = next(episodes[0]["steps"].as_numpy_iterator())
    assert 0 < len(first["observation"]["point_cloud"]) < 64


@pytest.mark.e2e  # make_demos, train.py and eval.py in subprocesses
@pytest.mark.parametrize("option", ["smoke"])  # the control differs by its config alone, checked above
def test_height_demos_train_and_one_closed_loop_episode(tmp_path, height_demos, option):
    dataset, shared = height_demos
    run = command_runner(shared)  # one compilation cache for both arms' runs
    config = f"{CONFIG}:{option}"
    run("train.py", "--config", config, f"--config.workdir={tmp_path / 'train'}",
        f"--config.data.datasets.main.path={dataset}")
    export = tmp_path / "train" / "export"
    # With photo, a second scene: the photo, where the robot-free crop is empty from the first step.
    run("eval.py", "--config", f"{config},photo", f"--config.checkpoint={export}",
        f"--config.output_dir={tmp_path / 'eval'}")

    result = json.loads((tmp_path / "eval" / "sim.json").read_text())
    assert result["complete"] and result["uses_point_cloud"] == (option == "smoke")
    scene = "transfer_cube/height_100mm_margin-10mm_slide60mm"
    assert list(result["scenes"]) == [scene, "transfer_cube/photo"]
    episode, = result["scenes"][scene]["episodes"]
    assert episode["length"] == 20 and episode["num_queries"] == 2 and episode["platform_height"] == 0.1
    assert episode["held_point_cloud_steps"] == 0  # hold_last_point_cloud is on; reset's cloud has the cube
    assert episode["empty_point_cloud_steps"] == 0 and result["scenes"][scene]["held_point_cloud_steps"] == 0
    # empty_point_cloud="no_points": every query read the photo scene's empty cloud as holding no points.
    photo = result["scenes"]["transfer_cube/photo"]
    assert photo["episodes_with_empty_point_clouds"] == 1 and photo["held_point_cloud_steps"] == 0
    assert photo["empty_point_cloud_steps"] >= photo["episodes"][0]["num_queries"] == 2
    assert set(photo["photo"]) >= {"criterion_met_rate", "average_reaches", "average_grasp_attempts"}

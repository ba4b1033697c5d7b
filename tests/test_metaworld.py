"""Meta-World behind the episode loop (issue 36): configurations by seed, the depth camera's cloud against
MuJoCo's own ray caster, the 9-D state, scripted-expert demonstrations, the episode's end, bad input, and
(e2e) make_demos → train.py → eval.py on configs/metaworld.py:smoke.

MuJoCo work runs in a spawned worker (tests/metaworld_workers.py); this process checks the data.
"""

import json
import os

import metaworld_workers
import numpy as np
import pytest
from command_helpers import REPO, command_runner

from pointvla_jax.sim import metaworld_tasks
from pointvla_jax.sim.config import SimConfig, Variant

os.environ.setdefault("MUJOCO_GL", "egl")


def test_task_facts(sim):
    groups = metaworld_tasks.DIFFICULTY_GROUPS
    assert len(metaworld_tasks.TASK_NAMES) == 50 and {k: len(v) for k, v in groups.items()} == {
        "easy": 28, "medium": 11, "hard": 6, "very_hard": 5}
    assert len(metaworld_tasks.BENCHMARK_TASKS) == 22 and metaworld_tasks.difficulty("stick-pull") == "very_hard"
    names = {name.removesuffix("-v3") for name in sim(metaworld_workers.metaworld_task_names)}
    assert names == set(metaworld_tasks.TASK_NAMES)  # every task has an instruction, and no other name


@pytest.mark.parametrize("name, message", [("pick-place-v3", "without the '-v3' suffix"),
                                           ("pick_place", r"expected one of \['assembly'")])
def test_unknown_task_lists_the_valid_ones(name, message):
    with pytest.raises(ValueError, match=message):
        metaworld_tasks.check_task(name)
    with pytest.raises(ValueError, match="unknown Meta-World task"):
        SimConfig(suite="metaworld", task=name, cameras=("corner2",), point_cloud_cameras=())


@pytest.mark.parametrize("changes, message", [
    (dict(cameras=("top",)), r"unknown cameras \['top'\]; the metaworld scenes have \('topview', 'corner'"),
    (dict(robot_filter="kinematic"), "9-D state holds no joint angles"),
    (dict(episode_len=501), "ends every episode at 500 steps"),
    (dict(variant=Variant("height", platform_height=0.05)), "standard scenes only"),
    (dict(object_state=True), "never object poses"),
    (dict(suite="isaac"), "SimConfig.suite: expected one of"),
])
def test_bad_metaworld_configs_are_named(changes, message):
    with pytest.raises(ValueError, match=message):
        metaworld_workers.config(**changes)


def test_metaworld_config_facts():
    config = metaworld_workers.config()
    assert config.state_dim == 9 and config.action_dim == 4 and config.max_steps == 200 and config.control_hz == 80
    assert config.instruction == "Pick up the puck and place it at the goal."
    assert config.state_names[:3] == ("hand_x", "hand_y", "hand_z")


def test_a_seed_fixes_the_configuration(sim):
    out = sim(metaworld_workers.seeds_fix_configurations, "pick-place")
    a, b, c = out["a"], out["b"], out["c"]
    np.testing.assert_array_equal(a["objects"], b["objects"])
    np.testing.assert_array_equal(a["goal"], b["goal"])
    np.testing.assert_array_equal(a["image"], b["image"])  # the same scene renders the same pixels
    assert np.abs(a["objects"][:3] - c["objects"][:3]).max() > 1e-3 or np.abs(a["goal"] - c["goal"]).max() > 1e-3
    # The state is the hand and the finger sites (9-D, float32), read from the physics.
    assert c["state"].shape == (9,) and c["state"].dtype == np.float32
    np.testing.assert_allclose(c["state"], out["sites"], atol=1e-6)
    assert min(out["camera_up_z"]) >= 0  # no fixed camera renders upside down (topview looks straight down)
    np.testing.assert_allclose(out["corner2_position"], metaworld_tasks.DP3_CAMERA_POSITIONS["corner2"])


def test_depth_cloud_agrees_with_mujocos_ray_caster(sim):
    out = sim(metaworld_workers.depth_against_mujoco_rays, "shelf-place", 3)
    assert len(out["ranges"]) > 500
    hit = out["rays"] > 0
    assert hit.mean() > 0.99
    # metric depth + pinhole intrinsics + the camera's pose put each pixel's point where MuJoCo's ray meets a geom;
    # a few silhouette pixels of the arm differ (the ray meets a collision mesh the rasteriser's pixel centre
    # misses, or the reverse: 4 of 835 here)
    error = np.abs(out["ranges"][hit] - out["rays"][hit])
    assert np.median(error) < 1e-5 and np.mean(error < 1e-3) > 0.98
    table = np.array([body == "tablelink" for body in out["geoms"]])
    assert table.sum() > 100
    assert np.abs(out["points"][table, 2]).max() < 1e-3  # every table point the camera sees lies on z = 0
    cloud, mask = out["cloud"], out["mask"]
    assert cloud.shape == (256, 3) and mask.all()  # the shelf, the block and the hand fill the crop
    low, high = np.array(metaworld_tasks.DEFAULT_CROP_LOW), np.array(metaworld_tasks.DEFAULT_CROP_HIGH)
    assert np.all(cloud >= low) and np.all(cloud <= high)  # cropped: no table plane


def test_expert_demonstration_records_what_a_robot_sees(sim):
    out = sim(metaworld_workers.expert_demonstration, "pick-place", 11)
    episode, attempt = out["episode"], out["attempt"]
    assert attempt["success"] and out["checked"]["success"]  # rendering changes nothing of the physics
    length = len(episode["action"])
    assert 10 < length < 200
    assert episode["state"].shape == (length, 9) and episode["action"].shape == (length, 4)
    assert np.abs(episode["action"]).max() <= 1.0  # clipped to the action box Meta-World executes
    assert episode["images"]["corner2"].shape == (length, 64, 64, 3)
    assert len(episode["point_cloud"]) == length and all(c.shape[1] == 3 for c in episode["point_cloud"])
    assert episode["language_instruction"] == metaworld_tasks.INSTRUCTIONS["pick-place"]
    assert episode["file_path"] == "sim://pick-place/standard/seed=11"


def test_a_step_past_the_episode_never_reaches_metaworld(sim):
    out = sim(metaworld_workers.steps_past_the_episode, 5)
    assert "step 6 is past the episode's 5 steps" in out["error"]
    assert out["metaworld_steps"] == 5


def test_episode_loop_runs_a_metaworld_scene(sim):
    out = sim(metaworld_workers.still_episode, 5_000_000, 12)
    assert not out["success"] and out["length"] == 12 and out["num_queries"] == 2
    assert out["frames"] == (12, 64, 64, 3)


def test_make_demos_flags_are_checked_per_suite(capsys):
    from pointvla_jax.sim.make_demos import parse_args

    args = parse_args(["--suite", "metaworld", "--output", "/tmp/x"])
    assert args.tasks == list(metaworld_tasks.BENCHMARK_TASKS) and args.cameras == ["corner2"]
    assert args.robot_filter == "none" and args.num_points == 512 and args.sampling == "farthest"
    assert parse_args(["--output", "/tmp/x"]).cameras == ["top", "left_wrist", "right_wrist"]  # gym-aloha's
    for argv, message in ((["--tasks", "pick-place"], "unknown aloha task"),
                          (["--suite", "metaworld", "--tasks", "pick-plate"], "unknown metaworld task"),
                          (["--suite", "metaworld", "--variant", "height"], "standard scenes only")):
        with pytest.raises(SystemExit):
            parse_args([*argv, "--output", "/tmp/x"])
        assert message in capsys.readouterr().err


def test_eval_scenes_of_metaworld():
    from configs import metaworld
    from pointvla_jax.eval.config import sim_scenes

    config = metaworld.get_config()
    scenes = sim_scenes(config, use_points=True, state_dim=9)
    assert [s.name for s in scenes] == [f"{t}/standard" for t in metaworld_tasks.BENCHMARK_TASKS]
    assert all(s.sim.metaworld and s.sim.num_points == 512 for s in scenes)
    config.eval.sim.tasks = ("pick-place", "pick-plate")
    with pytest.raises(ValueError, match=r"unknown metaworld tasks \['pick-plate'\]; expected some of"):
        sim_scenes(config, use_points=True)
    config.eval.sim.tasks = ("pick-place",)
    config.eval.sim.cameras = {"corner2": "top"}
    with pytest.raises(ValueError, match="not one of the metaworld scenes'"):
        sim_scenes(config, use_points=True)


@pytest.mark.e2e
def test_demos_train_and_evaluate_end_to_end(tmp_path):
    """configs/metaworld.py:base,smoke on make_demos' Meta-World demos, then its closed loop (1 episode)."""
    run = command_runner(tmp_path)
    run("-m", "pointvla_jax.sim.make_demos", "--suite", "metaworld", "--tasks", "pick-place",
        "--episodes-per-task", "1", "--image-size", "48", "48", "--num-points", "64", "--output", str(tmp_path),
        "--name", "demos")
    demos = tmp_path / "demos" / "1.0.0"
    summary = json.loads((demos / "demos_summary.json").read_text())
    assert summary["suite"] == "metaworld" and summary["tasks"]["pick-place"]["episodes"] == 1
    config = os.path.join(REPO, "configs", "metaworld.py") + ":base,smoke"
    run("train.py", "--config", config, f"--config.workdir={tmp_path / 'train'}",
        f"--config.data.datasets.main.path={demos}")
    run("eval.py", "--config", config, f"--config.checkpoint={tmp_path / 'train' / 'export'}",
        f"--config.output_dir={tmp_path / 'eval'}")
    result = json.loads((tmp_path / "eval" / "sim.json").read_text())
    episode, = result["scenes"]["pick-place/standard"]["episodes"]
    assert result["complete"] and episode["length"] == 10 and episode["num_queries"] == 3  # 4 executed per chunk


def test_arms_differ_only_by_the_point_branch_and_base_is_from_scratch():
    from configs import metaworld

    point, control, base = (metaworld.get_config(arg) for arg in (None, "control", "base"))
    assert point.init_checkpoint == control.init_checkpoint == metaworld.DEFAULT_INIT_CHECKPOINT
    assert point.model.expert.inject_blocks == metaworld.INJECT_BLOCKS and control.model.expert.inject_blocks == ()
    assert point.freeze.trainable == ("expert/injector/*", "expert/final_layer/*")
    assert control.freeze.trainable == ("expert/final_layer/*",) and point.freeze.frozen == control.freeze.frozen
    same = ("num_steps", "batch_size", "optimizer", "data", "processor", "num_episodes")
    assert {key for key in same if point[key] != control[key]} == set()
    assert point.eval.sim == control.eval.sim and point.data.datasets.main.path == metaworld.FEWSHOT_DEMOS
    assert base.init_checkpoint == "" and base.freeze == "none" and base.model.expert.inject_blocks == ()
    assert base.data.datasets.main.path == metaworld.BASE_DEMOS and base.workdir != point.workdir
    assert base.model.vlm == point.model.vlm and base.model.expert.depth == point.model.expert.depth
    assert point.eval.sim.first_seed // 50 > 900_000 // 50  # no evaluated configuration is a demo's


def test_points_only_row_sees_the_scene_through_its_cloud_alone():
    from configs import metaworld

    point, points_only = metaworld.get_config(), metaworld.get_config("points_only")
    assert points_only.init_checkpoint == "" and dict(points_only.processor.camera_sizes) == {}
    assert dict(points_only.eval.sim.cameras) == {} and points_only.eval.sim.point_cloud_cameras == ("corner2",)
    assert points_only.model.expert.inject_blocks == tuple(range(points_only.model.expert.depth))
    assert points_only.freeze.frozen == ("vlm/visual/*",) and points_only.freeze.trainable == ()
    same = ("num_steps", "batch_size", "optimizer", "num_episodes")
    assert {key for key in same if point[key] != points_only[key]} == set()
    data, data_of_points_only = point.data.to_dict(), points_only.data.to_dict()
    assert data.pop("cameras") == {"corner2": (84, 84)} and data_of_points_only.pop("cameras") == {}
    assert data == data_of_points_only  # the same 10 demos per task, the same cloud
    assert points_only.workdir != point.workdir and points_only.output_dir != point.output_dir
    with pytest.raises(ValueError, match="points_only"):
        metaworld.get_config("control,points_only")


def _sim_json(path, successes: dict[str, list[bool]], seeds) -> str:
    scenes = {f"{task}/standard": {"task": task, "variant": "standard", "success_rate": float(np.mean(wins)),
                                   "average_stages_completed": float(np.mean(wins)), "average_length": 100.0,
                                   "episodes": [{"seed": s, "success": w, "stages_completed": int(w), "length": 100}
                                                for s, w in zip(seeds, wins)]}
              for task, wins in successes.items()}
    path.mkdir()
    (path / "sim.json").write_text(json.dumps({"mode": "sim", "complete": True, "seeds": list(seeds),
                                               "uses_point_cloud": True, "scenes": scenes}))
    return str(path)


def test_benchmark_table_groups_tasks_and_pairs_all_episodes(tmp_path, capsys):
    from pointvla_jax.eval.benchmark_table import main

    seeds = [5_000_000 + i for i in range(4)]
    control = _sim_json(tmp_path / "control", {"push": [True, False, False, False], "pick-place": [False] * 4,
                                               "soccer": [True, True, False, False]}, seeds)
    point = _sim_json(tmp_path / "point", {"push": [True, True, True, False], "pick-place": [True, True, False, False],
                                           "soccer": [False, True, True, False]}, seeds)
    main([f"control={control}", f"PointVLA={point}", "--output_dir", str(tmp_path / "table")])
    table = json.loads((tmp_path / "table" / "benchmark.json").read_text())
    assert table["groups"]["hard"]["tasks"] == ["push", "pick-place"]
    assert table["groups"]["hard"]["PointVLA"] == pytest.approx(100 * (3 / 4 + 2 / 4) / 2)
    assert table["groups"]["medium"]["control"] == pytest.approx(50.0)
    every = table["paired"]["PointVLA"]["all"]
    assert (every["both"], every["only_reference"], every["only_model"], every["neither"]) == (2, 1, 5, 4)
    assert every["p_value"] == pytest.approx(2 * (1 + 6) / 2**6)  # exact McNemar on 1 against 5
    assert table["published"]["DP3"]["medium"] == 61.6
    assert (tmp_path / "table" / "benchmark.png").stat().st_size > 0 and "| push | hard |" in capsys.readouterr().out
    aloha = _sim_json(tmp_path / "aloha", {"transfer_cube": [True] * 4}, seeds)
    with pytest.raises(SystemExit):
        main([f"a={aloha}", "--output_dir", str(tmp_path / "t2")])
    assert "not Meta-World tasks" in capsys.readouterr().err


@pytest.mark.parametrize("option, export", [("", "export_pointvla"), ("control", "export_2d")])
def test_shipped_metaworld_exports_read_what_their_config_feeds_them(option, export):
    """experiments/metaworld's exports match configs/metaworld.py: its camera and, for PointVLA, its cloud."""
    from configs import metaworld

    config = metaworld.get_config(option or None)
    with open(os.path.join(REPO, "experiments", "metaworld", export, "policy.json")) as f:
        metadata = json.load(f)
    assert metadata["cameras"] == {camera: list(size) for camera, size in config.data.cameras.items()}
    points = metadata["point_cloud"]
    if option == "control":
        assert points is None
    else:
        wanted = config.data.point_cloud
        assert {key: points[key] for key in ("num_points", "point_dim", "sampling")} == \
            {key: wanted[key] for key in ("num_points", "point_dim", "sampling")}
        assert (tuple(points["crop_low"]), tuple(points["crop_high"])) == (wanted.crop_low, wanted.crop_high)


@pytest.mark.e2e
@pytest.mark.parametrize("export", ["export_pointvla", "export_2d"])
def test_shipped_metaworld_export_runs_through_the_contract_command(tmp_path, export):
    """`eval.py --config configs/metaworld.py --config.checkpoint=EXPORT` with the issue's overrides, as shipped."""
    run = command_runner(tmp_path)
    run("eval.py", "--config", os.path.join(REPO, "configs", "metaworld.py"),
        f"--config.checkpoint={os.path.join(REPO, 'experiments', 'metaworld', export)}",
        f"--config.output_dir={tmp_path / 'eval'}", "--config.num_episodes=1", "--config.eval.sim.max_steps=16",
        "--config.eval.sim.first_seed=6000000", "--config.eval.sim.tasks=('pick-place',)")
    result = json.loads((tmp_path / "eval" / "sim.json").read_text())
    assert result["complete"] and result["uses_point_cloud"] == (export == "export_pointvla")
    scene = result["scenes"]["pick-place/standard"]
    assert scene["num_episodes"] == 1 and 0.0 <= scene["success_rate"] <= 1.0
    episode, = scene["episodes"]
    assert episode["seed"] == 6_000_000 and episode["length"] == 16 and episode["num_queries"] == 2

"""Simulation: point clouds, scripted demonstrations, scene variants, the episode loop.

MuJoCo work runs in one spawned worker process (see tests/sim_workers.py); this process
only checks the returned data. The RLDS dataset make_demos writes is checked in test_sim_smoke.py,
from the demo its smoke run trains on.
"""

import os

import numpy as np
import pytest
import sim_workers

os.environ.setdefault("MUJOCO_GL", "egl")


def test_point_cloud_lands_on_the_box(sim):
    out = sim(sim_workers.box_point_cloud, 3)
    box = out["box"]
    # The cube (4 cm, centre at z = 0.02) seen from the top camera: its top face at z = 0.04,
    # centred on the box within a few millimetres.
    assert out["top_count"] > 20
    assert abs(out["near_max_z"] - (box[2] + 0.02)) < 0.002
    assert np.linalg.norm(out["top_centroid"][:2] - box[:2]) < 0.004
    cloud = out["cloud"]
    assert cloud.shape == (256, 3) and cloud.dtype == np.float32
    assert out["mask"].shape == (256,) and out["mask"].dtype == bool and out["mask"].sum() > 100
    assert np.all(cloud[:, 2] >= 0.002) and np.all(np.abs(cloud[:, 0]) <= 0.45)  # cropped: no table plane
    assert out["image"].shape == (48, 64, 3) and out["image"].dtype == np.uint8
    assert out["state"].shape == (14,) and out["state"].dtype == np.float32


def test_scripted_transfer_cube_succeeds(sim):
    out = sim(sim_workers.scripted_episode, "transfer_cube", 0)
    assert out["plan_shape"] == (400, 14)
    assert out["success"] and out["stages_completed"] == 4
    assert out["length"] < 400 and out["num_queries"] == -(-out["length"] // 100)


def test_height_variant_raises_the_objects(sim):
    heights = sim(sim_workers.object_heights, "insertion", 0.052)
    for standard, raised in zip(heights["standard"], heights["height"]):
        assert raised - standard == pytest.approx(0.052, abs=0.002)


def test_photo_variant_has_no_collision_geometry(sim):
    out = sim(sim_workers.photo_scene)
    assert out["geom_names"] == ["box_photo"]
    assert out["contype"] == [0] and out["conaffinity"] == [0]
    assert out["plate_size"][2] * 2 <= 0.001 + 1e-9  # flat
    assert 0 < out["plate_z"] < 0.002  # lies on the table and stays there
    # Holding still succeeds; the scripted grasp closes on the plate and fails.
    assert out["hold"]["success"] and out["hold"]["photo"]["grasp_attempts"] == 0
    assert not out["grasping"]["success"] and out["grasping"]["photo"]["grasp_attempts"] >= 1
    assert out["grasping"]["stages_completed"] == 0


@pytest.mark.parametrize("mode", ["chunk", "temporal_ensemble"])
def test_run_episode_with_a_trivial_policy(sim, mode, tmp_path):
    video = tmp_path / ("episode.mp4" if mode == "chunk" else "episode.gif")
    out = sim(sim_workers.trivial_rollout, mode, str(video))
    assert video.stat().st_size > 0
    summary = out["summary"]
    assert summary["length"] == 20 and not summary["success"] and summary["photo"] is None
    assert out["rewards"].shape == (20,)
    assert out["frames"].shape == (10, 48, 64, 3) and out["frames"].dtype == np.uint8
    steps = [s for s, _, _ in out["seen"]]
    assert steps == ([0, 5, 10, 15] if mode == "chunk" else [0, 4, 8, 12, 16])
    assert summary["num_queries"] == len(steps)
    assert all(cloud == (256, 3) and image == (48, 64, 3) for _, cloud, image in out["seen"])


def test_demo_action_t_follows_observation_t_through_closed_loop_execution(sim):
    """The recorded action of step t is the one taken after observing step t, and the executed chunk's
    row 0 is applied at the step whose observation the policy saw: replaying a demo's own chunks
    (chunk execution, then ACT's temporal ensembling) shows the policy the demo's observations bit
    for bit at every query and completes the task. (The pipeline's chunk of frame t = actions[t:t+K]
    is tested in test_data_pipeline.)"""
    out = sim(sim_workers.demo_alignment, 0)
    states, images = out["demo_state"], out["demo_image"]
    assert states.shape == (400, 14) and out["demo_action"].shape == (400, 14)
    # Position control: the arms move towards the action of step t between observations t and t+1.
    moved = np.abs(states[1:] - states[:-1]).sum()
    toward = np.abs(out["demo_action"][:-1] - states[1:]).sum() < np.abs(out["demo_action"][:-1] - states[:-1]).sum()
    assert moved > 0 and toward
    for mode, queries in (("chunk", list(range(0, 400, 25))), ("temporal_ensemble", list(range(0, 400, 5)))):
        run = out[mode]
        assert run["summary"]["success"] and run["summary"]["stages_completed"] == 4, mode
        assert [step for step, _, _ in run["seen"]] == queries, mode
        for step, state, image in run["seen"]:
            np.testing.assert_array_equal(state, states[step], err_msg=f"{mode} step {step}")
            np.testing.assert_array_equal(image, images[step], err_msg=f"{mode} step {step}")

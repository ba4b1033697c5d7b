"""The two gym-aloha tasks as data: scenes, objects, instructions, initial poses and rewards.

Rewards follow gym-aloha's four stages; contacts with a platform of the height variant
count as contacts with the table. Nothing here imports dm_control or a renderer.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from gym_aloha.utils import sample_box_pose, sample_insertion_pose

LEFT_FINGER = "vx300s_left/10_left_gripper_finger"
RIGHT_FINGER = "vx300s_right/10_right_gripper_finger"
SOCKET_GEOMS = ("socket-1", "socket-2", "socket-3", "socket-4")
STATE_DIM = ACTION_DIM = 14
# The robot state and action layout (gym-aloha's qpos): per arm 6 joints, then the gripper opening.
ROBOT_STATE_NAMES = tuple(f"{arm}_{joint}" for arm in ("left", "right")
                          for joint in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate",
                                        "gripper"))
OBJECT_POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")  # a free joint's qpos: position, then quaternion
ARMS = ("left", "right")  # also the order of gym-aloha's mocap bodies and welds
# The grasp point of a gripper: on its link's x axis (the fingers' direction), where the
# finger pads are. The fingers span 6.4-15.4 cm along it and pinch near their tips.
GRASP_OFFSET = np.array([0.13, 0.0, 0.002])


def grasp_point(physics, arm: str) -> np.ndarray:
    """(3,) world position of `arm`'s grasp point in a gym-aloha scene now."""
    link = f"vx300s_{arm}/gripper_link"
    return physics.named.data.xpos[link] + physics.named.data.xmat[link].reshape(3, 3) @ GRASP_OFFSET


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """What defines a task.

    Attributes:
      name: the task's name ("transfer_cube", "insertion").
      joint_xml, end_effector_xml: gym-aloha asset files of the joint-space scene and its mocap twin.
      objects: the bodies with a free joint that an episode places, in qpos order.
      rest_heights: each object's centre height (m) when it lies on the table.
      instruction: the language instruction of every step.
      episode_len: control steps (50 Hz) of a scripted demonstration and of an evaluation episode.
      stages: what each reward level means, level 1 first; success is the last.
    """

    name: str
    joint_xml: str
    end_effector_xml: str
    objects: tuple[str, ...]
    rest_heights: tuple[float, ...]
    instruction: str
    episode_len: int
    stages: tuple[str, ...]

    @property
    def max_reward(self) -> int:
        return len(self.stages)


TASKS = {
    "transfer_cube": TaskSpec(
        name="transfer_cube",
        joint_xml="bimanual_viperx_transfer_cube.xml",
        end_effector_xml="bimanual_viperx_end_effector_transfer_cube.xml",
        objects=("box",),
        rest_heights=(0.02,),
        instruction="Pick up the red cube with the right arm and hand it over to the left arm.",
        episode_len=400,
        stages=("right gripper touches the cube", "cube lifted", "left gripper touches the cube",
                "cube transferred (held by the left gripper off the table)"),
    ),
    "insertion": TaskSpec(
        name="insertion",
        joint_xml="bimanual_viperx_insertion.xml",
        end_effector_xml="bimanual_viperx_end_effector_insertion.xml",
        objects=("peg", "socket"),
        rest_heights=(0.01, 0.022),
        instruction="Pick up the red peg with the right arm and the blue socket with the left arm, "
                    "then insert the peg into the socket.",
        episode_len=400,
        stages=("both grippers touch their objects", "peg and socket lifted", "peg touches the socket",
                "peg inserted (touches the pin)"),
    ),
}


def get_task(name: str) -> TaskSpec:
    """The task called `name`; a ValueError lists the known tasks otherwise."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; expected one of {sorted(TASKS)}")
    return TASKS[name]


def state_names(task: TaskSpec, object_state: bool = False) -> tuple[str, ...]:
    """The name of every entry of an observation's state: the 14 robot entries, then (with `object_state`)
    each of `task.objects` (in that order) as OBJECT_x, _y, _z (m, world frame), _qw, _qx, _qy, _qz."""
    objects = tuple(f"{obj}_{field}" for obj in task.objects for field in OBJECT_POSE_FIELDS) if object_state else ()
    return ROBOT_STATE_NAMES + objects


def sample_object_poses(task: TaskSpec, seed: int) -> np.ndarray:
    """gym-aloha's initial object poses for `seed` (the same as `gym.make` + `reset(seed=seed)`).

    Returns:
      (len(task.objects), 7) float64: per object xyz then quaternion (w, x, y, z).
    """
    if task.name == "transfer_cube":
        return np.asarray(sample_box_pose(seed), np.float64)[None]
    if task.name == "insertion":
        return np.stack(sample_insertion_pose(seed)).astype(np.float64)
    raise ValueError(f"no initial pose sampler for task {task.name!r}")


def contact_pairs(physics) -> set[frozenset[str]]:
    """The unordered pairs of geom names in contact now."""
    names = physics.model.id2name
    return {frozenset((names(c.geom1, "geom"), names(c.geom2, "geom")))
            for c in physics.data.contact[:physics.data.ncon]}


def _touch(contacts, a: str, bs) -> bool:
    return any(frozenset((a, b)) in contacts for b in bs)


def transfer_cube_reward(contacts: set[frozenset[str]], supports: tuple[str, ...]) -> int:
    """gym-aloha's TransferCube stages (0..4); `supports` are the geoms the cube rests on."""
    on_support = _touch(contacts, "red_box", supports)
    reward = 0
    if _touch(contacts, "red_box", (RIGHT_FINGER,)):
        reward = 1 if on_support else 2
    if _touch(contacts, "red_box", (LEFT_FINGER,)):
        reward = 3 if on_support else 4
    return reward


def insertion_reward(contacts: set[frozenset[str]], supports: tuple[str, ...]) -> int:
    """gym-aloha's Insertion stages (0..4); `supports` are the geoms the objects rest on."""
    right = _touch(contacts, "red_peg", (RIGHT_FINGER,))
    left = any(_touch(contacts, s, (LEFT_FINGER,)) for s in SOCKET_GEOMS)
    lifted = not _touch(contacts, "red_peg", supports) and not any(_touch(contacts, s, supports)
                                                                     for s in SOCKET_GEOMS)
    reward = 0
    if left and right:
        reward = 2 if lifted else 1
    if _touch(contacts, "red_peg", SOCKET_GEOMS) and lifted:
        reward = 3
    if _touch(contacts, "red_peg", ("pin",)):
        reward = 4
    return reward


REWARDS = {"transfer_cube": transfer_cube_reward, "insertion": insertion_reward}

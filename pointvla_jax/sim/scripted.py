"""Scripted bimanual policies: end-effector waypoints in the mocap scene, turned into a joint trajectory.

As ACT records its simulated data: the waypoints (per arm: time step, grasp point position,
mocap orientation, gripper opening) are computed from the objects' resting poses and followed
by the mocap bodies welded to the grippers; the joint angles the arms take on the way, with the
commanded gripper openings, become the joint-space actions that are then replayed (and recorded)
in the joint-space scene. Between waypoints everything is interpolated linearly (quaternions
renormalised). The phases and timing are those of ACT's scripted policies; the waypoints place
the grasp point (`tasks.grasp_point`, between the finger pads) rather than the gripper link, so
they follow the platform of the height variant, and the meeting phase is planned again once,
from the simulator's object poses, because the objects shift in the grippers while lifted
(ACT's policies are fully open loop). Nothing is rendered here."""

from __future__ import annotations

import dataclasses

import numpy as np

from pointvla_jax.sim import scenes
from pointvla_jax.sim.config import MAX_PLATFORM_HEIGHT, SimConfig
from pointvla_jax.sim.env import make_environment
from pointvla_jax.sim.tasks import ARMS, GRASP_OFFSET, TaskSpec, get_task, grasp_point, sample_object_poses


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (4,) quaternions (w, x, y, z): the rotation b, then a (in a's frame)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def axis_angle_quat(axis, degrees: float) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) of a rotation by `degrees` about `axis`."""
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    half = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * axis])


@dataclasses.dataclass(frozen=True)
class Waypoints:
    """One arm's waypoints: times (K,) int steps, xyz (K, 3), quat (K, 4) (w, x, y, z), gripper (K,) in [0, 1]."""

    times: np.ndarray
    xyz: np.ndarray
    quat: np.ndarray
    gripper: np.ndarray

    @classmethod
    def of(cls, *points) -> "Waypoints":
        """From (t, xyz, quat, gripper) tuples in time order."""
        times, xyz, quat, gripper = zip(*points)
        if list(times) != sorted(times):
            raise ValueError(f"waypoint times must increase, got {times}")
        return cls(np.asarray(times), np.asarray(xyz, np.float64), np.asarray(quat, np.float64),
                   np.asarray(gripper, np.float64))

    def trajectory(self, length: int) -> np.ndarray:
        """(length, 8) float64 mocap action per step: xyz, unit quaternion, gripper; held after the last waypoint."""
        steps = np.arange(length)
        values = np.concatenate([self.xyz, self.quat, self.gripper[:, None]], axis=1)
        path = np.stack([np.interp(steps, self.times, values[:, i]) for i in range(values.shape[1])], axis=1)
        path[:, 3:7] /= np.linalg.norm(path[:, 3:7], axis=1, keepdims=True)
        return path


def transfer_cube_waypoints(left0: np.ndarray, right0: np.ndarray, poses: np.ndarray,
                            held: dict[str, np.ndarray], slide: float = 0.0) -> tuple[Waypoints, Waypoints]:
    """The right arm picks the cube and brings it to a meeting point; the left arm takes it over.

    Args:
      left0, right0: (7,) initial grasp point and mocap quaternion per arm.
      poses: (1, 7) the cube's pose when planned: at rest (step 0), or held at the meeting point (replan).
      held: at the replan, {"right": (3,) cube centre minus the right grasp point}; {} at step 0.
      slide: `Variant.pick_slide` (metres): once closed, the gripper first slides this far along +x at the
        grasp height and only then lifts (0: it lifts straight away, as ACT's policy).
    """
    cube = poses[0, :3]
    pick = quat_multiply(right0[3:], axis_angle_quat([0, 1, 0], -60))  # fingers pitched 60 degrees down
    take = axis_angle_quat([1, 0, 0], 90)  # the left jaws turned to close vertically, beside the right's
    meet = np.array([0.0, 0.5, 0.25])
    upright = np.array([1.0, 0.0, 0.0, 0.0])
    # The cube slips in the right gripper as it is lifted: once held, it is brought (not its
    # grasp point) to the meeting point, and the left gripper goes where it really is.
    carry = meet - held.get("right", np.zeros(3))
    handover = cube if "right" in held else meet
    right = Waypoints.of(
        (0, right0[:3], right0[3:], 0),
        (90, cube + [0, 0, 0.08], pick, 1),                # above the cube, open
        (130, cube + [0, 0, 0.005], pick, 1),              # around it
        (170, cube + [0, 0, 0.005], pick, 0),              # close
        # Slid off the post first: a gripper closed below the cube would otherwise lift it on its way up.
        *([(185, cube + [slide, 0, 0.005], pick, 0)] if slide else []),
        (200 + (5 if slide else 0), carry + [0.05, 0, 0], pick, 0),  # lift towards the meeting point
        (220, carry, pick, 0),
        (310, carry, pick, 1),                             # release while the left gripper closes
        (360, carry + [0.1, 0, 0], pick, 1),               # move out of the way
        (400, carry + [0.1, 0, 0], pick, 1),
    )
    left = Waypoints.of(
        (0, left0[:3], left0[3:], 0),
        (100, meet + [-0.12, 0, 0], take, 1),              # beside the meeting point, open
        (260, handover + [-0.012, 0, 0], take, 1),         # around the cube's left half
        (310, handover + [-0.012, 0, 0], take, 0),         # close
        (360, handover + [-0.12, 0, 0], upright, 0),       # pull it away
        (400, handover + [-0.12, 0, 0], upright, 0),
    )
    return left, right


def insertion_waypoints(left0: np.ndarray, right0: np.ndarray, poses: np.ndarray,
                        held: dict[str, np.ndarray]) -> tuple[Waypoints, Waypoints]:
    """The left arm picks the socket, the right arm the peg; they meet and the peg goes in to the pin.

    Args:
      left0, right0: (7,) initial grasp point and mocap quaternion per arm.
      poses: (2, 7) peg and socket poses when planned (at rest at step 0; held at the replan).
      held: at the replan, {"left": socket centre minus the left grasp point, "right": peg centre
        minus the right grasp point}, (3,) each; {} at step 0.
    """
    peg, socket = poses[0, :3], poses[1, :3]
    pick_right = quat_multiply(right0[3:], axis_angle_quat([0, 1, 0], -60))
    pick_left = quat_multiply(left0[3:], axis_angle_quat([0, 1, 0], 60))
    meet = np.array([0.0, 0.5, 0.15])
    # The peg (12 cm) touches the pin (8 cm, centred in the socket) when their centres are 10 cm
    # apart along x; 9 cm pushes it in. The objects, not the grasp points, are aligned.
    socket_at = meet + [-0.05, 0, 0] - held.get("left", np.zeros(3))
    peg_at = meet + [0.04, 0, 0] - held.get("right", np.zeros(3))
    left = Waypoints.of(
        (0, left0[:3], left0[3:], 0),
        (120, socket + [0, 0, 0.08], pick_left, 1),
        (170, socket + [0, 0, 0.005], pick_left, 1),
        (220, socket + [0, 0, 0.005], pick_left, 0),
        (285, socket_at + [-0.1, 0, 0], pick_left, 0),
        (340, socket_at, pick_left, 0),
        (400, socket_at, pick_left, 0),
    )
    right = Waypoints.of(
        (0, right0[:3], right0[3:], 0),
        (120, peg + [0, 0, 0.08], pick_right, 1),
        (170, peg + [0, 0, 0.005], pick_right, 1),
        (220, peg + [0, 0, 0.005], pick_right, 0),
        (285, peg_at + [0.1, 0, 0], pick_right, 0),
        (340, peg_at, pick_right, 0),                      # insertion
        (400, peg_at, pick_right, 0),
    )
    return left, right


WAYPOINTS = {"transfer_cube": transfer_cube_waypoints, "insertion": insertion_waypoints}
# When to plan again from the objects' actual poses, and which arm holds which object then:
# the objects shift in the grippers while lifted (ACT's policies are open loop; these correct
# the meeting phase with the simulator's object poses, still without any rendering).
REPLANS = {"transfer_cube": (225, {"right": 0}), "insertion": (250, {"left": 1, "right": 0})}
# At a replan, an object farther than this from its gripper's grasp point is not held.
HELD_DISTANCE = 0.05


def _rotate(quat: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """(T, 3) vectors rotated by (T, 4) unit quaternions (w, x, y, z)."""
    w, xyz = quat[:, :1], quat[:, 1:]
    t = 2.0 * np.cross(xyz, vector)
    return vector + w * t + np.cross(xyz, t)


def weld_rotation(physics, arm: str) -> np.ndarray:
    """(4,) the rotation (w, x, y, z) from `arm`'s mocap frame to its gripper link's, in the weld."""
    return np.array(physics.model.eq_data[ARMS.index(arm), 6:10])


def mocap_path(waypoints: Waypoints, length: int, relative: np.ndarray) -> np.ndarray:
    """(length, 8) mocap actions that put the grasp point on the waypoints' path.

    The link's orientation is the mocap's composed with the weld's relative rotation; the
    mocap (= link origin) sits at the grasp point minus the rotated grasp offset.
    """
    path = waypoints.trajectory(length)
    link_quat = np.stack([quat_multiply(q, relative) for q in path[:, 3:7]])
    path[:, :3] -= _rotate(link_quat, np.broadcast_to(GRASP_OFFSET, (length, 3)))
    return path


@dataclasses.dataclass(frozen=True)
class ScriptedPlan:
    """A scripted episode: joint_actions (T, 14) float32 for the joint-space scene, how the
    end-effector rollout that produced them went (stages_completed 0..4, success), and the
    episode's platform height (metres, 0 without platforms)."""

    seed: int
    joint_actions: np.ndarray
    stages_completed: int
    success: bool
    platform_height: float = 0.0


class ScriptedDemonstrator:
    """Plans scripted episodes in the task's mocap scene (variant included), without rendering.

    With `assumed_platform_height` (metres) the policy is *height-blind*: it plans every grasp as if
    the objects stood on a platform of that height (0: on the table), whatever the episode's is, as a
    policy that cannot see the height would (the x, y it reads are the true ones, and so is the
    replan, made once the object is held). None: it reads the true poses.
    """

    def __init__(self, config: SimConfig, assumed_platform_height: float | None = None):
        if assumed_platform_height is not None and not 0 <= assumed_platform_height <= MAX_PLATFORM_HEIGHT:
            raise ValueError(f"assumed_platform_height {assumed_platform_height} outside [0, "
                             f"{MAX_PLATFORM_HEIGHT}] (metres)")
        if config.variant.pick_slide and config.task != "transfer_cube":
            raise ValueError(f"Variant.pick_slide is a TransferCube pick; task {config.task!r} has none")
        self.config = config
        self.assumed_platform_height = assumed_platform_height
        self.task: TaskSpec = get_task(config.task)
        self._layout = None
        self._env = make_environment(config, lambda: self._layout, end_effector=True)

    def plan(self, seed: int) -> ScriptedPlan:
        """Follows the waypoints from the object poses of `seed` and returns the joint trajectory."""
        length = self.config.max_steps
        variant = self.config.variant
        height = variant.platform_height_for(seed)
        sampled = sample_object_poses(self.task, seed)
        self._layout = scenes.initial_poses(self.task, variant, sampled, height), height
        planned_poses = self._layout[0]
        if self.assumed_platform_height is not None:
            planned_poses = planned_poses.copy()
            planned_poses[:, 2] = self.assumed_platform_height + np.asarray(self.task.rest_heights)
        first = self._env.reset().observation
        physics = self._env.physics
        start = {arm: np.concatenate([grasp_point(physics, arm), first[f"mocap_pose_{arm}"][3:]]) for arm in ARMS}

        def mocap_plan(poses, held):
            options = {"slide": variant.pick_slide} if variant.pick_slide else {}
            left, right = WAYPOINTS[self.task.name](start["left"], start["right"], poses, held, **options)
            return np.concatenate([mocap_path(w, length, weld_rotation(physics, arm))
                                   for arm, w in zip(ARMS, (left, right))], axis=1)  # (T, 16)

        mocap = mocap_plan(planned_poses, {})
        replan_step, holders = REPLANS[self.task.name]
        slices = scenes.object_qpos_slices(physics, self.task)
        actions, best = np.empty((length, 14), np.float32), 0
        for t in range(length):
            if t == replan_step:
                poses = np.stack([physics.data.qpos[where] for where in slices])
                held = {arm: poses[obj, :3] - grasp_point(physics, arm) for arm, obj in holders.items()}
                # A dropped object keeps the open-loop plan: the episode will fail and be discarded.
                if all(np.linalg.norm(offset) < HELD_DISTANCE for offset in held.values()):
                    mocap[t:] = mocap_plan(poses, held)[t:]
            timestep = self._env.step(mocap[t])
            best = max(best, int(timestep.reward))
            qpos = timestep.observation["qpos"]
            # The joint targets are the angles the arms reached; the grippers keep their commands
            # (the reached opening stops at the object's width and would never squeeze it).
            actions[t] = np.concatenate([qpos[:6], mocap[t, 7:8], qpos[7:13], mocap[t, 15:16]])
        return ScriptedPlan(seed=seed, joint_actions=actions, stages_completed=best,
                            success=best >= self.task.max_reward, platform_height=height)

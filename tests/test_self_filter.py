"""pointvla_jax.core.self_filter against MuJoCo's own geom distances (`mj_geomDistance` from a tiny probe sphere at
each point to each robot geom): a two-link arm of a cylinder, a capsule, a box, a mesh box and a sphere, above a
table plane, beside a cube, posed through a JointMap from a measured joint state."""

import math

import numpy as np
import pytest

from pointvla_jax.core.self_filter import (
    CELL,
    SAMPLE_SPACING,
    JointMap,
    RobotSelfFilter,
    SelfFilterError,
    SelfFilterSpec,
    _near_binned_kernel,
    _near_kernel,
)

mujoco = pytest.importorskip("mujoco")

# The arm's root body is turned 20° about z; the probe (a mocap sphere that collides with nothing) is the oracle's.
ARM_MJCF = """
<mujoco model="two_link_arm">
  <asset>
    <mesh name="hand" vertex="-0.03 -0.02 -0.015  0.03 -0.02 -0.015  0.03 0.02 -0.015  -0.03 0.02 -0.015
                              -0.03 -0.02 0.015  0.03 -0.02 0.015  0.03 0.02 0.015  -0.03 0.02 0.015"/>
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="1 1 0.01"/>
    <body name="cube" pos="0.3 0.25 0.02"><geom name="cube" type="box" size="0.02 0.02 0.02"/></body>
    <body name="arm" pos="0.02 -0.01 0.05" euler="0 0 20">
      <geom name="base" type="cylinder" size="0.05 0.02"/>
      <body name="upper" pos="0 0 0.02">
        <joint name="shoulder" type="hinge" axis="0 0 1"/>
        <geom name="upper" type="capsule" fromto="0 0 0 0.2 0 0.1" size="0.02"/>
        <body name="fore" pos="0.2 0 0.1">
          <joint name="elbow" type="hinge" axis="0 1 0"/>
          <geom name="fore" type="box" pos="0.08 0 0" size="0.08 0.015 0.012" euler="10 0 0"/>
          <body name="hand" pos="0.16 0 0">
            <joint name="finger" type="slide" axis="0 1 0" range="0 0.04"/>
            <geom name="hand" type="mesh" mesh="hand" pos="0.03 0 0" euler="0 25 30"/>
            <geom name="tip" type="sphere" size="0.012" pos="0.075 0 0"/>
          </body>
        </body>
      </body>
    </body>
    <body name="probe" mocap="true">
      <geom name="probe" type="sphere" size="0.0001" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""
ROBOT_GEOMS = ("base", "upper", "fore", "hand", "tip")
PROBE_RADIUS = 0.0001
MARGIN = 0.01
# A 4-D joint state (the last entry not a joint of the model): shoulder as it is, the elbow measured with the
# opposite sign from 0.3 rad, the gripper opening normalised to [0, 1] of the finger's 4 cm.
JOINTS = (JointMap("shoulder", 0), JointMap("elbow", 1, -1.0, 0.3), JointMap("finger", 2, 0.04, 0.0))
STATE = np.array([-1.2, -0.2, 0.5, 7.0])
MAPPED_QPOS = {"shoulder": -1.2, "elbow": 0.5, "finger": 0.02}
# No point farther than this from the robot is dropped: a marked cell's centre lies within
# margin + SAMPLE_SPACING + half-diagonal of the surface, and a point within a half-diagonal of the centre
# (the module's bound, margin + 2 (SAMPLE_SPACING + half-diagonal), is looser); 1e-4 for float32 rounding.
KEPT_BEYOND = MARGIN + SAMPLE_SPACING + CELL * math.sqrt(3) + 1e-4


@pytest.fixture(scope="module")
def arm_xml(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("arm") / "arm.xml"
    path.write_text(ARM_MJCF)
    return str(path)


@pytest.fixture(scope="module")
def spec(arm_xml) -> SelfFilterSpec:
    return SelfFilterSpec(model=arm_xml, bodies=("arm",), joints=JOINTS, state_dim=4, margin=MARGIN)


@pytest.fixture(scope="module")
def robot(spec) -> RobotSelfFilter:
    return RobotSelfFilter(spec)


class Oracle:
    """MuJoCo's distance from points to the robot's geoms at a given qpos (the probe sphere moved to each point)."""

    def __init__(self, path: str, qpos: dict):
        self.model = mujoco.MjModel.from_xml_path(path)
        self.data = mujoco.MjData(self.model)
        for joint, value in qpos.items():
            self.data.qpos[self.model.jnt_qposadr[self.model.joint(joint).id]] = value
        mujoco.mj_kinematics(self.model, self.data)
        self.probe = self.model.geom("probe").id
        self.geoms = [self.model.geom(name).id for name in ROBOT_GEOMS]

    def distances(self, points: np.ndarray) -> np.ndarray:
        """(M, G) float64 signed distance from each point to each robot geom's surface (< 0 inside)."""
        fromto = np.zeros(6)
        out = np.empty((len(points), len(self.geoms)))
        for i, point in enumerate(points):
            self.data.mocap_pos[0] = point
            mujoco.mj_kinematics(self.model, self.data)
            out[i] = [mujoco.mj_geomDistance(self.model, self.data, self.probe, g, 0.2, fromto) + PROBE_RADIUS
                      for g in self.geoms]
        return out

    def classify(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(near, far) (M,) bool: within the margin of some geom's surface (inside or out: a depth camera sees
        surfaces, and the filter promises no more inside a mesh), and outside every geom by more than KEPT_BEYOND."""
        d = self.distances(np.asarray(points, np.float64))
        return (np.abs(d) < MARGIN).any(1), d.min(1) > KEPT_BEYOND

    def around_geoms(self, count: int, pad: float, seed: int) -> np.ndarray:
        """`count` points per robot geom, uniform in its box (MuJoCo's geom_aabb, geom frame) grown by `pad`."""
        rng = np.random.default_rng(seed)
        points = []
        for g in self.geoms:
            centre, half = self.model.geom_aabb[g][:3], self.model.geom_aabb[g][3:]
            local = centre + rng.uniform(-1, 1, (count, 3)) * (half + pad)
            rotation = self.data.geom_xmat[g].reshape(3, 3)
            points.append(local @ rotation.T + self.data.geom_xpos[g])
        return np.concatenate(points)


@pytest.fixture(scope="module")
def oracle(arm_xml) -> Oracle:
    return Oracle(arm_xml, MAPPED_QPOS)


def test_points_within_the_margin_are_dropped_and_far_ones_kept(robot, oracle):
    points = oracle.around_geoms(500, 0.035, seed=0).astype(np.float32)
    inside, beyond = oracle.classify(points)
    near = robot.near_robot(points, STATE)
    assert inside.sum() > 500 and beyond.sum() > 500  # both sides well populated
    assert near[inside].all(), f"kept within the margin: {points[inside & ~near][:3]}"
    assert not near[beyond].any(), f"dropped beyond {KEPT_BEYOND}: {points[beyond & near][:3]}"
    # the band between is where the grid decides; most of it goes
    band = ~inside & ~beyond
    assert band.sum() > 50 and near[band].mean() > 0.3


def test_the_binned_query_tests_every_geom_that_could_hold_a_point(robot, oracle):
    """The binned kernel (`near_robot` up to 64 geoms) marks exactly the points the kernel that tries every geom
    on every point marks: around the geoms, on their cell boundaries, and far away."""
    rng = np.random.default_rng(4)
    around = oracle.around_geoms(2000, 0.05, seed=3)
    snapped = np.round(around / CELL) * CELL  # on the grid lines of geoms with axis-aligned frames
    far = rng.uniform(-2, 2, (2000, 3))
    points = np.concatenate([around, snapped, far]).astype(np.float32)
    positions, rotations = robot.geom_poses(STATE)
    grids = robot._grids
    args = (positions.astype(np.float32), rotations.astype(np.float32), grids.local_low, grids.dims, grids.offsets,
            grids.cells, grids.radius, np.float32(CELL))
    near = _near_binned_kernel(points, *args)
    assert 0.1 < near.mean() < 0.9
    np.testing.assert_array_equal(near, _near_kernel(points, *args))


def test_the_table_and_the_cube_are_kept(robot, oracle):
    rng = np.random.default_rng(1)
    table = np.stack([rng.uniform(-0.4, 0.6, 4000), rng.uniform(-0.5, 0.5, 4000), np.zeros(4000)], -1)
    cube_centre, half = np.array([0.3, 0.25, 0.02]), 0.02
    faces = rng.uniform(-half, half, (1200, 3))
    axis = rng.integers(3, size=1200)
    faces[np.arange(1200), axis] = np.where(rng.random(1200) < 0.5, -half, half)
    cube = cube_centre + faces
    assert oracle.distances(cube).min() > KEPT_BEYOND + 0.02  # the pose keeps the arm away from the cube
    assert not robot.near_robot(cube.astype(np.float32), STATE).any()
    table_near_oracle, table_far = oracle.classify(table)
    table_near = robot.near_robot(table.astype(np.float32), STATE)
    assert table_far.mean() > 0.9 and not table_near[table_far].any()
    assert table_near[table_near_oracle].all()


def test_the_joint_map_poses_the_model(robot, arm_xml, oracle):
    """The filter reads qpos = state[index] * scale + offset: the points near the arm at the mapped pose are
    dropped, while the raw state (the elbow and finger unmapped) would pose the arm elsewhere."""
    raw = Oracle(arm_xml, {"shoulder": STATE[0], "elbow": STATE[1], "finger": STATE[2]})
    points = oracle.around_geoms(300, 0.02, seed=2)
    discriminating = oracle.classify(points)[0] & raw.classify(points)[1]
    assert discriminating.sum() > 100
    assert robot.near_robot(points.astype(np.float32), STATE)[discriminating].all()
    positions, _ = robot.geom_poses(STATE)
    np.testing.assert_allclose(positions, oracle.data.geom_xpos[oracle.geoms], atol=1e-12)
    # the unused state entry changes nothing
    np.testing.assert_array_equal(robot.near_robot(points.astype(np.float32), STATE),
                                  robot.near_robot(points.astype(np.float32), np.r_[STATE[:3], -3.0]))


def test_a_base_body_frame(spec, oracle):
    """With base_body "arm", the cloud is in the arm's own frame: the same points expressed there, the same mask."""
    robot = RobotSelfFilter(SelfFilterSpec(**{**spec.to_json(), "joints": JOINTS, "bodies": ("arm",),
                                              "base_body": "arm"}))
    world = oracle.around_geoms(200, 0.03, seed=3)
    arm = oracle.model.body("arm").id
    rotation, origin = oracle.data.xmat[arm].reshape(3, 3), oracle.data.xpos[arm]
    in_arm = (world - origin) @ rotation
    np.testing.assert_array_equal(robot.near_robot(in_arm.astype(np.float32), STATE),
                                  RobotSelfFilter(spec).near_robot(world.astype(np.float32), STATE))


def test_a_joint_state_that_does_not_fit_is_one_clear_error(robot):
    for state in (STATE[:3], np.r_[STATE, 0.0], STATE[None]):
        with pytest.raises(SelfFilterError, match=r"joint state: the self-filter reads a joint state of shape "
                                                  r"\(4,\), got float64 \(" ):
            robot.near_robot(np.zeros((5, 3), np.float32), state)
    with pytest.raises(SelfFilterError, match=r"NaN or inf at \[1\]"):
        robot.near_robot(np.zeros((5, 3), np.float32), np.r_[0.0, np.nan, 0.0, 0.0])
    with pytest.raises(SelfFilterError, match="shape"):
        robot.near_robot(np.zeros((5, 3), np.float32), ["a", "b", "c", "d"])


def test_specs_that_cannot_be_built(arm_xml, tmp_path):
    def error(**changes) -> str:
        values = {"model": arm_xml, "bodies": ("arm",), "joints": JOINTS, "state_dim": 4, **changes}
        with pytest.raises(SelfFilterError) as raised:
            RobotSelfFilter(SelfFilterSpec(**values))
        return str(raised.value)

    assert "['hand_x'] not in" in error(bodies=("hand_x",))
    assert "joint 'wrist' not in" in error(joints=(JointMap("wrist", 0),))
    assert "reads state index 4, outside a joint state of 4" in error(joints=(JointMap("elbow", 4),))
    assert "set twice" in error(joints=(JointMap("elbow", 0), JointMap("elbow", 1)))
    assert "does not exist" in error(model=str(tmp_path / "nothing.xml"))
    assert "planes, height fields" in error(bodies=("world",))  # the table plane cannot be part of a robot
    assert "margin: expected metres in [0, 0.2]" in error(margin=0.5)
    assert "base_body: 'nowhere' not in" in error(base_body="nowhere")
    (tmp_path / "broken.xml").write_text("<mujoco><worldbody><body name='a'></worldbody></mujoco>")
    assert "MuJoCo cannot load it" in error(model=str(tmp_path / "broken.xml"))
    with pytest.raises(SelfFilterError, match=r"unknown key\(s\) \['radius'\]"):
        SelfFilterSpec.from_json({"model": arm_xml, "bodies": ["arm"], "joints": [], "state_dim": 4, "radius": 1})
    with pytest.raises(SelfFilterError, match=r"missing key\(s\) \['state_dim'\]"):
        SelfFilterSpec.from_json({"model": arm_xml, "bodies": ["arm"], "joints": []})
    with pytest.raises(SelfFilterError, match=r"joints\[0\]: expected \{joint, state_index"):
        SelfFilterSpec.from_json({"model": arm_xml, "bodies": ["arm"], "joints": [{"name": "elbow"}],
                                  "state_dim": 4})


def test_spec_json_round_trip(spec):
    import json

    assert SelfFilterSpec.from_json(json.loads(json.dumps(spec.to_json()))) == spec

"""Scene loading and the paper's 3D-only variants, as edits of gym-aloha's MJCF at load time.

The installed asset files are never modified: `mujoco.MjSpec` parses them (includes and
meshes resolved from the assets folder), the variant edits the spec in memory, and the
compiled model becomes a dm_control `Physics`.

Variants (`Variant.kind`):
  "standard": gym-aloha's scene.
  "height":   every task object stands on a box platform `platform_height` metres high
              (paper §4: 3 mm foam in training, 52 mm at test). The platform's footprint
              is the object's (plus `platform_margin`, default 0, on each side: the fingers
              then reach down beside it; a negative margin makes a post narrower than the
              object, which then overhangs it on every side); it is moved under the object at every reset (a
              mocap body) and counts as the table in the rewards.
  "height_range": the same platforms, their height drawn per episode from its seed
              (`Variant.platform_height_for`). The scene is compiled once; at every reset
              `set_platform_height` resizes the platform geoms in place and updates what
              MuJoCo derives from their size, so the model equals, field for field, the one
              compiled at that height (tests/test_sim_height.py). At height 0 the platforms
              are switched off: no collisions, not drawn, the objects on the table.
  "photo":    every task object is replaced by a flat plate, `photo_thickness` thick, with
              the object's footprint and the colour of its top face: from the top camera it
              looks like the object, but it has no volume and no collision geometry
              (contype = conaffinity = 0). Its body is gravity-compensated so it lies where it
              was placed; nothing can touch it, so it never moves.
"""

from __future__ import annotations

import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco
from gym_aloha.constants import ASSETS_DIR, PUPPET_GRIPPER_POSITION_CLOSE, PUPPET_GRIPPER_POSITION_OPEN

from pointvla_jax.core.self_filter import DEFAULT_MARGIN as DEFAULT_SELF_FILTER_MARGIN
from pointvla_jax.core.self_filter import PACKAGE_SCHEME, JointMap, SelfFilterSpec
from pointvla_jax.sim.config import MAX_PLATFORM_HEIGHT, Variant
from pointvla_jax.sim.tasks import ARMS, TaskSpec

TABLE_GEOM = "table"
TABLE_TOP_Z = 0.0  # the tabletop mesh's upper face (a 4 cm cube rests with its centre at z = 0.02)
PLATFORM_RGBA = (0.85, 0.85, 0.78, 1.0)  # light foam
# The plate floats this far above the table: coplanar faces flicker (z-fighting) in renders.
PHOTO_LIFT = 0.0005


def platform_geom(obj: str) -> str:
    return f"{obj}_platform"


def photo_geom(obj: str) -> str:
    return f"{obj}_photo"


def robot_geoms(physics) -> np.ndarray:
    """(G,) int ids of the arms' own geoms: every geom of the bodies under gym-aloha's two arm roots."""
    model = physics.model
    roots = [model.name2id(f"vx300s_{arm}", "body") for arm in ARMS]
    return np.flatnonzero(np.isin(model.body_rootid[model.geom_bodyid], roots))


def support_geoms(task: TaskSpec, variant: Variant) -> tuple[str, ...]:
    """The geoms that count as the table in the rewards."""
    if variant.has_platforms:
        return (TABLE_GEOM,) + tuple(platform_geom(o) for o in task.objects)
    return (TABLE_GEOM,)


def _box_geoms(spec: mujoco.MjSpec, body_name: str) -> list:
    body = spec.body(body_name)
    geoms = list(body.geoms)
    if not geoms or any(g.type != mujoco.mjtGeom.mjGEOM_BOX for g in geoms):
        raise ValueError(f"object {body_name!r} must be made of box geoms to build its variant")
    return geoms


def _footprint(geoms) -> tuple[np.ndarray, np.ndarray]:
    """Half extents (x, y) of the geoms' union in the body frame (unrotated boxes), and its lowest z."""
    half = np.max([np.abs(np.asarray(g.pos[:2])) + np.asarray(g.size[:2]) for g in geoms], axis=0)
    bottom = min(g.pos[2] - g.size[2] for g in geoms)
    return half, bottom


def compiled_platform_height(variant: Variant) -> float:
    """The height the platforms are compiled at: the height variant's, the top of a range (resized at reset)."""
    return variant.platform_height if variant.kind == "height" else variant.platform_height_range[1]


# A post (negative platform_margin) narrower than this (half width, metres) could not hold its object.
MIN_POST_HALF_WIDTH = 0.002


def _add_platforms(spec: mujoco.MjSpec, task: TaskSpec, variant: Variant) -> None:
    for obj in task.objects:
        half, _ = _footprint(_box_geoms(spec, obj))
        if np.any(half + variant.platform_margin < MIN_POST_HALF_WIDTH):
            raise ValueError(f"platform_margin {variant.platform_margin} leaves {obj!r}'s post (half footprint "
                             f"{half.round(4).tolist()} m) less than {2 * MIN_POST_HALF_WIDTH} m wide")
        size = [*(half + variant.platform_margin), compiled_platform_height(variant) / 2]
        # A mocap body, so that `arrange` can move it under the object at every reset: MuJoCo's
        # collision structures of the world body are built once, at compile time, and would
        # miss a world geom moved later. Added after gym-aloha's two arm mocaps, whose
        # indices (0, 1) its end-effector task relies on.
        body = spec.worldbody.add_body(name=platform_geom(obj), mocap=True, pos=[0.0, 0.0, TABLE_TOP_Z + size[2]])
        # Contact parameters are MuJoCo's defaults, as the table's.
        body.add_geom(name=platform_geom(obj), type=mujoco.mjtGeom.mjGEOM_BOX, size=size, rgba=PLATFORM_RGBA)


def _replace_by_photos(spec: mujoco.MjSpec, task: TaskSpec, variant: Variant) -> None:
    for obj in task.objects:
        geoms = _box_geoms(spec, obj)
        half, _ = _footprint(geoms)
        top = max(geoms, key=lambda g: g.pos[2] + g.size[2])  # the face the top camera sees
        rgb = np.asarray(top.rgba[:3], np.float64)
        # A printed photo: the top face's colour with its rim drawn darker, as the cube's
        # side faces show at its edge from the top camera.
        spec.add_texture(name=f"{obj}_photo_texture", type=mujoco.mjtTexture.mjTEXTURE_CUBE,
                         builtin=mujoco.mjtBuiltin.mjBUILTIN_FLAT, mark=mujoco.mjtMark.mjMARK_EDGE,
                         rgb1=rgb, rgb2=rgb, markrgb=rgb * 0.6, width=64, height=64)
        spec.add_material(name=f"{obj}_photo_material", textures=["", f"{obj}_photo_texture"])
        for geom in geoms:
            geom.delete()  # mujoco 3.3.0's MjSpec API (the sim extra's pin); later releases moved it to spec.delete
        body = spec.body(obj)
        body.add_geom(name=photo_geom(obj), type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=[*half, variant.photo_thickness / 2], material=f"{obj}_photo_material",
                      rgba=[1, 1, 1, 1], contype=0, conaffinity=0)
        body.gravcomp = 1.0


# gym-aloha's welds (solimp .25 .25) let the grippers trail their mocaps by 3-7 cm under
# MuJoCo 3's joint friction; MuJoCo's default impedance keeps them within about 1 cm.
WELD_SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)


def _weld_mocaps_exactly(spec: mujoco.MjSpec) -> None:
    """Welds each gripper link to its mocap body at the mocap's position, and stiffer.

    gym-aloha's welds give no `relpose`, and MuJoCo 3 then keeps the relative pose of the
    reference configuration qpos0, where the arms are stretched and each gripper link sits
    13 cm from its mocap, while gym-aloha's initial mocap poses are the links' positions.
    The position part is zeroed; the orientation part of qpos0 is kept (the right link is
    turned 180 degrees about z from its mocap frame), see `scripted` for how waypoints use it.
    """
    model = spec.compile()  # equalities compile in spec order
    for index, equality in enumerate(spec.equalities):
        if equality.type == mujoco.mjtEq.mjEQ_WELD:
            data = np.array(model.eq_data[index])
            data[3:6] = 0.0  # relpose position; data[6:10] is its quaternion (w, x, y, z)
            equality.data = data
            equality.solimp = WELD_SOLIMP


def build_physics(task: TaskSpec, variant: Variant, end_effector: bool = False, shadow_size: int = 0,
                  offsamples: int = 0) -> dm_mujoco.Physics:
    """Loads the task's joint-space (or mocap) scene with `variant` applied.

    Args:
      shadow_size, offsamples: MuJoCo's visual quality settings. gym-aloha uses 4096 and 4;
        here 0 and 0 by default: software EGL renders ~10x faster without the shadow map, and
        the photo test is stricter when the real object casts no shadow the plate lacks.
    """
    xml = task.end_effector_xml if end_effector else task.joint_xml
    spec = mujoco.MjSpec.from_file(str(ASSETS_DIR / xml))
    spec.visual.quality.shadowsize = int(shadow_size)
    spec.visual.quality.offsamples = int(offsamples)
    if end_effector:
        _weld_mocaps_exactly(spec)
    if variant.has_platforms:
        _add_platforms(spec, task, variant)
    elif variant.kind == "photo":
        _replace_by_photos(spec, task, variant)
    return dm_mujoco.Physics.from_model(dm_mujoco.wrapper.MjModel(spec.compile()))


def initial_poses(task: TaskSpec, variant: Variant, poses: np.ndarray, platform_height: float = 0.0) -> np.ndarray:
    """The sampled object poses (K, 7) made to rest on their support: the table, the platform, or flat (photo).

    gym-aloha drops its objects from z = 0.05; here they start at rest (same x, y), so the
    first observation already shows the scene as it will be and the scripted waypoints can
    be computed from it.

    Args:
      platform_height: the episode's platform height (`Variant.platform_height_for`), metres;
        ignored without platforms.
    Returns:
      (K, 7) float64.
    """
    poses = np.array(poses, np.float64)
    if poses.shape != (len(task.objects), 7):
        raise ValueError(f"{task.name}: expected object poses of shape {(len(task.objects), 7)}, got {poses.shape}")
    if variant.kind == "photo":
        poses[:, 2] = TABLE_TOP_Z + variant.photo_thickness / 2 + PHOTO_LIFT
    else:
        support = platform_height if variant.has_platforms else 0.0
        poses[:, 2] = TABLE_TOP_Z + support + np.asarray(task.rest_heights)
    return poses


def object_qpos_slices(physics, task: TaskSpec) -> list[slice]:
    """Where each object's free joint (xyz + quaternion) sits in qpos."""
    model = physics.model
    slices = []
    for obj in task.objects:
        body = model.name2id(obj, "body")
        start = model.jnt_qposadr[model.body_jntadr[body]]
        slices.append(slice(start, start + 7))
    return slices


# A switched-off platform is in a geom group that renders leave out (mjvOption shows groups 0-2).
HIDDEN_GEOM_GROUP = 3


def platform_height_now(physics, task: TaskSpec) -> float:
    """The platforms' current height in metres (0 when switched off)."""
    model = physics.model.ptr
    geom = model.geom(platform_geom(task.objects[0]))
    return 0.0 if geom.contype[0] == 0 else 2.0 * float(geom.size[2])


def set_platform_height(physics, task: TaskSpec, variant: Variant, height: float) -> None:
    """Resizes every platform to `height` metres in place, with what MuJoCo derives from its size.

    The compiler derives from a platform box's half height: its bounding sphere (`geom_rbound`),
    its local bounding box (`geom_aabb`) and its body's bounding-volume node (`bvh_aabb`, centred
    on the body's inertial frame, which for this massless mocap body sits at the box centre), the
    body's rest position and inertial frame (`body_pos`, `body_ipos`, the keyframes' `key_mpos`)
    and the model statistics (`stat`), which `mj_setConst` recomputes as the compiler does. The
    mocap position itself is set by `arrange`. Height 0 restores the compiled size and switches the
    platforms off (contype = conaffinity = 0, a hidden geom group). Call it at reset, before
    `arrange`, then let MuJoCo recompute the state (`reset_context` does).
    """
    if not variant.has_platforms:
        return
    if not 0 <= height <= MAX_PLATFORM_HEIGHT:
        raise ValueError(f"platform height {height} outside [0, {MAX_PLATFORM_HEIGHT}] (metres)")
    model = physics.model.ptr
    size_height = height if height > 0 else compiled_platform_height(variant)
    half = size_height / 2
    for obj in task.objects:
        geom, body = model.geom(platform_geom(obj)), model.body(platform_geom(obj))
        g, b = geom.id, body.id
        model.geom_size[g, 2] = half
        sx, sy, sz = (float(v) for v in model.geom_size[g])
        model.geom_rbound[g] = np.sqrt(sx * sx + sy * sy + sz * sz)  # the compiler's box bound
        model.geom_aabb[g, 5] = half
        node = model.body_bvhadr[b]
        model.bvh_aabb[node, 2], model.bvh_aabb[node, 5] = -half, half
        model.body_pos[b, 2] = TABLE_TOP_Z + half
        model.body_ipos[b, 2] = half
        mocap = model.body_mocapid[b]
        model.key_mpos.reshape(model.nkey, model.nmocap, 3)[:, mocap, 2] = TABLE_TOP_Z + half
        on = 1 if height > 0 else 0
        model.geom_contype[g] = model.geom_conaffinity[g] = on  # MuJoCo's default, as the table's
        model.geom_group[g] = 0 if on else HIDDEN_GEOM_GROUP
    mujoco.mj_setConst(model, mujoco.MjData(model))


def arrange(physics, task: TaskSpec, variant: Variant, poses: np.ndarray, platform_height: float = 0.0) -> None:
    """Sets the objects' poses (from `initial_poses`) and moves the platforms under them, resized to
    `platform_height` when it is not their current height (`set_platform_height`)."""
    if variant.has_platforms and platform_height != platform_height_now(physics, task):
        set_platform_height(physics, task, variant, platform_height)
    for pose, where in zip(poses, object_qpos_slices(physics, task)):
        physics.data.qpos[where] = pose
    if variant.has_platforms:
        model = physics.model
        for obj, pose in zip(task.objects, poses):
            body = model.name2id(platform_geom(obj), "body")
            # z too: a platform resized after the data reset still has its old rest height there.
            physics.data.mocap_pos[model.body_mocapid[body]] = [*pose[:2], model.body_pos[body, 2]]


def aloha_self_filter_spec(task: TaskSpec, margin: float = DEFAULT_SELF_FILTER_MARGIN) -> SelfFilterSpec:
    """The self-filter of gym-aloha's bimanual ViperX, read from the task's own scene file (what a real ALOHA
    has: its model and its joint encoders), for ACT's 14-D joint state: per arm 6 joint angles, then the
    gripper opening normalised to [0, 1] (gym-aloha's PUPPET_GRIPPER_POSITION_NORMALIZE_FN of the left
    finger), which sets both fingers (the right one mirrors the left)."""
    close, open_ = PUPPET_GRIPPER_POSITION_CLOSE, PUPPET_GRIPPER_POSITION_OPEN
    joints = []
    for arm, base in zip(ARMS, (0, 7)):
        names = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
        joints += [JointMap(f"vx300s_{arm}/{name}", base + i) for i, name in enumerate(names)]
        joints.append(JointMap(f"vx300s_{arm}/left_finger", base + 6, open_ - close, close))
        joints.append(JointMap(f"vx300s_{arm}/right_finger", base + 6, -(open_ - close), -close))
    return SelfFilterSpec(model=f"{PACKAGE_SCHEME}gym_aloha/assets/{task.joint_xml}",
                          bodies=tuple(f"vx300s_{arm}" for arm in ARMS), joints=tuple(joints), state_dim=14,
                          margin=margin)

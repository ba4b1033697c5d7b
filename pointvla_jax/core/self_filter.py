"""The robot's own points out of the cloud: its links posed by forward kinematics from the measured joints.

    robot = RobotSelfFilter(SelfFilterSpec.from_json({...}))   # needs MuJoCo (the `sim` extra, or `pip install mujoco`)
    near = robot.near_robot(points, joint_state)               # (M,) bool: within `margin` of a link

A real robot knows its model file and its joint encoders, not a segmentation image. This filter loads
the robot's model (MJCF; MuJoCo also compiles URDF), maps the measured joint state to the model's
joints (`JointMap`: qpos = state[state_index] * scale + offset, e.g. a gripper opening normalised to
[0, 1] back to finger positions), poses every geom of the robot's bodies with `mj_kinematics`, and drops
each point that lies within `margin` of a link's surface: what a URDF self-filter does on ROS.

Each geom carries a precomputed occupancy grid in its own frame (cells of `CELL` metres), marking every
cell whose centre lies within margin + SAMPLE_SPACING + the cell's half-diagonal of the geom's surface
(meshes: their triangles sampled at most SAMPLE_SPACING apart; primitives: their exact distance). A point
is dropped when the cell it falls in is marked, so every point within `margin` of the surface is dropped
(the guarantee the tests check against MuJoCo's own geom distances), and no point farther than
margin + 2 (SAMPLE_SPACING + half-diagonal) (about 1 cm more) is. Points inside a link but far from its
surface are kept: a depth camera sees surfaces only. A query bins the posed geoms' bounding spheres into a
coarse grid first, so a point is tested only against the geoms whose sphere's box reaches its bin (the same
answer as testing every geom: `_near_binned_kernel`).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import math
import os
from collections.abc import Mapping

import numba
import numpy as np

# The lowest set bit of a uint64 by de Bruijn multiplication (numba's own trailing_zeros is internal API).
_DE_BRUIJN = np.uint64(0x03F79D71B4CB0A89)
_DE_BRUIJN_BIT = np.zeros(64, np.int64)
for _bit in range(64):
    _DE_BRUIJN_BIT[((1 << _bit) * 0x03F79D71B4CB0A89 % (1 << 64)) >> 58] = _bit
del _bit
CELL = 0.0025  # metres: the occupancy grids' resolution
SAMPLE_SPACING = 0.002  # metres: no point of a mesh's surface is farther from its nearest sample
DEFAULT_MARGIN = 0.01
PACKAGE_SCHEME = "package://"


class SelfFilterError(ValueError):
    """A self-filter that cannot be built (model, bodies, joints) or a joint state that does not fit it."""


@dataclasses.dataclass(frozen=True)
class JointMap:
    """One model joint set from the measured state: qpos[joint] = state[state_index] * scale + offset."""

    joint: str
    state_index: int
    scale: float = 1.0
    offset: float = 0.0


@dataclasses.dataclass(frozen=True)
class SelfFilterSpec:
    """What the self-filter needs (module docstring); JSON-serialisable, part of a policy's description.

    Attributes:
      model: path of the robot's model file (MJCF or URDF), or "package://MODULE/PATH" inside an installed
        Python package (e.g. "package://gym_aloha/assets/bimanual_viperx_transfer_cube.xml").
      bodies: the robot's root bodies: every geom in their subtrees is the robot.
      joints: how the measured joint state poses the model's joints (the others stay at the model's qpos0).
      state_dim: the length of the joint state it reads.
      margin: metres around each link inside which a point is dropped.
      base_body: the body whose frame is the cloud's base frame ("": the model's world frame).
    """

    model: str
    bodies: tuple[str, ...]
    joints: tuple[JointMap, ...]
    state_dim: int
    margin: float = DEFAULT_MARGIN
    base_body: str = ""

    def __post_init__(self):
        if not isinstance(self.model, str) or not self.model:
            raise SelfFilterError(f"self_filter.model: expected the path of the robot's model file, got {self.model!r}")
        bodies = tuple(self.bodies)
        if not bodies or not all(isinstance(b, str) and b for b in bodies):
            raise SelfFilterError(f"self_filter.bodies: expected the names of the robot's root bodies, got {bodies!r}")
        object.__setattr__(self, "bodies", bodies)
        if isinstance(self.state_dim, bool) or not isinstance(self.state_dim, (int, np.integer)) or self.state_dim < 1:
            raise SelfFilterError(f"self_filter.state_dim: expected a positive int, got {self.state_dim!r}")
        object.__setattr__(self, "state_dim", int(self.state_dim))
        joints = tuple(j if isinstance(j, JointMap) else _joint_map(j, i) for i, j in enumerate(self.joints))
        for j in joints:
            if not 0 <= j.state_index < self.state_dim:
                raise SelfFilterError(f"self_filter.joints: joint {j.joint!r} reads state index {j.state_index}, "
                                      f"outside a joint state of {self.state_dim}")
        names = [j.joint for j in joints]
        if len(set(names)) != len(names):
            raise SelfFilterError(f"self_filter.joints: a joint is set twice in {names}")
        object.__setattr__(self, "joints", joints)
        if not (isinstance(self.margin, (int, float)) and math.isfinite(self.margin) and 0 <= self.margin <= 0.2):
            raise SelfFilterError(f"self_filter.margin: expected metres in [0, 0.2], got {self.margin!r}")
        object.__setattr__(self, "margin", float(self.margin))

    def to_json(self) -> dict:
        return {"model": self.model, "bodies": list(self.bodies),
                "joints": [dataclasses.asdict(j) for j in self.joints], "state_dim": self.state_dim,
                "margin": self.margin, "base_body": self.base_body}

    @classmethod
    def from_json(cls, values, where: str = "self_filter") -> SelfFilterSpec:
        if not isinstance(values, Mapping):
            raise SelfFilterError(f"{where}: expected a map with model, bodies, joints, state_dim, got "
                                  f"{type(values).__name__}")
        fields = {f.name for f in dataclasses.fields(cls)}
        required = ("model", "bodies", "joints", "state_dim")
        missing = [k for k in required if k not in values]
        unknown = sorted(set(values) - fields)
        if missing or unknown:
            raise SelfFilterError(f"{where}: missing key(s) {missing}, unknown key(s) {unknown}; expected "
                                  f"{list(required)} and optionally margin, base_body")
        try:
            return cls(**{k: (tuple(v) if k in ("bodies", "joints") else v) for k, v in values.items()})
        except SelfFilterError as error:
            raise SelfFilterError(f"{where}: {str(error).removeprefix('self_filter.')}") from None


def _joint_map(values, index: int) -> JointMap:
    if not isinstance(values, Mapping) or set(values) - {"joint", "state_index", "scale", "offset"} \
            or not {"joint", "state_index"} <= set(values):
        raise SelfFilterError(f"self_filter.joints[{index}]: expected {{joint, state_index, scale?, offset?}}, got "
                              f"{values!r}")
    try:
        return JointMap(str(values["joint"]), int(values["state_index"]), float(values.get("scale", 1.0)),
                        float(values.get("offset", 0.0)))
    except (TypeError, ValueError):
        raise SelfFilterError(f"self_filter.joints[{index}]: state_index must be an int and scale, offset "
                              f"numbers, got {values!r}") from None


def resolve_model_path(model: str) -> str:
    """The file a spec's `model` names: a path as it is, or "package://MODULE/PATH" inside that package."""
    if model.startswith(PACKAGE_SCHEME):
        module, _, relative = model[len(PACKAGE_SCHEME):].partition("/")
        found = importlib.util.find_spec(module)
        if found is None or not found.submodule_search_locations:
            raise SelfFilterError(f"self_filter.model {model!r}: package {module!r} is not installed")
        path = os.path.join(list(found.submodule_search_locations)[0], relative)
    else:
        path = os.path.expanduser(model)
    if not os.path.isfile(path):
        raise SelfFilterError(f"self_filter.model: the robot's model file {path!r} does not exist")
    return path


@dataclasses.dataclass(frozen=True)
class _Grids:
    """Every robot geom's occupancy grid, packed for the query kernel (G geoms)."""

    geoms: np.ndarray  # (G,) int model geom ids
    local_low: np.ndarray  # (G, 3) float32 grid corner in the geom frame
    dims: np.ndarray  # (G, 3) int64 cells per axis
    offsets: np.ndarray  # (G,) int64 start of each grid in `cells`
    cells: np.ndarray  # (sum of cells,) uint8, 1 = near the surface
    radius: np.ndarray  # (G,) float32 bounding radius of the marked cells about the geom's origin


class RobotSelfFilter:
    """The self-filter of one `SelfFilterSpec` (module docstring). Not thread-safe (one MjData)."""

    def __init__(self, spec: SelfFilterSpec):
        try:
            import mujoco
        except ImportError:  # pragma: no cover - mujoco is in the sim and test extras
            raise SelfFilterError("the robot self-filter needs MuJoCo: pip install mujoco") from None
        self.spec = spec
        self._mujoco = mujoco
        path = resolve_model_path(spec.model)
        try:
            self.model = mujoco.MjModel.from_xml_path(path)
        except Exception as error:  # MuJoCo raises ValueError with the parser's message
            raise SelfFilterError(f"self_filter.model {path}: MuJoCo cannot load it: {error}") from None
        self.data = mujoco.MjData(self.model)
        model = self.model
        names = {model.body(i).name: i for i in range(model.nbody)}
        unknown = [b for b in spec.bodies if b not in names]
        if unknown:
            raise SelfFilterError(f"self_filter.bodies: {unknown} not in {path} (its bodies: {sorted(names)[:40]})")
        if spec.base_body and spec.base_body not in names:
            raise SelfFilterError(f"self_filter.base_body: {spec.base_body!r} not in {path}")
        self._base = names.get(spec.base_body, 0)
        roots = {names[b] for b in spec.bodies}
        in_robot = [self._below(i, roots) for i in range(model.nbody)]
        self.geoms = np.array([g for g in range(model.ngeom) if in_robot[model.geom_bodyid[g]]], np.int64)
        if not len(self.geoms):
            raise SelfFilterError(f"self_filter.bodies: {list(spec.bodies)} hold no geoms in {path}")
        joint_names = {model.joint(i).name: i for i in range(model.njnt)}
        self._qpos_address, self._state_index, self._scale, self._offset = [], [], [], []
        for entry in spec.joints:
            if entry.joint not in joint_names:
                raise SelfFilterError(f"self_filter.joints: joint {entry.joint!r} not in {path} (its joints: "
                                      f"{sorted(joint_names)})")
            joint = joint_names[entry.joint]
            if model.jnt_type[joint] not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                raise SelfFilterError(f"self_filter.joints: {entry.joint!r} is not a hinge or slide joint")
            self._qpos_address.append(int(model.jnt_qposadr[joint]))
            self._state_index.append(entry.state_index)
            self._scale.append(entry.scale)
            self._offset.append(entry.offset)
        self._state_index = np.array(self._state_index, np.int64)
        self._grids = _robot_grids(model, self.geoms, spec.margin)

    def _below(self, body: int, roots: set[int]) -> bool:
        while True:
            if body in roots:
                return True
            if body == 0:
                return False
            body = int(self.model.body_parentid[body])

    def check_joint_state(self, joint_state, where: str = "joint state") -> np.ndarray:
        state = np.asarray(joint_state)
        if state.shape != (self.spec.state_dim,) or not np.issubdtype(state.dtype, np.number):
            raise SelfFilterError(f"{where}: the self-filter reads a joint state of shape ({self.spec.state_dim},), "
                                  f"got {state.dtype} {state.shape}")
        if not np.all(np.isfinite(state)):
            raise SelfFilterError(f"{where}: NaN or inf at {np.flatnonzero(~np.isfinite(state)).tolist()}")
        return state.astype(np.float64)

    def geom_poses(self, joint_state) -> tuple[np.ndarray, np.ndarray]:
        """(positions (G, 3), rotations (G, 3, 3)) float64 of the robot's geoms in the base frame."""
        state = self.check_joint_state(joint_state)
        data = self.data
        data.qpos[:] = self.model.qpos0
        if len(self._state_index):
            data.qpos[self._qpos_address] = state[self._state_index] * self._scale + self._offset
        self._mujoco.mj_kinematics(self.model, data)
        positions = data.geom_xpos[self.geoms].copy()
        rotations = data.geom_xmat[self.geoms].reshape(-1, 3, 3).copy()
        if self._base:
            base_rotation = data.xmat[self._base].reshape(3, 3)
            positions = (positions - data.xpos[self._base]) @ base_rotation
            rotations = np.einsum("ji,gjk->gik", base_rotation, rotations)
        return positions, rotations

    def near_robot(self, points: np.ndarray, joint_state) -> np.ndarray:
        """(M,) bool, True where a point of `points` (M, >=3) float32 (base frame) lies within the margin of the
        robot at `joint_state` (state_dim,) (module docstring for the exact bound)."""
        positions, rotations = self.geom_poses(joint_state)
        grids = self._grids
        xyz = np.ascontiguousarray(np.asarray(points)[:, :3], np.float32)
        positions, rotations = positions.astype(np.float32), rotations.astype(np.float32)
        if len(positions) > 64 or not len(xyz):  # one bit of a cell's mask per geom
            return _near_kernel(xyz, positions, rotations, grids.local_low, grids.dims, grids.offsets, grids.cells,
                                grids.radius, np.float32(CELL))
        return _near_binned_kernel(xyz, positions, rotations, grids.local_low, grids.dims, grids.offsets,
                                   grids.cells, grids.radius, np.float32(CELL))


def _robot_grids(model, geoms: np.ndarray, margin: float) -> _Grids:
    reach = margin + SAMPLE_SPACING + CELL * math.sqrt(3) / 2
    lows, dims, offsets, cells, radius = [], [], [], [], []
    total = 0
    for geom in geoms:
        near, low = _geom_grid(model, int(geom), reach)
        lows.append(low)
        dims.append(near.shape)
        offsets.append(total)
        cells.append(near.ravel())
        total += near.size
        unit_cube = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        corners = low + unit_cube * np.array(near.shape) * CELL
        radius.append(np.linalg.norm(corners, axis=1).max())
    return _Grids(geoms, np.array(lows, np.float32), np.array(dims, np.int64), np.array(offsets, np.int64),
                  np.concatenate(cells).astype(np.uint8), np.array(radius, np.float32))


def _geom_grid(model, geom: int, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """(near (X, Y, Z) bool, low corner (3,)) of one geom, in its own frame."""
    import mujoco

    kind = model.geom_type[geom]
    if kind not in _GRID_TYPES:  # before the grid: a plane's box is unbounded
        raise SelfFilterError(f"self_filter: geom {model.geom(geom).name or geom!r} of type "
                              f"{mujoco.mjtGeom(kind).name} cannot be part of the robot (planes, height fields and "
                              "SDF geoms are not supported)")
    centre, half = model.geom_aabb[geom][:3], model.geom_aabb[geom][3:]
    low = centre - half - reach - CELL
    shape = tuple(int(n) for n in np.ceil((2 * (half + reach + CELL)) / CELL))
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        mesh = model.geom_dataid[geom]
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        vertices = model.mesh_vert[start:start + count].astype(np.float64)
        faces = model.mesh_face[model.mesh_faceadr[mesh]:model.mesh_faceadr[mesh] + model.mesh_facenum[mesh]]
        samples = surface_samples(vertices, faces, SAMPLE_SPACING)
        near = _mark_near(samples.astype(np.float64), low.astype(np.float64), CELL, np.array(shape, np.int64), reach)
        return near.astype(bool), low
    axes = [low[a] + (np.arange(shape[a]) + 0.5) * CELL for a in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    distance = _primitive_distance(int(kind), model.geom_size[geom], grid, mujoco)
    return distance <= reach, low


_GRID_TYPES = (2, 3, 4, 5, 6, 7)  # mjGEOM_SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH


def _primitive_distance(kind: int, size: np.ndarray, p: np.ndarray, mujoco) -> np.ndarray:
    """Distance (0 inside) from points p (..., 3) in the geom frame to a primitive geom of MuJoCo's `size`."""
    types = mujoco.mjtGeom
    if kind == types.mjGEOM_SPHERE:
        return np.maximum(np.linalg.norm(p, axis=-1) - size[0], 0.0)
    if kind == types.mjGEOM_CAPSULE:
        axial = np.clip(p[..., 2], -size[1], size[1])
        return np.maximum(np.linalg.norm(p - np.stack([0 * axial, 0 * axial, axial], -1), axis=-1) - size[0], 0.0)
    if kind == types.mjGEOM_CYLINDER:
        radial = np.maximum(np.linalg.norm(p[..., :2], axis=-1) - size[0], 0.0)
        axial = np.maximum(np.abs(p[..., 2]) - size[1], 0.0)
        return np.hypot(radial, axial)
    if kind in (types.mjGEOM_BOX, types.mjGEOM_ELLIPSOID):  # an ellipsoid by its box: never nearer than it is
        return np.linalg.norm(np.maximum(np.abs(p) - size[:3], 0.0), axis=-1)
    raise SelfFilterError(f"self_filter: geom type {mujoco.mjtGeom(kind).name} cannot be part of the robot "
                          "(planes, height fields and SDF geoms are not supported)")


def surface_samples(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> np.ndarray:
    """Points on every triangle, no point of the surface farther than `spacing` from one of them.

    Args:
      vertices: (V, 3) float; faces: (F, 3) int vertex indices.
    Returns:
      (K, 3) float64: each face's barycentric grid with n = ceil(longest edge / spacing) steps per side.
    """
    corners = vertices[faces]  # (F, 3, 3)
    edges = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=-1).max(-1)
    steps = np.maximum(np.ceil(edges / spacing).astype(np.int64), 1)
    out = [vertices]
    for n in np.unique(steps):
        chosen = corners[steps == n]
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = (i + j) <= n
        a, b = i[keep] / n, j[keep] / n
        weights = np.stack([1 - a - b, a, b], -1)  # (K_n, 3)
        out.append(np.einsum("kc,fcd->fkd", weights, chosen).reshape(-1, 3))
    return np.concatenate(out)


@numba.njit(cache=True)
def _mark_near(samples, low, cell, dims, reach):
    """uint8 grid of `dims`: 1 where a cell centre lies within `reach` of a sample."""
    grid = np.zeros((dims[0], dims[1], dims[2]), np.uint8)
    span = int(math.ceil(reach / cell)) + 1
    reach2 = reach * reach
    for k in range(samples.shape[0]):
        ci = int((samples[k, 0] - low[0]) / cell)
        cj = int((samples[k, 1] - low[1]) / cell)
        ck = int((samples[k, 2] - low[2]) / cell)
        for i in range(max(ci - span, 0), min(ci + span + 1, dims[0])):
            dx = low[0] + (i + 0.5) * cell - samples[k, 0]
            for j in range(max(cj - span, 0), min(cj + span + 1, dims[1])):
                dy = low[1] + (j + 0.5) * cell - samples[k, 1]
                for m in range(max(ck - span, 0), min(ck + span + 1, dims[2])):
                    if grid[i, j, m]:
                        continue
                    dz = low[2] + (m + 0.5) * cell - samples[k, 2]
                    if dx * dx + dy * dy + dz * dz <= reach2:
                        grid[i, j, m] = 1
    return grid


@numba.njit(nogil=True, cache=True)
def _near_kernel(xyz, positions, rotations, local_low, dims, offsets, cells, radius, cell):
    count = xyz.shape[0]
    near = np.zeros(count, np.bool_)
    for g in range(positions.shape[0]):
        bound = radius[g] * radius[g]
        for p in range(count):
            if near[p]:
                continue
            dx = xyz[p, 0] - positions[g, 0]
            dy = xyz[p, 1] - positions[g, 1]
            dz = xyz[p, 2] - positions[g, 2]
            if dx * dx + dy * dy + dz * dz > bound:
                continue
            # Into the geom's frame: Rᵀ (p - x), R's columns the geom's axes.
            lx = rotations[g, 0, 0] * dx + rotations[g, 1, 0] * dy + rotations[g, 2, 0] * dz
            ly = rotations[g, 0, 1] * dx + rotations[g, 1, 1] * dy + rotations[g, 2, 1] * dz
            lz = rotations[g, 0, 2] * dx + rotations[g, 1, 2] * dy + rotations[g, 2, 2] * dz
            i = int(np.floor((lx - local_low[g, 0]) / cell))
            j = int(np.floor((ly - local_low[g, 1]) / cell))
            k = int(np.floor((lz - local_low[g, 2]) / cell))
            if 0 <= i < dims[g, 0] and 0 <= j < dims[g, 1] and 0 <= k < dims[g, 2]:
                if cells[offsets[g] + (i * dims[g, 1] + j) * dims[g, 2] + k]:
                    near[p] = True
    return near


BIN_CELLS = 1 << 15  # the binned kernel's coarse grid: at most this many cells over the robot's bounding box


@numba.njit(nogil=True, cache=True)
def _near_binned_kernel(xyz, positions, rotations, local_low, dims, offsets, cells, radius, cell):
    """`_near_kernel`'s result (at most 64 geoms), without testing every point against every geom: a coarse
    grid over the geoms' bounding spheres holds, per cell, a bit mask of the geoms whose sphere's box (grown by a
    slack far above float32 rounding) reaches it; a point tests only the geoms of its cell's mask, in order,
    with the same float32 sphere test and grid lookup (written out here: a call per test costs twice the test).
    Cell indices are floor((p - low) / size) in float32, monotone in p, so a point inside a grown box lands in
    one of the cells the box was marked in."""
    count, num_geoms = xyz.shape[0], positions.shape[0]
    near = np.zeros(count, np.bool_)
    lo = np.empty((num_geoms, 3), np.float32)
    hi = np.empty((num_geoms, 3), np.float32)
    for g in range(num_geoms):
        for a in range(3):
            slack = np.float32(1e-3) + np.float32(1e-4) * (abs(positions[g, a]) + radius[g])
            lo[g, a] = positions[g, a] - radius[g] - slack
            hi[g, a] = positions[g, a] + radius[g] + slack
    low = np.empty(3, np.float32)
    extent = np.empty(3, np.float32)
    for a in range(3):
        low[a], top = lo[:, a].min(), hi[:, a].max()
        extent[a] = top - low[a]
    volume = max(np.float64(extent[0]), 1e-6) * max(np.float64(extent[1]), 1e-6) * max(np.float64(extent[2]), 1e-6)
    size = np.float32(max((volume / BIN_CELLS) ** (1.0 / 3.0), 1e-3))
    shape = np.empty(3, np.int64)
    for a in range(3):
        shape[a] = int(math.floor(extent[a] / size)) + 2  # floor((top - low) / size) + 1 cells, and one spare
    masks = np.zeros(shape[0] * shape[1] * shape[2], np.uint64)
    first = np.empty(3, np.int64)
    last = np.empty(3, np.int64)
    for g in range(num_geoms):
        for a in range(3):
            first[a] = int(math.floor((lo[g, a] - low[a]) / size))
            last[a] = min(int(math.floor((hi[g, a] - low[a]) / size)), shape[a] - 1)
        bit = np.uint64(1) << np.uint64(g)
        for i in range(first[0], last[0] + 1):
            for j in range(first[1], last[1] + 1):
                for k in range(first[2], last[2] + 1):
                    masks[(i * shape[1] + j) * shape[2] + k] |= bit
    for p in range(count):
        x, y, z = xyz[p, 0], xyz[p, 1], xyz[p, 2]
        ti, tj, tk = (x - low[0]) / size, (y - low[1]) / size, (z - low[2]) / size
        if not (0 <= ti < shape[0] and 0 <= tj < shape[1] and 0 <= tk < shape[2]):
            continue  # outside every grown box (NaN too)
        mask = masks[(int(ti) * shape[1] + int(tj)) * shape[2] + int(tk)]
        while mask:  # the geoms of its bin, in order, until one holds it
            g = _DE_BRUIJN_BIT[((mask & (~mask + np.uint64(1))) * _DE_BRUIJN) >> np.uint64(58)]
            mask &= mask - np.uint64(1)
            dx = x - positions[g, 0]
            dy = y - positions[g, 1]
            dz = z - positions[g, 2]
            if dx * dx + dy * dy + dz * dz > radius[g] * radius[g]:
                continue
            # Into the geom's frame: Rᵀ (p - x), R's columns the geom's axes.
            lx = rotations[g, 0, 0] * dx + rotations[g, 1, 0] * dy + rotations[g, 2, 0] * dz
            ly = rotations[g, 0, 1] * dx + rotations[g, 1, 1] * dy + rotations[g, 2, 1] * dz
            lz = rotations[g, 0, 2] * dx + rotations[g, 1, 2] * dy + rotations[g, 2, 2] * dz
            # np.floor is one instruction, math.floor a call of libm's floorf (this loop took a third longer); the
            # same integer.
            i = int(np.floor((lx - local_low[g, 0]) / cell))
            j = int(np.floor((ly - local_low[g, 1]) / cell))
            k = int(np.floor((lz - local_low[g, 2]) / cell))
            if 0 <= i < dims[g, 0] and 0 <= j < dims[g, 1] and 0 <= k < dims[g, 2]:
                if cells[offsets[g] + (i * dims[g, 1] + j) * dims[g, 2] + k]:
                    near[p] = True
                    break
    return near


@functools.lru_cache(maxsize=8)
def robot_self_filter(spec: SelfFilterSpec) -> RobotSelfFilter:
    """The filter of `spec`, built once per process (its grids take a fraction of a second)."""
    return RobotSelfFilter(spec)

"""MuJoCo cameras: intrinsics, extrinsics, RGB, depth and segmentation rendering, depth → world point cloud.

MuJoCo cameras look along their −z axis with +y up (OpenGL convention); `cam_xmat`'s
columns are the camera axes in the world frame. The vertical field of view `fovy` and the
image height give the focal length in pixels, f = H / (2 tan(fovy / 2)), the same for both
axes (square pixels), with the principal point at the image centre. The back-projection
itself and the crop/sampling are those of `pointvla_jax.core.points`, so
the clouds a policy sees in simulation are made like those it was trained on: a scene camera is a
`core.cameras.DepthCamera` (`depth_camera`), and the simulator's observations go through the same
`core.depth_pipeline.DepthPipeline` as a real robot's frames.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import mujoco
import numpy as np
from dm_control.mujoco import engine as dm_engine

from pointvla_jax.core.cameras import DepthCamera, deproject


def camera_id(physics, name: str) -> int:
    """The id of camera `name`; a ValueError lists the scene's cameras otherwise. `physics` is a dm_control
    Physics or anything with a raw `mujoco.MjModel` as `.model` and its `MjData` as `.data` (Meta-World's)."""
    model = getattr(physics.model, "ptr", physics.model)  # dm_control wraps the raw MjModel
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    if name not in names:
        raise ValueError(f"unknown camera {name!r}; the scene has {names}")
    return names.index(name)


def intrinsics(physics, camera: str, height: int, width: int) -> np.ndarray:
    """The (3, 3) float64 pinhole matrix [[f, 0, cx], [0, f, cy], [0, 0, 1]] of a (height, width) render.

    Pixel (row v, column u) has its centre at u + 0.5 in MuJoCo's image plane, so the
    principal point in pixel indices is ((W - 1) / 2, (H - 1) / 2).
    """
    fovy = np.deg2rad(physics.model.cam_fovy[camera_id(physics, camera)])
    focal = height / (2.0 * np.tan(fovy / 2.0))
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def extrinsics(physics, camera: str) -> np.ndarray:
    """The (4, 4) float64 camera-to-world transform (OpenGL camera axes) at the current state."""
    index = camera_id(physics, camera)
    pose = np.eye(4)
    pose[:3, :3] = physics.data.cam_xmat[index].reshape(3, 3)
    pose[:3, 3] = physics.data.cam_xpos[index]
    return pose


# Metres: a depth render's far wall and beyond give no point.
MAX_DEPTH = 3.0


def depth_camera(physics, camera: str, size: Sequence[int], max_depth: float = MAX_DEPTH) -> DepthCamera:
    """Scene camera `camera` rendered at size (H, W), at its current pose, as a depth camera: a pinhole
    (no distortion) in OpenGL axes, metric float depth, valid up to `max_depth` metres."""
    height, width = int(size[0]), int(size[1])
    matrix = intrinsics(physics, camera, height, width)
    return DepthCamera(name=camera, width=width, height=height, fx=matrix[0, 0], fy=matrix[1, 1], cx=matrix[0, 2],
                       cy=matrix[1, 2], extrinsics=extrinsics(physics, camera).tolist(), max_depth=max_depth,
                       convention="opengl")


# Where a physics keeps its render cameras (`_camera`).
_CAMERAS_ATTRIBUTE = "_pointvla_render_cameras"
# MuJoCo's object type of geoms as a plain int: numpy compares an array with the pybind11 enum itself one
# element at a time in Python (~40 ms for a 240x320 segmentation, against 0.5 ms for the int).
_GEOM_OBJECT_TYPE = int(mujoco.mjtObj.mjOBJ_GEOM)


def _camera(physics, camera: str, size: Sequence[int]) -> dm_engine.Camera:
    """The dm_control render camera of (`camera`, size), made once per physics and kept on it.

    `physics.render` builds a new `Camera` (and its `MjvScene`, room for 1000 geoms) on every call and frees it
    again; a camera kept and reused updates the same scene from the current state at every render, so it renders
    the same pixels (tests/test_sim_height.py) without the allocation (~7 ms a render here: 3 renders a step)."""
    cameras = physics.__dict__.setdefault(_CAMERAS_ATTRIBUTE, {})
    key = (camera_id(physics, camera), int(size[0]), int(size[1]))
    if key not in cameras:
        cameras[key] = dm_engine.Camera(physics=physics, height=key[1], width=key[2], camera_id=key[0])
    return cameras[key]


def render_rgb(physics, camera: str, size: Sequence[int]) -> np.ndarray:
    """(H, W, 3) uint8 image of `camera` at size (H, W)."""
    # A copy: the camera returns a view of its own pixel buffer, which its next render overwrites.
    return np.array(_camera(physics, camera, size).render(), np.uint8)


def render_depth(physics, camera: str, size: Sequence[int]) -> np.ndarray:
    """(H, W) float32 metric depth along the camera axis (dm_control linearises MuJoCo's z-buffer)."""
    return np.array(_camera(physics, camera, size).render(depth=True), np.float32)


def render_segmentation(physics, camera: str, size: Sequence[int]) -> np.ndarray:
    """(H, W) int32 id of the geom seen at each pixel of `camera` at size (H, W), -1 where none is."""
    labels = np.asarray(_camera(physics, camera, size).render(segmentation=True))
    return np.where(labels[..., 1] == _GEOM_OBJECT_TYPE, labels[..., 0], -1).astype(np.int32)


def world_points(physics, cameras: Sequence[str], size: Sequence[int],
                 images: Mapping[str, np.ndarray] | None = None, max_depth: float = MAX_DEPTH,
                 exclude_geoms: Sequence[int] = ()) -> np.ndarray:
    """Back-projects each camera's depth render into the world frame and concatenates the clouds (no crop,
    no self-filter: the raw fused cloud, for diagnostics; observations use `core.depth_pipeline`).

    Args:
      cameras: names of the depth cameras.
      size: (H, W) of the depth renders.
      images: {camera: (H, W, 3) uint8} registered RGB renders of the same size; when given for
        every camera, rgb in [0, 1] is appended to each point.
      max_depth: depths beyond it (the background, beyond the far wall) are dropped, metres.
      exclude_geoms: geom ids whose pixels give no point (a segmentation render of the same size
        tells them; e.g. the robot's own geoms, `scenes.robot_geoms`).
    Returns:
      (M, 3) float32 xyz, or (M, 6) with rgb.
    """
    clouds = []
    for camera in cameras:
        depth = render_depth(physics, camera, size)
        if len(exclude_geoms):
            depth = without_geoms(physics, camera, size, depth, exclude_geoms)
        rgb = None if images is None else images[camera]
        clouds.append(deproject(depth_camera(physics, camera, size, max_depth), depth, rgb=rgb))
    return np.concatenate(clouds, axis=0)


def without_geoms(physics, camera: str, size: Sequence[int], depth: np.ndarray,
                  geoms: Sequence[int]) -> np.ndarray:
    """`depth` (H, W) of `camera` with 0 (no measurement) at the pixels of `geoms` (a segmentation render)."""
    return np.where(np.isin(render_segmentation(physics, camera, size), geoms), np.float32(0.0), depth)

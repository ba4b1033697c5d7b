"""Reads one episode in the ACT/DexVLA HDF5 layout into an episode dict.

Layout (T steps; keys marked * are optional):

  /action                         float (T, A)
  /observations/qpos              float (T, S)            → observation/state
  /observations/images/<cam>      uint8 (T, H, W, 3), or, when the file's attribute
                                  `compress` is true, uint8 (T, L) zero-padded
                                  JPEG/PNG bytes (DexVLA's compressed variant)
  /observations/point_cloud*      float (T, N, 3|6)
  /observations/depth/<cam>*      float (T, H, W) metric depth, with
  /observations/intrinsics/<cam>* float (3, 3) and
  /observations/extrinsics/<cam>* float (4, 4) or (T, 4, 4) camera-to-world;
                                  the file attribute `camera_convention`* is
                                  "opencv" (default) or "opengl" (MuJoCo);
                                  or, with a calibration file (`depth_cameras`),
                                  uint16 (T, H, W) raw units or float metres of
                                  the cameras it names, no per-file intrinsics
  /language_raw                   bytes (1,) or (T,)      → language_instruction
  /substep_reasonings*            bytes (T,)              → reasoning

A stored point cloud wins over depth, except with a calibration file: its cameras' depth is then read.
"""

from __future__ import annotations

import io

import numpy as np

from pointvla_jax.data.features import DatasetSpec
from pointvla_jax.data.text import as_text


class HDF5LayoutError(ValueError):
    """An HDF5 file that does not follow the ACT/DexVLA layout."""


def _require(group, key: str, path: str):
    if key not in group:
        raise HDF5LayoutError(f"{path}: missing HDF5 key {group.name.rstrip('/')}/{key}")
    return group[key]


def decode_image_bytes(data: bytes, where: str, error=ValueError) -> np.ndarray:
    """PNG/JPEG (any PIL format) bytes → uint8 (H, W, 3) RGB; `error` (naming `where`) when they do not decode."""
    from PIL import Image

    try:
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    except Exception as e:  # PIL raises several types for bad bytes
        raise error(f"{where} does not decode: {e}") from e


def _decode_images(encoded: np.ndarray, cam: str, path: str) -> np.ndarray:
    return np.stack([decode_image_bytes(row.tobytes(), f"{path}: compressed image {cam} step {t}", HDF5LayoutError)
                     for t, row in enumerate(encoded)])


def _cameras(root, path: str, cameras):
    """(/observations, /observations/images, the cameras to read: all when None, each checked to be there)."""
    observations = _require(root, "observations", path)
    image_group = _require(observations, "images", path)
    available = sorted(image_group.keys())
    cameras = available if cameras is None else list(cameras)
    unknown = [c for c in cameras if c not in available]
    if unknown:
        raise HDF5LayoutError(f"{path}: cameras {unknown} not in the file (it has {available})")
    if not cameras:
        raise HDF5LayoutError(f"{path}: no cameras under /observations/images")
    return observations, image_group, cameras


def read_hdf5_episode(path: str, cameras=None, point_dim: int = 3, depth_cameras=None) -> dict:
    """Reads an ACT/DexVLA HDF5 episode (layout in the module doc).

    Args:
      path: the .hdf5 file.
      cameras: cameras to keep (all when None); each must be in the file.
      point_dim: 3 or 6 channels when the cloud is back-projected from depth
        (6 takes colours from the images); 0 ignores any point cloud or depth.
      depth_cameras: the cameras of a calibration file (`core.depth_pipeline`): their raw
        /observations/depth/<cam> frames go into episode["depth"] as stored (uint16 or float),
        for the pipeline to turn into clouds; None: the per-file intrinsics path.
    Returns:
      An episode dict (`pointvla_jax.data.episodes`), not yet validated.
    Raises:
      HDF5LayoutError: missing keys, undecodable images, unknown cameras.
      OSError: the file cannot be opened (corrupt, truncated, not HDF5).
    """
    import h5py

    with h5py.File(path, "r") as root:
        observations, image_group, cameras = _cameras(root, path, cameras)
        compressed = bool(root.attrs.get("compress", False))
        images = {}
        for cam in cameras:
            data = image_group[cam][()]
            images[cam] = _decode_images(data, cam, path) if compressed else data
        language = _require(root, "language_raw", path)[()]
        language = np.atleast_1d(language)
        episode = {
            "file_path": path,
            "action": _require(root, "action", path)[()],
            "state": _require(observations, "qpos", path)[()],
            "images": images,
            "language_instruction": (
                as_text(language[0]) if len(language) == 1 else [as_text(v) for v in language]
            ),
        }
        if "substep_reasonings" in root:
            episode["reasoning"] = [as_text(v) for v in np.atleast_1d(root["substep_reasonings"][()])]
        if point_dim == 0:
            return episode
        if depth_cameras is not None:
            episode["depth"] = _raw_depth(observations, depth_cameras, path)
        elif "point_cloud" in observations:
            cloud = observations["point_cloud"][()]
            episode["point_cloud"] = cloud[..., :point_dim] if cloud.ndim == 3 else cloud
        elif "depth" in observations:
            depth_group = observations["depth"]
            depth_cameras = sorted(depth_group.keys())
            intrinsics = _require(observations, "intrinsics", path)
            extrinsics = _require(observations, "extrinsics", path)
            for cam in depth_cameras:
                _require(intrinsics, cam, path)
                _require(extrinsics, cam, path)
            episode["depth"] = {cam: depth_group[cam][()] for cam in depth_cameras}
            episode["intrinsics"] = {cam: intrinsics[cam][()] for cam in depth_cameras}
            episode["extrinsics"] = {cam: extrinsics[cam][()] for cam in depth_cameras}
            episode["camera_convention"] = as_text(root.attrs.get("camera_convention", "opencv"))
    return episode


def _raw_depth(observations, cameras, path: str) -> dict:
    """{camera: (T, H, W) uint16 or float} of the calibrated cameras, as stored."""
    depth_group = _require(observations, "depth", path)
    missing = [c for c in cameras if c not in depth_group]
    if missing:
        raise HDF5LayoutError(f"{path}: no /observations/depth of the calibration's camera(s) {missing} (the file "
                              f"has {sorted(depth_group.keys())})")
    frames = {}
    for cam in cameras:
        data = depth_group[cam]
        if data.ndim != 3 or data.dtype.name not in ("uint16", "float16", "float32", "float64"):
            raise HDF5LayoutError(f"{path}: /observations/depth/{cam} must be uint16 raw units or float metres of "
                                  f"shape (T, H, W), got {data.dtype} {data.shape}")
        frames[cam] = data[()]
    return frames


def spec_from_episode(episode: dict, name: str, point_dim: int, image_encoding: str = "png") -> DatasetSpec:
    """The dataset spec an episode read by `read_hdf5_episode` implies."""
    images = episode["images"]
    first = next(iter(images.values()))
    has_points = episode.get("point_cloud") is not None or episode.get("depth") is not None
    if episode.get("point_cloud") is not None:
        point_dim = np.shape(episode["point_cloud"][0])[-1]
    return DatasetSpec(
        name=name,
        cameras=tuple(images),
        image_size=tuple(np.shape(first)[1:3]),
        state_dim=int(np.shape(episode["state"])[-1]),
        action_dim=int(np.shape(episode["action"])[-1]),
        point_dim=point_dim if has_points else 0,
        image_encoding=image_encoding,
    )


def read_hdf5_spec(path: str, name: str, cameras=None, point_dim: int = 3, image_encoding: str = "png",
                   depth_cameras=None) -> DatasetSpec:
    """The dataset spec an HDF5 episode implies, from its headers (and one compressed frame), not its pixels.

    Same arguments as `read_hdf5_episode`; equal to `spec_from_episode(read_hdf5_episode(...))`.
    Raises:
      HDF5LayoutError, OSError: as `read_hdf5_episode`.
    """
    import h5py

    with h5py.File(path, "r") as root:
        observations, image_group, cameras = _cameras(root, path, cameras)
        first = image_group[cameras[0]]
        if bool(root.attrs.get("compress", False)):
            if len(first) == 0:
                raise HDF5LayoutError(f"{path}: images {cameras[0]} has no frames")
            image_size = _decode_images(first[:1], cameras[0], path).shape[1:3]
        else:
            image_size = first.shape[1:3]
        _require(root, "language_raw", path)
        stored = 0
        if point_dim and depth_cameras is not None:
            _require(observations, "depth", path)
            stored = point_dim
        elif point_dim and "point_cloud" in observations:
            cloud = observations["point_cloud"]
            stored = min(cloud.shape[-1], point_dim) if cloud.ndim == 3 else point_dim
        elif point_dim and "depth" in observations:
            stored = point_dim
        return DatasetSpec(
            name=name, cameras=tuple(cameras), image_size=tuple(int(s) for s in image_size),
            state_dim=int(_require(observations, "qpos", path).shape[-1]),
            action_dim=int(_require(root, "action", path).shape[-1]), point_dim=stored,
            image_encoding=image_encoding,
        )

"""Reads LeRobot datasets (v3.0, and v2.1) into episode dicts with pyarrow and PyAV only.

Layout (design §9; `ROOT/meta/info.json` names the version and the path templates):

  v3.0  meta/episodes/chunk-*/file-*.parquet  one row an episode: episode_index, tasks, length,
                                              data/chunk_index, data/file_index, and per video key
                                              videos/<key>/{chunk_index, file_index, from_timestamp}
        meta/tasks.parquet                    task_index and the task text
        data/chunk-XXX/file-XXX.parquet       the frames of many episodes (column episode_index)
        videos/<key>/chunk-XXX/file-XXX.mp4   the frames of many episodes, one after the other
  v2.1  meta/episodes.jsonl, meta/tasks.jsonl, one parquet and one mp4 per episode (from_timestamp 0)

Frames are chosen as LeRobot's own reader chooses them: frame i of episode e is the
decoded video frame nearest in time to `from_timestamp + timestamp[i]` (the parquet
row's timestamp), and it must lie within `tolerance_s` (LeRobot's default 1e-4 s) or
the episode is refused; pixels are PyAV's `rgb24` conversion, as LeRobot's PyAV
backend returns them. "image" features are PNG bytes inside the parquet.

Depth maps (lerobot >= 0.6.1: a feature whose `info` has `"is_depth_map": true`, shape
(H, W, 1), `info["depth_unit"]` "mm" for uint16 input or "m" for float input) are read
into `episode["depth"] = {camera: (T, H, W)}` in the unit they were recorded in: uint16
millimetres or float32 metres (`episode["depth_unit"]` says which), with no other
conversion. As a "video" feature lerobot stores 12-bit codes (HEVC, gray12le, lossless
x265) of a log (or linear) quantization between `video.depth_min` and `video.depth_max`
(metres); they are decoded and dequantized as lerobot's reader does (`DepthQuantizer`: the
same millimetres, metres within 1 µm), so the depth is the recorded one within half a code
step, 0 (invalid) comes back as depth_min and anything beyond depth_max as depth_max. As an
"image" feature depth is a raw TIFF inside the parquet, read losslessly in its native dtype.
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import io
import json
import math
import os

import numpy as np

from pointvla_jax.data.features import DatasetSpec
from pointvla_jax.data.hdf5 import decode_image_bytes

VERSIONS = ("v3.0", "v2.1")
IMAGE_DTYPES = ("video", "image")
DEFAULT_TOLERANCE_S = 1e-4  # LeRobotDataset's tolerance_s
DEPTH_UNITS = {"mm": np.uint16, "m": np.float32}  # lerobot's depth_unit → the dtype it is read as
DEPTH_QMAX = 4095  # lerobot.configs.video.DEPTH_QMAX: 12-bit codes
DEPTH_PIX_FMT = "gray12le"  # how lerobot's reader decodes a depth video's frames


class LeRobotFormatError(ValueError):
    """A LeRobot dataset (or episode) this reader cannot read; the message says what and where."""


def _read_json(path: str) -> dict:
    try:
        with open(path) as handle:
            return json.load(handle)
    except FileNotFoundError as e:
        raise LeRobotFormatError(f"{path} is missing") from e
    except json.JSONDecodeError as e:
        raise LeRobotFormatError(f"{path} is not valid JSON: {e}") from e


def _read_jsonl(path: str) -> list[dict]:
    if not os.path.exists(path):
        raise LeRobotFormatError(f"{path} is missing")
    with open(path) as handle:
        return [json.loads(line) for line in handle if line.strip()]


def _column_array(column, shape, where: str) -> np.ndarray:
    """A pyarrow column of (nested) lists → numpy (rows, *shape)."""
    import pyarrow as pa

    values = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    rows = len(values)
    while pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type) or \
            pa.types.is_large_list(values.type):
        values = values.flatten()
    array = np.asarray(values.to_numpy(zero_copy_only=False))
    expected = int(np.prod(shape)) * rows
    if array.size != expected:
        raise LeRobotFormatError(f"{where}: {array.size} values for {rows} rows of shape {tuple(shape)}")
    return array.reshape(rows, *shape)


def image_shape(feature: dict, key: str) -> tuple[int, int]:
    """(H, W) of an image/video feature, whether its shape is (H, W, C) or (C, H, W) (by its names)."""
    shape, names = list(feature.get("shape", ())), list(feature.get("names") or ())
    if len(shape) != 3:
        raise LeRobotFormatError(f"feature {key}: expected an image shape of 3 values, got {shape}")
    if names[:1] == ["channels"] or (shape[0] == 3 and shape[-1] != 3):
        return int(shape[1]), int(shape[2])
    return int(shape[0]), int(shape[1])


def is_depth_feature(feature: dict) -> bool:
    """A depth map as lerobot marks one: `info.is_depth_map` (or the legacy `video.is_depth_map` keys)."""
    info, video_info = feature.get("info") or {}, feature.get("video_info") or {}
    return bool(info.get("is_depth_map") or info.get("video.is_depth_map") or video_info.get("video.is_depth_map"))


@dataclasses.dataclass(frozen=True)
class DepthQuantizer:
    """lerobot's depth quantizer (`lerobot.datasets.depth_utils`): depth ↔ 12-bit codes 0..DEPTH_QMAX.

    depth_min, depth_max and shift are metres (lerobot's defaults 0.01, 10.0, 3.5, log). With
    `use_log` code c stands for exp(log(depth_min + shift) + c·s) − shift, s = (log(depth_max +
    shift) − log(depth_min + shift)) / DEPTH_QMAX; without it for depth_min + c·(depth_max −
    depth_min) / DEPTH_QMAX; clipped to [depth_min, depth_max].
    """

    depth_min: float = 0.01
    depth_max: float = 10.0
    shift: float = 3.5
    use_log: bool = True

    @classmethod
    def from_info(cls, info: dict | None, where: str) -> DepthQuantizer:
        """From a feature's `info` (`video.depth_min`, `video.depth_max`, `video.shift`, `video.use_log`;
        a missing one takes lerobot's default, as `DepthEncoderConfig.from_video_info` does)."""
        info = info or {}
        values = {}
        for name in ("depth_min", "depth_max", "shift"):
            value = info.get(f"video.{name}")
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
                raise LeRobotFormatError(f"{where}: video.{name} {value!r} is not a number")
            values[name] = float(value)
        if info.get("video.use_log") is not None:
            if not isinstance(info["video.use_log"], bool):
                raise LeRobotFormatError(f"{where}: video.use_log {info['video.use_log']!r} is not true/false")
            values["use_log"] = info["video.use_log"]
        quantizer = cls(**values)
        if not quantizer.depth_max > quantizer.depth_min:
            raise LeRobotFormatError(f"{where}: video.depth_max {quantizer.depth_max} is not above video.depth_min "
                                     f"{quantizer.depth_min}")
        if quantizer.use_log and quantizer.depth_min + quantizer.shift <= 0:
            raise LeRobotFormatError(f"{where}: log depth quantization needs depth_min + shift > 0, got "
                                     f"{quantizer.depth_min} + {quantizer.shift}")
        return quantizer

    @functools.cache  # noqa: B019 (frozen, a few per dataset)
    def table(self, unit: str) -> np.ndarray:
        """The depth of every code, (DEPTH_QMAX + 1,): uint16 mm for "mm", float32 m for "m".

        Computed as lerobot's reader does (`dequantize_depth` on a torch tensor): float32 codes ·
        scale + offset, exp, − shift, clamp to [depth_min, depth_max]; for mm then · 1000, rounded
        half to even. The exp is float64 rounded to float32 (torch's float32 exp, SLEEF's, is not
        reproducible in numpy): against lerobot 0.6.1's tables this gives the same millimetres for
        every code and the same metres for all but ~40 of 4096 log codes, which differ by one float32
        ulp of depth + shift (≤ 5e-7 m).
        """
        if unit not in DEPTH_UNITS:
            raise ValueError(f"depth unit {unit!r}: expected one of {sorted(DEPTH_UNITS)}")
        if self.use_log:
            low, high = math.log(self.depth_min + self.shift), math.log(self.depth_max + self.shift)
            scale, offset = (high - low) / DEPTH_QMAX, low
        else:
            scale, offset = (self.depth_max - self.depth_min) / DEPTH_QMAX, self.depth_min
        depth = np.arange(DEPTH_QMAX + 1, dtype=np.float32) * np.float32(scale) + np.float32(offset)
        if self.use_log:
            depth = np.exp(depth.astype(np.float64)).astype(np.float32) - np.float32(self.shift)
        depth = np.clip(depth, np.float32(self.depth_min), np.float32(self.depth_max))
        if unit == "m":
            return depth.astype(np.float32)
        return np.clip(np.rint(depth * np.float32(1000.0)), 0, 65535).astype(np.uint16)

    def dequantize(self, codes: np.ndarray, unit: str, where: str = "depth") -> np.ndarray:
        """12-bit codes (any shape, integer) → depth of the same shape in `unit` (see `table`)."""
        codes = np.asarray(codes)
        if codes.size and (codes.min() < 0 or codes.max() > DEPTH_QMAX):
            raise LeRobotFormatError(f"{where}: depth codes {int(codes.min())}..{int(codes.max())} are not "
                                     f"12-bit (0..{DEPTH_QMAX})")
        return self.table(unit)[codes.astype(np.intp)]


@dataclasses.dataclass(frozen=True)
class DepthFeature:
    """How one depth feature of a dataset is stored and read.

    Attributes:
      key: the LeRobot feature key.
      storage: "video" (12-bit codes of `quantizer`, lossy by at most half a step) or "image" (raw TIFF, lossless).
      unit: "mm" (read as uint16) or "m" (read as float32): lerobot's recorded `depth_unit`; when it was not
        recorded, "mm" for a video (lerobot's default output unit) and, for images, the TIFF's dtype decides.
      image_size: (H, W).
      quantizer: the video's `DepthQuantizer`; None for images.
    """

    key: str
    storage: str
    unit: str | None
    image_size: tuple[int, int]
    quantizer: DepthQuantizer | None = None

    @property
    def dtype(self):
        return DEPTH_UNITS[self.unit] if self.unit else None


def depth_feature(feature: dict, key: str) -> DepthFeature:
    """The `DepthFeature` of a depth map's info.json entry; LeRobotFormatError for one this reader cannot read."""
    where = f"depth feature {key}"
    dtype, shape = feature.get("dtype"), list(feature.get("shape", ()))
    if dtype not in IMAGE_DTYPES:
        raise LeRobotFormatError(f"{where}: dtype {dtype!r}; a depth map is stored as {IMAGE_DTYPES}")
    names = list(feature.get("names") or ())
    if len(shape) == 2:
        size = (int(shape[0]), int(shape[1]))
    elif len(shape) == 3 and (names[:1] == ["channels"] or shape[-1] != 1) and shape[0] == 1:
        size = (int(shape[1]), int(shape[2]))  # (1, H, W)
    elif len(shape) == 3 and shape[-1] == 1:
        size = (int(shape[0]), int(shape[1]))  # (H, W, 1), as lerobot writes it
    else:
        raise LeRobotFormatError(f"{where}: shape {shape}; a depth map has one channel, (H, W, 1)")
    info = feature.get("info") or {}
    unit = info.get("depth_unit")
    if unit is not None and unit not in DEPTH_UNITS:
        raise LeRobotFormatError(f"{where}: depth_unit {unit!r}; lerobot records one of {sorted(DEPTH_UNITS)}")
    if dtype == "image":
        return DepthFeature(key, "image", unit, size)
    return DepthFeature(key, "video", unit or "mm", size, DepthQuantizer.from_info(info, where))


@dataclasses.dataclass(frozen=True)
class KeyMapping:
    """Which LeRobot features become which parts of an episode.

    Attributes:
      cameras: ((LeRobot image/video key, camera name), ...).
      state, action: LeRobot feature keys of the state and action vectors.
      point_cloud: the key of an (N, 3|6) float feature, or None.
      image_size: (H, W) every camera is resized to (bilinear, antialiased), or None to keep the
        stored size (then all cameras must share one).
      depth: ((LeRobot depth-map key, camera name), ...): read into episode["depth"][camera] at the
        stored size, in the recorded unit (never resized: a depth pixel is not an average).
    """

    cameras: tuple[tuple[str, str], ...]
    state: str = "observation.state"
    action: str = "action"
    point_cloud: str | None = None
    image_size: tuple[int, int] | None = None  # (H, W) to resize every camera to; None keeps the stored size
    depth: tuple[tuple[str, str], ...] = ()


class LeRobotReader:
    """One LeRobot dataset: its metadata, and episodes read on demand (`read_episode`)."""

    def __init__(self, root: str, tolerance_s: float = DEFAULT_TOLERANCE_S):
        if not os.path.isdir(root):
            raise FileNotFoundError(f"--input {root} is not a folder")
        info_path = os.path.join(root, "meta", "info.json")
        if not os.path.exists(info_path):
            below = sorted(os.path.dirname(os.path.dirname(p)) for p in glob.glob(os.path.join(root, "*", "meta",
                                                                                                "info.json")))
            hint = f"; datasets below it: {below[:5]}" if below else ""
            raise FileNotFoundError(f"--input {root} is not a LeRobot dataset root (no meta/info.json){hint}")
        self.root = root
        self.tolerance_s = float(tolerance_s)
        self.info = _read_json(info_path)
        self.version = str(self.info.get("codebase_version", ""))
        if self.version not in VERSIONS:
            raise LeRobotFormatError(f"{info_path}: codebase_version {self.version!r}; this reader knows {VERSIONS}")
        for key in ("fps", "features", "data_path"):
            if key not in self.info:
                raise LeRobotFormatError(f"{info_path}: no {key!r}")
        self.fps = float(self.info["fps"])
        self.features = self.info["features"]
        self.episodes = self._read_episodes()
        self.tasks = self._read_tasks()

    # Metadata.

    @property
    def image_keys(self) -> list[str]:
        """The RGB image/video features (depth maps are `depth_keys`)."""
        return [k for k, f in self.features.items() if f.get("dtype") in IMAGE_DTYPES and not is_depth_feature(f)]

    @property
    def depth_keys(self) -> list[str]:
        """The depth-map features (lerobot's `LeRobotDatasetMetadata.depth_keys`), video or image."""
        return [k for k, f in self.features.items() if is_depth_feature(f)]

    def depth_feature(self, key: str) -> DepthFeature:
        """How the depth map `key` is stored (unit, size, quantizer); LeRobotFormatError if it is not one."""
        if key not in self.features or not is_depth_feature(self.features[key]):
            raise LeRobotFormatError(f"--depth {key}: not a depth-map feature of {self.root}; it has "
                                     f"{self.depth_keys or 'none'}")
        return depth_feature(self.features[key], key)

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    def _read_episodes(self) -> list[dict]:
        if self.version == "v2.1":
            return sorted(_read_jsonl(os.path.join(self.root, "meta", "episodes.jsonl")),
                          key=lambda e: e["episode_index"])
        import pyarrow.parquet as pq

        files = sorted(glob.glob(os.path.join(self.root, "meta", "episodes", "chunk-*", "file-*.parquet")))
        if not files:
            raise LeRobotFormatError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet")
        wanted = {"episode_index", "tasks", "length", "data/chunk_index", "data/file_index"}
        for key in self.video_keys:
            wanted |= {f"videos/{key}/{field}" for field in ("chunk_index", "file_index", "from_timestamp")}
        rows = []
        for path in files:
            table = pq.read_table(path)
            missing = sorted(wanted - set(table.column_names) - {"tasks"})
            if missing:
                raise LeRobotFormatError(f"{path}: episode metadata lacks columns {missing}")
            rows += table.select([c for c in table.column_names if c in wanted]).to_pylist()
        return sorted(rows, key=lambda e: e["episode_index"])

    def _read_tasks(self) -> dict[int, str]:
        if self.version == "v2.1":
            rows = _read_jsonl(os.path.join(self.root, "meta", "tasks.jsonl"))
            return {int(r["task_index"]): str(r["task"]) for r in rows}
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = os.path.join(self.root, "meta", "tasks.parquet")
        if not os.path.exists(path):
            raise LeRobotFormatError(f"{path} is missing")
        table = pq.read_table(path)
        # pandas writes the task text as the index: a column "task" or "__index_level_0__".
        is_text = lambda c: pa.types.is_string(table.schema.field(c).type) or \
            pa.types.is_large_string(table.schema.field(c).type)
        text = [c for c in table.column_names if c != "task_index" and is_text(c)]
        if "task_index" not in table.column_names or not text:
            raise LeRobotFormatError(f"{path}: expected columns task_index and the task text, got "
                                     f"{table.column_names}")
        column = "task" if "task" in text else text[0]
        return dict(zip(table.column("task_index").to_pylist(), table.column(column).to_pylist()))

    def default_mapping(self) -> KeyMapping:
        """Every RGB image/video feature as a camera, every depth map as a depth camera, each named by its last
        dotted part (observation.images.top → top, observation.images.top_depth → top_depth)."""
        return KeyMapping(cameras=tuple((k, k.split(".")[-1]) for k in self.image_keys),
                          depth=tuple((k, k.split(".")[-1]) for k in self.depth_keys))

    def check_mapping(self, mapping: KeyMapping) -> None:
        """Raises LeRobotFormatError naming a mapped key the dataset lacks, or one of the wrong kind."""
        features = sorted(self.features)
        if not mapping.cameras:
            raise LeRobotFormatError(f"{self.root}: no cameras; it has image/video features {self.image_keys}")
        for key, _ in mapping.cameras:
            if key in self.depth_keys:
                raise LeRobotFormatError(f"--camera {key}: a depth map, not an RGB camera; read it as depth "
                                         f"(--depth {key}=NAME)")
            if key not in self.features or self.features[key].get("dtype") not in IMAGE_DTYPES:
                raise LeRobotFormatError(f"--camera {key}: not an image/video feature of {self.root}; "
                                         f"it has {self.image_keys}")
        for flag, key in (("--state", mapping.state), ("--action", mapping.action),
                          ("--point_cloud", mapping.point_cloud)):
            if key is None:
                continue
            if key not in self.features:
                raise LeRobotFormatError(f"{flag} {key}: not a feature of {self.root}; it has {features}")
            shape = list(self.features[key].get("shape", ()))
            if flag == "--point_cloud" and (len(shape) != 2 or shape[-1] not in (3, 6)):
                raise LeRobotFormatError(f"--point_cloud {key}: expected an (N, 3|6) feature, got shape {shape}")
            if flag != "--point_cloud" and len(shape) != 1:
                raise LeRobotFormatError(f"{flag} {key}: expected a vector feature, got shape {shape}")
        names = [camera for _, camera in mapping.depth]
        if len(set(names)) != len(names):
            raise LeRobotFormatError(f"depth cameras {names}: each name once")
        for key, _ in mapping.depth:
            self.depth_feature(key)
        sizes = {camera: image_shape(self.features[key], key) for key, camera in mapping.cameras}
        if len(set(sizes.values())) > 1 and mapping.image_size is None:
            raise LeRobotFormatError(f"cameras of different sizes {sizes}: a PointVLA dataset has one image size; "
                                     "resize them on import (--image_size H W) or pick cameras of one size (--camera)")

    def spec(self, mapping: KeyMapping, name: str, image_encoding: str = "png") -> DatasetSpec:
        """The `DatasetSpec` of the converted dataset (the same for every episode)."""
        self.check_mapping(mapping)
        first_key = mapping.cameras[0][0]
        point_dim = int(self.features[mapping.point_cloud]["shape"][-1]) if mapping.point_cloud else 0
        return DatasetSpec(
            name=name, cameras=tuple(camera for _, camera in mapping.cameras),
            image_size=tuple(mapping.image_size or image_shape(self.features[first_key], first_key)),
            state_dim=int(self.features[mapping.state]["shape"][0]),
            action_dim=int(self.features[mapping.action]["shape"][0]),
            point_dim=point_dim, image_encoding=image_encoding,
        )

    def episode_label(self, episode: dict) -> str:
        return os.path.join(self.root, f"episode_{int(episode['episode_index']):06d}")

    # Episodes.

    def _data_path(self, episode: dict) -> str:
        index = int(episode["episode_index"])
        if self.version == "v2.1":
            chunk = index // int(self.info.get("chunks_size", 1000))
            relative = self.info["data_path"].format(episode_chunk=chunk, episode_index=index)
        else:
            relative = self.info["data_path"].format(chunk_index=int(episode["data/chunk_index"]),
                                                     file_index=int(episode["data/file_index"]))
        return os.path.join(self.root, relative)

    def _video(self, episode: dict, key: str) -> tuple[str, float]:
        """The mp4 holding an episode's frames of one camera, and where in it the episode starts (s)."""
        index = int(episode["episode_index"])
        template = self.info.get("video_path")
        if not template:
            raise LeRobotFormatError(f"{self.root}/meta/info.json: no video_path for the video feature {key}")
        if self.version == "v2.1":
            chunk = index // int(self.info.get("chunks_size", 1000))
            return os.path.join(self.root, template.format(episode_chunk=chunk, video_key=key,
                                                           episode_index=index)), 0.0
        relative = template.format(video_key=key, chunk_index=int(episode[f"videos/{key}/chunk_index"]),
                                   file_index=int(episode[f"videos/{key}/file_index"]))
        return os.path.join(self.root, relative), float(episode[f"videos/{key}/from_timestamp"])

    # Consecutive episodes share a data file; a reader lives for one conversion, so caching on self is bounded.
    @functools.lru_cache(maxsize=2)  # noqa: B019
    def _table(self, path: str):
        import pyarrow.parquet as pq

        if not os.path.exists(path):
            raise LeRobotFormatError(f"{path} is missing")
        return pq.read_table(path)

    def _rows(self, episode: dict, mapping: KeyMapping):
        needed = {mapping.state, mapping.action}
        needed |= {k for k, _ in (*mapping.cameras, *mapping.depth) if self.features[k]["dtype"] == "image"}
        if mapping.point_cloud:
            needed.add(mapping.point_cloud)
        return self._episode_rows(episode, needed)

    def _episode_rows(self, episode: dict, columns):
        """The episode's rows of its data file, in frame order; LeRobotFormatError when `columns` are missing."""
        import pyarrow.compute as pc

        path = self._data_path(episode)
        table = self._table(path)
        needed = {*columns, "timestamp", "episode_index", "frame_index"}
        missing = sorted(needed - set(table.column_names))
        if missing:
            raise LeRobotFormatError(f"{path}: no columns {missing} (it has {table.column_names})")
        rows = table.filter(pc.equal(table.column("episode_index"), int(episode["episode_index"])))
        return rows.sort_by("frame_index"), path

    def read_episode(self, episode: dict, mapping: KeyMapping) -> dict:
        """One episode (a row of `self.episodes`) as an episode dict (`pointvla_jax.data.episodes`), not validated.

        With `mapping.depth`, also `depth` {camera: (T, H, W) uint16 mm or float32 m, as recorded} and
        `depth_unit` {camera: "mm" | "m"} (see `read_depth`).

        Raises:
          LeRobotFormatError: missing files or columns, a length that disagrees with the metadata,
            a frame outside the timestamp tolerance, undecodable images, depth of the wrong size or dtype.
        """
        label = self.episode_label(episode)
        rows, path = self._rows(episode, mapping)
        length = rows.num_rows
        if length != int(episode.get("length", length)):
            raise LeRobotFormatError(f"{label}: {path} holds {length} frames, the metadata says {episode['length']}")
        if length == 0:
            raise LeRobotFormatError(f"{label}: no frames in {path}")
        timestamps = np.asarray(rows.column("timestamp").to_numpy(zero_copy_only=False), np.float64)
        images = {}
        for key, camera in mapping.cameras:
            if self.features[key]["dtype"] == "video":
                video, start = self._video(episode, key)
                images[camera] = decode_video_frames(video, start + timestamps, self.tolerance_s, f"{label} {key}")
            else:
                images[camera] = self._parquet_images(rows.column(key), f"{label} {key}")
            if mapping.image_size is not None:
                images[camera] = resize_frames(images[camera], mapping.image_size)
        result = {
            "file_path": label,
            "images": images,
            "state": _column_array(rows.column(mapping.state), self.features[mapping.state]["shape"],
                                   f"{label} {mapping.state}"),
            "action": _column_array(rows.column(mapping.action), self.features[mapping.action]["shape"],
                                    f"{label} {mapping.action}"),
            "language_instruction": self._instructions(rows, episode, label),
        }
        if mapping.depth:
            result["depth"], result["depth_unit"] = {}, {}
            for key, camera in mapping.depth:
                result["depth"][camera], result["depth_unit"][camera] = self.read_depth(
                    episode, key, rows=rows, timestamps=timestamps)
        if mapping.point_cloud:
            result["point_cloud"] = _column_array(rows.column(mapping.point_cloud),
                                                  self.features[mapping.point_cloud]["shape"],
                                                  f"{label} {mapping.point_cloud}").astype(np.float32)
        return result

    def read_depth(self, episode: dict, key: str, rows=None, timestamps=None) -> tuple[np.ndarray, str]:
        """One episode's depth map `key`: ((T, H, W) uint16 mm or float32 m, its unit "mm" | "m").

        The unit is the one lerobot recorded (`info.depth_unit`), the values as recorded: a video's
        12-bit codes dequantized as lerobot's reader does (`DepthQuantizer`; lossy by at most half a
        code step, 0 → depth_min, beyond depth_max → depth_max), an image's TIFF as stored (lossless).
        `rows` / `timestamps` (the episode's parquet rows and their timestamps) are read when not given.

        Raises:
          LeRobotFormatError: `key` is not a depth map, its frames are missing, do not decode, or have
            another size, dtype or count than the feature says.
        """
        feature = self.depth_feature(key)
        label = f"{self.episode_label(episode)} {key}"
        if rows is None:
            rows, _ = self._episode_rows(episode, {key} if feature.storage == "image" else set())
        if timestamps is None:
            timestamps = np.asarray(rows.column("timestamp").to_numpy(zero_copy_only=False), np.float64)
        length = len(timestamps)
        if feature.storage == "video":
            video, start = self._video(episode, key)
            codes = decode_video_frames(video, start + timestamps, self.tolerance_s, label, pix_fmt=DEPTH_PIX_FMT)
            depth, unit = feature.quantizer.dequantize(codes, feature.unit, label), feature.unit
        else:
            if key not in rows.column_names:
                raise LeRobotFormatError(f"{label}: no column {key} in the episode's data file")
            depth = self._parquet_depth(rows.column(key), label)
            unit = feature.unit or ("m" if np.issubdtype(depth.dtype, np.floating) else "mm")
            if depth.dtype != DEPTH_UNITS[unit]:
                raise LeRobotFormatError(f"{label}: depth_unit {unit!r} is read as {np.dtype(DEPTH_UNITS[unit])}, "
                                         f"the frames are {depth.dtype}")
        if depth.shape != (length, *feature.image_size):
            raise LeRobotFormatError(f"{label}: depth frames of shape {depth.shape}, expected "
                                     f"{(length, *feature.image_size)} (T, H, W) from the feature's shape")
        return depth, unit

    def _parquet_depth(self, column, where: str) -> np.ndarray:
        """Raw depth images (TIFF bytes in the parquet, or a file they name) → (T, H, W) in their dtype."""
        from PIL import Image

        frames = []
        for t, value in enumerate(column.to_pylist()):
            data = value.get("bytes") if isinstance(value, dict) else value
            if not data and isinstance(value, dict) and value.get("path"):
                path = os.path.join(self.root, value["path"])
                if not os.path.exists(path):
                    raise LeRobotFormatError(f"{where} frame {t}: {path} is missing")
                with open(path, "rb") as handle:
                    data = handle.read()
            if not data:
                raise LeRobotFormatError(f"{where} frame {t}: no image bytes")
            try:
                with Image.open(io.BytesIO(data)) as image:
                    mode, frame = image.mode, np.asarray(image)
            except Exception as e:  # PIL raises several types for bad bytes
                raise LeRobotFormatError(f"{where} frame {t} does not decode: {e}") from e
            if frame.ndim == 3 and frame.shape[-1] == 1:
                frame = frame[..., 0]
            if frame.ndim != 2 or frame.dtype.newbyteorder("=") not in (np.dtype(np.uint16), np.dtype(np.float32)):
                raise LeRobotFormatError(f"{where} frame {t}: a {mode} image of shape {frame.shape} and dtype "
                                         f"{frame.dtype}; a depth map is one uint16 or float32 channel (TIFF)")
            frames.append(frame.astype(frame.dtype.newbyteorder("="), copy=False))
        if len({f.dtype for f in frames}) > 1:
            raise LeRobotFormatError(f"{where}: frames of dtypes {sorted({str(f.dtype) for f in frames})}")
        if len({f.shape for f in frames}) > 1:
            raise LeRobotFormatError(f"{where}: frames of shapes {sorted({f.shape for f in frames})}")
        return np.stack(frames)

    def _instructions(self, rows, episode: dict, label: str) -> list[str] | str:
        if "task_index" in rows.column_names:
            indices = rows.column("task_index").to_pylist()
            unknown = sorted(set(indices) - set(self.tasks))
            if unknown:
                raise LeRobotFormatError(f"{label}: task_index {unknown} not in the tasks table")
            return [self.tasks[i] for i in indices]
        tasks = list(episode.get("tasks") or [])
        if not tasks:
            raise LeRobotFormatError(f"{label}: no task_index column and no tasks in the episode metadata")
        return tasks[0]

    def _parquet_images(self, column, where: str) -> np.ndarray:
        frames = []
        for t, value in enumerate(column.to_pylist()):
            data = value.get("bytes") if isinstance(value, dict) else value
            if not data and isinstance(value, dict) and value.get("path"):
                with open(os.path.join(self.root, value["path"]), "rb") as handle:
                    data = handle.read()
            if not data:
                raise LeRobotFormatError(f"{where} frame {t}: no image bytes")
            frames.append(decode_image_bytes(data, f"{where} frame {t}", LeRobotFormatError))
        return np.stack(frames)


def resize_frames(frames: np.ndarray, size) -> np.ndarray:
    """uint8 (T, H, W, 3) → uint8 (T, size[0], size[1], 3), bilinear with antialiasing (PIL); same size: unchanged."""
    from PIL import Image

    height, width = (int(s) for s in size)
    if frames.shape[1:3] == (height, width):
        return frames
    return np.stack([np.asarray(Image.fromarray(f).resize((width, height), Image.BILINEAR)) for f in frames])


def decode_video_frames(path: str, timestamps: np.ndarray, tolerance_s: float, where: str,
                        pix_fmt: str = "rgb24") -> np.ndarray:
    """The video frames nearest to `timestamps` (s), each within `tolerance_s`, as uint8 (T, H, W, 3) RGB.

    With `pix_fmt` "gray12le" (a depth video), as uint16 (T, H, W) 12-bit codes instead.

    Seeks to the keyframe at or before the first timestamp and decodes forward until the
    last one is covered (as LeRobot's PyAV backend does).
    """
    import av

    if not os.path.exists(path):
        raise LeRobotFormatError(f"{where}: video {path} is missing")
    first, last = float(np.min(timestamps)), float(np.max(timestamps))
    stamps, frames = [], []
    try:
        with av.open(path) as container:
            stream = container.streams.video[0]
            container.seek(max(round(first / stream.time_base) - 1, 0), backward=True, any_frame=False,
                           stream=stream)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                stamp = float(frame.pts * stream.time_base)
                if stamp >= first - tolerance_s:  # earlier frames cannot be within tolerance of any query
                    stamps.append(stamp)
                    frames.append(frame.to_ndarray(format=pix_fmt))
                if stamp >= last:
                    break
    except av.error.FFmpegError as e:
        raise LeRobotFormatError(f"{where}: video {path} does not decode: {e}") from e
    if not frames:
        raise LeRobotFormatError(f"{where}: no frames in {path} between {first:.4f} s and {last:.4f} s")
    stamps = np.asarray(stamps)
    nearest = np.abs(timestamps[:, None] - stamps[None, :]).argmin(axis=1)
    distance = np.abs(stamps[nearest] - timestamps)
    if np.any(distance > tolerance_s):
        worst = int(np.argmax(distance))
        raise LeRobotFormatError(
            f"{where}: frame {worst} at {timestamps[worst]:.4f} s has no video frame within {tolerance_s} s in "
            f"{path} (nearest {stamps[nearest[worst]]:.4f} s); the video and the parquet timestamps disagree")
    return np.stack([frames[i] for i in nearest])

"""Writes small LeRobot datasets (v3.0 and v2.1) with pyarrow and PyAV, following the format (design §9).

Not LeRobot's writer (the `lerobot` package needs Python >= 3.12 here): the files are laid
out as lerobot 0.6 writes them, with one camera as an AV1 video (several episodes in one
mp4) and one as PNG bytes inside the parquet.
"""

from __future__ import annotations

import io
import json
import os

import numpy as np

FPS = 10
SIZE = (64, 64)  # (H, W); SVT-AV1 wants at least 64x64
VIDEO_KEY = "observation.images.cam_high"
IMAGE_KEY = "observation.images.cam_wrist"
POINTS_KEY = "observation.points"
DIM = 6
NUM_POINTS = 16
LENGTHS = (5, 7, 4)
FILE_OF_EPISODE = (0, 0, 1)  # episodes 0 and 1 share data file-000 and video file-000
TASKS = ("pick up the cube", "open the drawer")
AV1_ENCODERS = ("libsvtav1", "libaom-av1", "av1")


def av1_encoder() -> str:
    """The first AV1 encoder this PyAV build has (it decodes AV1 with dav1d either way)."""
    import av

    for name in AV1_ENCODERS:
        try:
            av.codec.Codec(name, "w")
            return name
        except Exception:  # UnknownCodecError: not in this build
            continue
    raise RuntimeError(f"PyAV here has none of the AV1 encoders {AV1_ENCODERS}")


def source_episode(index: int, wrist_size=SIZE) -> dict:
    """Episode `index`'s values: smooth, distinct frames (so a frame off by one is visible after AV1)."""
    length = LENGTHS[index]
    rng = np.random.default_rng(index)
    rows, cols = np.mgrid[0 : SIZE[0], 0 : SIZE[1]]
    frames = []
    for t in range(length):
        level = 20 + 30 * t + 7 * index
        frame = np.stack([(rows * 3 + level) % 256, (cols * 2 + 2 * level) % 256, np.full(SIZE, level % 256)], -1)
        frames.append(frame.astype(np.uint8))
    return {
        "video": np.stack(frames),
        "image": rng.integers(0, 256, (length, *wrist_size, 3), dtype=np.uint8),
        "state": rng.normal(size=(length, DIM)).astype(np.float32),
        "action": rng.normal(size=(length, DIM)).astype(np.float32),
        "points": rng.uniform(-0.5, 0.5, size=(length, NUM_POINTS, 3)).astype(np.float32),
        "task_index": [index % 2] * (length - 1) + [(index + 1) % 2],  # the task may change within an episode
    }


def _encode_video(path: str, frames: np.ndarray) -> None:
    import av

    os.makedirs(os.path.dirname(path), exist_ok=True)
    with av.open(path, "w") as container:
        stream = container.add_stream(av1_encoder(), rate=FPS)
        stream.width, stream.height, stream.pix_fmt = SIZE[1], SIZE[0], "yuv420p"
        for array in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(array, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _png(array: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def _frames_table(episodes: list[tuple[int, dict]], first_index: int):
    import pyarrow as pa

    columns = {name: [] for name in ("state", "action", "points", "image", "timestamp", "frame_index",
                                     "episode_index", "task_index")}
    for index, episode in episodes:
        for t in range(LENGTHS[index]):
            columns["state"].append(episode["state"][t].tolist())
            columns["action"].append(episode["action"][t].tolist())
            columns["points"].append(episode["points"][t].tolist())
            columns["image"].append({"bytes": _png(episode["image"][t]), "path": None})
            columns["timestamp"].append(t / FPS)
            columns["frame_index"].append(t)
            columns["episode_index"].append(index)
            columns["task_index"].append(episode["task_index"][t])
    count = len(columns["timestamp"])
    return pa.table({
        "observation.state": pa.array(columns["state"], pa.list_(pa.float32())),
        "action": pa.array(columns["action"], pa.list_(pa.float32(), DIM)),
        POINTS_KEY: pa.array(columns["points"], pa.list_(pa.list_(pa.float32(), 3))),
        IMAGE_KEY: pa.array(columns["image"], pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
        "timestamp": pa.array(columns["timestamp"], pa.float32()),
        "frame_index": pa.array(columns["frame_index"], pa.int64()),
        "episode_index": pa.array(columns["episode_index"], pa.int64()),
        "index": pa.array(range(first_index, first_index + count), pa.int64()),
        "task_index": pa.array(columns["task_index"], pa.int64()),
    })


def _info(version: str, wrist_size) -> dict:
    names = {"names": ["height", "width", "channels"]}
    features = {
        VIDEO_KEY: {"dtype": "video", "shape": [*SIZE, 3], **names},
        IMAGE_KEY: {"dtype": "image", "shape": [*wrist_size, 3], **names},
        "observation.state": {"dtype": "float32", "shape": [DIM], "names": None},
        "action": {"dtype": "float32", "shape": [DIM], "names": None},
        POINTS_KEY: {"dtype": "float32", "shape": [NUM_POINTS, 3], "names": None},
        **{k: {"dtype": d, "shape": [1], "names": None} for k, d in (
            ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
            ("task_index", "int64"))},
    }
    if version == "v3.0":
        paths = {"data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                 "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"}
    else:
        paths = {"data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                 "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"}
    return {"codebase_version": version, "robot_type": "aloha", "fps": FPS, "chunks_size": 1000,
            "total_episodes": len(LENGTHS), "total_frames": sum(LENGTHS), "total_tasks": len(TASKS),
            "features": features, **paths}


def write_lerobot_dataset(root: str, version: str = "v3.0", timestamp_shift: dict | None = None,
                          wrist_size=SIZE) -> dict:
    """Writes the fixture dataset to ROOT; returns {episode index: source_episode(index)}.

    wrist_size: (H, W) of the PNG camera (the video camera is SIZE).

    timestamp_shift: {episode index: seconds} added to that episode's video from_timestamp
      (v3.0), to make its frames miss the tolerance.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    episodes = {index: source_episode(index, wrist_size) for index in range(len(LENGTHS))}
    os.makedirs(os.path.join(root, "meta"), exist_ok=True)
    with open(os.path.join(root, "meta", "info.json"), "w") as handle:
        json.dump(_info(version, wrist_size), handle, indent=2)
    if version == "v2.1":
        os.makedirs(os.path.join(root, "data", "chunk-000"), exist_ok=True)
        for index, episode in episodes.items():
            pq.write_table(_frames_table([(index, episode)], sum(LENGTHS[:index])),
                           os.path.join(root, "data", "chunk-000", f"episode_{index:06d}.parquet"))
            _encode_video(os.path.join(root, "videos", "chunk-000", VIDEO_KEY, f"episode_{index:06d}.mp4"),
                          episode["video"])
        with open(os.path.join(root, "meta", "episodes.jsonl"), "w") as handle:
            for index in episodes:
                tasks = sorted({TASKS[i] for i in episodes[index]["task_index"]})
                handle.write(json.dumps({"episode_index": index, "tasks": tasks, "length": LENGTHS[index]}) + "\n")
        with open(os.path.join(root, "meta", "tasks.jsonl"), "w") as handle:
            for index, task in enumerate(TASKS):
                handle.write(json.dumps({"task_index": index, "task": task}) + "\n")
        return episodes

    shift = timestamp_shift or {}
    rows = []
    for file_index in sorted(set(FILE_OF_EPISODE)):
        members = [i for i in episodes if FILE_OF_EPISODE[i] == file_index]
        first_frame = sum(LENGTHS[: members[0]])
        directory = os.path.join(root, "data", "chunk-000")
        os.makedirs(directory, exist_ok=True)
        pq.write_table(_frames_table([(i, episodes[i]) for i in members], first_frame),
                       os.path.join(directory, f"file-{file_index:03d}.parquet"))
        _encode_video(os.path.join(root, "videos", VIDEO_KEY, "chunk-000", f"file-{file_index:03d}.mp4"),
                      np.concatenate([episodes[i]["video"] for i in members]))
        start = 0.0
        for i in members:
            begin = sum(LENGTHS[:i])
            rows.append({
                "episode_index": i, "tasks": sorted({TASKS[k] for k in episodes[i]["task_index"]}),
                "length": LENGTHS[i], "data/chunk_index": 0, "data/file_index": file_index,
                "dataset_from_index": begin, "dataset_to_index": begin + LENGTHS[i],
                f"videos/{VIDEO_KEY}/chunk_index": 0, f"videos/{VIDEO_KEY}/file_index": file_index,
                f"videos/{VIDEO_KEY}/from_timestamp": start + shift.get(i, 0.0),
                f"videos/{VIDEO_KEY}/to_timestamp": start + LENGTHS[i] / FPS,
            })
            start += LENGTHS[i] / FPS
    os.makedirs(os.path.join(root, "meta", "episodes", "chunk-000"), exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet"))
    # As pandas writes LeRobot's tasks frame: the task text is the (unnamed) index.
    pq.write_table(pa.table({"task_index": pa.array(range(len(TASKS)), pa.int64()),
                             "__index_level_0__": pa.array(TASKS, pa.string())}),
                   os.path.join(root, "meta", "tasks.parquet"))
    return episodes


def decode_all_frames(path: str) -> np.ndarray:
    """Every frame of an mp4 in order, rgb24, decoded by PyAV on its own (no seeking, no timestamps)."""
    import av

    with av.open(path) as container:
        return np.stack([frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)])

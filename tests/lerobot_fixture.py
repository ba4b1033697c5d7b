"""Writes small LeRobot datasets (v3.0 and v2.1) with pyarrow and PyAV, following the format (design §9).

Not LeRobot's writer (the `lerobot` package needs Python >= 3.12 here): the files are laid
out as lerobot 0.6 writes them, with one camera as an AV1 video (several episodes in one
mp4) and one as PNG bytes inside the parquet.
"""

from __future__ import annotations

import contextlib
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


@contextlib.contextmanager
def scheduling_restored():
    """Restores the calling thread's scheduling policy and priority on exit.

    SVT-AV1's encoder, run as root, moves the thread that drives it to SCHED_FIFO priority 99, and the threads
    and processes it starts later inherit that. On these 2-core machines (kernel.sched_rt_runtime_us equals the
    period: no real-time throttling), a real-time thread that spins while it waits starves the normal threads
    it waits for (a run here stalled after the 918th test, where CI's run was cut off at its limit).
    """
    policy, parameters = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, parameters)


def _encode_video(path: str, frames: np.ndarray) -> None:
    import av

    os.makedirs(os.path.dirname(path), exist_ok=True)
    with scheduling_restored(), av.open(path, "w") as container:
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


def decode_all_frames(path: str, pix_fmt: str = "rgb24") -> np.ndarray:
    """Every frame of an mp4 in order, as `pix_fmt`, decoded by PyAV on its own (no seeking, no timestamps)."""
    import av

    with av.open(path) as container:
        return np.stack([frame.to_ndarray(format=pix_fmt) for frame in container.decode(video=0)])


# Depth maps (lerobot >= 0.6.1), written by hand into the v3.0 fixture: a 12-bit depth video and raw TIFFs.
DEPTH_VIDEO_KEY = "observation.images.cam_high_depth"  # uint16 mm → linear 12-bit codes, HEVC gray12le lossless
DEPTH_IMAGE_KEY = "observation.images.cam_wrist_depth"  # float32 m, raw TIFF in the parquet
# Not lerobot's default quantizer (log, 0.01 .. 10 m, shift 3.5): the reader must take these from info.json.
DEPTH_QUANTIZER = {"depth_min": 0.2, "depth_max": 4.0, "shift": 3.5, "use_log": False}


def source_depth(index: int) -> dict:
    """Episode `index`'s depth: "mm" uint16 (T, H, W) for the video, "m" float32 (T, H, W) for the TIFFs.

    Each has 0 (invalid) in a corner and a row beyond the quantizer's depth_max.
    """
    rows, cols = np.mgrid[0 : SIZE[0], 0 : SIZE[1]]
    mm, m = [], []
    for t in range(LENGTHS[index]):
        frame = 250 + 45 * cols + 13 * rows + 31 * t + 97 * index
        frame[:4, :4] = 0
        frame[-1] = 4500
        mm.append(frame.astype(np.uint16))
        metres = 0.3 + 0.011 * cols + 0.017 * rows + 0.021 * t + 0.005 * index
        metres[-4:, -4:] = 0.0
        m.append(metres.astype(np.float32))
    return {"mm": np.stack(mm), "m": np.stack(m)}


def quantize_linear_mm(depth_mm: np.ndarray, depth_min: float, depth_max: float) -> np.ndarray:
    """lerobot's linear quantization of millimetres (depth_min/max in metres) → 12-bit codes, in float64."""
    norm = (depth_mm.astype(np.float64) - depth_min * 1000) / ((depth_max - depth_min) * 1000)
    return np.clip(np.rint(norm * 4095), 0, 4095).astype(np.uint16)


# x265's lossless mode is not always lossless on this content: 5 of 60 and 4 of 80 encodes of the two-episode
# file (23 of 80 with one thread) decoded with one 4x4 block of its last frame wrong (PyAV 18.1; frames kept
# alive or not; decoding one file gives the same frames every time). The fixture's promise is a file that holds
# exactly the codes, so each encode is decoded and checked, and redone when wrong.
GRAY12_ENCODE_ATTEMPTS = 8


def _encode_gray12(path: str, codes: np.ndarray) -> None:
    import av

    os.makedirs(os.path.dirname(path), exist_ok=True)
    for _ in range(GRAY12_ENCODE_ATTEMPTS):
        with scheduling_restored(), av.open(path, "w") as container:
            # lerobot's DepthEncoderConfig options (g 2, x265 lossless).
            stream = container.add_stream("libx265", rate=FPS, options={"g": "2", "crf": "30",
                                                                         "x265-params": "lossless=1:log-level=error"})
            stream.width, stream.height, stream.pix_fmt = SIZE[1], SIZE[0], "gray12le"
            for array in codes:
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(array), format="gray12le")
                for packet in stream.encode(frame):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
        if np.array_equal(decode_all_frames(path, "gray12le"), codes):
            return
    raise RuntimeError(f"x265 wrote {path} lossy in {GRAY12_ENCODE_ATTEMPTS} lossless encodes")


def tiff(array: np.ndarray) -> bytes:
    """A raw (uncompressed) TIFF of a 2D uint16 or float32 array, as lerobot's image writer saves depth."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(array)).save(buffer, format="TIFF", compression="raw")
    return buffer.getvalue()


def add_depth(root: str, episodes: dict, video_frames: dict | None = None) -> dict:
    """Adds DEPTH_VIDEO_KEY and DEPTH_IMAGE_KEY to the v3.0 fixture at ROOT, as lerobot 0.6.1 lays them out.

    info.json gets both features ((H, W, 1), `info.is_depth_map`, `depth_unit`, the video's codec and
    quantizer), the episodes parquet the depth video's columns, each data parquet a TIFF column.
    video_frames: {episode index: how many depth video frames to write} (default all), to cut a video short.
    Returns {episode index: {"mm", "m", "codes"}}.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    depth = {index: source_depth(index) for index in episodes}
    cut = video_frames or {}
    for values in depth.values():
        values["codes"] = quantize_linear_mm(values["mm"], DEPTH_QUANTIZER["depth_min"], DEPTH_QUANTIZER["depth_max"])
    info_path = os.path.join(root, "meta", "info.json")
    with open(info_path) as handle:
        info = json.load(handle)
    names = ["height", "width", "channels"]
    info["features"][DEPTH_VIDEO_KEY] = {
        "dtype": "video", "shape": [*SIZE, 1], "names": names,
        "info": {"is_depth_map": True, "depth_unit": "mm", "video.height": SIZE[0], "video.width": SIZE[1],
                 "video.codec": "hevc", "video.pix_fmt": "gray12le", "video.fps": FPS, "video.channels": 1,
                 "video.extra_options": {"x265-params": "lossless=1"},
                 **{f"video.{k}": v for k, v in DEPTH_QUANTIZER.items()}}}
    info["features"][DEPTH_IMAGE_KEY] = {"dtype": "image", "shape": [*SIZE, 1], "names": names,
                                         "info": {"is_depth_map": True, "depth_unit": "m"}}
    with open(info_path, "w") as handle:
        json.dump(info, handle, indent=2)
    for file_index in sorted(set(FILE_OF_EPISODE)):
        members = [i for i in episodes if FILE_OF_EPISODE[i] == file_index]
        _encode_gray12(os.path.join(root, "videos", DEPTH_VIDEO_KEY, "chunk-000", f"file-{file_index:03d}.mp4"),
                       np.concatenate([depth[i]["codes"][: cut.get(i, LENGTHS[i])] for i in members]))
        path = os.path.join(root, "data", "chunk-000", f"file-{file_index:03d}.parquet")
        table = pq.read_table(path)
        column = [{"bytes": tiff(depth[i]["m"][t]), "path": None} for i in members for t in range(LENGTHS[i])]
        table = table.append_column(DEPTH_IMAGE_KEY, pa.array(column, pa.struct([("bytes", pa.binary()),
                                                                                  ("path", pa.string())])))
        pq.write_table(table, path)
    path = os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet")
    rows = pq.read_table(path).to_pylist()
    for row in rows:
        for field in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            row[f"videos/{DEPTH_VIDEO_KEY}/{field}"] = row[f"videos/{VIDEO_KEY}/{field}"]
    pq.write_table(pa.Table.from_pylist(rows), path)
    return depth

"""RLDS datasets → training and validation batches (tf.data), one mixture of datasets.

  config = get_data_config()
  config.datasets.main.path = "/data/rlds/my_task/1.0.0"
  statistics = load_or_compute_statistics(config, workdir)   # JSON in the workdir
  for batch in numpy_batches(make_dataset(config, "train", statistics)):
      ...

A batch (B = config.batch_size / process_count per host, K = chunk_size,
P = point_cloud.num_points, C = point_cloud.point_dim):
  images:            {cam: uint8 (B, H, W, 3)}     config.cameras, resized to image_size
  state:             float32 (B, S)                normalised
  actions:           float32 (B, K, A)             normalised chunk from the sample's step
  is_pad:            bool (B, K)                   chunk entries past the episode end
  point_cloud:       float32 (B, P, C)             cropped, sampled; zeros when not valid
  point_mask:        bool (B, P)                   False on padding repeats and when not valid
  point_cloud_valid: bool (B,)                     False for 2D-only datasets
  language_instruction, reasoning: string (B,)     (str after `numpy_batches`)
  dataset_index:     int32 (B,)                    position of the dataset in sorted(config.datasets)
  step_index:        int32 (B,)                    step within its episode
  file_path:         string (B,)                   the episode's source

Train: episodes split by `val_fraction` (seeded, by episode), each host reads
only its share of them (`jax.process_index()`), shard files shuffled per epoch,
every `frame_stride`-th frame of an episode kept (its chunk at the full rate),
frames shuffled in a buffer, datasets mixed by weight, repeated forever.
Val: the held-out episodes, in order, one pass, last batch kept ("all": every
episode the same way). Everything is
seeded, so a seed gives the same batches every run.
"""

from __future__ import annotations

import functools
import operator
import os

import ml_collections
import numpy as np

from pointvla_jax.core.config_checks import check_config_keys
from pointvla_jax.core.points import SAMPLING_METHODS
from pointvla_jax.data.key_map import check_key_map, default_key_map, entry_keys
from pointvla_jax.data.normalization import (
    ACTION_NORMALIZATIONS,
    STATISTICS_FILE,
    compute_statistics,
    load_statistics,
    normalization_methods,
    save_statistics,
)
from pointvla_jax.data.paths import check_dataset_dir
from pointvla_jax.data.text import as_text
from pointvla_jax.data.writer import SPLIT

SPLITS = ("train", "val", "all")


def get_data_config() -> ml_collections.ConfigDict:
    """The default data config; every key the pipeline reads is here."""
    config = ml_collections.ConfigDict()
    # name → {path: a dataset folder NAME/VERSION, weight: sampling weight in the mixture,
    #         key_map: how to read a dataset of another RLDS schema (empty: this project's; key_map.py)}
    config.datasets = ml_collections.ConfigDict({"main": dataset_entry("")})
    config.cameras = ()  # camera order of the batch; () takes the first dataset's cameras
    config.image_size = (224, 224)  # (H, W); () keeps the stored size
    config.chunk_size = 50
    # Train on the observations of every frame_stride-th step of each episode (0, k, 2k, ...); their
    # action chunks stay at the recorded rate (action[t : t + chunk_size]). 1: every step.
    config.frame_stride = 1
    # DexVLA's: state by mean/std, actions to [-1, 1] (the sampler clips to [-1, 1]; see normalization.py)
    config.normalization = ml_collections.ConfigDict({"state": "mean_std", "action": "min_max"})
    config.point_cloud = ml_collections.ConfigDict(
        {
            "num_points": 1024,
            "point_dim": 3,  # 3: xyz, 6: xyz + rgb
            "sampling": "uniform",  # or "farthest" (farthest-point sampling)
            "crop_low": (-1.0, -1.0, -1.0),  # workspace box, world frame, metres
            "crop_high": (1.0, 1.0, 1.0),
            # The depth cameras the clouds come from (docs/data.md#depth-cameras): a calibration file, the
            # names of its cameras to fuse (() all) and a voxel grid (metres, 0 none). The export writes
            # them into policy.json, so a deployed policy builds its cloud from raw depth as the data did.
            "calibration": "",
            "cameras": (),
            "voxel_size": 0.0,
        }
    )
    config.val_fraction = 0.1  # share of episodes held out (at least one when > 0)
    config.seed = 0
    config.batch_size = 8  # global: divided among the hosts
    config.shuffle_buffer_size = 1000  # frames; holds encoded images, so mind the memory
    config.num_parallel_calls = 2
    config.num_threads = 2  # tf.data's private thread pool
    config.prefetch = 2  # batches
    # The training loop's input feed (training/input_feed.py): threads running the processor (image
    # resize / normalise / patchify, tokenisation) beside the step, and the finished batches kept on the
    # devices ahead of it. 0 workers: the processor runs on the training thread, between steps.
    config.processor_workers = 2
    config.device_prefetch = 2  # batches (>= 1)
    return config


def depth_pipeline_of(config: ml_collections.ConfigDict, where: str = "config.data.point_cloud",
                      empty_point_cloud: str = "error"):
    """The `core.depth_pipeline.DepthPipeline` of a data config's point_cloud section, or None without a
    calibration file; a ValueError names the key (e.g. `config.data.point_cloud.calibration`) and the fault."""
    from pointvla_jax.core.cameras import CalibrationError
    from pointvla_jax.core.depth_pipeline import pipeline_from_calibration

    points = config.point_cloud
    if not points.calibration:
        if points.cameras or points.voxel_size:
            raise ValueError(f"{where}.cameras/voxel_size: set only with {where}.calibration (the depth cameras' "
                             "calibration file)")
        return None
    try:
        return pipeline_from_calibration(
            points.calibration, tuple(points.crop_low), tuple(points.crop_high), points.num_points,
            cameras=tuple(points.cameras), point_dim=points.point_dim, sampling=points.sampling,
            voxel_size=points.voxel_size, empty_point_cloud=empty_point_cloud)
    except CalibrationError as error:
        raise ValueError(f"{where}.calibration: {error}") from None


def dataset_entry(path: str, weight: float = 1.0, key_map=None) -> ml_collections.ConfigDict:
    """One dataset entry of `config.datasets`: its folder, mixture weight and key map (`key_map.py`)."""
    entry = ml_collections.ConfigDict({"path": path, "weight": weight, "key_map": default_key_map()})
    if key_map:
        check_key_map(key_map, "key_map")
        entry.key_map.update(dict(key_map))
    return entry


def validate_data_config(config: ml_collections.ConfigDict, process_count: int = 1, *, check_paths: bool = False,
                         where: str = "config") -> None:
    """Raises ValueError naming any unknown key or bad value of a data config.

    Args:
      config: the data section (`get_data_config()`'s keys).
      process_count: the hosts the global batch is divided among.
      check_paths: also that every dataset folder exists and holds `dataset_info.json`.
      where: the section's dotted path in the messages ("config.data" inside a training config).
    """
    defaults = get_data_config()
    check_config_keys(config, defaults, where, skip=("datasets",))
    if check_paths:  # first: an unset path is the commonest mistake, and the pipeline's first read
        for name, entry in config.datasets.items():
            path = entry.get("path", "") if isinstance(entry, (dict, ml_collections.ConfigDict)) else ""
            try:
                check_dataset_dir(path, f"{where}.datasets.{name}.path")
            except FileNotFoundError as error:
                raise ValueError(f"{error}; pass --{where}.datasets.{name}.path=NAME/VERSION") from None
    if not config.datasets:
        raise ValueError(f"{where}.datasets: at least one dataset is needed")
    for name, entry in config.datasets.items():
        unknown = set(entry.keys()) - {"path", "weight", "key_map"}
        if unknown:
            raise ValueError(f"{where}.datasets.{name}: unknown keys {sorted(unknown)} (known: path, weight, key_map)")
        check_key_map(entry.get("key_map"), f"{where}.datasets.{name}.key_map")
        if not entry.get("path"):
            raise ValueError(f"{where}.datasets.{name}.path: empty; set it to a dataset folder NAME/VERSION")
        if not float(entry.get("weight", 1.0)) > 0:
            raise ValueError(f"{where}.datasets.{name}.weight: must be > 0, got {entry.get('weight')}")
    methods = normalization_methods(config.normalization)
    if methods["action"] not in ACTION_NORMALIZATIONS:
        raise ValueError(
            f"{where}.normalization.action: {methods['action']!r} cannot be sampled back: the DDIM sampler clips "
            f"its estimate of the normalised chunk to [-1, 1] (DexVLA's clip_sample=True), so actions beyond one "
            f"standard deviation would be unreachable; use one of {ACTION_NORMALIZATIONS}")
    points = config.point_cloud
    if points.sampling not in SAMPLING_METHODS:
        raise ValueError(f"{where}.point_cloud.sampling: expected one of {SAMPLING_METHODS}, got {points.sampling!r}")
    if points.point_dim not in (3, 6):
        raise ValueError(f"{where}.point_cloud.point_dim: expected 3 or 6, got {points.point_dim}")
    if points.num_points < 1:
        raise ValueError(f"{where}.point_cloud.num_points: must be >= 1, got {points.num_points}")
    if len(points.crop_low) != 3 or len(points.crop_high) != 3:
        raise ValueError(f"{where}.point_cloud.crop_low/crop_high: expected 3 values each")
    if points.calibration or points.cameras or points.voxel_size:
        depth_pipeline_of(config, f"{where}.point_cloud")
    if config.chunk_size < 1:
        raise ValueError(f"{where}.chunk_size: must be >= 1, got {config.chunk_size}")
    for key, low, meaning in (("processor_workers", 0, "0 runs the processor on the training thread"),
                              ("device_prefetch", 1, "batches kept ready on the devices")):
        value = config[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{where}.{key}: must be an integer >= {low} ({meaning}), got {value!r}")
    stride = config.frame_stride
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"{where}.frame_stride: must be an integer >= 1 (1 keeps every step, k every k-th "
                         f"observation of an episode), got {stride!r}")
    if not 0 <= config.val_fraction < 1:
        raise ValueError(f"{where}.val_fraction: must be in [0, 1), got {config.val_fraction}")
    if config.batch_size < 1 or config.batch_size % process_count:
        raise ValueError(
            f"{where}.batch_size {config.batch_size}: must be a positive multiple of the {process_count} hosts"
        )
    if config.image_size and len(config.image_size) != 2:
        raise ValueError(f"{where}.image_size: expected (H, W) or (), got {config.image_size}")


def split_episodes(num_episodes: int, val_fraction: float, seed: int) -> dict[str, np.ndarray]:
    """Assigns whole episodes to train and val with a seeded permutation.

    Returns:
      {"train": int64 (E_train,), "val": int64 (E_val,)}, sorted episode indices;
      val has round(E * val_fraction) episodes, at least 1 when val_fraction > 0,
      and train keeps at least one.
    """
    num_val = 0
    if val_fraction > 0:
        num_val = max(1, int(round(num_episodes * val_fraction)))
        if num_val >= num_episodes:
            raise ValueError(
                f"val_fraction {val_fraction} leaves no training episode out of {num_episodes}"
            )
    order = np.random.default_rng(seed).permutation(num_episodes)
    return {"train": np.sort(order[num_val:]), "val": np.sort(order[:num_val])}


def host_episodes(indices: np.ndarray, process_index: int, process_count: int) -> np.ndarray:
    """The episodes one host reads: every process_count-th, from its index on."""
    return indices[process_index::process_count]


def read_instruction(indices: np.ndarray):
    """A TFDS ReadInstruction that reads exactly these episodes (contiguous runs merged)."""
    import tensorflow_datasets as tfds

    if len(indices) == 0:
        raise ValueError("no episodes to read")
    runs, start = [], int(indices[0])
    for previous, current in zip(indices[:-1], indices[1:]):
        if current != previous + 1:
            runs.append((start, int(previous) + 1))
            start = int(current)
    runs.append((start, int(indices[-1]) + 1))
    instructions = [tfds.core.ReadInstruction(SPLIT, from_=a, to=b, unit="abs") for a, b in runs]
    return functools.reduce(operator.add, instructions)


def configure_tensorflow(num_threads: int) -> None:
    """Keeps TensorFlow off the accelerators (JAX owns them) and to a few host threads.

    Only effective before TensorFlow's first op; later calls change nothing.
    """
    import tensorflow as tf

    try:
        tf.config.set_visible_devices([], "GPU")
        tf.config.threading.set_intra_op_parallelism_threads(num_threads)
        tf.config.threading.set_inter_op_parallelism_threads(num_threads)
    except RuntimeError:  # TF already initialised: its pools are fixed by now
        pass


def load_or_compute_statistics(config: ml_collections.ConfigDict, directory: str) -> dict:
    """Reads DIR/dataset_statistics.json, or computes it over every dataset and writes it there.

    The file is reused as it is (at evaluation, on resume); it must name every
    dataset of the config and the config's normalisation.
    """
    configure_tensorflow(config.num_threads)  # before the first TF op, or it is too late
    path = os.path.join(directory, STATISTICS_FILE)
    if os.path.exists(path):
        statistics = load_statistics(path)
    else:
        statistics = {
            "normalization": normalization_methods(config.normalization),
            "datasets": {
                name: _statistics_of(name, entry)
                for name, entry in config.datasets.items()
            },
        }
        os.makedirs(directory, exist_ok=True)
        save_statistics(statistics, path)
    check_statistics(statistics, config)
    return statistics


def _statistics_of(name: str, entry) -> dict:
    builder, keys = entry_keys(entry, name)
    return compute_statistics(builder, entry.path, state_key=keys.state, action_key=keys.action)


def check_statistics(statistics: dict, config: ml_collections.ConfigDict) -> None:
    """Raises ValueError when statistics do not cover the config's datasets and normalisation."""
    stored, asked = normalization_methods(statistics["normalization"]), normalization_methods(config.normalization)
    if stored != asked:
        raise ValueError(f"statistics are for normalization {stored}, config asks for {asked}")
    missing = set(config.datasets.keys()) - set(statistics["datasets"])
    if missing:
        raise ValueError(f"statistics have no entry for datasets {sorted(missing)}")


def check_statistics_dimensions(statistics: dict, state_dim: int, action_dim: int) -> None:
    """A dataset whose state or action width is not the model's, named with both sides (not a broadcasting
    error deep inside the first compiled step)."""
    for name, entry in statistics["datasets"].items():
        for quantity, expected in (("state", state_dim), ("action", action_dim)):
            width = len(np.asarray(next(iter(entry[quantity].values()))).reshape(-1))
            if width != expected:
                raise ValueError(f"dataset {name!r} has {quantity} vectors of {width} values, the model's expert "
                                 f"expects {expected} (config.model.expert.{quantity}_dim): set it to {width} or "
                                 f"map another {quantity} key (config.data.datasets.{name}.key_map.{quantity})")


def _frames(name, entry, dataset_index, config, split, statistics, cameras, process_index, process_count):
    """One dataset's frames, decoded and processed (not batched)."""
    import tensorflow as tf
    import tensorflow_datasets as tfds

    from pointvla_jax.data import transforms

    builder, keys = entry_keys(entry, name)
    missing = [c for c in cameras if c not in keys.cameras]
    if missing:
        raise ValueError(f"dataset {name} ({entry.path}): no cameras {missing}; it has {list(keys.cameras)}")
    if keys.has_point_cloud and config.point_cloud.point_dim > keys.point_dim:
        raise ValueError(
            f"dataset {name}: config.point_cloud.point_dim {config.point_cloud.point_dim} "
            f"but its point clouds have {keys.point_dim} channels"
        )
    num_episodes = builder.info.splits[SPLIT].num_examples
    if split == "all":
        indices = np.arange(num_episodes)
    else:
        indices = split_episodes(num_episodes, config.val_fraction, config.seed)[split]
    indices = host_episodes(indices, process_index, process_count)
    if len(indices) == 0:
        raise ValueError(
            f"dataset {name}: no {split} episodes for host {process_index} of {process_count} "
            f"({num_episodes} episodes, val_fraction {config.val_fraction})"
        )
    train = split == "train"
    read_config = tfds.ReadConfig(
        shuffle_seed=config.seed + dataset_index,
        shuffle_reshuffle_each_iteration=True,
        try_autocache=False,
    )
    episodes = builder.as_dataset(
        split=read_instruction(indices),
        decoders={"steps": tfds.decode.SkipDecoding()},
        shuffle_files=train,
        read_config=read_config,
    )
    if train:
        episodes = episodes.repeat()
    parallel = config.num_parallel_calls
    stats = statistics["datasets"][name]

    def to_trajectory(episode):
        trajectory = transforms.restructure_episode(episode, keys, cameras)
        trajectory = transforms.chunk_actions(trajectory, config.chunk_size)
        if train:  # chunks first, so a kept frame's chunk is the full-rate action[t : t + K]
            trajectory = transforms.subsample_frames(trajectory, config.frame_stride)
        return transforms.normalize_trajectory(trajectory, stats, normalization_methods(config.normalization))

    # Mapped functions skip AutoGraph's conversion (tf.data applies it by default): they branch on Python
    # values only, and converting them took 1.2 s of each dataset's construction (a run builds train and val).
    plain_graph = tf.autograph.experimental.do_not_convert
    frames = episodes.map(plain_graph(to_trajectory), num_parallel_calls=parallel)
    frames = frames.flat_map(plain_graph(transforms.trajectory_to_frames))
    if train:
        frames = frames.shuffle(config.shuffle_buffer_size, seed=config.seed + dataset_index)
    image_size = tuple(config.image_size) or None
    observation_features = builder.info.features["steps"]["observation"]
    point_feature = observation_features[keys.point_cloud] if keys.has_point_cloud else None

    def to_model_frame(counter, frame):
        frame = transforms.decode_images(frame, image_size)
        if point_feature is not None:
            seed = tf.stack([tf.constant(config.seed, tf.int64), tf.constant(dataset_index, tf.int64), counter])
            frame = transforms.process_point_cloud(frame, point_feature, config.point_cloud, seed)
        else:
            frame = transforms.add_empty_point_cloud(frame, config.point_cloud)
        frame["dataset_index"] = tf.constant(dataset_index, tf.int32)
        return frame

    # The running frame count seeds each sample's point sampling: distinct per
    # sample and epoch, and the same on every run with the same seed.
    return frames.enumerate().map(plain_graph(to_model_frame), num_parallel_calls=parallel)


def make_dataset(
    config: ml_collections.ConfigDict,
    split: str,
    statistics: dict,
    process_index: int | None = None,
    process_count: int | None = None,
):
    """The batched tf.data.Dataset of one split (module doc: batch layout).

    Args:
      config: a data config (`get_data_config`); validated here.
      split: "train" (shuffled, mixed by weight, repeated), "val" (one pass, in
        order) or "all" (every episode, one pass, in order: inspection, statistics).
      statistics: from `load_or_compute_statistics`.
      process_index, process_count: this host and how many; None asks JAX.
    Returns:
      tf.data.Dataset of batch dicts with B = batch_size // process_count.
    """
    import tensorflow as tf

    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    if process_index is None or process_count is None:
        import jax

        process_index, process_count = jax.process_index(), jax.process_count()
    validate_data_config(config, process_count)
    check_statistics(statistics, config)
    configure_tensorflow(config.num_threads)

    names = sorted(config.datasets.keys())
    cameras = tuple(config.cameras) or entry_keys(config.datasets[names[0]], names[0])[1].cameras
    per_dataset = [
        _frames(name, config.datasets[name], i, config, split, statistics, cameras, process_index, process_count)
        for i, name in enumerate(names)
    ]
    if len(per_dataset) == 1:
        frames = per_dataset[0]
    elif split == "train":
        weights = np.array([float(config.datasets[n].weight) for n in names])
        frames = tf.data.Dataset.sample_from_datasets(
            per_dataset, weights=(weights / weights.sum()).tolist(), seed=config.seed
        )
    else:
        frames = functools.reduce(lambda a, b: a.concatenate(b), per_dataset)
    batches = frames.batch(config.batch_size // process_count, drop_remainder=split == "train")
    batches = batches.prefetch(config.prefetch)
    options = tf.data.Options()
    options.deterministic = True
    options.threading.private_threadpool_size = config.num_threads
    return batches.with_options(options)


STRING_KEYS = ("language_instruction", "reasoning", "file_path")


def numpy_batches(dataset):
    """Iterates a `make_dataset` dataset as dicts of numpy arrays; strings become str arrays (B,)."""
    for batch in dataset.as_numpy_iterator():
        for key in STRING_KEYS:
            batch[key] = np.array([as_text(s) for s in batch[key]], dtype=object)
        yield batch

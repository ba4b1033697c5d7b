"""Tiny episodes with known values for the data tests (no TF import here)."""

from __future__ import annotations

import numpy as np

from pointvla_jax.data.features import DatasetSpec

CAMERAS = ("top", "wrist")
IMAGE_SIZE = (8, 10)
STATE_DIM = 4
ACTION_DIM = 3
# Shorter and longer than the 50-step chunk, so chunks cross episode ends.
LENGTHS = (3, 5, 60, 4)


def tiny_spec(name: str, point_dim: int) -> DatasetSpec:
    return DatasetSpec(
        name=name, cameras=CAMERAS, image_size=IMAGE_SIZE, state_dim=STATE_DIM,
        action_dim=ACTION_DIM, point_dim=point_dim,
    )


def tiny_episode(length: int, seed: int, point_dim: int, file_path: str) -> dict:
    """An episode of random but known values; point clouds inside [-0.5, 0.5]^3, 20 + t points."""
    rng = np.random.default_rng(seed)
    episode = {
        "images": {
            cam: rng.integers(0, 256, (length, *IMAGE_SIZE, 3), dtype=np.uint8) for cam in CAMERAS
        },
        "state": rng.normal(size=(length, STATE_DIM)).astype(np.float32),
        "action": rng.normal(size=(length, ACTION_DIM)).astype(np.float32) * 3 + 1,
        "language_instruction": f"task of {file_path}",
        "reasoning": [f"{file_path} step {t}" for t in range(length)],
        "file_path": file_path,
    }
    if point_dim:
        episode["point_cloud"] = [
            np.concatenate(
                [
                    rng.uniform(-0.5, 0.5, size=(20 + t, 3)),
                    rng.uniform(0, 1, size=(20 + t, point_dim - 3)),
                ],
                axis=1,
            ).astype(np.float32)
            for t in range(length)
        ]
    return episode


def tiny_episodes(prefix: str, point_dim: int, lengths=LENGTHS) -> list[dict]:
    return [
        tiny_episode(length, seed=i + 100 * point_dim, point_dim=point_dim, file_path=f"{prefix}_{i}")
        for i, length in enumerate(lengths)
    ]


# An Open-X-style RLDS schema (other key names, a raw-tensor camera, no reasoning, no
# episode metadata) and the key map that reads it as this project's cameras "top" and "wrist".
OPENX_KEY_MAP = {"images": {"top": "image", "wrist": "wrist_image"}, "state": "proprio", "action": "action",
                 "language": "natural_language_instruction", "point_cloud": "points"}
OPENX_IMAGE_SIZES = {"image": (32, 32), "wrist_image": (24, 20)}
OPENX_DIM = 14
OPENX_POINTS = 64


def write_openx_dataset(output_dir: str, lengths=(6, 9, 5, 7)) -> tuple[str, list[dict]]:
    """Writes an Open-X-keyed RLDS dataset OUTPUT/openx_like/0.1.0; returns its folder and source steps.

    Returns:
      (dataset folder, episodes): episode i is {"image", "wrist_image": uint8 (T, H, W, 3), "proprio",
      "action": float32 (T, 14), "points": float32 (T, 64, 3), "instruction": str}.
    """
    import tensorflow_datasets as tfds

    from pointvla_jax.data.writer import write_examples

    features = tfds.features
    observation = {
        "image": features.Image(shape=(*OPENX_IMAGE_SIZES["image"], 3), encoding_format="png"),
        "wrist_image": features.Tensor(shape=(*OPENX_IMAGE_SIZES["wrist_image"], 3), dtype=np.uint8),
        "proprio": features.Tensor(shape=(OPENX_DIM,), dtype=np.float32),
        "points": features.Tensor(shape=(OPENX_POINTS, 3), dtype=np.float32),
    }
    schema = features.FeaturesDict({"steps": features.Dataset({
        "observation": features.FeaturesDict(observation),
        "action": features.Tensor(shape=(OPENX_DIM,), dtype=np.float32),
        "natural_language_instruction": features.Text(),
        "is_first": features.Scalar(dtype=np.bool_),
        "is_last": features.Scalar(dtype=np.bool_),
        "is_terminal": features.Scalar(dtype=np.bool_),
    })})
    episodes, examples = [], []
    for i, length in enumerate(lengths):
        rng = np.random.default_rng(1000 + i)
        episode = {key: rng.integers(0, 256, (length, *size, 3), dtype=np.uint8)
                   for key, size in OPENX_IMAGE_SIZES.items()}
        episode["proprio"] = rng.normal(size=(length, OPENX_DIM)).astype(np.float32)
        episode["action"] = rng.uniform(-2, 2, size=(length, OPENX_DIM)).astype(np.float32)
        episode["points"] = np.concatenate([rng.uniform(-0.5, 0.5, (length, OPENX_POINTS, 2)),
                                            rng.uniform(0.0, 0.4, (length, OPENX_POINTS, 1))], -1).astype(np.float32)
        episode["instruction"] = f"open-x task {i}"
        episodes.append(episode)
        examples.append({"steps": [{
            "observation": {key: episode[key][t] for key in observation},
            "action": episode["action"][t],
            "natural_language_instruction": episode["instruction"],
            "is_first": t == 0, "is_last": t == length - 1, "is_terminal": t == length - 1,
        } for t in range(length)]})
    return write_examples(examples, schema, output_dir, "openx_like", "0.1.0"), episodes

"""Rows of robot data → model batches: the processor's text and pixels next to the robot arrays.

Training (the pipeline's batches) and inference (`Policy`'s observations) both go through
`policy_batch`, so the model sees one layout from both.

The data pipeline yields per-sample arrays (images per camera, strings,
state, action chunks, point clouds); the policy wants token ids, flattened
image patches and grids. Everything here is host-side numpy. Every leaf of the
result has the batch as its leading axis — pixel patches as (B, patches per
sample, C) and grids as (B, cameras, 3) — so one sharding rule splits the whole
batch over devices; `flatten_images` restores the processor's layout inside
the compiled step.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

from pointvla_jax.data.processor import VLAProcessor
from pointvla_jax.data.text import as_text


def policy_batch(batch: Mapping[str, object], processor: VLAProcessor, *, train: bool, use_points: bool,
                 use_reasoning: bool = True) -> dict[str, np.ndarray]:
    """A pipeline batch → the arrays `pointvla_loss` / `sample_actions` read.

    Input (from `pointvla_jax.data.pipeline`): images {cam: uint8 (B, H, W, 3)},
    language_instruction (B,) str, reasoning (B,) str (optional), state (B, S) f32,
    actions (B, T, A) f32, is_pad (B, T) bool, point_cloud (B, N, C) f32 and point_mask (B, N) bool.
    Output: input_ids, attention_mask, labels (train) (B, L) int32; pixel_values (B, P, C) f32;
    image_grid_thw (B, cameras, 3) int32; state; actions, is_pad (train); points, points_mask (if use_points).
    """
    images = batch["images"]
    size = len(batch["state"])
    samples = [{camera: np.asarray(images[camera][b]) for camera in processor.cameras} for b in range(size)]
    reasonings = None
    if train and use_reasoning and "reasoning" in batch:
        reasonings = [text or None for text in map(as_text, batch["reasoning"])]
    inputs = processor(samples, [as_text(v) for v in batch["language_instruction"]], reasonings, train=train)
    cameras = len(processor.cameras)
    out = dict(input_ids=inputs["input_ids"], attention_mask=inputs["attention_mask"],
               pixel_values=inputs["pixel_values"].reshape(size, -1, inputs["pixel_values"].shape[-1]),
               image_grid_thw=inputs["image_grid_thw"].reshape(size, cameras, 3),
               state=np.asarray(batch["state"], np.float32))
    if train:
        out.update(labels=inputs["labels"], actions=np.asarray(batch["actions"], np.float32),
                   is_pad=np.asarray(batch["is_pad"], bool))
    if use_points:
        out.update(points=np.asarray(batch["point_cloud"], np.float32),
                   points_mask=np.asarray(batch["point_mask"], bool))
    return out


def flatten_images(batch: Mapping[str, jnp.ndarray]) -> dict:
    """Undo the batch-major image layout of `policy_batch`: (B, P, C) → (B·P, C), (B, I, 3) → (B·I, 3)."""
    out = dict(batch)
    pixels, grid = batch["pixel_values"], batch["image_grid_thw"]
    out["pixel_values"] = pixels.reshape(-1, pixels.shape[-1])
    out["image_grid_thw"] = grid.reshape(-1, 3)
    return out

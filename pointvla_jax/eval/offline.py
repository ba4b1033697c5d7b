"""Offline evaluation: predicted action chunks against the recorded ones on held-out RLDS episodes.

    data = prepare_offline_data(loaded, config)      # runs the processor and the VLM once per batch
    metrics = score_expert(loaded.model.config.expert, loaded.params["expert"], data, loaded.statistics)
    evaluate_offline(config)                          # the above + OUTPUT_DIR/offline.json and offline_errors.png

Errors are squared errors of the un-normalised actions (each row with its dataset's statistics),
over the chunk steps that are not padding (`is_pad`), reported per chunk step (T,), per action
dimension (A,) and overall; the same in the network's normalised space (`*_normalized`, every
dimension weighted alike: the skip-block analysis scores with it). The VLM's condition does not
depend on the expert, so it is computed once and every expert variant is scored on the same
condition, the same batches and the same diffusion noise (fold_in(PRNGKey(seed), batch index)).

The episodes are preprocessed as the export's `policy.json` says (points cropped and sampled, images resized),
as closed loop and the server do: `adopt_export_preprocessing` sets those config keys from it, and refuses
a command-line value that disagrees, naming both.

This module reads RLDS through TensorFlow: never run it in a process that renders with MuJoCo.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Collection, Iterator
from typing import NamedTuple

import jax
import numpy as np

from pointvla_jax.data.normalization import normalization_methods, unnormalize
from pointvla_jax.eval.config import OFFLINE_FILE, OFFLINE_PLOT
from pointvla_jax.models.pointvla import fused_condition
from pointvla_jax.models.sampling import prepare_inference_params, sample_action_chunk
from pointvla_jax.models.scaledp import ScaleDPConfig
from pointvla_jax.policy.batches import flatten_images, policy_batch

logger = logging.getLogger(__name__)
ROW_KEYS = ("images", "language_instruction", "state", "actions", "is_pad", "point_cloud", "point_mask",
            "dataset_index")


class OfflineBatch(NamedTuple):
    """What scoring an expert needs of one batch (B rows, T chunk steps, A action dims, N points, D width).

    cond (B, D) f32 fused VLM condition; state (B, S) f32 normalised; points (B, N, C) f32 and
    points_mask (B, N) bool; targets (B, T, A) f32 normalised recorded chunk; is_pad (B, T) bool;
    valid (B,) bool (False on rows that pad the last batch); dataset_index (B,) int32.
    """

    cond: np.ndarray
    state: np.ndarray
    points: np.ndarray
    points_mask: np.ndarray
    targets: np.ndarray
    is_pad: np.ndarray
    valid: np.ndarray
    dataset_index: np.ndarray


def _rows(batch: dict, index) -> dict:
    return {k: ({c: v[index] for c, v in batch[k].items()} if k == "images" else batch[k][index]) for k in ROW_KEYS}


def _concat(parts: list[dict]) -> dict:
    return {k: ({c: np.concatenate([p[k][c] for p in parts]) for c in parts[0][k]} if k == "images"
                else np.concatenate([p[k] for p in parts])) for k in ROW_KEYS}


def rebatch(batches, size: int, frame_stride: int = 1) -> Iterator[tuple[dict, np.ndarray]]:
    """Pipeline batches → (batch of exactly `size` rows, valid (size,) bool), keeping the frames whose
    `step_index` is a multiple of `frame_stride`. The last batch is padded with copies of its first
    row (valid False), so every batch has one shape and one compilation."""
    pending, count = [], 0
    for batch in batches:
        keep = np.flatnonzero(np.asarray(batch["step_index"]) % frame_stride == 0)
        if len(keep):
            pending.append(_rows(batch, keep))
            count += len(keep)
        while count >= size:
            merged = _concat(pending)
            yield _rows(merged, slice(0, size)), np.ones(size, bool)
            rest = _rows(merged, slice(size, None))
            count -= size
            pending = [rest] if count else []
    if count:
        merged = _concat(pending)
        fill = np.concatenate([np.arange(count), np.zeros(size - count, int)])
        yield _rows(merged, fill), np.arange(size) < count


def prepare_offline_data(loaded, config, reasoning: bool | None = None) -> list[OfflineBatch]:
    """Runs the processor and the VLM over the config's held-out split (`config.eval.offline`).

    Args:
      loaded: the `pointvla_jax.policy.Policy` evaluated (its model, params, processor, statistics).
      config: a training config with the eval keys (its `data` section reads the episodes).
      reasoning: greedy reasoning before fusing (None: `config.eval.reasoning`).
    """
    from tqdm import tqdm

    from pointvla_jax.data import pipeline

    offline = config.eval.offline
    reasoning = config.eval.reasoning if reasoning is None else reasoning
    check_dataset_widths(loaded.model.config.expert, config.data)
    dataset = pipeline.make_dataset(config.data, offline.split, loaded.statistics)
    size = config.data.batch_size // jax.process_count()
    out = []
    batches = rebatch(pipeline.numpy_batches(dataset), size, offline.frame_stride)
    for raw, valid in tqdm(batches, desc=f"offline {offline.split} batches", unit="batch"):
        if offline.max_batches and len(out) >= offline.max_batches:
            break
        batch = policy_batch(raw, loaded.processor, train=False, use_points=False)
        cond, _, _ = fused_condition(loaded.model, loaded.params, flatten_images(batch), reasoning=reasoning,
                                     max_new_tokens=config.eval.max_new_tokens or None)
        out.append(OfflineBatch(np.asarray(cond), batch["state"], np.asarray(raw["point_cloud"], np.float32),
                                np.asarray(raw["point_mask"], bool), np.asarray(raw["actions"], np.float32),
                                np.asarray(raw["is_pad"], bool), valid, np.asarray(raw["dataset_index"], np.int32)))
    if not out:
        raise ValueError(f"no {offline.split} frames to evaluate on (config.eval.offline, config.data)")
    return out


def check_dataset_widths(expert, data_config) -> None:
    """Each dataset's state and action widths are the export's expert's, else a ValueError naming both (before
    TensorFlow would fail to broadcast the export's statistics over the frames, deep in its graph)."""
    from pointvla_jax.data.key_map import entry_keys

    for name, entry in data_config.datasets.items():
        _, keys = entry_keys(entry, name)
        for quantity, width, expected in (("state", keys.state_dim, expert.state_dim),
                                          ("action", keys.action_dim, expert.action_dim)):
            if width != expected:
                raise ValueError(f"dataset {name!r} ({entry.path}) has {quantity} vectors of {width} values, the "
                                 f"export's expert {expected}: evaluate on data of the robot it was trained for "
                                 f"(or map another {quantity} key: config.data.datasets.{name}.key_map.{quantity})")


def _unnormalize_rows(values: np.ndarray, dataset_index: np.ndarray, statistics: dict) -> np.ndarray:
    """(B, T, A) normalised → raw, each row with its dataset's action statistics (sorted names, as the pipeline)."""
    names = sorted(statistics["datasets"])
    out = np.empty_like(values)
    for index in np.unique(dataset_index):
        rows = dataset_index == index
        out[rows] = unnormalize(values[rows], statistics["datasets"][names[index]]["action"],
                                normalization_methods(statistics["normalization"])["action"])
    return out


def _mean_or_none(total: np.ndarray, count: np.ndarray) -> list:
    return [float(t / c) if c else None for t, c in zip(np.atleast_1d(total), np.atleast_1d(count))]


def _summaries(sums: np.ndarray, counts: np.ndarray, suffix: str) -> dict:
    """sums (T, A) of squared errors, counts (T,) of valid rows per chunk step → the reported MSEs."""
    dims = sums.shape[1]
    return {f"mse{suffix}": float(sums.sum() / max(counts.sum() * dims, 1)),
            f"per_step_mse{suffix}": _mean_or_none(sums.sum(1), counts * dims),
            f"per_dim_mse{suffix}": _mean_or_none(sums.sum(0), np.full(dims, counts.sum()))}


def score_expert(expert: ScaleDPConfig, expert_params, data: list[OfflineBatch], statistics: dict,
                 seed: int = 0) -> dict:
    """Samples a chunk per row with this expert and returns its errors (module docstring).

    Returns:
      {"mse", "per_step_mse" (T,), "per_dim_mse" (A,), the same with "_normalized", "num_samples"}.
    """
    base = jax.random.PRNGKey(seed)
    shape = data[0].targets.shape[1:]
    sums = {"": np.zeros(shape), "_normalized": np.zeros(shape)}
    counts = np.zeros(shape[0])
    expert_params = prepare_inference_params(expert_params)  # laid out for the sampler once, not per batch
    for index, batch in enumerate(data):
        points = (batch.points, batch.points_mask) if expert.inject_blocks else (None, None)
        predicted = np.asarray(sample_action_chunk(expert, expert_params, jax.random.fold_in(base, index),
                                                   batch.cond, batch.state, *points), np.float32)
        weight = (batch.valid[:, None] & ~batch.is_pad)[..., None]  # (B, T, 1)
        raw_error = (_unnormalize_rows(predicted, batch.dataset_index, statistics)
                     - _unnormalize_rows(batch.targets, batch.dataset_index, statistics))
        sums[""] += np.sum(weight * raw_error.astype(np.float64) ** 2, axis=0)
        sums["_normalized"] += np.sum(weight * (predicted - batch.targets).astype(np.float64) ** 2, axis=0)
        counts += weight[..., 0].sum(0)
    metrics = {"num_samples": int(sum(b.valid.sum() for b in data))}
    for suffix, total in sums.items():
        metrics.update(_summaries(total, counts, suffix))
    return metrics


def plot_errors(metrics: dict, path: str, title: str = "") -> str:
    """A PNG of the per-chunk-step and per-dimension (un-normalised) MSE."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (steps, dims) = plt.subplots(1, 2, figsize=(10, 3.4))
    per_step = [np.nan if v is None else v for v in metrics["per_step_mse"]]
    steps.plot(np.arange(len(per_step)), per_step, "o-", markersize=3)
    steps.set(xlabel="chunk step", ylabel="action MSE", title="per chunk step", yscale="log")
    per_dim = [np.nan if v is None else v for v in metrics["per_dim_mse"]]
    dims.bar(np.arange(len(per_dim)), per_dim)
    dims.set(xlabel="action dimension", ylabel="action MSE", title="per dimension", yscale="log")
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def _export_preprocessing(directory: str) -> dict:
    """{config key: value} of the preprocessing an export's policy.json records ({} for an export without one)."""
    from pointvla_jax.policy.export import SPEC_FILE, PolicySpec

    path = os.path.join(directory, SPEC_FILE)
    if not os.path.isfile(path):
        return {}
    with open(path) as handle:
        spec = PolicySpec.from_json(json.load(handle), path)
    values = {"data.image_size": tuple(spec.image_size or ())}
    if spec.point_cloud is not None:
        points = spec.point_cloud
        values.update({"data.point_cloud.num_points": points.num_points,
                       "data.point_cloud.crop_low": tuple(points.crop_low),
                       "data.point_cloud.crop_high": tuple(points.crop_high),
                       "data.point_cloud.sampling": points.sampling})
    return values


def _as_comparable(value):
    return tuple(float(v) for v in value) if isinstance(value, list | tuple) else value


def adopt_export_preprocessing(config, overridden: Collection[str] = ()) -> None:
    """Sets the data keys of the preprocessing (`data.image_size`, `data.point_cloud.*`) to the export's.

    Args:
      config: an eval config whose `checkpoint` is an export (changed in place).
      overridden: the dotted keys the command line set (`config_flags.get_override_values`): one of them
        that disagrees with the export is a ValueError naming both values; any other is replaced (logged).
    """
    for key, exported in _export_preprocessing(config.checkpoint).items():
        *parents, leaf = key.split(".")
        section = config
        for name in parents:
            section = section[name]
        if _as_comparable(section[leaf]) == _as_comparable(exported):
            continue
        if key in overridden:
            raise ValueError(f"--config.{key}={section[leaf]!r} disagrees with the export's policy.json "
                             f"({exported!r} in {config.checkpoint}): the model was trained with that preprocessing "
                             "and closed loop and the server use it; drop the override")
        logger.info("config.%s: %r → %r, as the export's policy.json says", key, section[leaf], exported)
        section[leaf] = exported


def evaluate_offline(config) -> dict:
    """Offline evaluation of `config.checkpoint`; writes OUTPUT_DIR/offline.json and offline_errors.png.

    The data keys of the preprocessing are the export's (`adopt_export_preprocessing`)."""
    from pointvla_jax.eval.policy import load_for_eval

    adopt_export_preprocessing(config)
    loaded = load_for_eval(config)
    data = prepare_offline_data(loaded, config)
    metrics = score_expert(loaded.model.config.expert, loaded.params["expert"], data, loaded.statistics,
                           config.eval.seed)
    os.makedirs(config.output_dir, exist_ok=True)
    result = {"mode": "offline", "checkpoint": os.path.abspath(config.checkpoint), "split": config.eval.offline.split,
              "reasoning": bool(config.eval.reasoning), "frame_stride": int(config.eval.offline.frame_stride),
              "seed": int(config.eval.seed), **metrics}
    path = os.path.join(config.output_dir, OFFLINE_FILE)
    with open(path, "w") as handle:
        json.dump(result, handle, indent=1)
    result["plot"] = plot_errors(metrics, os.path.join(config.output_dir, OFFLINE_PLOT),
                                 f"{os.path.basename(os.path.abspath(config.checkpoint))}: {metrics['num_samples']} "
                                 f"{config.eval.offline.split} frames")
    result["json"] = path
    return result

"""Key maps: RLDS datasets in another schema (Open-X, Octo's, a lab's own) read without conversion.

Every dataset entry of a data config carries

  key_map = {images: {CAMERA: OBS_KEY, ...}, state: OBS_KEY, action: STEP_KEY,
             language: STEP_KEY, point_cloud: OBS_KEY or ""}

Image, state and point-cloud keys name entries of a step's `observation`;
action and language keys name entries of the step itself. An empty field
means this project's own key (`pointvla_jax.data.features`): images
`image_<camera>`, `state`, `action`, `language_instruction`, and
`point_cloud` when the dataset has one. `reasoning` is read when the step has
it and is "" otherwise.

`resolve_keys` checks a key map against a dataset's features once, before
any data is read, and returns the concrete keys (`DatasetKeys`) that the
pipeline, the statistics and the tokenizer's text scan read through.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import ml_collections
import numpy as np

from pointvla_jax.data.features import IMAGE_PREFIX

KEY_MAP_FIELDS = ("images", "state", "action", "language", "point_cloud")
OWN_KEYS = {"state": "state", "action": "action", "language": "language_instruction", "point_cloud": "point_cloud"}
REASONING_KEY = "reasoning"
POINT_DIMS = (3, 6)


def default_key_map() -> ml_collections.ConfigDict:
    """The empty key map of a dataset entry: this project's own schema."""
    return ml_collections.ConfigDict({"images": {}, "state": "", "action": "", "language": "", "point_cloud": ""})


def check_key_map(key_map, where: str) -> None:
    """Raises ValueError naming an unknown field or a value of the wrong type in a key map."""
    if key_map is None:
        return
    if not isinstance(key_map, (Mapping, ml_collections.ConfigDict)):
        raise ValueError(f"{where}: expected a mapping with fields {KEY_MAP_FIELDS}, got {key_map!r}")
    unknown = set(key_map.keys()) - set(KEY_MAP_FIELDS)
    if unknown:
        raise ValueError(f"{where}: unknown fields {sorted(unknown)}; known: {list(KEY_MAP_FIELDS)}")
    images = key_map.get("images") or {}
    if not isinstance(images, (Mapping, ml_collections.ConfigDict)):
        raise ValueError(f"{where}.images: expected {{CAMERA: OBS_KEY}}, got {images!r}")
    for camera, key in images.items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"{where}.images.{camera}: expected an observation key (a non-empty string), got {key!r}")
    for field in KEY_MAP_FIELDS[1:]:
        value = key_map.get(field, "")
        if not isinstance(value, str):
            raise ValueError(f"{where}.{field}: expected a key (a string, \"\" for the default), got {value!r}")


@dataclasses.dataclass(frozen=True)
class DatasetKeys:
    """The concrete keys and sizes of one dataset, checked against its features.

    Attributes:
      images: ((camera, observation key), ...) in the dataset's camera order.
      image_encoded: per camera, True when stored encoded (PNG/JPEG bytes), False for raw uint8.
      state, point_cloud: observation keys (point_cloud None: a 2D-only dataset).
      action, language: step keys; reasoning: a step key or None (then "").
      image_size: (H, W) of the first camera; state_dim, action_dim; point_dim (0 without points).
    """

    images: tuple[tuple[str, str], ...]
    image_encoded: tuple[bool, ...]
    state: str
    action: str
    language: str
    reasoning: str | None
    point_cloud: str | None
    image_size: tuple[int, int]
    state_dim: int
    action_dim: int
    point_dim: int

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(camera for camera, _ in self.images)

    @property
    def has_point_cloud(self) -> bool:
        return self.point_cloud is not None


def _names(features) -> list[str]:
    return sorted(features.keys())


def _lookup(features, key: str, field: str, part: str, where: str):
    if key not in features:
        raise ValueError(
            f"{where}: key_map.{field} = {key!r} is not a key of the dataset's {part}; it has {_names(features)}"
        )
    return features[key]


def _vector_size(feature, field: str, key: str, where: str) -> int:
    shape = tuple(getattr(feature, "shape", ()) or ())
    if len(shape) != 1 or shape[0] is None:
        raise ValueError(
            f"{where}: key_map.{field} = {key!r} must name a vector feature of shape (D,), got "
            f"{type(feature).__name__} of shape {shape}"
        )
    return int(shape[0])


def resolve_keys(info, key_map=None, where: str = "dataset") -> DatasetKeys:
    """Checks a key map against a dataset's features and returns the keys to read.

    Args:
      info: the dataset's `tfds.core.DatasetInfo` (RLDS: `steps` with `observation`).
      key_map: a dataset entry's key map (module doc), None or empty for this project's schema.
      where: names the dataset in errors (e.g. "dataset main (/data/x/1.0.0)").
    Returns:
      DatasetKeys.
    Raises:
      ValueError: a mapped key the dataset lacks (naming it and the keys it has), a feature
        of the wrong kind, or a dataset that is not RLDS.
    """
    import tensorflow_datasets as tfds

    check_key_map(key_map, f"{where}: key_map")
    key_map = key_map or {}
    features = info.features
    if "steps" not in features:
        raise ValueError(f"{where}: not an RLDS dataset (no `steps` feature; it has {_names(features)})")
    step = features["steps"]
    if "observation" not in step:
        raise ValueError(f"{where}: RLDS steps without `observation` (the steps have {_names(step)})")
    observation = step["observation"]
    field = lambda name: key_map.get(name) or OWN_KEYS[name]

    images = dict(key_map.get("images") or {})
    if not images:
        images = {k[len(IMAGE_PREFIX):]: k for k in _names(observation) if k.startswith(IMAGE_PREFIX)}
        if not images:
            raise ValueError(
                f"{where}: no `{IMAGE_PREFIX}<camera>` observation keys; name the cameras with "
                f"key_map.images = {{CAMERA: OBS_KEY}}; the observation has {_names(observation)}"
            )
    encoded, image_size = [], None
    for camera, key in images.items():
        feature = _lookup(observation, key, f"images.{camera}", "observation", where)
        shape = tuple(getattr(feature, "shape", ()) or ())
        if len(shape) != 3 or shape[-1] != 3 or np.dtype(getattr(feature, "np_dtype", None) or object) != np.uint8:
            raise ValueError(
                f"{where}: key_map.images.{camera} = {key!r} must name an RGB image (H, W, 3) uint8, got "
                f"{type(feature).__name__} of shape {shape}"
            )
        encoded.append(isinstance(feature, tfds.features.Image))
        image_size = image_size or tuple(int(s) for s in shape[:2])

    state_key, action_key, language_key = field("state"), field("action"), field("language")
    state_dim = _vector_size(_lookup(observation, state_key, "state", "observation", where), "state", state_key,
                             where)
    action_dim = _vector_size(_lookup(step, action_key, "action", "steps", where), "action", action_key, where)
    language = _lookup(step, language_key, "language", "steps", where)
    if not isinstance(language, tfds.features.Text):
        raise ValueError(f"{where}: key_map.language = {language_key!r} must name a text feature, "
                         f"got {type(language).__name__}")

    point_key, point_dim = key_map.get("point_cloud") or None, 0
    if point_key is None and OWN_KEYS["point_cloud"] in observation:
        point_key = OWN_KEYS["point_cloud"]
    if point_key is not None:
        shape = tuple(getattr(_lookup(observation, point_key, "point_cloud", "observation", where), "shape", ()))
        if len(shape) != 2 or shape[-1] not in POINT_DIMS:
            raise ValueError(f"{where}: key_map.point_cloud = {point_key!r} must name a float (N, 3|6) feature, "
                             f"got shape {shape}")
        point_dim = int(shape[-1])
    reasoning = REASONING_KEY if REASONING_KEY in step and isinstance(step[REASONING_KEY], tfds.features.Text) \
        else None
    return DatasetKeys(
        images=tuple(images.items()), image_encoded=tuple(encoded), state=state_key, action=action_key,
        language=language_key, reasoning=reasoning, point_cloud=point_key, image_size=image_size,
        state_dim=state_dim, action_dim=action_dim, point_dim=point_dim,
    )


def entry_keys(entry, name: str):
    """Opens a data config's dataset entry and resolves its key map.

    Returns:
      (tfds builder, DatasetKeys).
    """
    from pointvla_jax.data.paths import open_dataset

    builder = open_dataset(entry.path, f"config.datasets.{name}.path")
    return builder, resolve_keys(builder.info, entry.get("key_map"), f"dataset {name} ({entry.path})")

"""Camera images + instruction (+ reasoning) → Qwen2-VL model inputs, in DexVLA's prompt format.

Reads a local tokenizer directory (a checkpoint's tokenizer files, an export's `processor/`, or
`build_tiny_processor_dir`'s) without transformers, whose import costs seconds per start (it imports
torch wherever torch is installed): the tokenizer through the `tokenizers` library and the chat template
through jinja2 (`pointvla_jax.data.tokenizer`), and Qwen2-VL's image preprocessing (smart resize, PIL
resampling, rescale, normalisation, patchify) in numpy and Pillow here. Every output array equals
transformers' (its tokenizer, `apply_chat_template` and `Qwen2VLImageProcessorPil`): tests/test_processor.py
compares them bit for bit. The placeholder expansion — one `<|image_pad|>` per merged patch — is
`Qwen2VLProcessor`'s.

Prompt (DexVLA): one user turn with one image per camera (in the configured order)
and the instruction, then the generation prompt `<|im_start|>assistant\\n`. With no cameras
(a state-only policy) the turn holds the instruction alone and the batch has zero patches. For
training the answer `"<reasoning>Next action:<|im_end|>"` (or just `<|im_end|>`
without reasoning) is tokenised separately and appended; `labels` hold its ids and
-100 everywhere else.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from pointvla_jax.data.tokenizer import (
    CLIP_IMAGE_MEAN,
    CLIP_IMAGE_STD,
    IMAGE_PROCESSOR_FILE,
    PIL_BICUBIC,
    ChatTemplate,
    QwenTokenizer,
    read_chat_template,
)
from pointvla_jax.models.tokens import EOS_TOKEN, IGNORE_INDEX, IMAGE_TOKEN

# Qwen2-VL merges 2x2 patches of 14 pixels: image sides are multiples of 28 (its image processor's
# patch_size * merge_size).
IMAGE_FACTOR = 28
# smart_resize refuses images more elongated than this (as Qwen2-VL's image processor does).
MAX_ASPECT_RATIO = 200
CHANNELS = 3


def check_camera_sizes(cameras: Mapping[str, Sequence[int] | None], factor: int = IMAGE_FACTOR,
                       where: str = "processor.camera_sizes") -> None:
    """Each camera's size is None (the image processor decides) or (height, width), positive multiples of
    `factor`; otherwise a ValueError naming `where` (the setting), the camera and its size."""
    for name, size in cameras.items():
        if size is None:
            continue
        pair = isinstance(size, Sequence) and not isinstance(size, str) and len(size) == 2
        if not (pair and all(isinstance(side, (int, np.integer)) and not isinstance(side, bool) and side > 0
                             and side % factor == 0 for side in size)):
            shown = tuple(size) if isinstance(size, (list, tuple)) else size
            raise ValueError(f"{where}: camera {name!r}: size {shown} must be (height, width), positive multiples "
                             f"of {factor} (Qwen2-VL's merged patch), or None")


def dexvla_answer(reasoning: str | None) -> str:
    """The assistant answer DexVLA trains on (`use_reasoning` = reasoning is not None)."""
    return ("" if reasoning is None else reasoning + "Next action:") + EOS_TOKEN


@dataclasses.dataclass(frozen=True)
class ImageProcessorConfig:
    """Qwen2-VL's image preprocessing, as preprocessor_config.json sets it (transformers' defaults where absent).

    min_pixels / max_pixels bound the resized area (the file's `size.shortest_edge` / `size.longest_edge`,
    or its older top-level `min_pixels` / `max_pixels`, which win); `resample` is a PIL filter number.
    """

    min_pixels: int = 56 * 56
    max_pixels: int = 28 * 28 * 1280
    patch_size: int = 14
    temporal_patch_size: int = 2
    merge_size: int = 2
    do_resize: bool = True
    resample: int = PIL_BICUBIC
    do_rescale: bool = True
    rescale_factor: float = 1 / 255
    do_normalize: bool = True
    image_mean: tuple[float, ...] = CLIP_IMAGE_MEAN
    image_std: tuple[float, ...] = CLIP_IMAGE_STD

    @classmethod
    def from_file(cls, path: str | Path) -> ImageProcessorConfig:
        path = Path(path)
        try:
            settings = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ValueError(f"{path.parent} has no {path.name} (Qwen2-VL's image-processor settings)") from None
        size = settings.get("size") or {}
        min_pixels = settings.get("min_pixels", size.get("shortest_edge") if size else cls.min_pixels)
        max_pixels = settings.get("max_pixels", size.get("longest_edge") if size else cls.max_pixels)
        if not min_pixels or not max_pixels:
            raise ValueError(f"{path}: size {size} must give shortest_edge and longest_edge (the least and most "
                             "pixels of a resized image), or set min_pixels and max_pixels")
        fields = {field.name for field in dataclasses.fields(cls)} - {"min_pixels", "max_pixels"}
        values = {name: settings[name] for name in fields if settings.get(name) is not None}
        for name in ("image_mean", "image_std"):  # one number stands for every channel
            if name in values:
                value = values[name]
                values[name] = tuple(float(v) for v in value) if isinstance(value, list) else (float(value),) * 3
                if len(values[name]) != CHANNELS:
                    raise ValueError(f"{path}: {name} {value} must have {CHANNELS} entries (RGB)")
        return cls(min_pixels=int(min_pixels), max_pixels=int(max_pixels), **values)

    @functools.cached_property
    def pixel_table(self) -> np.ndarray:
        """float32 (256, 3): what rescaling and normalising make of each uint8 value in each channel.

        Both steps act on each value of each channel alone, so looking pixels up here gives exactly what
        computing them gives (the table is computed by that very arithmetic), several times faster.
        """
        every_value = np.repeat(np.arange(256, dtype=np.uint8)[:, None], CHANNELS, axis=1)
        return self.rescale_and_normalize(every_value)

    def rescale_and_normalize(self, pixels: np.ndarray) -> np.ndarray:
        """uint8 (..., 3) → float32 (..., 3) as transformers' PIL image processor computes it: the rescale as a
        float64 product cast to float32, then (x - mean) / std in float32 with float32 mean and std."""
        if self.do_rescale:
            pixels = (pixels.astype(np.float64) * self.rescale_factor).astype(np.float32)
        if self.do_normalize:
            pixels = pixels if np.issubdtype(pixels.dtype, np.floating) else pixels.astype(np.float32)
            pixels = (pixels - np.asarray(self.image_mean, pixels.dtype)) / np.asarray(self.image_std, pixels.dtype)
        return pixels.astype(np.float32, copy=False)

    @property
    def factor(self) -> int:
        """Resized sides are multiples of this: one merged patch (28 pixels for Qwen2-VL)."""
        return self.patch_size * self.merge_size

    @property
    def patch_dim(self) -> int:
        """The length of one flattened patch, (channels, temporal_patch_size, patch_size, patch_size): 1176."""
        return CHANNELS * self.temporal_patch_size * self.patch_size**2


def smart_resize(height: int, width: int, factor: int, min_pixels: int, max_pixels: int) -> tuple[int, int]:
    """Qwen2-VL's resized (height, width): each side a multiple of `factor` near the original (Python's
    round-half-to-even), the area scaled into [min_pixels, max_pixels] with the aspect ratio kept."""
    if max(height, width) / min(height, width) > MAX_ASPECT_RATIO:
        raise ValueError(f"image {height}x{width}: aspect ratio {max(height, width) / min(height, width):.1f} is over "
                         f"{MAX_ASPECT_RATIO}, which Qwen2-VL's image processor refuses")
    resized_height, resized_width = round(height / factor) * factor, round(width / factor) * factor
    if resized_height * resized_width > max_pixels:
        shrink = math.sqrt(height * width / max_pixels)
        resized_height = max(factor, math.floor(height / shrink / factor) * factor)
        resized_width = max(factor, math.floor(width / shrink / factor) * factor)
    elif resized_height * resized_width < min_pixels:
        grow = math.sqrt(min_pixels / (height * width))
        resized_height = math.ceil(height * grow / factor) * factor
        resized_width = math.ceil(width * grow / factor) * factor
    return resized_height, resized_width


def pil_resize(image: np.ndarray, size: tuple[int, int], resample: int) -> np.ndarray:
    """uint8 (H, W, 3) → uint8 (size[0], size[1], 3) through PIL's `resize` with filter `resample` (PIL returns
    an unchanged copy when the size is already right)."""
    from PIL import Image

    height, width = size
    return np.asarray(Image.fromarray(image).resize((width, height), resample=resample))


def image_patches(image: np.ndarray, config: ImageProcessorConfig) -> tuple[np.ndarray, tuple[int, int, int]]:
    """One uint8 (H, W, 3) image → (patches float32 (grid_h * grid_w, patch_dim), its grid (1, grid_h, grid_w)).

    Qwen2-VL's preprocessing, step for step as transformers' PIL image processor: smart resize (PIL,
    `config.resample`), rescale and normalise (`ImageProcessorConfig.rescale_and_normalize`, through its
    table), then patches in merge order — for each 2x2 group of 14-pixel patches, row by row, each
    patch laid out (channel, frame, row, column) with the still image repeated as both frames.
    """
    height, width = image.shape[:2]
    if config.do_resize:
        height, width = smart_resize(height, width, config.factor, config.min_pixels, config.max_pixels)
        image = pil_resize(image, (height, width), config.resample)
    if height % config.factor or width % config.factor:
        raise ValueError(f"image {height}x{width}: sides must be multiples of {config.factor} (patch_size x "
                         "merge_size) when preprocessor_config.json turns do_resize off")
    pixels = np.empty(image.shape, np.float32)
    for channel in range(CHANNELS):
        np.take(config.pixel_table[:, channel], image[..., channel], out=pixels[..., channel])
    patch, merge, frames = config.patch_size, config.merge_size, config.temporal_patch_size
    grid_h, grid_w = height // patch, width // patch
    # (H, W, C) → (merged rows, merged columns, row in group, column in group, C, patch row, patch column)
    groups = pixels.reshape(grid_h // merge, merge, patch, grid_w // merge, merge, patch, CHANNELS)
    groups = groups.transpose(0, 3, 1, 4, 6, 2, 5)
    repeated = np.broadcast_to(groups[:, :, :, :, :, None], (*groups.shape[:5], frames, patch, patch))
    return repeated.reshape(grid_h * grid_w, config.patch_dim), (1, grid_h, grid_w)


class VLAProcessor:
    """Builds Qwen2-VL inputs for a batch of robot observations.

    Args:
      path: directory with tokenizer.json, tokenizer_config.json, a chat template (`chat_template.jinja`,
        `chat_template.json` or inside `tokenizer_config.json`) and `preprocessor_config.json`.
      cameras: camera name → (height, width) each image is resized to first, or None to
        leave the size to the image processor (DexVLA resizes only the wrist cameras, to a
        smaller size). Sizes must be multiples of patch_size * merge_size (28). Empty: a
        prompt without images (the state-only reference of the sim experiment).
      max_length: longest allowed sequence (prompt + answer); longer raises.
      pad_to_max_length: pad every batch to `max_length` (static shapes for jit) instead of
        to its longest row.
      length_buckets: increasing sequence lengths ending at `max_length` (e.g. 128, 256, ...,
        max_length): each batch is padded to the smallest that fits its longest row, so a jitted
        step compiles once per bucket instead of running every batch at `max_length`. Takes the
        place of `pad_to_max_length` (which is the single bucket `(max_length,)`).

    Attributes: `tokenizer` (a `QwenTokenizer`: len(), convert_tokens_to_ids, encode, decode),
    `image_config` (an `ImageProcessorConfig`), `image_token_id`, `pad_token_id`, `patch_dim`.
    """

    def __init__(self, path: str | Path, cameras: Mapping[str, tuple[int, int] | None], *, max_length: int = 512,
                 pad_to_max_length: bool = False, length_buckets: Sequence[int] = ()):
        path = Path(path)
        self.tokenizer = QwenTokenizer(path)
        self.image_config = ImageProcessorConfig.from_file(path / IMAGE_PROCESSOR_FILE)
        self.chat_template = ChatTemplate(read_chat_template(path), self.tokenizer.special_tokens)
        check_camera_sizes(cameras, self.image_config.factor)
        self.cameras = dict(cameras)
        self.max_length = max_length
        self.pad_to_max_length = pad_to_max_length
        self.length_buckets = check_length_buckets(length_buckets, max_length)
        self.image_token_id = self.tokenizer.convert_tokens_to_ids(IMAGE_TOKEN)
        if self.image_token_id is None or self.image_token_id == self.tokenizer.unk_token_id:
            raise ValueError(f"the tokenizer in {path} has no {IMAGE_TOKEN} token")
        self.pad_token_id = self.tokenizer.pad_token_id
        if self.pad_token_id is None:
            raise ValueError(f"the tokenizer in {path} has no pad token (pad_token in tokenizer_config.json)")
        self.patch_dim = self.image_config.patch_dim

    def padded_length(self, longest: int) -> int:
        """The sequence length a batch whose longest row has `longest` tokens is padded to."""
        if self.length_buckets:
            return next(bucket for bucket in self.length_buckets if bucket >= longest)
        return self.max_length if self.pad_to_max_length else longest

    def prompt_text(self, instruction: str) -> str:
        content = [{"type": "image"} for _ in self.cameras] + [{"type": "text", "text": instruction}]
        return self.chat_template.render([{"role": "user", "content": content}], add_generation_prompt=True)

    def _images(self, index: int, images: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        missing = [c for c in self.cameras if c not in images]
        extra = [c for c in images if c not in self.cameras]
        if missing or extra:
            raise ValueError(f"sample {index}: images missing for camera(s) {missing}, unknown camera(s) {extra}; "
                             f"the config names {list(self.cameras)}")
        out = []
        for cam, size in self.cameras.items():
            image = np.asarray(images[cam])
            if image.ndim != 3 or image.shape[-1] != CHANNELS or image.dtype != np.uint8:
                raise ValueError(f"sample {index}, camera {cam!r}: expected uint8 (H, W, 3), "
                                 f"got {image.dtype} {image.shape}")
            if size is not None and image.shape[:2] != tuple(size):
                # The same PIL bicubic resize DexVLA's qwen_vl_utils.fetch_image applies.
                image = pil_resize(image, tuple(size), PIL_BICUBIC)
            out.append(image)
        return out

    def _encode_images(self, index: int, images: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """One sample's pixel_values float32 (patches, patch_dim) and image_grid_thw int (cameras, 3); zero rows
        of each without cameras."""
        encoded = [image_patches(image, self.image_config) for image in self._images(index, images)]
        if not encoded:
            return np.zeros((0, self.patch_dim), np.float32), np.zeros((0, 3), np.int64)
        return np.concatenate([patches for patches, _ in encoded]), np.array([grid for _, grid in encoded], np.int64)

    def __call__(self, images: Sequence[Mapping[str, np.ndarray]], instructions: Sequence[str],
                 reasonings: Sequence[str | None] | None = None, *, train: bool = False) -> dict[str, np.ndarray]:
        """images[b][camera]: uint8 (H, W, 3); instructions[b]: str; reasonings[b]: str or None (train only).

        Returns numpy arrays, rows left-padded:
          input_ids (B, L) int32, attention_mask (B, L) int32 (1 = token),
          pixel_values (P, C*2*14*14) float32 (all images, row by row, camera by camera; P = 0 without
          cameras), image_grid_thw (B * cameras, 3) int32, and with train=True labels (B, L) int32.
        """
        if len(images) != len(instructions):
            raise ValueError(f"{len(images)} image sets for {len(instructions)} instructions")
        if reasonings is not None and (not train or len(reasonings) != len(instructions)):
            raise ValueError("reasonings need train=True and one entry per instruction")
        merge = self.image_config.merge_size
        rows, row_labels, pixels, grids = [], [], [], []
        for b, (sample, instruction) in enumerate(zip(images, instructions)):
            sample_pixels, sample_grids = self._encode_images(b, sample)
            text = self.prompt_text(instruction)
            pieces = text.split(IMAGE_TOKEN)
            if len(pieces) != len(self.cameras) + 1:
                raise ValueError(f"the chat template made {len(pieces) - 1} image slots for "
                                 f"{len(self.cameras)} cameras")
            counts = (sample_grids.prod(-1) // merge**2).tolist()
            text = pieces[0] + "".join(IMAGE_TOKEN * n + p for n, p in zip(counts, pieces[1:]))
            ids = self.tokenizer.encode(text)
            labels = [IGNORE_INDEX] * len(ids)
            if train:
                answer = self.tokenizer.encode(dexvla_answer(None if reasonings is None else reasonings[b]))
                ids, labels = ids + answer, labels + answer
            if len(ids) > self.max_length:
                raise ValueError(f"sample {b}: prompt{' + answer' if train else ''} is {len(ids)} tokens, "
                                 f"longer than max_length={self.max_length}")
            rows.append(ids)
            row_labels.append(labels)
            pixels.append(sample_pixels)
            grids.append(sample_grids)
        length = self.padded_length(max(map(len, rows)))
        batch = len(rows)
        input_ids = np.full((batch, length), self.pad_token_id, np.int32)
        attention_mask = np.zeros((batch, length), np.int32)
        labels = np.full((batch, length), IGNORE_INDEX, np.int32)
        for b, (ids, lab) in enumerate(zip(rows, row_labels)):
            input_ids[b, length - len(ids):] = ids
            attention_mask[b, length - len(ids):] = 1
            labels[b, length - len(ids):] = lab
        out = dict(input_ids=input_ids, attention_mask=attention_mask,
                   pixel_values=np.concatenate(pixels).astype(np.float32),
                   image_grid_thw=np.concatenate(grids).astype(np.int32))
        if train:
            out["labels"] = labels
        return out


def check_length_buckets(buckets: Sequence[int], max_length: int) -> tuple[int, ...]:
    """`buckets` as a tuple after checking they increase and end at `max_length` (the setting is
    `processor.length_buckets` in a training config); () stays ()."""
    buckets = tuple(int(b) for b in buckets)
    if not buckets:
        return ()
    if any(b <= 0 for b in buckets) or any(a >= b for a, b in zip(buckets, buckets[1:])):
        raise ValueError(f"processor.length_buckets {list(buckets)} must be positive and increasing")
    if buckets[-1] != max_length:
        raise ValueError(f"processor.length_buckets {list(buckets)} must end at processor.max_length={max_length} "
                         f"(the longest a batch is padded to); add {max_length} or change max_length")
    return buckets


def length_buckets_by(step: int, max_length: int) -> tuple[int, ...]:
    """Multiples of `step` up to `max_length`, and `max_length` itself: (128, 256, 384, 400) for 128 and 400."""
    if step <= 0:
        raise ValueError(f"bucket step {step} must be positive")
    return tuple(range(step, max_length, step)) + (max_length,)

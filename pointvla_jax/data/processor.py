"""Camera images + instruction (+ reasoning) → Qwen2-VL model inputs, in DexVLA's prompt format.

Everything that touches pixels or text is transformers' own code, loaded offline from
a local directory (the tokenizer files of a checkpoint, or `build_tiny_processor_dir`):
the chat template, the tokenizer, and the Qwen2-VL image processor (smart resize,
normalisation, patchify). Only the placeholder expansion — one `<|image_pad|>` per
merged patch, what `Qwen2VLProcessor` does — is done here, because that class cannot
be built without torchvision.

Prompt (DexVLA): one user turn with one image per camera (in the configured order)
and the instruction, then the generation prompt `<|im_start|>assistant\\n`. With no cameras
(a state-only policy) the turn holds the instruction alone and the batch has zero patches. For
training the answer `"<reasoning>Next action:<|im_end|>"` (or just `<|im_end|>`
without reasoning) is tokenised separately and appended; `labels` hold its ids and
-100 everywhere else.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from pointvla_jax.models.tokens import EOS_TOKEN, IGNORE_INDEX, IMAGE_TOKEN

# Qwen2-VL merges 2x2 patches of 14 pixels: image sides are multiples of 28 (its image processor's
# patch_size * merge_size).
IMAGE_FACTOR = 28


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


class VLAProcessor:
    """Builds Qwen2-VL inputs for a batch of robot observations.

    Args:
      path: directory with the tokenizer files, a chat template (`chat_template.jinja`,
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
    """

    def __init__(self, path: str | Path, cameras: Mapping[str, tuple[int, int] | None], *, max_length: int = 512,
                 pad_to_max_length: bool = False, length_buckets: Sequence[int] = ()):
        from transformers import AutoTokenizer
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

        path = Path(path)
        self.tokenizer = AutoTokenizer.from_pretrained(path)
        self.image_processor = Qwen2VLImageProcessorPil.from_pretrained(path)
        self.chat_template = _chat_template(path, self.tokenizer)
        check_camera_sizes(cameras, self.image_processor.patch_size * self.image_processor.merge_size)
        self.cameras = dict(cameras)
        self.max_length = max_length
        self.pad_to_max_length = pad_to_max_length
        self.length_buckets = check_length_buckets(length_buckets, max_length)
        self.image_token_id = self.tokenizer.convert_tokens_to_ids(IMAGE_TOKEN)
        if self.image_token_id is None or self.image_token_id == self.tokenizer.unk_token_id:
            raise ValueError(f"the tokenizer in {path} has no {IMAGE_TOKEN} token")
        self.pad_token_id = self.tokenizer.pad_token_id
        processor = self.image_processor
        self.patch_dim = 3 * processor.temporal_patch_size * processor.patch_size**2  # a flattened patch
    def padded_length(self, longest: int) -> int:
        """The sequence length a batch whose longest row has `longest` tokens is padded to."""
        if self.length_buckets:
            return next(bucket for bucket in self.length_buckets if bucket >= longest)
        return self.max_length if self.pad_to_max_length else longest

    def prompt_text(self, instruction: str) -> str:
        content = [{"type": "image"} for _ in self.cameras] + [{"type": "text", "text": instruction}]
        return self.tokenizer.apply_chat_template([{"role": "user", "content": content}], tokenize=False,
                                                  add_generation_prompt=True, chat_template=self.chat_template)

    def _images(self, index: int, images: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        from transformers.image_transforms import resize
        from transformers.image_utils import ChannelDimension, PILImageResampling

        missing = [c for c in self.cameras if c not in images]
        extra = [c for c in images if c not in self.cameras]
        if missing or extra:
            raise ValueError(f"sample {index}: images missing for camera(s) {missing}, unknown camera(s) {extra}; "
                             f"the config names {list(self.cameras)}")
        out = []
        for cam, size in self.cameras.items():
            image = np.asarray(images[cam])
            if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
                raise ValueError(f"sample {index}, camera {cam!r}: expected uint8 (H, W, 3), "
                                 f"got {image.dtype} {image.shape}")
            if size is not None and image.shape[:2] != tuple(size):
                # The same PIL bicubic resize DexVLA's qwen_vl_utils.fetch_image applies.
                image = resize(image, tuple(size), resample=PILImageResampling.BICUBIC,
                               input_data_format=ChannelDimension.LAST)
            out.append(image)
        return out

    def _encode_images(self, index: int, images: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One sample's pixel_values (patches, patch_dim) and image_grid_thw (cameras, 3); zero rows of each
        without cameras."""
        if not self.cameras:
            self._images(index, images)  # no camera: a stray image is still an error
            return {"pixel_values": np.zeros((0, self.patch_dim), np.float32),
                    "image_grid_thw": np.zeros((0, 3), np.int64)}
        return self.image_processor(images=self._images(index, images), return_tensors="np")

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
        merge = self.image_processor.merge_size
        rows, row_labels, pixels, grids = [], [], [], []
        for b, (sample, instruction) in enumerate(zip(images, instructions)):
            enc = self._encode_images(b, sample)
            text = self.prompt_text(instruction)
            pieces = text.split(IMAGE_TOKEN)
            if len(pieces) != len(self.cameras) + 1:
                raise ValueError(f"the chat template made {len(pieces) - 1} image slots for "
                                 f"{len(self.cameras)} cameras")
            counts = (enc["image_grid_thw"].prod(-1) // merge**2).tolist()
            text = pieces[0] + "".join(IMAGE_TOKEN * n + p for n, p in zip(counts, pieces[1:]))
            ids = self.tokenizer(text, add_special_tokens=False)["input_ids"]
            labels = [IGNORE_INDEX] * len(ids)
            if train:
                answer = self.tokenizer(dexvla_answer(None if reasonings is None else reasonings[b]),
                                        add_special_tokens=False)["input_ids"]
                ids, labels = ids + answer, labels + answer
            if len(ids) > self.max_length:
                raise ValueError(f"sample {b}: prompt{' + answer' if train else ''} is {len(ids)} tokens, "
                                 f"longer than max_length={self.max_length}")
            rows.append(ids)
            row_labels.append(labels)
            pixels.append(enc["pixel_values"])
            grids.append(enc["image_grid_thw"])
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


def _chat_template(path: Path, tokenizer) -> str:
    if (path / "chat_template.jinja").exists():
        return (path / "chat_template.jinja").read_text()
    if (path / "chat_template.json").exists():
        return json.loads((path / "chat_template.json").read_text())["chat_template"]
    if getattr(tokenizer, "chat_template", None):
        return tokenizer.chat_template
    raise ValueError(f"{path} has no chat template (chat_template.jinja / .json or in tokenizer_config.json)")

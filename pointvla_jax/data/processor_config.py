"""The `processor` section of a training config: its keys with their defaults, and its checks.

  processor.path             tokenizer directory; "": a tiny tokenizer trained on the datasets' texts
  processor.camera_sizes     camera → (H, W), multiples of 28, or None (the image processor decides);
                             empty: a prompt without images (a state-only policy)
  processor.max_length       prompt + answer tokens, the longest a batch is padded to
  processor.length_buckets   increasing lengths ending at max_length: a batch pads to the smallest that
                             fits its longest row; (): every batch padded to max_length
  processor.tiny_vocab_size  vocabulary of that tiny tokenizer
"""

from __future__ import annotations

import os

import ml_collections

from pointvla_jax.data.processor import check_camera_sizes, check_length_buckets


def get_processor_config() -> ml_collections.ConfigDict:
    """The `processor` section with its defaults."""
    return ml_collections.ConfigDict(dict(path="", camera_sizes={}, max_length=512, length_buckets=(),
                                          tiny_vocab_size=512))


def validate_processor_config(processor: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming the first bad key of a config's `processor` section."""
    # Empty camera_sizes: a prompt without images (configs/sim_state.py, the state-only reference).
    check_camera_sizes(processor.camera_sizes, where="config.processor.camera_sizes")
    if isinstance(processor.max_length, bool) or not isinstance(processor.max_length, int) \
            or processor.max_length < 1:
        raise ValueError(f"config.processor.max_length={processor.max_length!r}: must be a positive integer")
    check_length_buckets(processor.length_buckets, processor.max_length)
    if processor.path and not os.path.isdir(processor.path):
        raise ValueError(f"config.processor.path: {processor.path!r} is not a directory; pass the tokenizer "
                         f"directory of the checkpoint, or \"\" to train a tiny tokenizer on the datasets")

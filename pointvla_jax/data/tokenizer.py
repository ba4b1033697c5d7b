"""A tiny local Qwen2-VL tokenizer + processor directory, for tests and tiny configs (nothing downloaded).

A byte-level BPE is trained with the `tokenizers` library on the given texts using
Qwen2's own normalizer and pre-tokenizer, saved as a `Qwen2Tokenizer` with the special
tokens Qwen2-VL needs, next to Qwen2-VL-Instruct's chat template and a
`preprocessor_config.json` for transformers' Qwen2-VL image processor. The
directory loads exactly like the tokenizer files of a real checkpoint.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

BYTE_ALPHABET_SIZE = 256  # byte-level BPE: every byte is a symbol before any merge
SPECIAL_TOKENS = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>", "<|box_start|>",
    "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>", "<|vision_end|>", "<|vision_pad|>",
    "<|image_pad|>", "<|video_pad|>",
)

# The chat template shipped with Qwen2-VL-*-Instruct (one system turn is added when missing).
QWEN2_VL_CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n"
    "{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}Picture {{ image_count.value }}: "
    "{% endif %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}{% set video_count.value = video_count.value + 1 %}"
    "{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endif %}{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def build_tiny_processor_dir(out_dir: str | Path, texts: Iterable[str], *, vocab_size: int = 512,
                             min_pixels: int = 28 * 28, max_pixels: int = 28 * 28 * 1280) -> dict[str, int]:
    """Train and save a tiny tokenizer + chat template + image-processor config into `out_dir`.

    `texts`: the instructions (and reasonings) it should tokenize compactly; any text still
    tokenizes (byte level). Returns the ids of the special tokens by name
    (`image_token_id`, `video_token_id`, `vision_start_token_id`, `vision_end_token_id`,
    `eos_token_id` (<|im_end|>), `pad_token_id` (<|endoftext|>)) and `vocab_size`, to put into a
    matching tiny Qwen2-VL config.
    """
    smallest = BYTE_ALPHABET_SIZE + len(SPECIAL_TOKENS) + 1
    if vocab_size < smallest:
        # BPE's alphabet is the 256 byte symbols: a smaller vocabulary learns no merges at all, and every
        # character becomes a token (a 12-token image drowned in 100 prompt characters).
        raise ValueError(f"tiny tokenizer vocab_size={vocab_size}: the 256-byte alphabet and {len(SPECIAL_TOKENS)} "
                         f"special tokens leave no room for merges; use at least {smallest} (e.g. 512 or 1024; "
                         "config.processor.tiny_vocab_size)")
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
    from transformers import Qwen2Tokenizer
    from transformers.models.qwen2.tokenization_qwen2 import PRETOKENIZE_REGEX
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    bpe = Tokenizer(models.BPE())
    bpe.normalizer = normalizers.NFC()
    bpe.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(PRETOKENIZE_REGEX), behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)])
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS), show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    # The template's own words, so prompts stay short.
    corpus = list(texts) + ["system\nYou are a helpful assistant.", "user\n", "assistant\n", "Next action:"]
    bpe.train_from_iterator(corpus, trainer)
    model = json.loads(bpe.to_str())["model"]
    merges = [tuple(m) if isinstance(m, list) else tuple(m.split(" ")) for m in model["merges"]]
    tokenizer = Qwen2Tokenizer(vocab=model["vocab"], merges=merges, unk_token=None, eos_token="<|im_end|>",
                               pad_token="<|endoftext|>")
    tokenizer.add_special_tokens({"additional_special_tokens": list(SPECIAL_TOKENS[1:])})
    tokenizer.chat_template = QWEN2_VL_CHAT_TEMPLATE
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tokenizer.save_pretrained(out_dir)
    (out_dir / "chat_template.jinja").write_text(QWEN2_VL_CHAT_TEMPLATE)
    Qwen2VLImageProcessorPil(min_pixels=min_pixels, max_pixels=max_pixels).save_pretrained(out_dir)
    ids = tokenizer.convert_tokens_to_ids
    return dict(image_token_id=ids("<|image_pad|>"), video_token_id=ids("<|video_pad|>"),
                vision_start_token_id=ids("<|vision_start|>"), vision_end_token_id=ids("<|vision_end|>"),
                eos_token_id=ids("<|im_end|>"), pad_token_id=ids("<|endoftext|>"), vocab_size=len(tokenizer))

"""Qwen2-VL's special tokens and the label value the LM loss ignores: one place for the whole package.

The ids are those of the released Qwen2-VL tokenizer; a tokenizer of its own (the tiny one
the tests train) maps the same strings to other ids, so code holding a tokenizer asks it
(`convert_tokens_to_ids(EOS_TOKEN)`) and the ids here are only the defaults of configs
that come without one (a DexVLA config.json lacking them).
"""

IGNORE_INDEX = -100  # labels outside the answer: skipped by the LM cross-entropy (torch's ignore_index)

IMAGE_TOKEN = "<|image_pad|>"
VIDEO_TOKEN = "<|video_pad|>"
VISION_START_TOKEN = "<|vision_start|>"
VISION_END_TOKEN = "<|vision_end|>"
EOS_TOKEN = "<|im_end|>"  # ends the assistant answer: greedy reasoning stops here
PAD_TOKEN = "<|endoftext|>"

QWEN2_VL_EOS_TOKEN_ID = 151645
QWEN2_VL_PAD_TOKEN_ID = 151643

# Qwen2VLConfig fields holding the id of each vision token.
VISION_TOKEN_FIELDS = {"image_token_id": IMAGE_TOKEN, "video_token_id": VIDEO_TOKEN,
                       "vision_start_token_id": VISION_START_TOKEN, "vision_end_token_id": VISION_END_TOKEN}

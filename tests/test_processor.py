"""VLAProcessor (DexVLA prompt through transformers' tokenizer, chat template and image processor)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
import tokenizers  # noqa: F401
import transformers  # noqa: F401  (the oracle; must be installed)

from pointvla_jax.data.processor import VLAProcessor, length_buckets_by  # noqa: E402
from pointvla_jax.data.tokenizer import build_tiny_processor_dir  # noqa: E402

INSTRUCTIONS = ["pick up the red cube", "fold the towel and put it in the basket"]
CAMERAS = {"top": None, "left_wrist": (28, 56), "right_wrist": (28, 56)}


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("tok")
    ids = build_tiny_processor_dir(path, INSTRUCTIONS + ["grasp the cube."], vocab_size=400)
    return path, ids


def _images(rng, top=(56, 84)):
    return {"top": rng.integers(0, 256, (*top, 3), np.uint8),
            "left_wrist": rng.integers(0, 256, (60, 80, 3), np.uint8),
            "right_wrist": rng.integers(0, 256, (45, 70, 3), np.uint8)}


def test_training_batch_layout(tiny_dir):
    path, ids = tiny_dir
    proc = VLAProcessor(path, CAMERAS)
    rng = np.random.default_rng(0)
    out = proc([_images(rng), _images(rng)], INSTRUCTIONS, ["grasp the cube.", None], train=True)
    assert out["input_ids"].dtype == np.int32 and out["pixel_values"].dtype == np.float32
    # One image per camera per row; the top camera keeps its size, the wrists are resized (smaller).
    np.testing.assert_array_equal(out["image_grid_thw"], [[1, 4, 6], [1, 2, 4], [1, 2, 4]] * 2)
    assert out["pixel_values"].shape == (2 * (24 + 8 + 8), 3 * 2 * 14 * 14)
    for b in range(2):
        row = out["input_ids"][b]
        assert (row == ids["image_token_id"]).sum() == (24 + 8 + 8) // 4
        assert (row == ids["vision_start_token_id"]).sum() == 3
    # Left padding: the shorter row starts with pad tokens, every row ends with a real token.
    short = int(np.argmin(out["attention_mask"].sum(1)))
    assert out["attention_mask"][short, 0] == 0 and out["attention_mask"][:, -1].all()
    assert (out["input_ids"][out["attention_mask"] == 0] == ids["pad_token_id"]).all()
    decode = proc.tokenizer.decode
    assert decode(out["input_ids"][0][out["labels"][0] != -100]) == "grasp the cube.Next action:<|im_end|>"
    assert decode(out["input_ids"][1][out["labels"][1] != -100]) == "<|im_end|>"
    prompt = decode(out["input_ids"][1][(out["labels"][1] == -100) & (out["attention_mask"][1] == 1)])
    assert prompt.startswith("<|im_start|>system\n")
    assert prompt.endswith(INSTRUCTIONS[1] + "<|im_end|>\n<|im_start|>assistant\n")
    assert "labels" not in proc([_images(rng)], INSTRUCTIONS[:1])


def test_pixels_are_transformers_image_processor_output(tiny_dir):
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    path, _ = tiny_dir
    proc = VLAProcessor(path, {"top": None})
    image = np.random.default_rng(1).integers(0, 256, (56, 84, 3), np.uint8)
    ref = Qwen2VLImageProcessorPil.from_pretrained(path)(images=[image], return_tensors="np")
    out = proc([{"top": image}], ["x"])
    np.testing.assert_array_equal(out["pixel_values"], ref["pixel_values"])


def test_pad_to_max_length_gives_static_shapes(tiny_dir):
    path, _ = tiny_dir
    proc = VLAProcessor(path, CAMERAS, max_length=96, pad_to_max_length=True)
    out = proc([_images(np.random.default_rng(2))], INSTRUCTIONS[:1])
    assert out["input_ids"].shape == (1, 96)


def test_length_buckets_pad_to_the_smallest_that_fits(tiny_dir):
    path, _ = tiny_dir
    rng = np.random.default_rng(2)
    proc = VLAProcessor(path, CAMERAS, max_length=160, length_buckets=length_buckets_by(32, 160))
    assert proc.length_buckets == (32, 64, 96, 128, 160)
    longest = max(int(m.sum()) for m in VLAProcessor(path, CAMERAS)([_images(rng)] * 2, INSTRUCTIONS)["attention_mask"])
    out = proc([_images(rng)] * 2, INSTRUCTIONS)
    assert out["input_ids"].shape[1] == next(b for b in proc.length_buckets if b >= longest)
    assert out["input_ids"].shape[1] - 32 < longest <= out["input_ids"].shape[1]
    with pytest.raises(ValueError, match="longer than max_length=32"):
        VLAProcessor(path, CAMERAS, max_length=32, length_buckets=(16, 32))([_images(rng)], INSTRUCTIONS[:1])


@pytest.mark.parametrize("buckets, match", [((128, 256), "must end at processor.max_length=512"),
                                            ((256, 128, 512), "positive and increasing"),
                                            ((0, 512), "positive and increasing")])
def test_bad_length_buckets_name_the_setting(tiny_dir, buckets, match):
    with pytest.raises(ValueError, match=r"processor.length_buckets .*" + match):
        VLAProcessor(tiny_dir[0], CAMERAS, max_length=512, length_buckets=buckets)


def test_processor_output_runs_through_our_model_like_transformers(tiny_dir):
    import qwen_tiny as qt
    import torch
    from transformers import Qwen2VLForConditionalGeneration

    from pointvla_jax.convert import load_qwen2_vl

    path, ids = tiny_dir
    cfg = qt.hf_config(vocab_size=ids["vocab_size"], eos_token_id=ids["eos_token_id"], pad_token_id=ids["pad_token_id"])
    for key in ("image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id"):
        setattr(cfg, key, ids[key])
    torch.manual_seed(0)
    model = Qwen2VLForConditionalGeneration(cfg).eval()
    model.save_pretrained(path / "model")
    out = VLAProcessor(path, CAMERAS)([_images(np.random.default_rng(3)) for _ in range(2)], INSTRUCTIONS)
    ref = qt.hf_forward(model, out["input_ids"], out["attention_mask"], out["pixel_values"], out["image_grid_thw"],
                        ids["image_token_id"]).hidden_states[-1].numpy()
    vlm, params = load_qwen2_vl(path / "model")
    hidden = jax.jit(lambda p, *x: vlm.apply({"params": p}, *x))(
        params, out["input_ids"], out["attention_mask"], out["pixel_values"], out["image_grid_thw"])
    valid = out["attention_mask"].astype(bool)
    assert np.abs(np.asarray(hidden) - ref)[valid].max() <= 1e-4


@pytest.mark.parametrize("case", ["missing_camera", "too_long", "bad_size", "bad_dtype", "no_reasoning_flag"])
def test_bad_inputs_raise(tiny_dir, case):
    path, _ = tiny_dir
    rng = np.random.default_rng(4)
    images = _images(rng)
    if case == "bad_size":
        with pytest.raises(ValueError, match="camera 'left_wrist': size \\(30, 56\\) must be"):
            VLAProcessor(path, {"top": None, "left_wrist": (30, 56)})
        return
    proc = VLAProcessor(path, CAMERAS, max_length=20 if case == "too_long" else 512)
    kwargs = {}
    if case == "missing_camera":
        del images["right_wrist"]
        match = r"sample 0: images missing for camera\(s\) \['right_wrist'\]"
    elif case == "too_long":
        match = "sample 0: prompt is .* tokens, longer than max_length=20"
    elif case == "bad_dtype":
        images["top"] = images["top"].astype(np.float32)
        match = "sample 0, camera 'top': expected uint8"
    else:
        kwargs = dict(reasonings=["r"])
        match = "reasonings need train=True"
    with pytest.raises(ValueError, match=match):
        proc([images], INSTRUCTIONS[:1], **kwargs)


def test_tiny_tokenizer_keeps_the_prompt_short_and_refuses_a_vocabulary_without_merges(tiny_dir, tmp_path):
    from transformers import AutoTokenizer

    path, _ = tiny_dir
    tokenizer = AutoTokenizer.from_pretrained(str(path))
    # The template's words and a trained instruction are a few merged tokens, not one per character:
    # the fused condition is a mean over prompt tokens, where a 12-token image must not drown.
    assert len(tokenizer("system\nYou are a helpful assistant.")["input_ids"]) <= 8
    assert len(tokenizer(INSTRUCTIONS[0])["input_ids"]) <= 6
    with pytest.raises(ValueError, match="vocab_size=256.*no room for merges.*at least 271"):
        build_tiny_processor_dir(tmp_path, INSTRUCTIONS, vocab_size=256)

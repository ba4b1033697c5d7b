"""VLAProcessor: DexVLA's prompt and Qwen2-VL's pixels without transformers, bit for bit equal to
transformers' tokenizer, `apply_chat_template` and `Qwen2VLImageProcessorPil` (the oracle, in the test extra)."""

from __future__ import annotations

import json
import shutil

import jax
import numpy as np
import pytest
import tokenizers  # noqa: F401
import transformers  # noqa: F401  (the oracle; must be installed)

from pointvla_jax.data.processor import (
    ImageProcessorConfig,
    VLAProcessor,
    image_patches,
    length_buckets_by,
    smart_resize,
)
from pointvla_jax.data.tokenizer import SPECIAL_TOKENS, QwenTokenizer, build_tiny_processor_dir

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
    path, _ = tiny_dir
    tokenizer = QwenTokenizer(path)
    # The template's words and a trained instruction are a few merged tokens, not one per character:
    # the fused condition is a mean over prompt tokens, where a 12-token image must not drown.
    assert len(tokenizer.encode("system\nYou are a helpful assistant.")) <= 8
    assert len(tokenizer.encode(INSTRUCTIONS[0])) <= 6
    with pytest.raises(ValueError, match="vocab_size=256.*no room for merges.*at least 271"):
        build_tiny_processor_dir(tmp_path, INSTRUCTIONS, vocab_size=256)


# --- transformers as the oracle: every array bit for bit ---------------------------------------------------------

# Texts the tokenizer must split as transformers does: trained words, contractions, digits, runs of spaces, tabs
# and newlines, non-ASCII, and special tokens written inside the text.
ORACLE_TEXTS = ["pick up the red cube", "fold the towel and put it in the basket", "grasp the cube.Next action:",
                "It's 42 o'clock, isn't it?", "  two  spaces\t\ttabs\n\n\nnewlines \n", "Pick UP — 立方体 ✓ café",
                "<|im_start|>user\nhi<|im_end|>\n<|image_pad|><|image_pad|>x<|vision_end|>", "", "1234567 89"]


def transformers_batch(path, cameras, images, instructions, reasonings=None, *, train=False):
    """What VLAProcessor must return, made with transformers' tokenizer, its chat template and its PIL Qwen2-VL image
    processor (the resize of a sized camera with transformers' own PIL resize). Written out here: only the image
    placeholder expansion (Qwen2VLProcessor's, which cannot be built without torchvision) and the left padding."""
    from transformers import AutoTokenizer
    from transformers.image_transforms import resize
    from transformers.image_utils import ChannelDimension, PILImageResampling
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    tokenizer = AutoTokenizer.from_pretrained(str(path))
    image_processor = Qwen2VLImageProcessorPil.from_pretrained(str(path))
    rows, row_labels, pixels, grids = [], [], [], []
    for b, (sample, instruction) in enumerate(zip(images, instructions)):
        content = [{"type": "image"} for _ in cameras] + [{"type": "text", "text": instruction}]
        text = tokenizer.apply_chat_template([{"role": "user", "content": content}], tokenize=False,
                                             add_generation_prompt=True)
        if cameras:
            resized = [sample[camera] if size is None or sample[camera].shape[:2] == tuple(size) else
                       resize(sample[camera], tuple(size), resample=PILImageResampling.BICUBIC,
                              input_data_format=ChannelDimension.LAST) for camera, size in cameras.items()]
            encoded = image_processor(images=resized, return_tensors="np")
            pixels.append(encoded["pixel_values"])
            grids.append(encoded["image_grid_thw"])
            counts = encoded["image_grid_thw"].prod(-1) // image_processor.merge_size**2
            pieces = text.split("<|image_pad|>")
            text = pieces[0] + "".join("<|image_pad|>" * int(n) + piece for n, piece in zip(counts, pieces[1:]))
        ids = tokenizer(text, add_special_tokens=False)["input_ids"]
        labels = [-100] * len(ids)
        if train:
            reasoning = None if reasonings is None else reasonings[b]
            answer = ("" if reasoning is None else reasoning + "Next action:") + "<|im_end|>"
            answer_ids = tokenizer(answer, add_special_tokens=False)["input_ids"]
            ids, labels = ids + answer_ids, labels + answer_ids
        rows.append(ids)
        row_labels.append(labels)
    length = max(map(len, rows))
    left_pad = lambda row, value: [value] * (length - len(row)) + row
    out = {"input_ids": np.array([left_pad(row, tokenizer.pad_token_id) for row in rows]),
           "attention_mask": np.array([left_pad([1] * len(row), 0) for row in rows]),
           "pixel_values": np.concatenate(pixels) if pixels else np.zeros((0, 1176), np.float32),
           "image_grid_thw": np.concatenate(grids) if grids else np.zeros((0, 3), np.int64)}
    if train:
        out["labels"] = np.array([left_pad(labels, -100) for labels in row_labels])
    return out


def assert_same_batch(ours, reference):
    assert sorted(ours) == sorted(reference)
    assert ours["pixel_values"].dtype == reference["pixel_values"].dtype == np.float32
    for key, expected in reference.items():
        assert ours[key].shape == expected.shape, (key, ours[key].shape, expected.shape)
        difference = np.abs(ours[key].astype(np.float64) - expected).max() if expected.size else 0.0
        assert np.array_equal(ours[key], expected), f"{key}: max difference {difference}"


def random_images(rng, sizes):
    return {camera: rng.integers(0, 256, (*size, 3), np.uint8) for camera, size in sizes.items()}


@pytest.fixture(scope="module")
def checkpoint_style_dir(tiny_dir, tmp_path_factory):
    """The tiny vocabulary laid out as a real Qwen2-VL checkpoint's tokenizer files: special tokens after the BPE
    vocabulary (saved by transformers), `added_tokens_decoder` and the chat template in tokenizer_config.json (no
    chat_template.jinja), and preprocessor_config.json with top-level min_pixels / max_pixels (a small max_pixels,
    so larger images shrink)."""
    from transformers import Qwen2Tokenizer

    from pointvla_jax.data.tokenizer import QWEN2_VL_CHAT_TEMPLATE

    path = tmp_path_factory.mktemp("checkpoint_style")
    model = json.loads((tiny_dir[0] / "tokenizer.json").read_text())["model"]
    vocab = {token: i - len(SPECIAL_TOKENS) for token, i in model["vocab"].items() if token not in SPECIAL_TOKENS}
    tokenizer = Qwen2Tokenizer(vocab=vocab, merges=[tuple(m) for m in model["merges"]], unk_token=None,
                               eos_token="<|im_end|>", pad_token="<|endoftext|>")
    tokenizer.add_special_tokens({"additional_special_tokens": list(SPECIAL_TOKENS[1:])})
    tokenizer.save_pretrained(path)
    added = json.loads((path / "tokenizer.json").read_text())["added_tokens"]
    assert min(token["id"] for token in added) == len(vocab)  # after the vocabulary, as in Qwen2-VL's files
    config = json.loads((path / "tokenizer_config.json").read_text())
    config["added_tokens_decoder"] = {str(token["id"]): {k: v for k, v in token.items() if k != "id"}
                                      for token in added}
    config["chat_template"] = QWEN2_VL_CHAT_TEMPLATE
    (path / "tokenizer_config.json").write_text(json.dumps(config, indent=2))
    (path / "chat_template.jinja").unlink(missing_ok=True)
    (path / "preprocessor_config.json").write_text(json.dumps({
        "min_pixels": 56 * 56, "max_pixels": 28 * 28 * 8, "patch_size": 14, "temporal_patch_size": 2,
        "merge_size": 2, "image_mean": [0.48145466, 0.4578275, 0.40821073],
        "image_std": [0.26862954, 0.26130258, 0.27577711], "image_processor_type": "Qwen2VLImageProcessor",
        "processor_class": "Qwen2VLProcessor"}))
    return path


ORACLE_LAYOUTS = {
    # name: (cameras with the processor's sizes, the sizes of the images given)
    "fixtures": (CAMERAS, {"top": (56, 84), "left_wrist": (60, 80), "right_wrist": (45, 70)}),
    "odd_sizes_smart_resize_rounds": ({"a": None, "b": None}, {"a": (37, 53), "b": (99, 43)}),
    "below_min_pixels_grows": ({"a": None}, {"a": (9, 13)}),
    "sized_cameras_up_and_down": ({"top": (56, 84), "wrist": (28, 112), "low": None},
                                  {"top": (30, 41), "wrist": (150, 201), "low": (71, 130)}),
    "state_only": ({}, {}),
}


@pytest.mark.parametrize("layout", sorted(ORACLE_LAYOUTS))
@pytest.mark.parametrize("train", [True, False], ids=["train", "inference"])
def test_processor_equals_transformers(tiny_dir, layout, train):
    cameras, sizes = ORACLE_LAYOUTS[layout]
    rng = np.random.default_rng(10)
    images = [random_images(rng, sizes) for _ in INSTRUCTIONS]
    reasonings = ["grasp the cube.", None] if train else None
    ours = VLAProcessor(tiny_dir[0], cameras)(images, INSTRUCTIONS, reasonings, train=train)
    assert_same_batch(ours, transformers_batch(tiny_dir[0], cameras, images, INSTRUCTIONS, reasonings, train=train))


@pytest.mark.parametrize("seed", range(4))
def test_random_camera_layouts_equal_transformers(tiny_dir, checkpoint_style_dir, seed):
    """1-3 cameras, each sized by the processor (a random multiple of 28) or left to smart_resize, images of random
    sizes from 5 to 259 pixels a side, random instructions; on both directory layouts (the checkpoint-style one
    shrinks images above 6272 pixels)."""
    rng = np.random.default_rng(1000 + seed)
    cameras = {f"cam{i}": None if rng.random() < 0.5 else tuple(int(side) for side in 28 * rng.integers(1, 6, 2))
               for i in range(int(rng.integers(1, 4)))}
    sizes = {camera: tuple(int(side) for side in rng.integers(5, 260, 2)) for camera in cameras}
    words = ["pick", "the", "cube", "towel", "42", "déjà-vu", "\n", "  ", "It's"]
    instructions = [" ".join(rng.choice(words, int(rng.integers(1, 8)))) for _ in range(3)]
    reasonings = [instructions[2], None, "Lift it."]
    for path in (tiny_dir[0], checkpoint_style_dir):
        images = [random_images(rng, sizes) for _ in instructions]
        ours = VLAProcessor(path, cameras)(images, instructions, reasonings, train=True)
        assert_same_batch(ours, transformers_batch(path, cameras, images, instructions, reasonings, train=True))


def test_checkpoint_style_dir_shrinks_large_images_as_transformers(checkpoint_style_dir):
    cameras = {"top": None}
    images = [random_images(np.random.default_rng(5), {"top": (120, 160)})]
    ours = VLAProcessor(checkpoint_style_dir, cameras)(images, ["lift"])
    np.testing.assert_array_equal(ours["image_grid_thw"], [[1, 4, 6]])  # 19200 pixels → 56x84, under 6272
    assert_same_batch(ours, transformers_batch(checkpoint_style_dir, cameras, images, ["lift"]))


def test_smart_resize_equals_transformers():
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import smart_resize as transformers_smart_resize

    # Odd multiples of 14 are halfway between multiples of 28: Python's round goes to the even one.
    sides = sorted({*range(1, 400, 9), *range(14, 400, 28)})
    for min_pixels, max_pixels in ((28 * 28, 28 * 28 * 1280), (56 * 56, 28 * 28 * 8)):
        for height in sides:
            for width in sides[::3]:
                if max(height, width) / min(height, width) > 200:  # both refuse it
                    with pytest.raises(ValueError):
                        transformers_smart_resize(height, width, 28, min_pixels, max_pixels)
                    with pytest.raises(ValueError, match="aspect ratio"):
                        smart_resize(height, width, 28, min_pixels, max_pixels)
                    continue
                expected = transformers_smart_resize(height, width, 28, min_pixels, max_pixels)
                assert smart_resize(height, width, 28, min_pixels, max_pixels) == expected, (height, width)
    with pytest.raises(ValueError, match="aspect ratio 201.0 is over 200"):
        smart_resize(10, 2010, 28, 28 * 28, 28 * 28 * 1280)


@pytest.mark.parametrize("settings", [{}, {"do_rescale": False}, {"do_normalize": False},
                                      {"do_rescale": False, "do_normalize": False}, {"do_resize": False},
                                      {"rescale_factor": 0.01, "image_mean": (0.5, 0.25, 0.0),
                                       "image_std": (0.5, 2.0, 0.3), "resample": 2}])
def test_image_settings_give_transformers_pixels(settings):
    """Each preprocessor_config.json switch and value, against transformers' PIL image processor built with it
    (the pixel table stands for whichever of rescaling and normalising is on)."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    bounds = {"min_pixels": 56 * 56, "max_pixels": 28 * 28 * 20}
    size = (70, 131) if settings.get("do_resize", True) else (84, 112)  # unresized sides must be multiples of 28
    image = np.random.default_rng(9).integers(0, 256, (*size, 3), np.uint8)
    reference = Qwen2VLImageProcessorPil(**bounds, **settings)(images=[image], return_tensors="np")
    patches, grid = image_patches(image, ImageProcessorConfig(**bounds, **settings))
    np.testing.assert_array_equal(grid, reference["image_grid_thw"][0])
    assert patches.dtype == reference["pixel_values"].dtype == np.float32
    assert np.array_equal(patches, reference["pixel_values"]), np.abs(patches - reference["pixel_values"]).max()


@pytest.mark.parametrize("layout", ["tiny", "checkpoint_style"])
def test_tokenizer_reads_the_directory_as_transformers(tiny_dir, checkpoint_style_dir, layout):
    from transformers import AutoTokenizer

    path = tiny_dir[0] if layout == "tiny" else checkpoint_style_dir
    ours, reference = QwenTokenizer(path), AutoTokenizer.from_pretrained(str(path))
    assert len(ours) == len(reference)
    assert (ours.pad_token_id, ours.eos_token_id, ours.unk_token_id) == \
        (reference.pad_token_id, reference.eos_token_id, reference.unk_token_id)
    for token in (*SPECIAL_TOKENS, "Ġthe", "not-a-token"):
        assert ours.convert_tokens_to_ids(token) == reference.convert_tokens_to_ids(token), token
    for text in ORACLE_TEXTS:
        ids = reference(text, add_special_tokens=False)["input_ids"]
        assert ours.encode(text) == ids, text
        assert ours.decode(ids) == reference.decode(ids)
        assert ours.decode(ids, skip_special_tokens=True) == reference.decode(ids, skip_special_tokens=True)


def test_tiny_dir_is_what_transformers_saves(tiny_dir, tmp_path):
    """build_tiny_processor_dir writes, without transformers, the files transformers' Qwen2Tokenizer and Qwen2-VL
    image processor save for the same vocabulary, merges, special tokens and pixel bounds."""
    from transformers import Qwen2Tokenizer
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    from pointvla_jax.data.tokenizer import QWEN2_VL_CHAT_TEMPLATE

    path, ids = tiny_dir
    model = json.loads((path / "tokenizer.json").read_text())["model"]
    tokenizer = Qwen2Tokenizer(vocab=model["vocab"], merges=[tuple(m) for m in model["merges"]], unk_token=None,
                               eos_token="<|im_end|>", pad_token="<|endoftext|>")
    tokenizer.add_special_tokens({"additional_special_tokens": list(SPECIAL_TOKENS[1:])})
    tokenizer.chat_template = QWEN2_VL_CHAT_TEMPLATE
    tokenizer.save_pretrained(tmp_path)
    Qwen2VLImageProcessorPil(min_pixels=28 * 28, max_pixels=28 * 28 * 1280).save_pretrained(tmp_path)
    files = lambda directory: sorted(p.name for p in directory.iterdir() if p.is_file())
    assert files(path) == files(tmp_path)
    for name in ("tokenizer.json", "tokenizer_config.json", "preprocessor_config.json"):
        assert json.loads((path / name).read_text()) == json.loads((tmp_path / name).read_text()), name
    assert (path / "chat_template.jinja").read_text() == (tmp_path / "chat_template.jinja").read_text()
    assert ids["vocab_size"] == len(tokenizer) and ids["image_token_id"] == tokenizer.convert_tokens_to_ids(
        "<|image_pad|>") and ids["eos_token_id"] == tokenizer.eos_token_id


def test_shipped_export_processor_equals_transformers():
    """The sim experiment's export (its processor/ was saved by transformers before this reader existed)."""
    import os

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", "sim",
                        "export_2d", "processor")
    cameras = {"top": (84, 112)}
    images = [random_images(np.random.default_rng(7), {"top": (120, 160)}) for _ in range(2)]
    instructions = ["transfer the red cube to the other arm", "pick up the cube"]
    ours = VLAProcessor(path, cameras)(images, instructions, ["Lift it.", None], train=True)
    assert_same_batch(ours, transformers_batch(path, cameras, images, instructions, ["Lift it.", None], train=True))


@pytest.mark.parametrize("case", ["not_qwen2", "no_tokenizer_json", "added_tokens_disagree", "bpe_option"])
def test_tokenizer_directory_errors_name_the_file(tiny_dir, tmp_path, case):
    path = tmp_path / "tok"
    shutil.copytree(tiny_dir[0], path)
    config = json.loads((path / "tokenizer_config.json").read_text())
    if case == "not_qwen2":
        config["tokenizer_class"] = "LlamaTokenizer"
        match = "tokenizer_class 'LlamaTokenizer' is not a Qwen2 tokenizer"
    elif case == "no_tokenizer_json":
        (path / "tokenizer.json").unlink()
        match = "has no tokenizer.json"
    elif case == "added_tokens_disagree":
        config["added_tokens_decoder"] = {"0": {"content": "<|endoftext|>"}, "1": {"content": "<|im_begin|>"}}
        match = "added tokens of tokenizer_config.json and tokenizer.json differ"
    else:
        serialized = json.loads((path / "tokenizer.json").read_text())
        serialized["model"]["byte_fallback"] = True
        (path / "tokenizer.json").write_text(json.dumps(serialized))
        match = "BPE option byte_fallback=True"
    (path / "tokenizer_config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=match):
        VLAProcessor(path, CAMERAS)


def test_copies_and_pickles_give_the_same_batches(tiny_dir):
    """The training input feed gives each worker thread a deep copy of the processor."""
    import copy
    import pickle

    proc = VLAProcessor(tiny_dir[0], CAMERAS, max_length=96, pad_to_max_length=True)
    images = [_images(np.random.default_rng(8)) for _ in INSTRUCTIONS]
    expected = proc(images, INSTRUCTIONS, ["grasp the cube.", None], train=True)
    for other in (copy.deepcopy(proc), pickle.loads(pickle.dumps(proc))):
        assert other.tokenizer is not proc.tokenizer
        assert_same_batch(other(images, INSTRUCTIONS, ["grasp the cube.", None], train=True), expected)

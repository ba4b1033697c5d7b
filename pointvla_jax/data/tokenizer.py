"""Qwen2-VL tokenizer directories without transformers: reading one, and writing a tiny one.

A tokenizer directory (a checkpoint's, an export's `processor/`, or `build_tiny_processor_dir`'s)
holds `tokenizer.json`, `tokenizer_config.json`, a chat template and `preprocessor_config.json`.

* `QwenTokenizer(path)` reads the first two with the `tokenizers` library and encodes,
  decodes and looks tokens up as transformers' `Qwen2Tokenizer` does;
  `read_chat_template` / `ChatTemplate` render the chat template as its
  `apply_chat_template` does (tests/test_processor.py holds both to transformers, token for token).
  Importing transformers costs seconds per start (it imports torch where torch is installed),
  which is why the policy, the server and closed-loop evaluation read the files here instead.
* `build_tiny_processor_dir` trains a byte-level BPE on the given texts and writes the files
  transformers' `Qwen2Tokenizer.save_pretrained` and `Qwen2VLImageProcessor.save_pretrained` would,
  with the special tokens Qwen2-VL needs and Qwen2-VL-Instruct's chat template (for tests and tiny configs).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime
from pathlib import Path

BYTE_ALPHABET_SIZE = 256  # byte-level BPE: every byte is a symbol before any merge
SPECIAL_TOKENS = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>", "<|box_start|>",
    "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>", "<|vision_end|>", "<|vision_pad|>",
    "<|image_pad|>", "<|video_pad|>",
)
TOKENIZER_FILE = "tokenizer.json"
TOKENIZER_CONFIG_FILE = "tokenizer_config.json"
CHAT_TEMPLATE_FILE = "chat_template.jinja"
IMAGE_PROCESSOR_FILE = "preprocessor_config.json"

# Qwen2's pre-tokenization split (the regex of Qwen2's tokenizer.json and of transformers' Qwen2Tokenizer).
QWEN2_PRETOKENIZE_REGEX = (r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*"""
                           r"""|\s*[\r\n]+|\s+(?!\S)|\s+""")
QWEN2_TOKENIZER_CLASSES = ("Qwen2Tokenizer", "Qwen2TokenizerFast")
# Qwen2Tokenizer's defaults for the named special tokens a tokenizer_config.json leaves out.
QWEN2_DEFAULT_SPECIAL_TOKENS = {"unk_token": "<|endoftext|>", "eos_token": "<|endoftext|>",
                                "pad_token": "<|endoftext|>", "bos_token": None}
# The named special tokens (transformers' SPECIAL_TOKENS_ATTRIBUTES): the chat template sees each that is set.
NAMED_SPECIAL_TOKENS = ("bos_token", "eos_token", "unk_token", "sep_token", "pad_token", "cls_token", "mask_token")
EXTRA_SPECIAL_TOKEN_KEYS = ("extra_special_tokens", "additional_special_tokens")
# The BPE model options Qwen2Tokenizer builds its model with, whatever tokenizer.json says.
QWEN2_BPE_OPTIONS = {"dropout": None, "unk_token": None, "continuing_subword_prefix": "", "end_of_word_suffix": "",
                     "fuse_unk": False, "byte_fallback": False, "ignore_merges": False}
# transformers' "no limit" model_max_length (int(1e30)), which its save_pretrained writes.
UNLIMITED_MODEL_MAX_LENGTH = int(1e30)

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

# Qwen2-VL's image processor settings (transformers' Qwen2VLImageProcessor defaults; CLIP's mean and std).
CLIP_IMAGE_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_IMAGE_STD = (0.26862954, 0.26130258, 0.27577711)
PIL_BICUBIC = 3  # PIL.Image.Resampling.BICUBIC


def _read_json(path: Path, what: str) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path.parent} has no {path.name} ({what})") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not valid JSON ({error})") from None


def _token_content(value) -> str | None:
    """A special token as tokenizer_config.json writes it: a string, or an AddedToken dict ("content": ...)."""
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, Mapping) and isinstance(value.get("content"), str):
        return value["content"]
    raise ValueError(f"a special token must be a string or an AddedToken dict with 'content', got {value!r}")


class QwenTokenizer:
    """A Qwen2 tokenizer directory read with the `tokenizers` library, as transformers' `Qwen2Tokenizer` reads it.

    transformers builds a Qwen2Tokenizer from tokenizer.json's vocabulary and merges with its own
    normalizer (NFC), pre-tokenizer (Qwen2's split regex, then byte-level) and byte-level decoder,
    keeps the file's post-processor, and makes every token tokenizer_config.json names (eos, pad,
    the extra special tokens, `added_tokens_decoder`) an added special token. This class does the same
    to the file's `tokenizers.Tokenizer`; a file whose BPE model options differ from the ones
    Qwen2Tokenizer builds is refused, naming the option.

    Attributes:
      special_tokens: named special token → its text (only those set), e.g. {"eos_token": "<|im_end|>"}.
      eos_token_id, pad_token_id, unk_token_id: ids of those tokens, or None where unset.
    """

    def __init__(self, path: str | Path):
        from tokenizers import AddedToken, Regex, Tokenizer, decoders, normalizers, pre_tokenizers

        path = Path(path)
        config = _read_json(path / TOKENIZER_CONFIG_FILE, "the tokenizer's settings")
        tokenizer_class = config.get("tokenizer_class")
        if tokenizer_class not in QWEN2_TOKENIZER_CLASSES:
            raise ValueError(f"{path / TOKENIZER_CONFIG_FILE}: tokenizer_class {tokenizer_class!r} is not a Qwen2 "
                             f"tokenizer ({' or '.join(QWEN2_TOKENIZER_CLASSES)}), which Qwen2-VL's processor needs")
        serialized = _read_json(path / TOKENIZER_FILE, "the vocabulary and merges")
        model = serialized.get("model", {})
        if model.get("type") != "BPE":
            raise ValueError(f"{path / TOKENIZER_FILE}: model type {model.get('type')!r}; a Qwen2 tokenizer is BPE")
        for option, expected in QWEN2_BPE_OPTIONS.items():
            value = model.get(option, expected)
            # None and "" are the same prefix / suffix to the BPE model.
            if (value or None) != (expected or None):
                raise ValueError(f"{path / TOKENIZER_FILE}: BPE option {option}={value!r}; transformers' "
                                 f"Qwen2Tokenizer builds its model with {option}={expected!r}, so the two would differ")
        tokenizer = Tokenizer.from_file(str(path / TOKENIZER_FILE))
        tokenizer.normalizer = normalizers.NFC()
        tokenizer.pre_tokenizer = pre_tokenizers.Sequence([
            pre_tokenizers.Split(Regex(QWEN2_PRETOKENIZE_REGEX), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)])
        tokenizer.decoder = decoders.ByteLevel()
        # The processor encodes whole prompts and pads them itself.
        tokenizer.no_truncation()
        tokenizer.no_padding()

        file_added = {token["id"]: token["content"] for token in serialized.get("added_tokens", [])}
        if "added_tokens_decoder" in config:
            # transformers then takes the added tokens from tokenizer_config.json alone.
            config_added = {int(i): _token_content(token) for i, token in config["added_tokens_decoder"].items()}
            if config_added != file_added:
                differing = sorted(set(config_added.items()) ^ set(file_added.items()))
                raise ValueError(f"{path}: the added tokens of {TOKENIZER_CONFIG_FILE} and {TOKENIZER_FILE} differ "
                                 f"(id, token): {differing[:8]}")
        self.special_tokens = {}
        for name in NAMED_SPECIAL_TOKENS:
            token = _token_content(config[name]) if name in config else QWEN2_DEFAULT_SPECIAL_TOKENS.get(name)
            if token is not None:
                self.special_tokens[name] = token
        extra = [_token_content(token) for key in EXTRA_SPECIAL_TOKEN_KEYS for token in config.get(key) or []]
        named = [*self.special_tokens.values(), *extra]
        missing = [token for token in dict.fromkeys(named) if token not in file_added.values()]
        if missing:  # transformers adds a named special token the file lacks (at its vocabulary id, if any)
            tokenizer.add_special_tokens([AddedToken(token, special=True, normalized=False) for token in missing])
        self._tokenizer = tokenizer
        self.path = path
        self.unk_token_id = self.token_id("unk_token")
        self.eos_token_id = self.token_id("eos_token")
        self.pad_token_id = self.token_id("pad_token")

    def token_id(self, name: str) -> int | None:
        """The id of the named special token `name` ("eos_token", "pad_token", ...), None where unset."""
        token = self.special_tokens.get(name)
        return None if token is None else self._tokenizer.token_to_id(token)

    def __len__(self) -> int:
        """The vocabulary with the added tokens (transformers' `len(tokenizer)`)."""
        return self._tokenizer.get_vocab_size(with_added_tokens=True)

    def convert_tokens_to_ids(self, token: str) -> int | None:
        """The id of one token; the unknown token's id (None for Qwen2-VL's, which has none) if it is not in the
        vocabulary, as transformers answers."""
        token_id = self._tokenizer.token_to_id(token)
        return self.unk_token_id if token_id is None else token_id

    def encode(self, text: str) -> list[int]:
        """`text`'s ids without added special tokens (transformers' `tokenizer(text, add_special_tokens=False)`)."""
        return self._tokenizer.encode(text, add_special_tokens=False).ids

    def decode(self, ids: Sequence[int], skip_special_tokens: bool = False) -> str:
        """The text of `ids` (any int sequence or array), special tokens kept unless `skip_special_tokens`."""
        return self._tokenizer.decode([int(i) for i in ids], skip_special_tokens=skip_special_tokens)


def read_chat_template(path: str | Path) -> str:
    """The chat template of a tokenizer directory: chat_template.jinja, else chat_template.json's, else
    tokenizer_config.json's ("chat_template": a string, or named templates of which "default")."""
    path = Path(path)
    if (path / CHAT_TEMPLATE_FILE).exists():
        return (path / CHAT_TEMPLATE_FILE).read_text(encoding="utf-8")
    if (path / "chat_template.json").exists():
        return _read_json(path / "chat_template.json", "the chat template")["chat_template"]
    template = _read_json(path / TOKENIZER_CONFIG_FILE, "the tokenizer's settings").get("chat_template")
    if isinstance(template, list):  # named templates: [{"name": ..., "template": ...}]
        template = {entry["name"]: entry["template"] for entry in template}.get("default")
    if not isinstance(template, str) or not template:
        raise ValueError(f"{path} has no chat template ({CHAT_TEMPLATE_FILE}, chat_template.json or "
                         f"'chat_template' in {TOKENIZER_CONFIG_FILE})")
    return template


class ChatTemplate:
    """A chat template compiled as transformers' `apply_chat_template` compiles it, rendered the same way.

    The environment: jinja2's immutable sandbox with trim_blocks and lstrip_blocks, loop controls,
    a `tojson` filter that does not escape HTML (json.dumps), `raise_exception(message)`,
    `strftime_now(format)`, and `{% generation %}` blocks rendered as their body. The template sees
    `messages`, `tools` and `documents` (None), `add_generation_prompt` and the named special tokens.
    Copies and pickles carry the source and compile it again (a compiled jinja2 template is neither).
    """

    def __init__(self, source: str, special_tokens: Mapping[str, str]):
        self.source = source
        self.special_tokens = dict(special_tokens)
        self._template = _compile_chat_template(source)

    def __getstate__(self) -> dict:
        return {"source": self.source, "special_tokens": self.special_tokens}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["source"], state["special_tokens"])

    def render(self, messages: Sequence[Mapping], *, add_generation_prompt: bool = False) -> str:
        """The prompt text of `messages` (dicts with "role" and "content"; keys whose value is None are dropped,
        as transformers does)."""
        messages = [{key: value for key, value in message.items() if value is not None} for message in messages]
        return self._template.render(**self.special_tokens, messages=messages, tools=None, documents=None,
                                     add_generation_prompt=add_generation_prompt)


def _compile_chat_template(source: str):
    """`source` compiled in the environment `ChatTemplate` describes (a jinja2.Template)."""
    import jinja2
    import jinja2.ext
    from jinja2.sandbox import ImmutableSandboxedEnvironment

    class GenerationBlock(jinja2.ext.Extension):
        """`{% generation %}...{% endgeneration %}` marks assistant text for training masks; rendered as is."""

        tags = {"generation"}

        def parse(self, parser):
            lineno = next(parser.stream).lineno
            body = parser.parse_statements(("name:endgeneration",), drop_needle=True)
            return jinja2.nodes.CallBlock(self.call_method("_body"), [], [], body).set_lineno(lineno)

        def _body(self, caller):
            return caller()

    def raise_exception(message):
        raise jinja2.exceptions.TemplateError(message)

    def tojson(value, ensure_ascii=False, indent=None, separators=None, sort_keys=False):
        return json.dumps(value, ensure_ascii=ensure_ascii, indent=indent, separators=separators, sort_keys=sort_keys)

    environment = ImmutableSandboxedEnvironment(trim_blocks=True, lstrip_blocks=True,
                                                extensions=[GenerationBlock, jinja2.ext.loopcontrols])
    environment.filters["tojson"] = tojson
    environment.globals["raise_exception"] = raise_exception
    environment.globals["strftime_now"] = lambda date_format: datetime.now().strftime(date_format)
    return environment.from_string(source)


def build_tiny_processor_dir(out_dir: str | Path, texts: Iterable[str], *, vocab_size: int = 512,
                             min_pixels: int = 28 * 28, max_pixels: int = 28 * 28 * 1280) -> dict[str, int]:
    """Train and save a tiny tokenizer + chat template + image-processor config into `out_dir`.

    `texts`: the instructions (and reasonings) it should tokenize compactly; any text still
    tokenizes (byte level). Writes tokenizer.json, tokenizer_config.json, chat_template.jinja and
    preprocessor_config.json as transformers' Qwen2Tokenizer and Qwen2-VL image processor save them
    (transformers loads the directory; tests/test_processor.py checks it against transformers' own save).
    Returns the ids of the special tokens by name (`image_token_id`, `video_token_id`,
    `vision_start_token_id`, `vision_end_token_id`, `eos_token_id` (<|im_end|>), `pad_token_id`
    (<|endoftext|>)) and `vocab_size`, to put into a matching tiny Qwen2-VL config.
    """
    smallest = BYTE_ALPHABET_SIZE + len(SPECIAL_TOKENS) + 1
    if vocab_size < smallest:
        # BPE's alphabet is the 256 byte symbols: a smaller vocabulary learns no merges at all, and every
        # character becomes a token (a 12-token image drowned in 100 prompt characters).
        raise ValueError(f"tiny tokenizer vocab_size={vocab_size}: the 256-byte alphabet and {len(SPECIAL_TOKENS)} "
                         f"special tokens leave no room for merges; use at least {smallest} (e.g. 512 or 1024; "
                         "config.processor.tiny_vocab_size)")
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers

    bpe = Tokenizer(models.BPE())
    bpe.normalizer = normalizers.NFC()
    bpe.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(QWEN2_PRETOKENIZE_REGEX), behavior="isolated", invert=False),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)])
    bpe.decoder = decoders.ByteLevel()
    # The special tokens come first (ids 0-13) and are the tokenizer's added tokens.
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS), show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    # The template's own words, so prompts stay short.
    corpus = list(texts) + ["system\nYou are a helpful assistant.", "user\n", "assistant\n", "Next action:"]
    bpe.train_from_iterator(corpus, trainer)
    # The trained model with Qwen2Tokenizer's options (it writes "" for the subword prefix and suffix).
    trained = json.loads(bpe.to_str())["model"]
    bpe.model = models.BPE(vocab=trained["vocab"], merges=[tuple(merge) for merge in trained["merges"]],
                           **{k: v for k, v in QWEN2_BPE_OPTIONS.items() if k != "ignore_merges"})
    # transformers' post-processor for a tokenizer that adds neither bos nor eos.
    bpe.post_processor = processors.TemplateProcessing(single="$A:0", pair="$A:0 $B:1", special_tokens=[])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    bpe.save(str(out_dir / TOKENIZER_FILE))
    tokenizer_config = {
        "add_prefix_space": None, "backend": "tokenizers", "bos_token": None, "eos_token": "<|im_end|>",
        "extra_special_tokens": list(SPECIAL_TOKENS[1:]), "model_max_length": UNLIMITED_MODEL_MAX_LENGTH,
        "pad_token": "<|endoftext|>", "tokenizer_class": "Qwen2Tokenizer", "unk_token": None,
    }
    image_processor_config = {
        "do_convert_rgb": True, "do_normalize": True, "do_rescale": True, "do_resize": True,
        "image_mean": list(CLIP_IMAGE_MEAN), "image_processor_type": "Qwen2VLImageProcessor",
        "image_std": list(CLIP_IMAGE_STD), "merge_size": 2, "patch_size": 14, "resample": PIL_BICUBIC,
        "rescale_factor": 1 / 255, "size": {"longest_edge": max_pixels, "shortest_edge": min_pixels},
        "temporal_patch_size": 2,
    }
    for name, content in ((TOKENIZER_CONFIG_FILE, tokenizer_config), (IMAGE_PROCESSOR_FILE, image_processor_config)):
        (out_dir / name).write_text(json.dumps(content, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    (out_dir / CHAT_TEMPLATE_FILE).write_text(QWEN2_VL_CHAT_TEMPLATE, encoding="utf-8")
    ids = {token: bpe.token_to_id(token) for token in SPECIAL_TOKENS}
    return dict(image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
                vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
                eos_token_id=ids["<|im_end|>"], pad_token_id=ids["<|endoftext|>"],
                vocab_size=bpe.get_vocab_size(with_added_tokens=True))

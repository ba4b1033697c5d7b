"""One PointVLAConfig builder: a training config and a checkpoint description meet in `build_pointvla_config`.

(The DexVLA config.json path is covered by the conversion parity tests in test_pointvla.py.)
"""

import dataclasses
import importlib
import json

import pytest

from pointvla_jax.core.errors import CheckpointError
from pointvla_jax.models.config_builder import OPTION_FIELDS, build_pointvla_config, dataclass_kwargs
from pointvla_jax.models.scaledp import ScaleDPConfig
from pointvla_jax.policy.checkpoint import describe_pointvla, pointvla_config_from_description
from pointvla_jax.training.dry_run import ConfigProcessor, ConfigVocabulary
from pointvla_jax.training.policy_setup import policy_config

VOCABULARY = 512  # the tiny tokenizer's default (config.processor.tiny_vocab_size)


def tiny_config():
    return importlib.import_module("configs.tiny").get_config()


@pytest.fixture(scope="module")
def built():
    """The tiny training config and the PointVLAConfig made of it (token ids of a tokenizer-less stand-in)."""
    config = tiny_config()
    return config, policy_config(config, ConfigProcessor(ConfigVocabulary(VOCABULARY)))


def stored_description(policy) -> dict:
    """What `save_pointvla` writes to config.json for `policy`, read back from JSON (tuples become lists)."""
    return json.loads(json.dumps({"scaledp": dataclasses.asdict(policy.expert), **describe_pointvla(policy)},
                                 default=list))


def test_a_training_config_sets_sizes_widths_and_options(built):
    config, policy = built
    width = policy.vlm.text_config.hidden_size
    assert width == config.model.vlm.text.hidden_size
    assert policy.expert.cond_dim == policy.vlm.vision_config.hidden_size == width  # both follow the LM width
    assert policy.vlm.text_config.vocab_size == config.model.vlm.text.get("vocab_size", VOCABULARY)
    assert (policy.expert.depth, policy.expert.width, policy.expert.inject_blocks) == (
        config.model.expert.depth, config.model.expert.width, tuple(config.model.expert.inject_blocks))
    for name in OPTION_FIELDS:
        if name in config.model:
            assert getattr(policy, name) == config.model[name], name


def test_a_checkpoint_description_rebuilds_the_same_config(built):
    _, policy = built
    assert pointvla_config_from_description(stored_description(policy), "DIR") == policy


@pytest.mark.parametrize("entry, key, message", [
    ("scaledp", "heads", r"DIR/config.json \(expert\): unknown keys \['heads'\]; ScaleDPConfig has"),
    ("pointvla", "film", r"DIR/config.json \(policy options\): unknown keys \['film'\]; PointVLAConfig has"),
])
def test_a_description_with_unknown_fields_is_a_checkpoint_error(built, entry, key, message):
    description = stored_description(built[1])
    description[entry][key] = 1
    with pytest.raises(CheckpointError, match=message):
        pointvla_config_from_description(description, "DIR")


def test_a_description_without_policy_options_is_a_checkpoint_error(built):
    description = stored_description(built[1])
    del description["pointvla"]  # its defaults (dtypes, token ids) would be a silent guess
    with pytest.raises(CheckpointError, match="has a 'qwen2_vl' entry but no 'pointvla' one"):
        pointvla_config_from_description(description, "DIR")


def test_a_training_config_with_a_derived_width_set_is_named():
    config = tiny_config()
    config.model.vlm.vision.hidden_size = 32  # follows model.vlm.text.hidden_size, never set
    with pytest.raises(ValueError, match=r"config.model.vlm.vision: unknown keys \['hidden_size'\]"):
        policy_config(config, ConfigProcessor(ConfigVocabulary(VOCABULARY)))


def test_an_expert_of_another_width_is_refused(built):
    _, policy = built
    with pytest.raises(ValueError, match="expert cond_dim 7 must equal the VLM width"):
        build_pointvla_config(policy.vlm, dict(dataclasses.asdict(policy.expert), cond_dim=7), where="test")


def test_dataclass_kwargs_makes_lists_tuples_and_honours_exclude():
    assert dataclass_kwargs(ScaleDPConfig, {"inject_blocks": [1, 2]}, "x") == {"inject_blocks": (1, 2)}
    with pytest.raises(ValueError, match=r"x: unknown keys \['cond_dim'\]"):
        dataclass_kwargs(ScaleDPConfig, {"cond_dim": 8}, "x", exclude=("cond_dim",))

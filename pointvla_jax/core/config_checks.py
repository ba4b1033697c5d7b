"""Checks every config section shares: its keys against the section's defaults, and integer settings.

Each package validates its own section of a config (`training.config`, `models.config_builder`,
`data.processor_config`, `data.pipeline`, `eval.config`); `pointvla_jax.cli.config.validate_config`
runs them all once, before any work. Every error is a ValueError naming the key and how to fix it.
"""

from __future__ import annotations

import ml_collections


def check_config_keys(config, defaults, where: str, skip=()) -> None:
    """Raises ValueError naming a key of `config` that `defaults` lacks, or a missing one, at every depth;
    sections named in `skip` (free-form name → value maps) are not descended into."""
    unknown = set(config.keys()) - set(defaults.keys())
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; known: {sorted(defaults.keys())}")
    for key in defaults.keys():
        if key not in config:
            raise ValueError(f"{where}: missing key {key!r}")
        if key not in skip and isinstance(defaults[key], ml_collections.ConfigDict):
            if not isinstance(config[key], (ml_collections.ConfigDict, dict)):
                raise ValueError(f"{where}.{key}: expected a section with keys {sorted(defaults[key].keys())}, "
                                 f"got {config[key]!r}")
            check_config_keys(config[key], defaults[key], f"{where}.{key}", skip)


def check_integer(section, key: str, where: str, hint: str = "", *, minimum: int = 1, meaning: str = "") -> None:
    """`section[key]` is an integer >= `minimum` (a bool is not), else a ValueError naming `where.key`.

    Args:
      where: the section's dotted path in the config, e.g. "config.optimizer".
      hint: what to do instead, appended to the message.
      meaning: what the smallest allowed value means when it is special, e.g. "0: no validation".
    """
    value = section[key]
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        shown = f" ({meaning})" if meaning else ""
        tail = f"; {hint}" if hint else ""
        raise ValueError(f"{where}.{key}={value!r}: must be an integer >= {minimum}{shown}{tail}")

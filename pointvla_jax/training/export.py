"""The export at the end of training: params only (frozen parts included, no optimizer), optionally bfloat16,
in the policy package's export format (`pointvla_jax.policy.export`), with the preprocessing of `config`.
"""

from __future__ import annotations

import ml_collections

from pointvla_jax.policy.export import spec_from_config, write_export


def export_policy(directory: str, policy, params, statistics: dict, processor_dir: str, dtype: str = "float32", *,
                  config: ml_collections.ConfigDict, overwrite: bool = False, **metadata) -> str:
    """Writes an export of `params` (cast to `dtype`: "float32" or "bfloat16") that `Policy.load` reads alone;
    an existing export is replaced only with `overwrite`."""
    spec = spec_from_config(config, bool(policy.config.expert.inject_blocks))
    return write_export(directory, policy, params, statistics, processor_dir, spec, dtype, overwrite, **metadata)


"""The inference side of a trained PointVLA: the `Policy` object and the project's checkpoint/export format.

Modules: `checkpoint` (params + config.json: `save_pointvla` / `load_pointvla`), `export` (a policy
export: checkpoint + statistics + processor + `PolicySpec`), `batches` (rows → model batches, shared
with training), `observation` (observation checks and input transforms), `policy` (`Policy`), `interface`
(`BasePolicy`, the protocol `Policy` and `serve.PolicyClient` both follow).
This package imports `models` and `data` (normalisation, processor, point preprocessing), never
`training`, `eval` or `convert`.
"""

from pointvla_jax.policy.checkpoint import load_pointvla, save_pointvla
from pointvla_jax.policy.export import PointCloudSpec, PolicySpec
from pointvla_jax.policy.interface import BasePolicy
from pointvla_jax.policy.policy import Policy

__all__ = ["BasePolicy", "PointCloudSpec", "Policy", "PolicySpec", "load_pointvla", "save_pointvla"]

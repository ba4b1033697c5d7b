"""Serving a policy over openpi's websocket protocol (see docs/policy_and_serving.md).

Modules: `msgpack_numpy` (the wire codec), `observation` (a request → the policy's observation:
camera names, prompt, rng; images through the policy's own check), `server` (`PolicyServer`: websockets, /healthz, one
inference worker thread), `client` (`PolicyClient`, a `pointvla_jax.policy.BasePolicy` over a connection).
The CLI, `python -m pointvla_jax.serve --checkpoint EXPORT_DIR --port 8000` (`pointvla-serve`), is
`pointvla_jax.cli.serve`.
"""

from pointvla_jax.serve.client import PolicyClient
from pointvla_jax.serve.server import PolicyServer

__all__ = ["PolicyClient", "PolicyServer"]

"""Serving a policy over openpi's websocket protocol (see README "Serving").

Modules: `msgpack_numpy` (the wire codec), `observation` (a request → the policy's observation:
camera names, image layouts, prompt, rng), `server` (`PolicyServer`: websockets, /healthz, one
inference worker thread), `client` (`PolicyClient`, the `Policy` interface over a connection),
`__main__` (`python -m pointvla_jax.serve --checkpoint EXPORT_DIR --port 8000`).
"""

from pointvla_jax.serve.client import PolicyClient
from pointvla_jax.serve.server import PolicyServer

__all__ = ["PolicyClient", "PolicyServer"]

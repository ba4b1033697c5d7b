"""A request of the websocket protocol → the observation `Policy.sample` takes.

    adapter = RequestAdapter(policy.metadata, camera_map={"cam_high": "top"}, default_prompt="fold")
    observation, rng = adapter(request)   # raises ValueError naming the bad key

The server only renames and re-lays what clients send; normalisation, the processor and point
preprocessing stay the policy's, exactly as in-process evaluation:

* `images`: {client camera: image}; a camera is renamed by `camera_map` (client → policy name,
  an empty target drops it) or must already be a policy camera. An image is uint8 (H, W, 3) or
  (3, H, W) (openpi's ALOHA clients send CHW), or float in [0, 1] of either layout; the policy's
  own check (`policy.observation.check_image`) makes it uint8 (H, W, 3).
* `prompt`: a string; absent or "" → the server's default prompt (an error if there is none).
* `state`, `point_cloud`, `point_mask`: passed on as numpy arrays; the policy checks them.
* `rng` (optional, an extension of openpi's protocol): uint32 (2,) raw key data of a
  `jax.random.PRNGKey`; the policy samples with exactly this key, so a remote rollout repeats an
  in-process one. Without it (openpi's clients) the server draws from its own sequence.
Any other key is refused: a misspelt key must not be silently ignored.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from pointvla_jax.policy.observation import check_image

RNG_KEY = "rng"
PASSED_ARRAYS = ("state", "point_cloud", "point_mask")
KNOWN_KEYS = frozenset(("images", "prompt", RNG_KEY, *PASSED_ARRAYS))


def parse_camera_map(text: str) -> dict[str, str]:
    """"cam_high=top,cam_left_wrist=wrist,cam_low=" → {client camera: policy camera ("" drops it)}."""
    mapping = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        client, sep, policy = item.partition("=")
        if not sep or not client.strip():
            raise ValueError(f"--camera_map: expected CLIENT_CAMERA=POLICY_CAMERA items separated by commas, "
                             f"got {item!r}")
        mapping[client.strip()] = policy.strip()
    return mapping


class RequestAdapter:
    """Turns decoded requests into policy observations for one policy's metadata (see module docstring)."""

    def __init__(self, metadata: Mapping, camera_map: Mapping[str, str] | None = None,
                 default_prompt: str | None = None):
        self.policy_cameras = list(metadata["cameras"])
        self.camera_map = dict(camera_map or {})
        bad = sorted(c for c in set(self.camera_map.values()) - {""} if c not in self.policy_cameras)
        if bad:
            raise ValueError(f"--camera_map names policy camera(s) {bad}; the policy's cameras are "
                             f"{self.policy_cameras}")
        self.default_prompt = default_prompt or None

    def client_cameras(self) -> dict[str, str]:
        """Every camera name a client may send → the policy camera it feeds ("" = ignored)."""
        names = {c: c for c in self.policy_cameras}
        names.update(self.camera_map)
        return names

    def __call__(self, request) -> tuple[dict, np.ndarray | None]:
        """Decoded request → (policy observation, rng key data uint32 (2,) or None)."""
        if not isinstance(request, Mapping):
            raise ValueError(f"the observation must be a map (dict) of keys to values, got {type(request).__name__}")
        unknown = sorted(map(str, set(request) - KNOWN_KEYS))
        if unknown:
            raise ValueError(f"unknown observation key(s) {unknown}; expected some of {sorted(KNOWN_KEYS)}")
        observation = {"images": self._images(request.get("images")), "prompt": self._prompt(request.get("prompt"))}
        for key in PASSED_ARRAYS:
            if key in request:
                observation[key] = np.asarray(request[key])
        return observation, self._rng(request.get(RNG_KEY))

    def _images(self, images) -> dict[str, np.ndarray]:
        if images is None and not self.policy_cameras:  # a policy without cameras (the state-only reference)
            return {}
        if images is None:
            raise ValueError(f"observation key 'images' is missing; send {{camera: image}} for the cameras "
                             f"{sorted(self.client_cameras())}")
        if not isinstance(images, Mapping):
            raise ValueError(f"'images' must be a map of camera name to image, got {type(images).__name__}")
        routes = self.client_cameras()
        out = {}
        for name, image in images.items():
            if name not in routes:
                raise ValueError(f"images: unknown camera {name!r}; the policy reads {sorted(self.policy_cameras)}"
                                 + (f", the server maps {self.camera_map}" if self.camera_map else "")
                                 + " (start the server with --camera_map CLIENT=POLICY to rename or CLIENT= to drop)")
            target = routes[name]
            if not target:
                continue
            if target in out:
                raise ValueError(f"images: two cameras feed the policy camera {target!r}")
            out[target] = check_image(image, f"images[{name!r}]")
        missing = [c for c in self.policy_cameras if c not in out]
        if missing:
            sources = {c: [k for k, v in routes.items() if v == c] for c in missing}
            raise ValueError(f"images: no image for the policy camera(s) {missing}; send one of {sources}")
        return out

    def _prompt(self, prompt) -> str:
        if prompt is None or prompt == "":
            if self.default_prompt is None:
                raise ValueError("observation key 'prompt' is missing and the server has no --default_prompt")
            return self.default_prompt
        if isinstance(prompt, np.ndarray) and prompt.ndim == 0 and prompt.dtype.kind == "U":
            prompt = str(prompt)
        if not isinstance(prompt, str):
            raise ValueError(f"'prompt' must be a string, got {type(prompt).__name__}")
        return prompt

    @staticmethod
    def _rng(rng) -> np.ndarray | None:
        if rng is None:
            return None
        rng = np.asarray(rng)
        if rng.shape != (2,) or rng.dtype != np.uint32:
            raise ValueError(f"'rng' must be uint32 (2,) key data of a jax.random.PRNGKey, got {rng.dtype} "
                             f"{rng.shape}")
        return rng

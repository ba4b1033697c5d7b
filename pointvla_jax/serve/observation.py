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
* `depth` (in place of `point_cloud`, for a policy whose export describes its depth cameras; metadata's
  `point_cloud.depth_cameras`): {depth camera: uint16 (H, W) raw units or float32 (H, W) metres}, passed
  on as numpy arrays; the policy builds its cloud with the export's depth pipeline and the request's state.
* `rng` (optional, an extension of openpi's protocol): uint32 (2,) raw key data of a
  `jax.random.PRNGKey`; the policy samples with exactly this key, so a remote rollout repeats an
  in-process one. Without it (openpi's clients) the server draws from its own sequence.
* `realtime` (optional, an extension: real-time chunking, docs/realtime_chunking.md): a map with
  `previous_actions` float (T', action_dim), the previous chunk's actions not yet executed when this
  observation was taken (robot units, row 0 at this observation's step), `delay` int d (control steps until
  this reply will be used: its first d rows are executed from the previous chunk meanwhile), and optionally
  `execute_horizon` s (default H − T'), `max_guidance` β (default 10) and `schedule` ("exp" or "linear").
  The reply's chunk is then guided to continue the previous one. Absent: today's sampling.
Any other key is refused: a misspelt key must not be silently ignored.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from pointvla_jax.policy.observation import check_image

RNG_KEY = "rng"
REALTIME_KEY = "realtime"
REALTIME_FIELDS = frozenset(("previous_actions", "delay", "execute_horizon", "max_guidance", "schedule"))
PASSED_ARRAYS = ("state", "point_cloud", "point_mask")
DEPTH_KEY = "depth"
KNOWN_KEYS = frozenset(("images", "prompt", RNG_KEY, REALTIME_KEY, DEPTH_KEY, *PASSED_ARRAYS))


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
        if DEPTH_KEY in request:
            depth = request[DEPTH_KEY]
            if not isinstance(depth, Mapping):
                raise ValueError(f"'depth' must be a map of depth camera name to (H, W) frame, got "
                                 f"{type(depth).__name__}")
            observation[DEPTH_KEY] = {str(name): np.asarray(frame) for name, frame in depth.items()}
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
    def realtime(request: Mapping, horizon: int, max_guidance: float = 10.0):
        """The request's `realtime` field as a `models.sampling.RealtimeChunking` (robot units), or None when
        absent; raises ValueError naming the bad field. The policy checks shapes against its horizon again."""
        field = request.get(REALTIME_KEY) if isinstance(request, Mapping) else None
        if field is None:
            return None
        if not isinstance(field, Mapping):
            raise ValueError(f"'realtime' must be a map with previous_actions and delay, got {type(field).__name__}")
        unknown = sorted(map(str, set(field) - REALTIME_FIELDS))
        missing = [k for k in ("previous_actions", "delay") if k not in field]
        if unknown or missing:
            raise ValueError(f"'realtime': unknown field(s) {unknown}, missing {missing}; expected previous_actions, "
                             f"delay and optionally execute_horizon, max_guidance, schedule")
        previous = np.asarray(field["previous_actions"])
        if previous.ndim != 2 or previous.dtype.kind != "f":
            raise ValueError(f"'realtime.previous_actions' must be float (T', action_dim), got {previous.dtype} "
                             f"{previous.shape}")

        def integer(name, default):
            value = field.get(name, default)
            if isinstance(value, np.integer):
                value = int(value)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"'realtime.{name}' must be an int, got {value!r}")
            return value

        guidance = field.get("max_guidance", max_guidance)
        if isinstance(guidance, bool) or not isinstance(guidance, (int, float, np.floating, np.integer)):
            raise ValueError(f"'realtime.max_guidance' must be a number, got {guidance!r}")
        schedule = field.get("schedule", "exp")
        if not isinstance(schedule, str):
            raise ValueError(f"'realtime.schedule' must be a string, got {schedule!r}")
        from pointvla_jax.models.sampling import RealtimeChunking  # jax: only where the field is used

        return RealtimeChunking(previous.astype(np.float32), integer("delay", None),
                                integer("execute_horizon", horizon - len(previous)), float(guidance), schedule)

    @staticmethod
    def _rng(rng) -> np.ndarray | None:
        if rng is None:
            return None
        rng = np.asarray(rng)
        if rng.shape != (2,) or rng.dtype != np.uint32:
            raise ValueError(f"'rng' must be uint32 (2,) key data of a jax.random.PRNGKey, got {rng.dtype} "
                             f"{rng.shape}")
        return rng

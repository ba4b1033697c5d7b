"""`Policy`: an exported PointVLA as one object — observations in, action chunks in robot units out.

    from pointvla_jax.policy import Policy
    policy = Policy.load(export_dir, dataset="", reasoning=None, seed=0)
    policy.warmup(batch_size=1)                       # compile before the first real call
    actions = policy.sample(observation)              # float32 (horizon, action_dim), robot units
    actions = policy.sample_batch([obs, ...])         # float32 (B, horizon, action_dim)
    policy.save(directory)                            # an export that Policy.load reads back identically

The object owns the module, params, normalisation statistics, processor and the point
preprocessing of its export. Input transforms (observation checks, the processor's prompt and
pixels, the state normalised with the training statistics, the point cloud cropped and sampled
by the pipeline's own function) and output transforms (un-normalise) run on the host; the model
runs in two compiled pieces, condition and chunk sampler, each compiled once per batch size (the
processor pads to max_length).

Randomness is explicit: `rng` (a jax PRNG key) draws the diffusion noise, and the point sampling
is seeded from it. With `rng=None` the policy uses its own stream, fold_in(PRNGKey(seed), call).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from pointvla_jax.core.points import check_empty_point_cloud_mode
from pointvla_jax.data.normalization import normalization_methods, normalize, unnormalize
from pointvla_jax.data.processor import VLAProcessor
from pointvla_jax.models.inference_layout import prepare_inference_params
from pointvla_jax.models.parameters import reconcile_injector
from pointvla_jax.models.pointvla import PointVLA, sample_actions
from pointvla_jax.models.sampling import RealtimeChunking
from pointvla_jax.policy.action_checks import check_chunk, far_outside
from pointvla_jax.policy.batches import flatten_images, policy_batch
from pointvla_jax.policy.export import PolicySpec, depth_description, read_export, write_export
from pointvla_jax.policy.observation import example_observation, observation_row

logger = logging.getLogger(__name__)
_POINT_STREAM = 1  # fold_in tag of the point-sampling seed, apart from the diffusion noise's key


def with_calibration(spec: PolicySpec, calibration: str) -> PolicySpec:
    """`spec` with its depth cameras (and self-filter, when the file has one) from a calibration file
    (`Policy.load(..., calibration=)`); the crop, point count and sampling stay the export's."""
    from pointvla_jax.core.cameras import CalibrationError
    from pointvla_jax.core.depth_pipeline import pipeline_from_calibration

    points = spec.point_cloud
    if points is None:
        raise ValueError(f"calibration={calibration!r}: this is a 2D policy; it reads no point cloud")
    try:
        pipeline = pipeline_from_calibration(calibration, points.crop_low, points.crop_high, points.num_points,
                                             point_dim=points.point_dim, sampling=points.sampling)
    except CalibrationError as error:
        raise ValueError(f"calibration={calibration!r}: {error}") from None
    depth = depth_description(pipeline)
    if pipeline.self_filter is None and points.depth is not None:
        depth["self_filter"] = points.depth.get("self_filter")
    if points.depth is not None:
        depth["voxel_size"] = points.depth.get("voxel_size", 0.0)
    return dataclasses.replace(spec, point_cloud=dataclasses.replace(points, depth=depth))


def select_statistics(statistics: dict, name: str = "") -> tuple[str, dict]:
    """(name, {"state": ..., "action": ...}) of dataset `name` in an export's statistics ("" = the only one)."""
    datasets = statistics["datasets"]
    if not name:
        if len(datasets) != 1:
            raise ValueError(f"the export has statistics of several datasets {sorted(datasets)}: "
                             f"choose one (dataset=NAME)")
        name = next(iter(datasets))
    if name not in datasets:
        raise ValueError(f"dataset {name!r}: the export has statistics of {sorted(datasets)} only")
    return name, datasets[name]


class Policy:
    """See the module docstring. Build with `Policy.load`; the constructor takes what an export holds.

    Attributes:
      model: the PointVLA module; params: its float32 param tree {"vlm", "fusion", "expert"}.
      statistics: the export's dataset statistics; processor: the VLAProcessor of its tokenizer files.
      spec: the `PolicySpec` (cameras, max_length, point preprocessing, datasets).
      dataset: whose statistics (un)normalise; reasoning / max_new_tokens: greedy reasoning first.
      empty_point_cloud: "error" or "no_points", what a cloud with no point inside the crop means (`load`).
      last_reasoning: (N,) int32 token ids of the last call's first row, when reasoning was generated.
    """

    def __init__(self, model: PointVLA, params: dict, statistics: dict, processor_dir: str, spec: PolicySpec, *,
                 dataset: str = "", reasoning: bool | None = None, max_new_tokens: int | None = None,
                 seed: int = 0, processor: VLAProcessor | None = None, empty_point_cloud: str = "error"):
        expert = model.config.expert
        if bool(expert.inject_blocks) != (spec.point_cloud is not None):
            raise ValueError(f"the expert {'injects' if expert.inject_blocks else 'does not inject'} points "
                             f"(inject_blocks={expert.inject_blocks}) but the spec's point_cloud is {spec.point_cloud}")
        if spec.point_cloud is not None and spec.point_cloud.point_dim != expert.point_dim:
            raise ValueError(f"the spec's point_dim {spec.point_cloud.point_dim} differs from the expert's "
                             f"{expert.point_dim}")
        self.model, self.params, self.statistics, self.spec = model, params, statistics, spec
        self.processor_dir = processor_dir
        self.processor = processor or VLAProcessor(processor_dir, spec.cameras, max_length=spec.max_length,
                                                   pad_to_max_length=True)
        self.dataset, stats = select_statistics(statistics, dataset)
        self._state_stats, self._action_stats = stats["state"], stats["action"]
        self._methods = normalization_methods(statistics["normalization"])
        self.reasoning = spec.reasoning if reasoning is None else bool(reasoning)
        self.max_new_tokens = max_new_tokens or None
        self.seed = seed
        self.empty_point_cloud = check_empty_point_cloud_mode(empty_point_cloud)
        self.depth_pipeline = (None if spec.point_cloud is None
                               else spec.point_cloud.depth_pipeline(self.empty_point_cloud))
        if self.depth_pipeline is not None and self.depth_pipeline.self_filter is not None \
                and self.depth_pipeline.self_filter.state_dim != expert.state_dim:
            raise ValueError(f"the depth pipeline's self-filter reads a joint state of "
                             f"{self.depth_pipeline.self_filter.state_dim}, the policy's state has {expert.state_dim}")
        self._base_key = jax.random.PRNGKey(seed)
        self._calls = 0
        self.last_reasoning = None
        self._inference_params = None
        self._warned: set[str] = set()  # the input entries already logged as far outside the statistics

    # -- construction ------------------------------------------------------------------------------
    @classmethod
    def load(cls, export_dir: str, dataset: str = "", reasoning: bool | None = None, seed: int = 0, *,
             config: ml_collections.ConfigDict | None = None, max_new_tokens: int | None = None,
             empty_point_cloud: str = "error", calibration: str | None = None) -> "Policy":
        """The policy of an export. `config` (its training config) is read only for an export without
        policy.json; `reasoning=None` keeps what the model was trained for; `empty_point_cloud`: what an
        observation whose cloud holds no point inside the crop means, "error" (EmptyPointCloudError) or
        "no_points" (a 2D-only row: the injector adds nothing). `calibration`: an explicit override of the
        export's depth cameras by a calibration file's (a camera re-calibrated or moved since training: its
        "self_filter" section, if it has one, replaces the export's too); the crop and sampling stay the
        export's. Without it, `observation["depth"]` goes through the cameras the training data used."""
        model, params, statistics, processor_dir, spec = read_export(export_dir, config)
        if calibration is not None:
            spec = with_calibration(spec, calibration)
        return cls(model, params, statistics, processor_dir, spec, dataset=dataset, reasoning=reasoning,
                   max_new_tokens=max_new_tokens, seed=seed, empty_point_cloud=empty_point_cloud)

    def save(self, directory: str, dtype: str = "float32", overwrite: bool = False, **metadata) -> str:
        """Writes this policy as an export (params cast to `dtype`; an existing export is replaced only with
        `overwrite`); returns the directory."""
        return write_export(directory, self.model, self.params, self.statistics, self.processor_dir, self.spec,
                            dtype, overwrite, **metadata)

    def with_expert(self, **changes) -> "Policy":
        """The same policy with its expert config changed (e.g. `skip_blocks`, or `inject_blocks=()` for the
        2D expert: the injector is dropped and observations need no point cloud); same params otherwise."""
        cfg = self.model.config
        expert = dataclasses.replace(cfg.expert, **changes)
        params = dict(self.params, expert=reconcile_injector(expert, self.params["expert"], source="the policy"))
        spec = self.spec if expert.inject_blocks else dataclasses.replace(self.spec, point_cloud=None)
        return Policy(PointVLA(dataclasses.replace(cfg, expert=expert)), params, self.statistics, self.processor_dir,
                      spec, dataset=self.dataset, reasoning=self.reasoning, max_new_tokens=self.max_new_tokens,
                      seed=self.seed, processor=self.processor, empty_point_cloud=self.empty_point_cloud)

    @property
    def inference_params(self) -> dict:
        """The params the calls run on (`models.inference_layout`), made at the first call and kept: the
        expert and the fusion with their matrices stored transposed, which makes a batch-1 chunk about twice
        as fast on CPU, and the VLM too when the policy does not reason (its condition is then one forward
        pass, faster in that layout); a reasoning policy keeps the VLM as it is, since greedy decoding's
        one-row matmuls run slower in it (docs/benchmarks.md). Memory: one more copy of those matrices
        (float32: 1.8 GB for ScaleDP_L, 3.8 GB for ScaleDP_H)."""
        if self._inference_params is None:
            transposed = ("expert", "fusion") if self.reasoning else ("expert", "fusion", "vlm")
            self._inference_params = {name: prepare_inference_params(part) if name in transposed else part
                                      for name, part in self.params.items()}
        return self._inference_params

    # -- description -------------------------------------------------------------------------------
    @property
    def use_points(self) -> bool:
        return self.spec.point_cloud is not None

    @property
    def metadata(self) -> dict:
        """What a client needs to build observations (the websocket server sends it on connect)."""
        expert, points = self.model.config.expert, self.spec.point_cloud
        return {
            "cameras": {name: list(size) if size else (list(self.spec.image_size) if self.spec.image_size else None)
                        for name, size in self.spec.cameras.items()},
            "state_dim": expert.state_dim, "action_dim": expert.action_dim, "action_horizon": expert.horizon,
            "point_cloud": None if points is None else {
                "point_dim": points.point_dim, "num_points": points.num_points, "crop_low": list(points.crop_low),
                "crop_high": list(points.crop_high), "sampling": points.sampling,
                # {camera: [H, W]} of the frames `observation["depth"]` may carry instead of a cloud
                "depth_cameras": None if self.depth_pipeline is None else {
                    c.name: [c.height, c.width] for c in self.depth_pipeline.cameras}},
            "dataset": self.dataset, "datasets": list(self.statistics["datasets"]), "reasoning": self.reasoning,
            "max_length": self.spec.max_length,
        }

    # -- transforms --------------------------------------------------------------------------------
    def model_inputs(self, observations: Sequence[Mapping], rng: jax.Array) -> dict:
        """The batch `sample_actions` reads, for these observations (module docstring of `observation`)."""
        if not observations:
            raise ValueError("sample_batch: no observations")
        point_key = jax.random.fold_in(rng, _POINT_STREAM)
        rows = []
        for index, observation in enumerate(observations):
            seed = np.asarray(jax.random.key_data(jax.random.fold_in(point_key, index))).tolist()
            try:
                rows.append(observation_row(observation, self.spec, self.model.config.expert.state_dim, seed,
                                            self.empty_point_cloud, self.depth_pipeline))
            except ValueError as error:
                raise ValueError(f"observation {index}: {error}" if len(observations) > 1 else str(error)) from None
        raw = {"images": {c: np.stack([r["images"][c] for r in rows]) for c in self.spec.cameras},
               "language_instruction": [r["language_instruction"] for r in rows],
               "state": normalize(np.stack([r["state"] for r in rows]), self._state_stats,
                                  self._methods["state"]).astype(np.float32)}
        if self.use_points:
            raw["point_cloud"] = np.stack([r["point_cloud"] for r in rows])
            raw["point_mask"] = np.stack([r["point_mask"] for r in rows])
        try:
            return flatten_images(policy_batch(raw, self.processor, train=False, use_points=self.use_points))
        except ValueError as error:
            raise ValueError(f"observation['prompt']: {error}") from None

    def unnormalize_actions(self, actions) -> np.ndarray:
        """(..., action_dim) network actions → robot units, float32."""
        return np.asarray(unnormalize(np.asarray(actions, np.float32), self._action_stats, self._methods["action"]),
                          np.float32)

    # -- inference ---------------------------------------------------------------------------------
    def _next_key(self, rng: jax.Array | None) -> jax.Array:
        if rng is not None:
            return rng
        key = jax.random.fold_in(self._base_key, self._calls)
        self._calls += 1
        return key

    def sample_batch(self, observations: Sequence[Mapping], rng: jax.Array | None = None,
                     realtime: RealtimeChunking | None = None) -> np.ndarray:
        """float32 (B, horizon, action_dim) action chunks in robot units, row b for observations[b].

        `realtime`: real-time chunking toward the previous chunks' unexecuted actions, (B, T', A) in robot
        units (`models.sampling.RealtimeChunking`); None samples as before.

        Never returns a NaN or inf action: such a chunk raises `policy.action_checks.NonFiniteActionError` (a
        ValueError) naming the input that drove it out of range (a state or previous action far outside the
        export's dataset statistics, with the statistic); such an input is also logged once as a warning."""
        key = self._next_key(rng)
        observations = list(observations)
        batch = self.model_inputs(observations, key)
        rows = None if len(observations) == 1 else [f"observations[{b}]['state']" for b in range(len(observations))]
        state = np.asarray(batch["state"])
        findings = far_outside("observation['state']", state if rows else state[0], self._state_stats,
                               self._methods["state"], self.dataset, rows=rows)
        if realtime is not None:
            expert = self.model.config.expert
            previous = np.asarray(realtime.previous_actions, np.float32)
            previous = previous[None] if previous.ndim == 2 else previous
            if previous.ndim != 3 or previous.shape[-1] != expert.action_dim:
                raise ValueError(f"realtime.previous_actions: expected (B, T', {expert.action_dim}) robot-unit "
                                 f"actions, got {previous.shape}")
            network = normalize(previous, self._action_stats, self._methods["action"]).astype(np.float32)
            findings += far_outside("realtime.previous_actions", network if len(previous) > 1 else network[0],
                                    self._action_stats, self._methods["action"], self.dataset)
            realtime = dataclasses.replace(realtime, previous_actions=network).checked(
                expert.horizon, expert.action_dim, len(observations))
        self._warn_far_outside(findings)
        out = sample_actions(self.model, self.inference_params, key, batch, reasoning=self.reasoning,
                             max_new_tokens=self.max_new_tokens, realtime=realtime)
        if out.reasoning is not None:
            self.last_reasoning = np.asarray(out.reasoning[0, :int(out.num_reasoning_tokens[0])])
        # A robot never receives a NaN or inf action: refused, naming the input that drove the chunk there.
        return check_chunk(self.unnormalize_actions(out.actions), findings, "the policy")

    def _warn_far_outside(self, findings: list) -> None:
        """Logs each input entry far outside the export's dataset statistics (`policy.action_checks`), once per
        entry and policy: the chunk sampled from it may be finite and still wrong."""
        for _, description in findings:
            entry = description.split(" = ")[0]
            if entry not in self._warned:
                self._warned.add(entry)
                logger.warning("%s: far outside the data the policy was trained on (warned once per entry)",
                               description)

    def sample(self, observation: Mapping, rng: jax.Array | None = None,
               realtime: RealtimeChunking | None = None) -> np.ndarray:
        """float32 (horizon, action_dim) action chunk in robot units for one observation (`realtime`: its
        previous_actions (T', action_dim) in robot units, see `sample_batch`)."""
        return self.sample_batch([observation], rng, realtime)[0]

    def example_observation(self, seed: int = 0, prompt: str = "pick up the object") -> dict:
        """A valid observation of this policy's shapes (`policy.observation.example_observation`)."""
        return example_observation(self.metadata, seed, prompt)

    def warmup(self, batch_size: int = 1) -> None:
        """Compiles for `batch_size` rows (condition, reasoning and sampler), so the first real call is not
        slower than the rest. Does not advance the policy's own rng stream."""
        jax.block_until_ready(jnp.asarray(
            self.sample_batch([self.example_observation()] * batch_size, jax.random.PRNGKey(0))))
        self.last_reasoning = None

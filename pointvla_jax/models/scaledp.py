"""ScaleDP, DexVLA's diffusion-transformer action expert, with PointVLA's point injector.

The expert predicts the noise ε in a noisy action chunk (or, with `prediction_type`, the
clean chunk or v) from the VLM condition, the robot state and the diffusion timestep: `c = t_emb(t) + cond_obs_emb(
combine([cond, state]))` drives adaLN-Zero modulations in `depth` DiT blocks.
Blocks listed in `inject_blocks` add point-cloud features after they run
(`injector.py`); blocks in `skip_blocks` are left out (the skip-block analysis).

The parameter tree mirrors DexVLA's `policy_head.*` names (see
`pointvla_jax/convert/scaledp.py`), so converted checkpoints load one-to-one.

From-scratch initialisation follows DexVLA's `ScaleDP.initialize_weights` (the DiT recipe):
xavier-uniform Linear weights with zero biases, `cond_obs_emb` and the timestep MLP normal(0.02),
`pos_embed` normal(0.02), and zero adaLN modulations and final linear, so every block starts as the
identity and the untrained expert predicts ε̂ = 0. Converted checkpoints overwrite all of it.

Axes: B batch, T chunk steps (= horizon), A action dim, D width, N heads,
H head dim, S diffusion steps of a sampling schedule.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from pointvla_jax.core.points import check_point_cloud
from pointvla_jax.models.attention import attention
from pointvla_jax.models.injector import PointInjector
from pointvla_jax.models.remat import remat_block

# What the models compute in (parameters stay float32): the expert's `dtype` and the VLM's `vlm_dtype`.
COMPUTE_DTYPES = ("float32", "bfloat16")
PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")
POINT_INPUTS = ("cloud", "constant")
SCALEDP_SIZES = {
    "ScaleDP_H": dict(depth=32, width=1280, num_heads=16),
    "ScaleDP_L": dict(depth=24, width=1024, num_heads=16),
}


@dataclasses.dataclass(frozen=True)
class ScaleDPConfig:
    """Sizes and options of the expert. `inject_blocks=()` is the vanilla 2D DexVLA expert."""

    depth: int = 32
    width: int = 1280
    num_heads: int = 16
    action_dim: int = 14
    state_dim: int = 14
    cond_dim: int = 1536
    horizon: int = 50
    inject_blocks: tuple[int, ...] = ()
    point_dim: int = 3
    mlp_ratio: float = 4.0
    combine_hidden_dim: int = 1024
    frequency_dim: int = 256
    # DexVLA computes the timestep frequencies in bfloat16 and rounds the
    # sinusoidal embedding to bfloat16; exact parity with its checkpoints needs it.
    bf16_timestep_embedding: bool = True
    skip_blocks: tuple[int, ...] = ()
    point_hidden_dim: int = 128
    point_out_dim: int = 128
    point_stages: int = 4
    injector_bottleneck_dim: int = 32
    injector_hidden_dim: int | None = None  # adapter MLP width; None = width // 2
    # What the point encoder reads: the observation's cloud, or ("constant", an ablation) the same cloud for
    # every sample (one point at the origin), so the injector trains and adds as in PointVLA with every
    # parameter it has, but carries nothing of the scene: a control of equal capacity.
    point_input: str = "cloud"
    # Compute dtype of matmuls ("float32" or "bfloat16"); parameters stay float32.
    dtype: str = "float32"
    # What the network outputs: DexVLA's checkpoints predict the noise ("epsilon"). "sample" (the clean
    # chunk) weighs every noise level equally in action space, so the nearly-pure-noise steps, where the
    # condition alone decides the chunk, are learnt as fast as the rest (experiments/sim/README.md);
    # "v_prediction" is Salimans & Ho's v. Training and sampling both read it.
    prediction_type: str = "epsilon"
    # Length of the diffusion schedule the expert was trained on (DexVLA's `num_train_timesteps`, 100);
    # training draws timesteps below it and sampling strides through it (`models.sampling.expert_scheduler`).
    num_train_timesteps: int = 100

    def __post_init__(self):
        object.__setattr__(self, "inject_blocks", tuple(int(i) for i in self.inject_blocks))
        object.__setattr__(self, "skip_blocks", tuple(int(i) for i in self.skip_blocks))
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} is not divisible by num_heads {self.num_heads}")
        for name in ("inject_blocks", "skip_blocks"):
            blocks = getattr(self, name)
            outside = [i for i in blocks if not 0 <= i < self.depth]
            if outside:
                raise ValueError(f"{name} {outside} are outside the expert's blocks 0..{self.depth - 1}")
            if len(set(blocks)) != len(blocks):
                raise ValueError(f"{name} {blocks} lists a block twice")
        both = sorted(set(self.inject_blocks) & set(self.skip_blocks))
        if both:
            raise ValueError(f"blocks {both} are both injected and skipped")
        if self.point_dim not in (3, 6):
            raise ValueError(f"point_dim must be 3 (xyz) or 6 (xyz+rgb), got {self.point_dim}")
        if self.dtype not in COMPUTE_DTYPES:
            raise ValueError(f"dtype must be one of {COMPUTE_DTYPES}, got {self.dtype!r}")
        if isinstance(self.num_train_timesteps, bool) or not isinstance(self.num_train_timesteps, int) \
                or self.num_train_timesteps < 1:
            raise ValueError(f"num_train_timesteps must be a positive integer, got {self.num_train_timesteps!r}")
        if self.point_input not in POINT_INPUTS:
            raise ValueError(f"point_input must be one of {POINT_INPUTS}, got {self.point_input!r}")
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {self.prediction_type!r}")

    @classmethod
    def named(cls, name: str, **overrides) -> "ScaleDPConfig":
        """`ScaleDPConfig.named("ScaleDP_H", inject_blocks=(11, 12, 13, 14, 15))`."""
        if name not in SCALEDP_SIZES:
            raise ValueError(f"unknown ScaleDP size {name!r}; known: {sorted(SCALEDP_SIZES)}")
        return cls(**{**SCALEDP_SIZES[name], **overrides})

    @property
    def compute_dtype(self) -> jnp.dtype:
        return jnp.dtype(self.dtype)


def timestep_frequencies(half: int, bf16_like_dexvla: bool, max_period: float = 10000.0) -> np.ndarray:
    """(half,) float32 frequencies exp(-ln(max_period) · k / half).

    With `bf16_like_dexvla`, every op rounds to bfloat16 as PyTorch does for
    DexVLA's `torch.arange(..., dtype=torch.bfloat16)` chain: the arange, the
    scaling, the division and the exp each round once. XLA would fuse the chain
    and round once, so the table is built here as a constant.
    """
    steps = np.arange(half, dtype=np.float32)
    if not bf16_like_dexvla:
        return np.exp(np.float32(-math.log(max_period)) * steps / np.float32(half)).astype(np.float32)
    bf16 = ml_dtypes.bfloat16

    def rounded(values: np.ndarray) -> np.ndarray:
        return values.astype(bf16).astype(np.float32)

    scaled = rounded(np.float32(-math.log(max_period)) * rounded(steps))
    return rounded(np.exp(rounded(scaled / np.float32(half))))


def layer_norm(x: Float[Array, "... D"], eps: float = 1e-6) -> Float[Array, "... D"]:
    """LayerNorm without affine parameters, two-pass statistics in float32 (as torch)."""
    x32 = x.astype(jnp.float32)
    centered = x32 - jnp.mean(x32, axis=-1, keepdims=True)
    variance = jnp.mean(jnp.square(centered), axis=-1, keepdims=True)
    return centered * jax.lax.rsqrt(variance + eps)


def modulate(x: Float[Array, "B T D"], shift: Float[Array, "B D"], scale: Float[Array, "B D"]) -> Float[Array, "B T D"]:
    return x * (1 + scale[:, None, :]) + shift[:, None, :]


# DiT's initialisation (see the module docstring); Dense biases default to zero in Flax.
XAVIER = nn.initializers.xavier_uniform()
SMALL_NORMAL = nn.initializers.normal(0.02)
ZEROS = nn.initializers.zeros


class SelfAttention(nn.Module):
    width: int
    num_heads: int
    dtype: jnp.dtype = jnp.float32
    implementation: str = "xla"  # attention.ATTENTION_IMPLEMENTATIONS

    @nn.compact
    def __call__(self, x: Float[Array, "B T D"]) -> Float[Array, "B T D"]:
        batch, length, _ = x.shape
        head_dim = self.width // self.num_heads
        qkv = nn.Dense(3 * self.width, dtype=self.dtype, kernel_init=XAVIER, name="qkv")(x)
        q, k, v = jnp.split(qkv.reshape(batch, length, 3, self.num_heads, head_dim), 3, axis=2)
        out = attention(q[:, :, 0], k[:, :, 0], v[:, :, 0], implementation=self.implementation)
        out = out.reshape(batch, length, self.width)
        return nn.Dense(self.width, dtype=self.dtype, kernel_init=XAVIER, name="proj")(out)


class Mlp(nn.Module):
    hidden_dim: int
    out_dim: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Float[Array, "B T D"]) -> Float[Array, "B T D"]:
        x = nn.gelu(nn.Dense(self.hidden_dim, dtype=self.dtype, kernel_init=XAVIER, name="fc1")(x), approximate=True)
        return nn.Dense(self.out_dim, dtype=self.dtype, kernel_init=XAVIER, name="fc2")(x)


class ScaleDPBlock(nn.Module):
    """An adaLN-Zero DiT block; `modulation` is precomputed so samplers can batch it over steps."""

    width: int
    num_heads: int
    mlp_ratio: float
    dtype: jnp.dtype = jnp.float32
    attention: str = "xla"

    def setup(self):
        self.attn = SelfAttention(self.width, self.num_heads, dtype=self.dtype, implementation=self.attention)
        self.mlp = Mlp(int(self.width * self.mlp_ratio), self.width, dtype=self.dtype)
        self.adaLN_modulation = nn.Dense(6 * self.width, dtype=self.dtype, kernel_init=ZEROS)

    def modulation(self, c: Float[Array, "... D"]) -> Float[Array, "... 6D"]:
        return self.adaLN_modulation(nn.silu(c)).astype(jnp.float32)

    def __call__(self, x: Float[Array, "B T D"], modulation: Float[Array, "B 6D"]) -> Float[Array, "B T D"]:
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = jnp.split(modulation, 6, axis=-1)
        x = x + gate_msa[:, None] * self.attn(modulate(layer_norm(x), shift_msa, scale_msa))
        return x + gate_mlp[:, None] * self.mlp(modulate(layer_norm(x), shift_mlp, scale_mlp))


class FinalLayer(nn.Module):
    width: int
    out_dim: int
    dtype: jnp.dtype = jnp.float32

    def setup(self):
        self.adaLN_modulation = nn.Dense(2 * self.width, dtype=self.dtype, kernel_init=ZEROS)
        self.linear = nn.Dense(self.out_dim, dtype=self.dtype, kernel_init=ZEROS)

    def modulation(self, c: Float[Array, "... D"]) -> Float[Array, "... 2D"]:
        return self.adaLN_modulation(nn.silu(c)).astype(jnp.float32)

    def __call__(self, x: Float[Array, "B T D"], modulation: Float[Array, "B 2D"]) -> Float[Array, "B T A"]:
        shift, scale = jnp.split(modulation, 2, axis=-1)
        return self.linear(modulate(layer_norm(x), shift, scale)).astype(jnp.float32)


@dataclasses.dataclass(frozen=True)
class DenoiseContext:
    """What stays fixed while one chunk is denoised; leaves carry a leading step axis S when batched.

    block_modulations: per run block, (…, B, 6D) float32; final_modulation: (…, B, 2D);
    point_embedding: (B, D) or None; has_points: (B,) bool or None.
    """

    block_modulations: tuple[Array, ...]
    final_modulation: Array
    point_embedding: Array | None
    has_points: Array | None

    def step(self, index) -> "DenoiseContext":
        """The context of step `index` of a schedule's context (leading step axis S dropped)."""
        return DenoiseContext(tuple(m[index] for m in self.block_modulations), self.final_modulation[index],
                              self.point_embedding, self.has_points)


jax.tree_util.register_dataclass(
    DenoiseContext, data_fields=["block_modulations", "final_modulation", "point_embedding", "has_points"],
    meta_fields=[])


class ScaleDP(nn.Module):
    """ScaleDP expert: `apply({"params": p}, noisy_actions, timesteps, cond, state, points=None)` → ε̂.

    `remat` (remat.REMAT_POLICIES) rematerialises each block; `attention` picks the attention
    implementation (attention.ATTENTION_IMPLEMENTATIONS). Neither changes the params or the numbers.
    """

    config: ScaleDPConfig
    remat: str = "none"
    attention: str = "xla"

    def setup(self):
        cfg = self.config
        dtype = cfg.compute_dtype
        self.combine = CombineMLP(cfg.combine_hidden_dim, cfg.cond_dim, dtype=dtype)
        self.x_embedder = nn.Dense(cfg.width, dtype=dtype, kernel_init=XAVIER)
        self.pos_embed = self.param("pos_embed", SMALL_NORMAL, (1, cfg.horizon, cfg.width))
        self.t_embedder = TimestepMLP(cfg.width, dtype=dtype)
        self.cond_obs_emb = nn.Dense(cfg.width, dtype=dtype, kernel_init=SMALL_NORMAL)
        block = remat_block(ScaleDPBlock, self.remat)
        self.blocks = [block(cfg.width, cfg.num_heads, cfg.mlp_ratio, dtype=dtype, attention=self.attention)
                       for _ in range(cfg.depth)]
        self.final_layer = FinalLayer(cfg.width, cfg.action_dim, dtype=dtype)
        if cfg.inject_blocks:
            self.injector = point_injector(cfg)

    @property
    def run_blocks(self) -> tuple[int, ...]:
        """Indices of the blocks that run; at init all of them, so skipped blocks still get parameters."""
        if self.is_initializing():
            return tuple(range(self.config.depth))
        return tuple(i for i in range(self.config.depth) if i not in self.config.skip_blocks)

    # -- pieces that samplers compute once per chunk ------------------------------------------
    def encode_condition(self, cond: Float[Array, "B C"], state: Float[Array, "B S"]) -> Float[Array, "B D"]:
        """cond_obs_emb(combine([cond, state])): the timestep-independent part of c."""
        combined = self.combine(jnp.concatenate([cond, state], axis=-1))
        return self.cond_obs_emb(combined).astype(jnp.float32)

    def embed_timesteps(self, timesteps: Int[Array, "*S"]) -> Float[Array, "*S D"]:
        cfg = self.config
        half = cfg.frequency_dim // 2
        freqs = jnp.asarray(timestep_frequencies(half, cfg.bf16_timestep_embedding))
        args = timesteps.astype(jnp.float32)[..., None] * freqs
        embedding = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
        if cfg.bf16_timestep_embedding:
            embedding = embedding.astype(jnp.bfloat16).astype(jnp.float32)
        return self.t_embedder(embedding).astype(jnp.float32)

    def modulations(self, c: Float[Array, "... B D"]) -> tuple[tuple[Array, ...], Array]:
        """adaLN modulations of the run blocks and the final layer; any leading axes batch into one matmul."""
        return tuple(self.blocks[i].modulation(c) for i in self.run_blocks), self.final_layer.modulation(c)

    def encode_points(self, points: Float[Array, "B N C"], points_mask: Bool[Array, "B N"] | None = None
                      ) -> tuple[Float[Array, "B D"], Bool[Array, " B"]]:
        check_expert_points(self.config, points, points_mask)
        return self.injector.encode(points, points_mask)

    def context(self, timesteps: Int[Array, " B"] | Int[Array, "steps 1"], cond: Float[Array, "B C"],
                state: Float[Array, "B S"], points: Float[Array, "B N P"] | None = None,
                points_mask: Bool[Array, "B N"] | None = None) -> DenoiseContext:
        """Everything but the noisy sample: c = t_emb(t) + cond_obs_emb(combine([cond, state])), its adaLN
        modulations, and the point embedding. The training forward passes one timestep per row, (B,); a
        sampler passes its whole schedule, (steps, 1), and gets every step's modulations with a leading steps axis.
        """
        width = self.config.width
        t_emb = self.embed_timesteps(timesteps.reshape(-1)).reshape(timesteps.shape + (width,))
        c = t_emb + self.encode_condition(cond, state)
        block_modulations, final_modulation = self.modulations(c)
        point_embedding = has_points = None
        require_points(self.config, points)
        check_expert_batch(cond, state, points)
        if self.config.inject_blocks:
            point_embedding, has_points = self.encode_points(points, points_mask)
        return DenoiseContext(block_modulations, final_modulation, point_embedding, has_points)

    # -- the network ---------------------------------------------------------------------------
    def denoise(self, noisy_actions: Float[Array, "B T A"], context: DenoiseContext) -> Float[Array, "B T A"]:
        """ε̂ for one step given that step's precomputed modulations and point features."""
        x = self.x_embedder(noisy_actions).astype(jnp.float32) + self.pos_embed
        for modulation, index in zip(context.block_modulations, self.run_blocks):
            x = self.blocks[index](x, modulation)
            if index in self.config.inject_blocks and context.point_embedding is not None:
                x = self.injector.inject(index, x, context.point_embedding, context.has_points)
        return self.final_layer(x, context.final_modulation)

    def __call__(self, noisy_actions: Float[Array, "B T A"], timesteps: Int[Array, " B"], cond: Float[Array, "B C"],
                 state: Float[Array, "B S"], points: Float[Array, "B N P"] | None = None,
                 points_mask: Bool[Array, "B N"] | None = None) -> Float[Array, "B T A"]:
        """Predicted noise (B, T, A) float32.

        noisy_actions (B, horizon, action_dim) f32; timesteps (B,) int32; cond
        (B, cond_dim) f32; state (B, state_dim) f32; points (B, N, point_dim) f32
        or None (2D only); points_mask (B, N) bool or None (all valid). A sample
        whose mask has no valid point gets no injection (a 2D-only sample).
        """
        check_expert_inputs(self.config, noisy_actions, timesteps, cond, state)
        if points is None and self.config.inject_blocks and self.is_initializing():
            # init without a cloud: a dummy one builds the point branch's parameters
            points = jnp.zeros((noisy_actions.shape[0], 1, self.config.point_dim), jnp.float32)
        return self.denoise(noisy_actions, self.context(timesteps, cond, state, points, points_mask))


class CombineMLP(nn.Module):
    """DexVLA's `combine`: Linear(cond+state, 1024), ReLU, Linear(1024, 1024), ReLU, Linear(1024, cond)."""

    hidden_dim: int
    out_dim: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Float[Array, "B I"]) -> Float[Array, "B C"]:
        x = nn.relu(nn.Dense(self.hidden_dim, dtype=self.dtype, kernel_init=XAVIER, name="fc_0")(x))
        x = nn.relu(nn.Dense(self.hidden_dim, dtype=self.dtype, kernel_init=XAVIER, name="fc_1")(x))
        return nn.Dense(self.out_dim, dtype=self.dtype, kernel_init=XAVIER, name="fc_2")(x)


class TimestepMLP(nn.Module):
    """DexVLA's `t_embedder.mlp`: Linear(256, D), SiLU, Linear(D, D)."""

    width: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, embedding: Float[Array, "... F"]) -> Float[Array, "... D"]:
        x = nn.silu(nn.Dense(self.width, dtype=self.dtype, kernel_init=SMALL_NORMAL, name="fc_0")(embedding))
        return nn.Dense(self.width, dtype=self.dtype, kernel_init=SMALL_NORMAL, name="fc_1")(x)


def point_injector(config: ScaleDPConfig) -> PointInjector:
    """The injector module a config describes (unbound)."""
    return PointInjector(config.inject_blocks, config.width, config.point_hidden_dim, config.point_out_dim,
                         config.point_stages, config.injector_bottleneck_dim, config.injector_hidden_dim,
                         dtype=config.compute_dtype, read_scene=config.point_input == "cloud")


def init_injector(config: ScaleDPConfig, rng: jax.Array) -> dict:
    """Fresh injector parameters alone (the `injector` subtree), without building the whole expert."""
    injector = point_injector(config)
    variables = jax.jit(lambda key: injector.init(key, config.horizon, config.point_dim,
                                                  method=PointInjector.initialize))(rng)
    return variables["params"]


def check_expert_inputs(config: ScaleDPConfig, noisy_actions, timesteps, cond, state) -> None:
    """Raises a ValueError naming the input whose shape or dtype does not fit `config`."""
    batch = noisy_actions.shape[0] if noisy_actions.ndim else None
    expected = {
        "noisy_actions": (noisy_actions, (batch, config.horizon, config.action_dim)),
        "timesteps": (timesteps, (batch,)),
        "cond": (cond, (batch, config.cond_dim)),
        "state": (state, (batch, config.state_dim)),
    }
    for name, (value, shape) in expected.items():
        if tuple(value.shape) != shape:
            raise ValueError(f"{name} has shape {tuple(value.shape)}, expected {shape} "
                             "(batch, and horizon / action_dim / cond_dim / state_dim of the ScaleDPConfig)")
    if not jnp.issubdtype(timesteps.dtype, jnp.integer):
        raise ValueError(f"timesteps must be integers, got dtype {timesteps.dtype}")


def require_points(config: ScaleDPConfig, points) -> None:
    """Points exactly when the expert has a point branch."""
    if config.inject_blocks and points is None:
        raise ValueError(f"this expert injects points into blocks {config.inject_blocks}: "
                         "pass `points`, or build it with inject_blocks=() for 2D inputs")
    if not config.inject_blocks and points is not None:
        raise ValueError("points were given to an expert with inject_blocks=(): it has no point branch")


def check_expert_arguments(config: ScaleDPConfig, noisy_actions, timesteps, cond, state, points=None,
                           points_mask=None) -> None:
    """Every check of a forward pass, for callers that validate eagerly before a compiled call (the sampler):
    shapes and dtypes, points present iff injected, and (on concrete arrays) finite, non-empty clouds."""
    check_expert_inputs(config, noisy_actions, timesteps, cond, state)
    for name, value in (("cond", cond), ("state", state)):
        _check_finite(name, value)
    require_points(config, points)
    if points is not None:
        check_expert_points(config, points, points_mask)


def _check_finite(name: str, value) -> None:
    """A NaN/inf condition or state would come back as a whole chunk of NaN actions: refuse it by row."""
    if isinstance(value, (jax.core.Tracer, jax.ShapeDtypeStruct)):
        return
    finite = np.isfinite(np.asarray(value)).reshape(len(value), -1).all(-1)
    if not finite.all():
        raise ValueError(f"{name} is non-finite (NaN or inf) in rows {np.flatnonzero(~finite).tolist()}")


def check_expert_points(config: ScaleDPConfig, points, points_mask) -> None:
    """Shape checks always; NaN / empty checks when concrete. An all-invalid sample is a 2D-only sample."""
    if points_mask is not None and not isinstance(points_mask, jax.core.Tracer) \
            and not isinstance(points, jax.core.Tracer):
        if tuple(points_mask.shape) != tuple(points.shape[:2]):
            raise ValueError(f"points_mask has shape {tuple(points_mask.shape)}, expected {tuple(points.shape[:2])}")
        points = np.where(np.asarray(points_mask, bool)[..., None], np.asarray(points), 0.0)
        points_mask = None
    check_point_cloud(points, points_mask, point_dim=config.point_dim)


def check_expert_batch(cond, state, points) -> None:
    """The expert's inputs share one batch, and a point cloud is batched (B, N, C): otherwise a ValueError
    naming both shapes, where the network would fail inside Flax (a param shape error, a concatenation)."""
    if points is not None and len(points.shape) != 3:
        raise ValueError(f"points: expected a batch of clouds (B, N, C), got shape {tuple(points.shape)} "
                         "(add the batch axis: points[None])")
    inputs = {"cond": cond, "state": state, **({"points": points} if points is not None else {})}
    batches = {name: value.shape[0] for name, value in inputs.items() if len(value.shape) >= 1}
    if len(set(batches.values())) > 1:
        shapes = ", ".join(f"{name} {tuple(inputs[name].shape)}" for name in batches)
        raise ValueError(f"the expert's inputs disagree on the batch size: {shapes}")


@functools.partial(jax.jit, static_argnums=(0, 2, 3))
def init_scaledp(config: ScaleDPConfig, rng: jax.Array, batch_size: int = 1, num_points: int = 16) -> dict:
    """Fresh parameters of the expert (DiT / adaLN-Zero init, module docstring) and injector, float32.

    Compiled (once per config): op by op, every initializer and every layer of the dummy forward pass would be
    compiled on its own, about 3x slower for the tiny test expert."""
    model = ScaleDP(config)
    noisy = jnp.zeros((batch_size, config.horizon, config.action_dim), jnp.float32)
    points = jnp.zeros((batch_size, num_points, config.point_dim), jnp.float32) if config.inject_blocks else None
    variables = model.init(rng, noisy, jnp.zeros((batch_size,), jnp.int32),
                           jnp.zeros((batch_size, config.cond_dim), jnp.float32),
                           jnp.zeros((batch_size, config.state_dim), jnp.float32), points)
    return variables["params"]
